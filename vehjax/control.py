r"""Baseline semi-active damper controllers, pure JAX.

A :class:`Controller` is a pair of pure functions over a parameter pytree ``params``:
``init(params, n_dampers) -> state`` and ``apply(params, obs, state) -> (command, state)``, where
``obs`` is a :class:`vehjax.simulate.Observation` (per damper, along its axis) and ``command`` the
damping coefficients (N s/m). Commands are held for one control step and clipped to each damper's
[min, max] by the simulator. Parameters are arrays, so a batch of gains is one ``vmap``.

Sign convention (Karnopp): the damper's ``body`` end is the sprung side (the cab, velocity
:math:`\dot z_s` = ``obs.v_body``), its ``to`` end the unsprung side (the frame, :math:`\dot z_u` =
``obs.v_to``), and :math:`v = \dot z_s - \dot z_u` (``obs.v_rel``). The damper pushes the sprung
side with :math:`-c\,v`.

- passive: :math:`c = c_p`.
- skyhook, continuous (clipped): the force of a damper to the sky, :math:`-c_{sky}\dot z_s`, where
  the damper can make it: :math:`c = c_{sky}\dot z_s / v` if :math:`\dot z_s v > 0`, else
  :math:`c_{min}`; clipped to [min, max].
- skyhook, on–off: :math:`c_{max}` if :math:`\dot z_s v > 0`, else :math:`c_{min}`.
- groundhook: the force :math:`-c_{gnd}\dot z_u` on the unsprung side (which the damper pushes with
  :math:`+c\,v`): :math:`c = -c_{gnd}\dot z_u / v` if :math:`-\dot z_u v > 0`, else :math:`c_{min}`.
- hybrid: :math:`c = \alpha\,c_{sky}(\ldots) + (1-\alpha)\,c_{gnd}(\ldots)`, each term as above
  (zero where its condition fails), then clipped.
- alternating: :math:`c_{min}` and :math:`c_{max}` on alternate steps (a stress test of the
  discretisation, not a controller anyone would use).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax.numpy as jnp
import numpy as np

from .model import Model


@dataclasses.dataclass(frozen=True)
class Controller:
    """A semi-active control law: ``init(params, n) -> state``, ``apply(params, obs, state) ->
    (command, state)``. Hashable (a static argument of ``jit``). ``observes``: False for a law
    whose commands never depend on the sensor signals of ``obs`` (its bounds ``c_min``/``c_max``
    aside): a rollout then runs it open loop (:func:`vehjax.simulate.rollout_from`: the same
    trajectory, faster), handing it an ``obs`` whose sensor signals are NaN. Mark only laws that
    do not read them: a comparison with NaN is False, so a switching law marked so would quietly
    command its fallback, not fail."""

    name: str
    apply: Callable[[Any, Any, Any], tuple]
    init: Callable[[Any, int], Any] = lambda params, n: ()
    observes: bool = True


_TINY = 1e-12  # m^2/s^2: guards c = F / v at v = 0 (the result is clipped to c_max there)


def _ratio(force_per_gain, v):
    """``force / v`` where the sign condition ``force * v > 0`` holds, else 0."""
    ok = force_per_gain * v > 0
    return jnp.where(ok, force_per_gain * v / (v * v + _TINY), 0.0)


def _passive(params, obs, state):
    return jnp.broadcast_to(params["c"], obs.v_rel.shape), state


def _skyhook(params, obs, state):
    c = params["c_sky"] * _ratio(obs.v_body, obs.v_rel)
    return jnp.where(obs.v_body * obs.v_rel > 0, c, obs.c_min), state


def _skyhook_onoff(params, obs, state):
    return jnp.where(obs.v_body * obs.v_rel > 0, obs.c_max, obs.c_min), state


def _groundhook(params, obs, state):
    c = params["c_gnd"] * _ratio(-obs.v_to, obs.v_rel)
    return jnp.where(-obs.v_to * obs.v_rel > 0, c, obs.c_min), state


def _hybrid(params, obs, state):
    alpha = params["alpha"]
    c = alpha * params["c_sky"] * _ratio(obs.v_body, obs.v_rel) + (1 - alpha) * params["c_gnd"] * _ratio(-obs.v_to, obs.v_rel)
    return jnp.maximum(c, obs.c_min), state


def _alternating(params, obs, state):
    return jnp.where(state % 2 == 0, obs.c_min, obs.c_max), state + 1


def passive() -> Controller:
    """Fixed damping ``params = {"c": (n,) or scalar}`` (N s/m)."""
    return _PASSIVE


def skyhook() -> Controller:
    """Continuous clipped skyhook, ``params = {"c_sky": gain}`` (N s/m)."""
    return _SKYHOOK


def skyhook_onoff() -> Controller:
    """On–off skyhook, no parameters (``params = {}``)."""
    return _SKYHOOK_ONOFF


def groundhook() -> Controller:
    """Continuous clipped groundhook, ``params = {"c_gnd": gain}`` (N s/m)."""
    return _GROUNDHOOK


def hybrid() -> Controller:
    """Hybrid skyhook–groundhook, ``params = {"c_sky", "c_gnd", "alpha"}`` (alpha in [0, 1])."""
    return _HYBRID


def alternating() -> Controller:
    """c_min, c_max, c_min, … on successive steps (discretisation stress test)."""
    return _ALTERNATING


_PASSIVE = Controller("passive", _passive, observes=False)
_SKYHOOK = Controller("skyhook", _skyhook)
_SKYHOOK_ONOFF = Controller("skyhook_onoff", _skyhook_onoff)
_GROUNDHOOK = Controller("groundhook", _groundhook)
_HYBRID = Controller("hybrid", _hybrid)
_ALTERNATING = Controller("alternating", _alternating, init=lambda params, n: jnp.zeros((), jnp.int32), observes=False)

BY_NAME = {c.name: c for c in (_PASSIVE, _SKYHOOK, _SKYHOOK_ONOFF, _GROUNDHOOK, _HYBRID, _ALTERNATING)}


def passive_params(model: Model) -> dict:
    """The model file's passive setting of each semi-active damper."""
    p = model.params["mount"]["damping"]
    return {"c": np.array([p[s.mount, s.axis] for s in model.topology.semi_active])}


def default_params(name: str, model: Model) -> dict:
    """Untuned but sensible gains: skyhook/groundhook gains at each damper's maximum."""
    c_max = model.params["semi_active"]["max"]
    return {
        "passive": passive_params(model),
        "skyhook": {"c_sky": c_max},
        "skyhook_onoff": {},
        "groundhook": {"c_gnd": c_max},
        "hybrid": {"c_sky": c_max, "c_gnd": c_max, "alpha": np.full_like(c_max, 0.5)},
        "alternating": {},
    }[name]
