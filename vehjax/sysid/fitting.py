"""The fits: :func:`fit` (one dataset), :func:`fit_batch` (many at once, vmapped and sharded) and
the :class:`~vehjax.sysid.results.FitResult` each gives, with its warnings.

A fit poses the least-squares problem of each dataset (:mod:`vehjax.sysid.problem`), runs
Levenberg–Marquardt on every (dataset, start) member at once (:mod:`vehjax.sysid.lm`), keeps each
dataset's best converged start and computes its uncertainties at that optimum
(:mod:`vehjax.sysid.uncertainty`). Random starts (``n_starts`` > 1) are drawn log-uniform within a
factor ``spread`` of the model's values, inside the bounds (a linear parameter, a centre of
gravity's coordinate, starts at the model's value in each).
"""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import sharding
from ..model import Model
from . import lm
from .parameters import (
    dlog_dz,
    linear_mask,
    log_values,
    log_values_np,
    select,
    set_parameters,
    theta_of,
    z_from_log,
)
from .problem import LeastSquares, input_noise_terms, least_squares, load_data, n_residuals
from .results import FitResult
from .stops import fitted_contacts, linear_fit_warnings, linear_part, open_clearances
from .uncertainty import Z95, log_uncertainty


@dataclasses.dataclass(frozen=True)
class FitOptions:
    r"""How a fit searches and what it reports; :func:`fit` and :func:`fit_batch` take it whole or
    any field by keyword.

    ``bounds``: ``{pattern: (lo, hi)}`` in parameter units (None for an open side); semi-active
    dampings are kept in their ``[min, max]`` without it. ``n_starts`` > 1 adds random starts,
    log-uniform within a factor ``spread`` of the model's values (and inside the bounds), drawn with
    ``seed``, all run in one batch; the best is kept. ``max_iter``, ``xtol``, ``ftol``, ``gtol``:
    when Levenberg–Marquardt stops (:mod:`vehjax.sysid.lm`). ``max_rse``: relative standard error
    above which a parameter is reported as not identifiable (a linear one's standard error over
    its natural scale: 1 m for a centre of gravity, :math:`\sqrt{J_{jj} J_{kk}}` for a product of
    inertia). ``linear``: fit the model without its bump stops, and report which of them the fitted
    motion would have touched (:mod:`vehjax.sysid.stops`). ``settle``: the first seconds of a time
    record drive the model but are left out of the residuals (a record that does not start at rest,
    as a road test's: the model starts at rest, and its start-up transient is not in the data)."""

    bounds: dict | None = None
    n_starts: int = 1
    spread: float = 2.0
    seed: int = 0
    max_iter: int = 100
    xtol: float = 1e-8
    ftol: float = 1e-10
    gtol: float = 1e-10
    max_rse: float = 0.5
    linear: bool = False
    settle: float = 0.0


def fit(
    model: Model,
    data,
    free: Sequence[str],
    options: FitOptions | None = None,
    *,
    progress: Callable | None = None,
    **settings,
) -> FitResult:
    """Fit the ``free`` parameters of ``model`` (its values are the start) to ``data`` (a path,
    a table or a loaded dataset, see :func:`~vehjax.sysid.problem.load_data`).

    ``options``: a :class:`FitOptions`; ``settings``: any of its fields by keyword, over
    ``options`` (``bounds={"cab_*.damping.z": (200.0, None)}``, ``n_starts=4``, ``max_rse=1.0``).
    ``progress(iteration, cost, n_done, n_total)`` is called after each iteration. Returns a
    :class:`~vehjax.sysid.results.FitResult`."""
    return fit_batch(model, [data], free, options, progress=progress, **settings)[0]


def fit_batch(
    model: Model | Sequence[Model],
    datasets: Sequence,
    free: Sequence[str],
    options: FitOptions | None = None,
    *,
    progress: Callable | None = None,
    mesh=None,
    **settings,
) -> list[FitResult]:
    """:func:`fit` for many datasets at once (a fleet of trucks), in one vmapped computation:
    every dataset of the same kind and shape (channels, samples, time step or frequencies).
    ``model`` is one model (the common start) or one per dataset (same topology). ``mesh``: a
    ``jax.sharding.Mesh`` to split the batch (datasets × starts) over (default: every device,
    :mod:`vehjax.sharding`; results equal the unsharded fit). Returns one
    :class:`~vehjax.sysid.results.FitResult` per dataset."""
    opts = dataclasses.replace(options or FitOptions(), **settings)
    datasets = list(datasets)
    models = _batch_models(model, datasets, opts)
    loaded = [load_data(d, m) for d, m in zip(datasets, models)]
    names = select(models[0], free)
    posed = models
    if opts.linear and models[0].topology.bump_stops:
        stop_params = [n for n in names if ".bump_stop." in n]
        if stop_params:
            raise ValueError(f"free parameter '{stop_params[0]}': a linear fit leaves the bump stops out")
        posed = [linear_part(m) for m in models]
    problems = [least_squares(m, names, d, opts.bounds, opts.settle) for m, d in zip(posed, loaded)]
    spec = problems[0].spec
    for d, pr in zip(loaded[1:], problems[1:]):
        if pr.spec != spec or pr.arrays["measured"].shape != problems[0].arrays["measured"].shape:
            raise ValueError(
                f"{d.source}: a batch needs datasets of the same kind, channels, length and time "
                f"step (or frequencies) as {loaded[0].source}"
            )
    starts = _starts(problems, len(names), opts)
    st = _levenberg_marquardt(problems, starts, opts, progress, mesh)
    results = []
    for b, (mdl, d) in enumerate(zip(models, loaded)):
        members = [k for k, (bb, _) in enumerate(starts) if bb == b]
        best, note = _best_start(st, members, d)
        res = _finish(mdl, problems[b], d, jax.tree.map(operator.itemgetter(best), st), opts, note)
        res.starts = len(members)
        results.append(res)
    return results


def _batch_models(model, datasets: list, opts: FitOptions) -> list[Model]:
    """The model of each dataset (``model`` repeated, or one per dataset), the batch and the
    options checked."""
    if not datasets:
        raise ValueError("no datasets to fit")
    models = list(model) if isinstance(model, (list, tuple)) else [model] * len(datasets)
    if len(models) != len(datasets):
        raise ValueError(f"{len(models)} models for {len(datasets)} datasets")
    for m in models[1:]:
        if m.topology != models[0].topology:
            raise ValueError(
                f"{m.source}: every model of a batch must have the same bodies, mounts and points as {models[0].source}"
            )
    if not (isinstance(opts.n_starts, int) and opts.n_starts >= 1):
        raise ValueError(f"n_starts must be an integer >= 1, got {opts.n_starts!r}")
    if not opts.spread > 1:
        raise ValueError(f"spread must be > 1, got {opts.spread}")
    return models


def _starts(problems: list[LeastSquares], n_params: int, opts: FitOptions) -> list[tuple]:
    """``(dataset, z0)`` per batch member: each dataset's model values, then ``n_starts - 1``
    random starts, log-uniform within a factor ``spread`` of them and inside the bounds."""
    rng = np.random.default_rng(opts.seed)
    code = np.asarray(problems[0].spec.bound_code)
    width = np.where(linear_mask(problems[0].spec.params), 0.0, np.log(opts.spread))
    starts = []  # (dataset, z0) per batch member
    for b, pr in enumerate(problems):
        llo, lhi = np.asarray(pr.arrays["lo"]), np.asarray(pr.arrays["hi"])
        logp0 = np.asarray(log_values_np(code, pr.z0, llo, lhi))
        starts.append((b, pr.z0))
        for _ in range(opts.n_starts - 1):
            lo_s = np.maximum(logp0 - width, np.where(np.isfinite(llo), llo, -np.inf))
            hi_s = np.minimum(logp0 + width, np.where(np.isfinite(lhi), lhi, np.inf))
            span = hi_s - lo_s
            logp = lo_s + span * (0.02 + 0.96 * rng.uniform(size=n_params))
            starts.append((b, z_from_log(code, logp, llo, lhi)))
    return starts


def _levenberg_marquardt(problems: list[LeastSquares], starts: list[tuple], opts: FitOptions, progress, mesh):
    """Levenberg–Marquardt on every batch member at once (one member unbatched; several vmapped and
    sharded over ``mesh``) until all are done or ``max_iter``; the final states, gathered, NumPy,
    with a leading member axis."""
    spec = problems[0].spec
    m = n_residuals(spec, problems[0].arrays)
    tol = lm.Tolerances(float(opts.xtol), float(opts.ftol), float(opts.gtol))
    with jax.enable_x64(True):
        single = len(starts) == 1
        if single:
            base, data_b = problems[0].base, problems[0].arrays
            state = lm.init(jnp.asarray(starts[0][1]), m)
        else:
            base = _stack([problems[b].base for b, _ in starts])
            data_b = _stack([problems[b].arrays for b, _ in starts])
            state = lm.init(jnp.asarray(np.stack([z for _, z in starts])), m)
            # split the batch over the devices (no-op on one device); padded members repeat the last
            (base, data_b, state), _ = sharding.shard_batch((base, data_b, state), mesh)
        n_members = len(starts)
        it = 0
        while it <= opts.max_iter:  # the first call evaluates the starts
            state = (
                lm.single_step(spec, tol, base, data_b, state)
                if single
                else lm.sharded_step(spec, tol, mesh)(base, data_b, state)[0]
            )
            done = sharding.gather(state.done).reshape(-1)[:n_members]
            if progress is not None and it > 0:
                progress(
                    it, float(np.min(sharding.gather(state.cost).reshape(-1)[:n_members])), int(done.sum()), len(done)
                )
            if done.all():
                break
            it += 1
        return jax.tree.map(lambda x: np.asarray(x)[None], state) if single else sharding.gather(state, n_members)


def _best_start(st: lm.LMState, members: list[int], data) -> tuple[int, list]:
    """``(best, notes)``: the member of a dataset's starts with the least cost among those that
    converged (among all if none did), and a note where some starts stopped in local minima."""
    costs = np.array([st.cost[k] for k in members])
    ok = [k for k in members if st.converged[k]]
    pool = ok if ok else members
    best = min(pool, key=lambda k: st.cost[k])
    if not np.isfinite(st.cost[best]):
        raise ValueError(
            f"{data.source}: the model's response at the starting values is not finite (e.g. "
            "an FRF at a frequency where a rigid-body mode responds without bound)"
        )
    note = []
    if len(members) > 1:
        reached = [k for k in members if st.cost[k] <= st.cost[best] * (1 + 1e-6) + 1e-12]
        if len(reached) < len(members):
            note.append(
                f"multi-start: {len(reached)} of {len(members)} starts reached the best cost "
                f"{st.cost[best]:.6g}; the others stopped at higher costs (up to {np.max(costs):.6g}): "
                "local minima"
            )
    return best, note


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _finish(model: Model, ls: LeastSquares, data, best: lm.LMState, opts: FitOptions, notes: list) -> FitResult:
    """The :class:`FitResult` of dataset ``data`` (posed as ``ls``) at the optimum ``best`` (one
    member's final state, NumPy), its warnings ending with ``notes``."""
    max_rse = opts.max_rse
    spec, names, p0 = ls.spec, [p.name for p in ls.spec.params], ls.p0
    lo, hi, why = ls.bounds
    z, r, J = best.z, best.r, best.J
    n_iter, converged = int(best.n_iter) - 1, bool(best.converged)
    value, pinned, J_theta = _fitted_values(ls, z, J)
    n_ch = len(data.channels)
    if spec.kind == "time":
        ch_of_r = np.tile(np.arange(n_ch), len(data.t) - spec.skip)
    else:
        ch_of_r = np.concatenate([np.tile(np.arange(n_ch), len(data.f_hz))] * 2)
    scale = _natural_scale(model, spec.params)
    noise = None
    if spec.kind == "time" and data.input_noise is not None:
        noise = input_noise_terms(ls, z, J_theta, data.input_noise)
    se_log, corr, lost, dead, weak, null = log_uncertainty(J_theta, r, ch_of_r, n_ch, max_rse, scale, noise)
    linear = linear_mask(spec.params)  # their θ is the value: a standard error in their unit
    stderr = np.where(linear, se_log, value * se_log)
    with np.errstate(over="ignore", invalid="ignore"):
        ci = np.where(
            linear[:, None],
            np.column_stack([value - Z95 * se_log, value + Z95 * se_log]),
            np.column_stack([value * np.exp(-Z95 * se_log), value * np.exp(Z95 * se_log)]),
        )
    ci[lost] = np.nan
    stderr[lost] = np.inf
    warnings = []
    if not converged:
        warnings.append(
            f"not converged after {n_iter} iterations: the values are the best found, the uncertainties may be wrong"
        )
    warnings += _identifiability_warnings(names, p0, value, pinned, se_log, ci, lost, dead, weak, null, linear)
    warnings += _bound_warnings(names, value, lo, hi, why, linear)
    warnings += _correlated_residuals_warnings(spec, data, r, noise)
    fitted = set_parameters(model, {n: float(v) for n, v in zip(names, value)})
    contacts = []
    if spec.kind == "time" and model.topology.bump_stops:
        contacts = fitted_contacts(fitted, linear_part(fitted) if opts.linear else fitted, data)
        if opts.linear:
            warnings += linear_fit_warnings(contacts)
        for k, note in open_clearances(names, fitted, data, float(0.5 * r @ r), spec.skip).items():
            warnings = [w for w in warnings if not w.startswith(f"not identifiable: '{names[k]}'")] + [note]
            stderr[k], ci[k] = np.inf, (value[k], np.inf)
    warnings += notes
    return FitResult(
        names=tuple(names),
        initial=np.asarray(p0, float),
        value=value,
        stderr=stderr,
        ci95=ci,
        correlation=corr,
        nrmse={c: float(v) for c, v in zip(data.channels, _nrmse(spec, data, r))},
        iterations=int(n_iter),
        converged=bool(converged),
        warnings=warnings,
        cost=float(0.5 * r @ r),
        model=fitted,
        data=data,
        stops=contacts,
    )


def _fitted_values(ls: LeastSquares, z, J):
    """``(value, pinned, J_theta)``: the parameters at the optimum ``z`` (in their units, within
    their bounds), which of them are pinned against a bound, and the residuals' Jacobian ``J``
    with respect to their θ (logarithms; linear ones' values; zero for the pinned ones)."""
    spec, p0 = ls.spec, ls.p0
    lo, hi, _ = ls.bounds
    code = np.asarray(spec.bound_code)
    llo, lhi = np.asarray(ls.arrays["lo"]), np.asarray(ls.arrays["hi"])
    with jax.enable_x64(True):
        logp = np.asarray(log_values(code, jnp.asarray(z), jnp.asarray(llo), jnp.asarray(lhi)))
    with np.errstate(divide="ignore", invalid="ignore"):  # exactly the start where a parameter did not move
        moved = np.where(linear_mask(spec.params), logp, p0 * np.exp(logp - theta_of(spec.params, p0)))
    value = np.clip(moved, lo, hi)
    dlog = dlog_dz(code, z, llo, lhi)
    # a parameter pressed against a bound, where the logistic map has gone flat: no statistics
    pinned = (code != 0) & (np.abs(dlog) <= 1e-9 * np.where(code == 1, lhi - llo, 1.0))
    J_theta = np.where(pinned[None, :], 0.0, J / np.where(pinned, 1.0, dlog)[None, :])
    return value, pinned, J_theta


def _natural_scale(model: Model, plist) -> np.ndarray:
    r"""What a standard error of θ is measured against for ``max_rse``: 1 (θ = log p, a relative
    error) for a positive parameter, 1 m for a centre of gravity's coordinate, and
    :math:`\sqrt{J_{jj} J_{kk}}` for a product of inertia :math:`J_{jk}`."""
    out = np.ones(len(plist))
    for k, p in enumerate(plist):
        if p.leaf == "inertia" and p.linear:
            J = np.asarray(model.params["body"]["inertia"][p.index[0]])
            out[k] = np.sqrt(J[p.index[1], p.index[1]] * J[p.index[2], p.index[2]])
    return out


def _nrmse(spec, data, r):
    """Per-channel NRMSE: the residuals are already divided by each channel's measured r.m.s."""
    n_ch = len(data.channels)
    if spec.kind == "time":
        rr = r.reshape(len(data.t) - spec.skip, n_ch)
        return np.sqrt(np.mean(rr**2, axis=0))
    nf = len(data.f_hz)
    re, im = r[: nf * n_ch].reshape(nf, n_ch), r[nf * n_ch :].reshape(nf, n_ch)
    return np.sqrt(np.mean(re**2 + im**2, axis=0))


def _identifiability_warnings(names, p0, value, pinned, se_log, ci, lost, dead, weak, null, linear) -> list[str]:
    """A warning for each parameter the data do not identify (pinned ones excepted: they are
    reported with their bound)."""
    warnings = []
    for k, n in enumerate(names):
        if pinned[k]:
            continue  # reported with its bound below
        if dead[k] and linear[k]:
            warnings.append(
                f"not identifiable: '{n}': no measured channel responds to it, so the data say nothing "
                "about its value; its interval is unbounded"
            )
        elif dead[k] and value[k] < 1e-6 * p0[k]:
            warnings.append(
                f"not identifiable: '{n}': the fit drove it towards 0 (from {p0[k]:.6g} to {value[k]:.3g}): "
                "the data are matched as well or better without it; its interval is unbounded"
            )
        elif dead[k] and value[k] > 1e6 * p0[k]:
            warnings.append(
                f"not identifiable: '{n}': the fit drove it towards infinity (from {p0[k]:.6g} "
                f"to {value[k]:.3g}): the data cannot tell it from a rigid connection; its interval "
                "is unbounded"
            )
        elif dead[k]:
            warnings.append(
                f"not identifiable: '{n}': no measured channel responds to it (nothing in the "
                "data excites the motion it acts on), so the data say nothing about its value; "
                "its interval is unbounded"
            )
        elif lost[k]:
            partners = [
                names[j]
                for j in range(len(names))
                if j != k and lost[j] and not dead[j] and np.any(np.abs(null[:, j] * null[:, k]) > 0.01)
            ]
            warnings.append(
                f"not identifiable: '{n}': the data determine only a combination of it"
                + (f" with {', '.join(repr(x) for x in partners)}" if partners else " with other parameters")
                + "; its interval is unbounded"
            )
        elif weak[k]:
            if not linear[k]:
                spread = f"relative standard error {100 * se_log[k]:.0f} %"
            elif ".cg." in n:
                spread = f"standard error {1000 * se_log[k]:.0f} mm"
            else:
                spread = f"standard error {se_log[k]:.3g} kg m^2"
            warnings.append(
                f"not identifiable: '{n}': {spread} (95 "
                f"% interval [{ci[k, 0]:.4g}, {ci[k, 1]:.4g}]); the data barely constrain it"
            )
    return warnings


def _bound_warnings(names, value, lo, hi, why, linear) -> list[str]:
    """A warning for each parameter that ended at one of its bounds (within 1e-4 of it, relative;
    a linear one's within 1e-4 of its range, or 0.1 mm)."""
    warnings = []
    for k, n in enumerate(names):
        if linear[k]:
            span = hi[k] - lo[k] if np.isfinite(hi[k] - lo[k]) else 1.0
            at_lo = np.isfinite(lo[k]) and value[k] <= lo[k] + 1e-4 * span
            at_hi = np.isfinite(hi[k]) and value[k] >= hi[k] - 1e-4 * span
        else:
            at_lo = lo[k] > 0 and value[k] <= lo[k] * (1 + 1e-4)
            at_hi = np.isfinite(hi[k]) and value[k] >= hi[k] * (1 - 1e-4)
        if at_lo or at_hi:
            warnings.append(
                f"'{n}' ended at its {'lower' if at_lo else 'upper'} bound {lo[k] if at_lo else hi[k]:g} "
                f"({why[k]}): the best fit may lie beyond it"
            )
    return warnings


def _correlated_residuals_warnings(spec, data, r, noise) -> list[str]:
    """A warning where a time-domain fit's residuals are correlated in time (lag-1
    autocorrelation above 0.5 in a channel): the model does not reach the noise level. Where the
    inputs are noisy (``noise``, an :class:`~vehjax.sysid.problem.InputNoise`), the lag-1
    autocovariance their noise explains is taken out first (it is in the intervals), and what is
    left is measured against the channel's whole variance."""
    if not (spec.kind == "time" and len(data.t) > 20):
        return []
    n_ch = len(data.channels)
    rr = r.reshape(len(data.t) - spec.skip, n_ch)
    c0, c1 = np.mean(rr**2, axis=0), np.mean(rr[1:] * rr[:-1], axis=0)
    if noise is not None:
        c1 = c1 - noise.lag1
    rho1 = c1 / np.maximum(c0, 1e-300)
    worst = int(np.argmax(rho1))
    if rho1[worst] > 0.5:
        return [
            f"residuals are correlated in time (lag-1 autocorrelation {rho1[worst]:.2f} in "
            f"'{data.channels[worst]}'): the model does not reproduce the data to the noise "
            "level, so the intervals are too narrow"
        ]
    return []
