r"""The bump stops in a time-domain fit: how long the fitted motion touches each one, and what that
says about the fit.

- A fit with the stops (the model's own, their clearances free or not) reports each stop's contact
  in the fitted motion. A free clearance is identified only by the samples in contact on its side:
  (:func:`open_clearances`) where the data do not need that contact, they say only that the
  clearance is at least its fitted value (the motion reaches no further): its interval is open
  above.
- A linear fit (``linear=True``: the stops left out) reports which of the model's stops the
  fitted motion would have touched, and when: there the linear model cannot follow the record.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..model import Model
from ..simulate import SimConfig, simulate, stop_contacts

OUT_OF_REACH = 10.0  # m: a clearance no motion of a ride model reaches
CHI2_1_95 = 3.841458820694124  # the 95 % point of chi-squared with one degree of freedom


def linear_part(model: Model) -> Model:
    """``model`` without its bump stops, every other value as it is (its parameters, not its file:
    a fit's values need not make a file that parses, e.g. inertias off the triangle inequality)."""
    params = {k: v for k, v in model.params.items() if k != "bump_stop"}
    return dataclasses.replace(model, topology=dataclasses.replace(model.topology, bump_stops=()), params=params)


def fitted_contacts(stops: Model, fitted: Model, data) -> list[dict]:
    """:func:`vehjax.simulate.stop_contacts` of ``fitted``'s motion over the record's inputs (the
    fit's own discretisation: no damper lag), against the stops of ``stops``."""
    config = SimConfig(dt=data.dt, damper_lag=0.0, velocity_tau=0.0)
    names, y = simulate(fitted, np.asarray(data.road), config=config)
    return stop_contacts(stops, names, y, data.dt, float(data.t[0]))


def open_clearances(names, fitted: Model, data, cost: float, skip: int = 0) -> dict[int, str]:
    """``{k: warning}`` for each free clearance ``names[k]`` whose stop's contact on that side the
    data do not need: moved out of reach (:data:`OUT_OF_REACH`), the fit's cost rises by less than
    a 95 % likelihood-ratio test's threshold (:math:`\tfrac12\\chi^2_{1,0.95}\\,s^2`, with
    :math:`s^2 = 2\\,\\mathrm{cost}/(m - p)` the residuals' variance). The data then say only that
    the clearance is at least where the fitted motion reaches. ``skip``: the samples the fit's
    residuals leave out."""
    from .parameters import set_parameters
    from .problem import predict

    measured = np.asarray(data.values)[skip:]
    scale = np.sqrt(np.mean(measured**2, axis=0))
    s2 = 2 * cost / max(measured.size - len(names), 1)
    out = {}
    for k, n in enumerate(names):
        if ".bump_stop.clearance." not in n:
            continue
        away = predict(set_parameters(fitted, {n: OUT_OF_REACH}), data)[skip:]
        rise = 0.5 * float(np.sum(((away - measured) / scale) ** 2)) - cost
        if rise < 0.5 * CHI2_1_95 * s2:
            out[k] = (
                f"not identifiable: '{n}': the data do not need that stop's contact (out of reach, the fit's cost "
                f"rises by {rise:.3g}, less than {0.5 * CHI2_1_95 * s2:.3g}): they say only that the clearance is at "
                "least the fitted value; its interval is open above"
            )
    return out


def linear_fit_warnings(contacts: list[dict]) -> list[str]:
    """A warning for each of the model's stops a linear fit's motion would have touched."""
    out = []
    for c in contacts:
        if c["contact_s"] > 0:
            sides = " and ".join(f"{s} {c[f'{s}_s']:.3g} s" for s in ("compression", "rebound") if c[f"{s}_s"] > 0)
            out.append(
                f"a linear model: the fitted motion would have touched the stop of '{c['mount']}' ({sides}, from "
                f"t = {c['first_contact_t']:.3f} s, {1e3 * c['max_penetration']:.1f} mm past its clearance), and a "
                "linear model has no stop there: fit with the stops (not linear), or a record that stays off them"
            )
    return out
