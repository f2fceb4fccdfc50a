r"""The least-squares problem of a fit: the data, the model's response to them and the residuals.

Data (:mod:`vehjax.data`): a time record (``t``, the road inputs ``road.<channel>`` and measured
channels named as :func:`vehjax.simulate.output_names`) or measured FRFs (``f_hz`` and
``<output>/<input>.re``, ``.im``), CSV or NPZ.

The response to a time record is the exact time-domain simulation, a ``lax.scan`` over an exact
discretisation whose Φ, Γ0, Γ1 come from φ-functions of the 2n × 2n system matrix (see
:func:`vehjax.simulate.discretize`); the simulation's passive command of a semi-active damper is
its (traced) damping, so the discretisation (exact at the passive setting) and the command move
together. The response to FRF data is :func:`vehjax.frf.frf_matrix`.

Residuals are the model's outputs minus the measurements, each channel divided by its measured
r.m.s. (FRFs: by the r.m.s. of :math:`|H|` over frequency; real and imaginary parts both count), as
functions of the unconstrained coordinates z of :mod:`vehjax.sysid.parameters`; the fit solves
:math:`\min_z \tfrac12\,\lVert r(z)\rVert^2`.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .. import control
from ..assembly import as_jax
from ..data import FrfMeasurements, Measurements, frf_measurements, read_table, time_measurements
from ..model import Model
from ..simulate import SimConfig, discretize, linear_system, output_names, outputs, rollout
from .parameters import (
    Bounds,
    Param,
    linear_mask,
    log_bounds,
    log_values,
    lookup,
    parameter_bounds,
    select,
    theta_of,
    value,
    values_of,
    with_values,
    z_from_log,
)


def load_data(source, model: Model) -> Measurements | FrfMeasurements:
    """Read and validate measurements for ``model``: a path (CSV or NPZ; FRF data when it has a
    column ``f_hz``), a ``(columns, values)`` table, or an already loaded dataset (checked
    against the model). Raises :class:`vehjax.data.DataError`."""
    from ..frf import input_names

    topo = model.topology
    outs = output_names(topo)
    if isinstance(source, (Measurements, FrfMeasurements)):
        if isinstance(source, Measurements):
            cols = ["t"] + list(topo.input_channels) + list(source.channels)
            return time_measurements(
                source.source,
                cols,
                np.column_stack([source.t, source.road, source.values]),
                topo.road_channels,
                outs,
                motion=_motion(model, source.source, cols),
            )._replace(input_noise=source.input_noise)
        cols = ["f_hz"]
        vals = [source.f_hz]
        for j, (o, i) in enumerate(source.pairs):
            cols += [f"{o}/{i}.re", f"{o}/{i}.im"]
            vals += [source.H[:, j].real, source.H[:, j].imag]
        return frf_measurements(source.source, cols, np.column_stack(vals), input_names(topo), outs)
    if isinstance(source, tuple) and len(source) == 2:
        columns, values, where = list(source[0]), source[1], "<table>"
    else:
        columns, values = read_table(source)
        where = str(source)
    if "f_hz" in columns or ("t" not in columns and any("/" in c for c in columns)):
        return frf_measurements(where, columns, values, input_names(topo), outs)
    return time_measurements(where, columns, values, topo.road_channels, outs, motion=_motion(model, where, columns))


def _motion(model: Model, where, columns):
    """``time_measurements``' ``motion`` for a model with a prescribed body (else None)."""
    if model.topology.prescribed is None:
        return None
    from .. import prescribed

    return prescribed.motion_columns(model, columns), partial(prescribed.body_motion, where, model)


@dataclasses.dataclass(frozen=True)
class Spec:
    """Everything static about a fit (hashable: the jit cache key)."""

    topology: object
    params: tuple[Param, ...]
    kind: str  # "time" | "frf"
    channel_idx: tuple[int, ...] = ()  # time: columns of simulate.outputs
    dt: float = 0.0
    frf_inputs: tuple[str, ...] = ()
    frf_outputs: tuple[str, ...] = ()
    pair_idx: tuple[tuple[int, int], ...] = ()
    bound_code: tuple[int, ...] = ()  # 0 none, 1 both, 2 lower only, 3 upper only
    skip: int = 0  # time: the first samples, left out of the residuals (a settling start)


def make_spec(model: Model, names, data, bound_code, skip: int = 0) -> Spec:
    """The :class:`Spec` of fitting parameters ``names`` of ``model`` to ``data`` (a time record's
    first ``skip`` samples left out of the residuals)."""
    topo = model.topology
    plist = lookup(topo, names)
    if isinstance(data, Measurements):
        outs = output_names(topo)
        return Spec(
            topo,
            plist,
            "time",
            tuple(outs.index(c) for c in data.channels),
            float(f"{data.dt:.12g}"),
            bound_code=tuple(int(c) for c in bound_code),
            skip=int(skip),
        )
    ins = tuple(dict.fromkeys(i for _, i in data.pairs))
    outs = tuple(dict.fromkeys(o for o, _ in data.pairs))
    pair_idx = tuple((outs.index(o), ins.index(i)) for o, i in data.pairs)
    return Spec(
        topo,
        plist,
        "frf",
        frf_inputs=ins,
        frf_outputs=outs,
        pair_idx=pair_idx,
        bound_code=tuple(int(c) for c in bound_code),
    )


def response(spec: Spec, params, data_in):
    """Model outputs for the data's channels: time (N, n_ch) or FRF complex (n_f, n_pairs)."""
    topo = spec.topology
    if spec.kind == "time":
        sys = linear_system(topo, params)
        disc = discretize(sys, spec.dt)
        idx = np.array([[s.mount, s.axis] for s in topo.semi_active], dtype=int).reshape(-1, 2)
        # the passive command is the (traced) damping the discretisation is exact for
        command = {"c": params["mount"]["damping"][idx[:, 0], idx[:, 1]]}
        traj = rollout(
            sys, disc, SimConfig(dt=spec.dt, damper_lag=0.0, velocity_tau=0.0), data_in, control.passive(), command
        )
        return outputs(sys, traj)[:, np.array(spec.channel_idx)]
    from ..frf import frf_matrix

    H = frf_matrix(topo, params, data_in, spec.frf_inputs, spec.frf_outputs)
    io = np.array(spec.pair_idx).reshape(-1, 2)
    return H[:, io[:, 0], io[:, 1]]


def residuals(spec: Spec, base, data, z):
    """The normalised residuals at z (``base``: the params pytree; ``data``: the arrays of a
    :class:`LeastSquares`), flat: time (N n_ch,), FRF (2 n_f n_pairs,) real parts first."""
    theta = log_values(spec.bound_code, z, data["lo"], data["hi"])
    params = with_values(base, spec.params, values_of(spec.params, theta))
    y = response(spec, params, data["input"])
    d = (y - data["measured"]) / data["scale"]
    if spec.kind == "time":
        return d[spec.skip :].ravel()
    return jnp.concatenate([d.real.ravel(), d.imag.ravel()])


class LeastSquares(NamedTuple):
    """The fit of one dataset: :attr:`spec` (static), :attr:`base` (the model's params pytree,
    float64 JAX), :attr:`arrays` (``input``, ``measured``, ``scale`` and the log bounds ``lo``,
    ``hi``), the start :attr:`z0`, the starting values :attr:`p0` and the :attr:`bounds`."""

    spec: Spec
    base: dict
    arrays: dict
    z0: np.ndarray
    p0: np.ndarray
    bounds: Bounds


def least_squares(model: Model, names, data, bounds, settle: float = 0.0) -> LeastSquares:
    """The problem of fitting parameters ``names`` of ``model`` (its values are the start) to the
    loaded ``data`` within ``bounds`` ({pattern: (lo, hi)} or None), a time record's first
    ``settle`` seconds driving the model but left out of the residuals. Raises ValueError when
    there are no more residuals than parameters."""
    limits = parameter_bounds(model, names, bounds)
    llo, lhi, code = log_bounds(limits.lo, limits.hi, linear_mask(lookup(model.topology, names)))
    skip = 0
    if isinstance(data, Measurements):
        skip = int(round(float(settle) / data.dt))
        if not 0 <= skip < len(data.t) - 1:
            raise ValueError(
                f"settle {settle:g} s: must be >= 0 and shorter than the record ({data.t[-1] - data.t[0]:g} s)"
            )
    elif settle:
        raise ValueError("settle: a time record's, not FRF data's")
    spec = make_spec(model, names, data, code, skip)
    p0 = np.array([value(model.params, p) for p in spec.params])
    logp0 = theta_of(spec.params, p0)
    # a start on a bound would sit at z = ±inf, where the map is flat: move it 2 % inside
    span = np.where(code == 1, lhi - llo, 1.0)
    logp0 = np.where(np.isfinite(llo), np.maximum(logp0, llo + 0.02 * span), logp0)
    logp0 = np.where(np.isfinite(lhi), np.minimum(logp0, lhi - 0.02 * span), logp0)
    z0 = z_from_log(code, logp0, llo, lhi)
    with jax.enable_x64(True):
        base = as_jax(model.params, jnp.float64)
        arrays = _data_arrays(spec, data, llo, lhi)
    n_res = n_residuals(spec, arrays)
    if n_res <= len(names):
        raise ValueError(
            f"{data.source}: {n_res} residuals for {len(names)} free parameters: need more data than parameters"
        )
    return LeastSquares(spec, base, arrays, z0, p0, limits)


def n_residuals(spec: Spec, arrays: dict) -> int:
    """How many residuals :func:`residuals` gives."""
    n, n_ch = arrays["measured"].shape[0], int(np.prod(arrays["measured"].shape[1:]))
    return (n - spec.skip) * n_ch if spec.kind == "time" else 2 * n * n_ch


def _data_arrays(spec: Spec, data, llo, lhi) -> dict:
    if spec.kind == "time":
        if not spec.topology.input_channels:
            raise ValueError(
                f"{data.source}: the model has no road channels: a time record needs a model "
                "excited through road inputs or a prescribed body (or use FRF data)"
            )
        measured = np.asarray(data.values, float)
        scale = np.sqrt(np.mean(measured[spec.skip :] ** 2, axis=0))
        inp = np.asarray(data.road, float)
    else:
        measured = np.asarray(data.H, complex)
        scale = np.sqrt(np.mean(np.abs(measured) ** 2, axis=0))
        inp = np.asarray(data.f_hz, float)
    return {
        "input": jnp.asarray(inp),
        "measured": jnp.asarray(measured),
        "scale": jnp.asarray(scale),
        "lo": jnp.asarray(llo),
        "hi": jnp.asarray(lhi),
    }


class InputNoise(NamedTuple):
    """What the inputs' measurement noise adds to a fit's normalised residuals
    (:func:`input_noise_terms`): ``omega`` (p, p), the covariance of :math:`J_\theta^T G n_u`;
    ``var`` and ``lag1`` (n_channels,), each channel's mean variance and lag-1 autocovariance of
    :math:`G n_u`."""

    omega: np.ndarray
    var: np.ndarray
    lag1: np.ndarray


def input_noise_terms(ls: LeastSquares, z, J_theta, input_noise, n_draws: int = 16) -> InputNoise:
    r"""The :class:`InputNoise` of problem ``ls`` at ``z``. With :math:`n_u` white input noise of
    covariance ``input_noise`` (:math:`\Sigma_u`, per sample) and :math:`G = \partial r/\partial u`
    the residuals' response to the input, the residuals carry :math:`-G n_u` beside the outputs'
    own noise. ``omega`` is :math:`\sum_t K_t \Sigma_u K_t^T` with :math:`K = G^T J_\theta` (one
    adjoint simulation per parameter), which the parameters' covariance needs
    (:func:`vehjax.sysid.uncertainty.log_uncertainty`); ``var`` and ``lag1`` come from ``n_draws``
    draws of :math:`n_u` (a fixed key; tangent simulations), to tell the outputs' own noise from
    the input's."""
    with jax.enable_x64(True):
        w, Q = np.linalg.eigh(np.asarray(input_noise, float))
        root = jnp.asarray(Q * np.sqrt(np.maximum(w, 0.0)))  # root @ root.T = Σ_u
        z, J_theta = jnp.asarray(z, jnp.float64), jnp.asarray(J_theta)
        terms = _noise_terms_jit(ls.spec, ls.base, ls.arrays, z, J_theta, root, n_draws)
        return InputNoise(*(np.asarray(x) for x in terms))


@partial(jax.jit, static_argnums=(0, 6))
def _noise_terms_jit(spec, base, arrays, z, J_theta, root, n_draws):
    def of_input(u):
        return residuals(spec, base, {**arrays, "input": u}, z)

    u0 = arrays["input"]
    _, vjp = jax.vjp(of_input, u0)
    KL = jax.lax.map(lambda c: vjp(c)[0], J_theta.T) @ root  # (p, N, n_in)
    omega = jnp.einsum("ptj,qtj->pq", KL, KL)
    draws = jax.random.normal(jax.random.PRNGKey(0), (n_draws, *u0.shape), u0.dtype) @ root.T
    n_ch = arrays["measured"].shape[1]
    Gn = jax.lax.map(lambda e: jax.jvp(of_input, (u0,), (e,))[1], draws).reshape(n_draws, -1, n_ch)
    return omega, jnp.mean(Gn**2, axis=(0, 1)), jnp.mean(Gn[:, 1:] * Gn[:, :-1], axis=(0, 1))


class Problem:
    """A fit's residual function, for inspection and tests: ``residuals(z)`` and ``jacobian(z)``
    (NumPy, float64) over the unconstrained coordinates z (:attr:`z0` = the model's values;
    without bounds ``z = log p``)."""

    def __init__(self, model: Model, data, free, bounds=None):
        self.data = load_data(data, model)
        self.names = select(model, free)
        ls = least_squares(model, self.names, self.data, bounds)
        self._spec, self._base, self._arrays, self.z0 = ls.spec, ls.base, ls.arrays, ls.z0

    def log_values(self, z) -> np.ndarray:
        with jax.enable_x64(True):
            return np.asarray(
                log_values(self._spec.bound_code, jnp.asarray(z, jnp.float64), self._arrays["lo"], self._arrays["hi"])
            )

    def residuals(self, z) -> np.ndarray:
        with jax.enable_x64(True):
            return np.asarray(_res_jit(self._spec, self._base, self._arrays, jnp.asarray(z, jnp.float64)))

    def jacobian(self, z) -> np.ndarray:
        with jax.enable_x64(True):
            return np.asarray(_jac_jit(self._spec, self._base, self._arrays, jnp.asarray(z, jnp.float64)))


_res_jit = jax.jit(residuals, static_argnums=0)
_jac_jit = jax.jit(jax.jacfwd(residuals, argnums=3), static_argnums=0)


def predict(model: Model, data) -> np.ndarray:
    """The model's response for a dataset's channels: (N, n_channels) for a time record, complex
    (n_f, n_pairs) for FRF data (e.g. ``predict(result.model, result.data)`` against the data)."""
    data = load_data(data, model)
    spec = make_spec(model, (), data, ())
    with jax.enable_x64(True):
        inp = jnp.asarray(data.road if isinstance(data, Measurements) else data.f_hz, jnp.float64)
        return np.asarray(_predict_jit(spec, as_jax(model.params, jnp.float64), inp))


_predict_jit = jax.jit(response, static_argnums=0)
