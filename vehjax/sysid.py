r"""System identification: fit mount (and body) parameters to measured responses, exact gradients.

>>> from vehjax import load_model, sysid
>>> model = load_model("examples/sysid_truck48/truck48_guess.toml")      # the guesses
>>> result = sysid.fit(model, "examples/sysid_truck48/measured.csv",
...                    free=["cab_*.stiffness.z", "cab_*.damping.z"])
>>> result.parameters["cab_FL.stiffness.z"]   # Estimate(initial, value, stderr, ci95)
>>> sysid.write_model("fitted.toml", result.model)

Data (:mod:`vehjax.data`): a time record (``t``, the road inputs ``road.<channel>`` and measured
channels named as :func:`vehjax.simulate.output_names`) or measured FRFs (``f_hz`` and
``<output>/<input>.re``, ``.im``), CSV or NPZ.

Free parameters are named ``<mount>.stiffness.<x|y|z>``, ``<mount>.damping.<x|y|z>``,
``<body>.mass`` and ``<body>.inertia.<xx|yy|zz>``; ``free`` takes shell patterns of these
(``"cab_*.stiffness.z"``; a pattern without the last part takes every axis: ``"cab_FL.damping"``).
The model file's values are the starting point.

Problem. Each free parameter :math:`p_i > 0` is fitted as :math:`\log p_i` (positive, and every
parameter on the same relative scale), through a logistic map where bounded,
:math:`\log p = a + (b - a)\,\sigma(z)` for bounds :math:`[e^a, e^b]` (one-sided bounds use a
softplus). The damping of a semi-active damper is bounded by its ``[min, max]`` (the model file
requires its passive setting there), and the simulation's passive command is the same traced value,
so the discretisation (exact at the passive setting) and the command move together. Residuals are
the model's outputs minus the measurements, each channel divided by its measured r.m.s. (FRFs: by
the r.m.s. of :math:`|H|` over frequency; real and imaginary parts both count), and

.. math::  \min_z \tfrac12\,\lVert r(z)\rVert^2

is solved by Levenberg–Marquardt: the Jacobian is exact (``jax.jacfwd``, the time-domain
simulation being a ``lax.scan`` over an exact discretisation whose Φ, Γ0, Γ1 come from
φ-functions of the 2n × 2n system matrix: see :func:`vehjax.simulate.discretize`), the step solves
:math:`(J^TJ + \lambda\,\mathrm{diag}(J^TJ))\,\delta = -J^Tr` through the SVD of J with unit
columns, leaving out directions the data do not see (so an unidentifiable parameter stays put),
λ follows Nielsen's gain-ratio rule, and it stops when the predicted or achieved relative decrease
of the cost falls below ``ftol``, the step below ``xtol`` or the gradient below ``gtol`` (cosine
between r and each column of J). One jitted step serves a single fit, multi-start and a batch of
datasets alike (``vmap``).

Uncertainty, at the optimum, in :math:`\theta = \log p` (columns of :math:`J_\theta`): the
covariance is the sandwich :math:`(J^TJ)^{-1} J^T \hat\Sigma J (J^TJ)^{-1}` with
:math:`\hat\Sigma` the residual variance of each channel (dof-corrected, m/(m − n_p)), which is
:math:`s^2 (J^TJ)^{-1}` when every channel is equally noisy relative to its r.m.s. and stays right
when one is noisier. Standard errors in parameter units are :math:`p\,\mathrm{se}(\theta)`
(delta method); the 95 % interval is :math:`p\,e^{\pm 1.96\,\mathrm{se}(\theta)}` (positive, as the
parametrisation). This assumes white measurement noise and a model that can reproduce the data:
residuals correlated in time give a warning.

Identifiability. With the columns of :math:`J_\theta` scaled to unit norm, singular values below
``1e-7`` of the largest are directions the data do not see: a parameter whose column is below
``1e-8`` of the largest (no channel responds to it), or with weight in such a direction (only a
combination with others is seen), is *not identifiable*: its standard error is infinite and its
interval unbounded. A parameter whose relative standard error exceeds ``max_rse`` (50 %) is
reported as not identifiable from these data too. Each gets a warning naming it (as does a fit
that drives a parameter towards 0 or infinity, or onto a bound).
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import functools
import json
import math
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import control, sharding
from .assembly import as_jax
from .data import FrfMeasurements, Measurements, frf_measurements, read_table, time_measurements
from .model import AXES, Model, ModelError, parse_model
from .simulate import SimConfig, discretize, linear_system, output_names, outputs, rollout

Z95 = 1.959963984540054  # two-sided 95 % normal quantile
_DEAD_SENSITIVITY = 1e-8  # a column of J (per log p) this small against the largest: no response
_RCOND = 1e-7  # singular values of the unit-column J below this fraction of the largest: not seen
_INERTIA_AXES = ("xx", "yy", "zz")
FITTABLE_FORMS = "<mount>.stiffness.<x|y|z>, <mount>.damping.<x|y|z>, <body>.mass, <body>.inertia.<xx|yy|zz>"


# ---------------------------------------------------------------------------------------------
# Parameters: names, selection, setting values


@dataclasses.dataclass(frozen=True)
class _Param:
    name: str
    leaf: str  # "mass" | "inertia" | "stiffness" | "damping"
    index: tuple[int, ...]  # into params["body"][leaf] or params["mount"][leaf]


def _all_params(topology) -> list[_Param]:
    out = []
    for i, m in enumerate(topology.mount_names):
        for leaf in ("stiffness", "damping"):
            out += [_Param(f"{m}.{leaf}.{ax}", leaf, (i, j)) for j, ax in enumerate(AXES)]
    for i, b in enumerate(topology.body_names):
        out.append(_Param(f"{b}.mass", "mass", (i,)))
        out += [_Param(f"{b}.inertia.{ax}", "inertia", (i, j, j)) for j, ax in enumerate(_INERTIA_AXES)]
    return out


def parameter_names(topology) -> tuple[str, ...]:
    """Every parameter :func:`fit` can free, in model-file order."""
    return tuple(p.name for p in _all_params(topology))


def _matches(name: str, pattern: str) -> bool:
    return fnmatch.fnmatchcase(name, pattern) or fnmatch.fnmatchcase(name, pattern + ".*")


def select(model: Model, free: Sequence[str]) -> tuple[str, ...]:
    """The parameter names ``free`` patterns pick (pattern order, model-file order within one,
    each once). Raises ValueError for a pattern that matches nothing or a parameter that starts at
    0 (the fit works on its logarithm)."""
    if isinstance(free, str):
        free = [free]
    if not free:
        raise ValueError("no free parameters: give at least one pattern (e.g. 'cab_*.stiffness.z')")
    params = _all_params(model.topology)
    chosen: list[_Param] = []
    for pattern in free:
        hits = [p for p in params if _matches(p.name, pattern)]
        if not hits:
            raise ValueError(
                f"free parameter '{pattern}': matches no parameter of the model (parameters are {FITTABLE_FORMS}; e.g. {model.topology.mount_names[0] if model.topology.mount_names else 'm'}.stiffness.z)"
            )
        chosen += [p for p in hits if p not in chosen]
    for p in chosen:
        if not _value(model.params, p) > 0:
            raise ValueError(
                f"free parameter '{p.name}': starts at {_value(model.params, p):g}; the fit works on log(value), so give it a positive starting value in the model file"
            )
    return tuple(p.name for p in chosen)


def _lookup(topology, names) -> tuple[_Param, ...]:
    by_name = {p.name: p for p in _all_params(topology)}
    return tuple(by_name[n] for n in names)


def _value(params, p: _Param) -> float:
    group = "body" if p.leaf in ("mass", "inertia") else "mount"
    return float(np.asarray(params[group][p.leaf])[p.index])


def _set(params, plist: tuple[_Param, ...], values):
    """The params pytree with the listed parameters replaced by ``values`` (pure; traced values ok)."""
    params = {k: dict(v) for k, v in params.items()}
    for leaf in ("mass", "inertia", "stiffness", "damping"):
        sel = [(j, p) for j, p in enumerate(plist) if p.leaf == leaf]
        if not sel:
            continue
        group = "body" if leaf in ("mass", "inertia") else "mount"
        idx = tuple(np.array([p.index[d] for _, p in sel]) for d in range(len(sel[0][1].index)))
        arr = jnp.asarray(params[group][leaf])
        params[group][leaf] = arr.at[idx].set(values[np.array([j for j, _ in sel])].astype(arr.dtype))
    return params


def set_parameters(model: Model, values: dict) -> Model:
    """``model`` with parameters set by name (``{"cab_FL.stiffness.z": 5e4, …}``): the params
    pytree and the TOML document both (so :func:`write_model` writes them)."""
    plist = _lookup_checked(model.topology, list(values))
    vals = np.array([float(values[p.name]) for p in plist])
    params = jax.tree.map(np.array, model.params)
    for p, v in zip(plist, vals):
        group = "body" if p.leaf in ("mass", "inertia") else "mount"
        params[group][p.leaf][p.index] = v
    doc = copy.deepcopy(model.document)
    for p, v in zip(plist, vals):
        if p.leaf in ("mass", "inertia"):
            entry = doc["body"][p.index[0]]
            if p.leaf == "mass":
                entry["mass"] = v
            else:
                j = p.index[1]
                inertia = entry["inertia"]
                if isinstance(inertia[0], list):
                    inertia[j][j] = v
                else:
                    inertia[j] = v
        else:
            entry = doc["mount"][p.index[0]]
            entry.setdefault(p.leaf, [0.0, 0.0, 0.0])[p.index[1]] = v
    return dataclasses.replace(model, params=params, document=doc)


def _lookup_checked(topology, names) -> tuple[_Param, ...]:
    by_name = {p.name: p for p in _all_params(topology)}
    for n in names:
        if n not in by_name:
            raise ValueError(f"unknown parameter '{n}' (parameters are {FITTABLE_FORMS})")
    return tuple(by_name[n] for n in names)


# ---------------------------------------------------------------------------------------------
# Model files: a small TOML writer for the schema (the library's runtime needs only jax + numpy)

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+\Z")


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch in "\b\t\n\f\r":
            out.append({"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_str(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def dumps_model(document: dict, comment: str | None = None) -> str:
    """TOML text of a model document (the parsed file, e.g. ``model.document``): top-level values,
    then ``[[body]]``, ``[[mount]]``, ``[[point]]`` arrays of tables (comments are not kept)."""
    lines = [f"# {line}" if line else "#" for line in comment.splitlines()] if comment else []
    tables = {k: v for k, v in document.items() if isinstance(v, list) and v and all(isinstance(e, dict) for e in v)}
    for k, v in document.items():
        if k not in tables:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, entries in tables.items():
        for e in entries:
            lines += ["", f"[[{_toml_key(k)}]]"]
            lines += [f"{_toml_key(f)} = {_toml_value(x)}" for f, x in e.items()]
    return "\n".join(lines) + "\n"


def write_model(path: str | Path, model: Model, comment: str | None = None) -> None:
    """Write ``model.document`` as a model file (atomically), after checking that it parses back to
    the same parameters."""
    text = dumps_model(model.document, comment)
    back = parse_model(text, source=str(path))
    for group in ("body", "mount"):
        for leaf, arr in model.params[group].items():
            if not np.allclose(np.asarray(back.params[group][leaf]), np.asarray(arr), rtol=1e-12, atol=0):
                raise ModelError(
                    f"{path}: the document does not hold the model's {group} {leaf} (set values with sysid.set_parameters)"
                )
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------
# Data


def load_data(source, model: Model) -> Measurements | FrfMeasurements:
    """Read and validate measurements for ``model``: a path (CSV or NPZ; FRF data when it has a
    column ``f_hz``), a ``(columns, values)`` table, or an already loaded dataset (checked
    against the model). Raises :class:`vehjax.data.DataError`."""
    from .frf import input_names

    topo = model.topology
    outs = output_names(topo)
    if isinstance(source, (Measurements, FrfMeasurements)):
        if isinstance(source, Measurements):
            cols = ["t"] + [f"road.{c}" for c in topo.road_channels] + list(source.channels)
            return time_measurements(
                source.source, cols, np.column_stack([source.t, source.road, source.values]), topo.road_channels, outs
            )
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
    return time_measurements(where, columns, values, topo.road_channels, outs)


# ---------------------------------------------------------------------------------------------
# The problem: static description, parametrisation, residuals


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Everything static about a fit (hashable: the jit cache key)."""

    topology: object
    params: tuple[_Param, ...]
    kind: str  # "time" | "frf"
    channel_idx: tuple[int, ...] = ()  # time: columns of simulate.outputs
    dt: float = 0.0
    frf_inputs: tuple[str, ...] = ()
    frf_outputs: tuple[str, ...] = ()
    pair_idx: tuple[tuple[int, int], ...] = ()
    bound_code: tuple[int, ...] = ()  # 0 none, 1 both, 2 lower only, 3 upper only


def _spec(model: Model, names, data, bound_code) -> _Spec:
    topo = model.topology
    plist = _lookup(topo, names)
    if isinstance(data, Measurements):
        outs = output_names(topo)
        return _Spec(
            topo,
            plist,
            "time",
            tuple(outs.index(c) for c in data.channels),
            float(f"{data.dt:.12g}"),
            bound_code=tuple(int(c) for c in bound_code),
        )
    ins = tuple(dict.fromkeys(i for _, i in data.pairs))
    outs = tuple(dict.fromkeys(o for o, _ in data.pairs))
    pair_idx = tuple((outs.index(o), ins.index(i)) for o, i in data.pairs)
    return _Spec(
        topo,
        plist,
        "frf",
        frf_inputs=ins,
        frf_outputs=outs,
        pair_idx=pair_idx,
        bound_code=tuple(int(c) for c in bound_code),
    )


def _log_values(spec: _Spec, z, lo, hi):
    """log p from the unconstrained z (lo/hi: log bounds, ±inf where none)."""
    code = np.asarray(spec.bound_code)
    a = jnp.where(jnp.isfinite(lo), lo, 0.0)
    b = jnp.where(jnp.isfinite(hi), hi, 0.0)
    both = a + (b - a) * jax.nn.sigmoid(z)
    lower = a + jax.nn.softplus(z)
    upper = b - jax.nn.softplus(z)
    return jnp.where(code == 1, both, jnp.where(code == 2, lower, jnp.where(code == 3, upper, z)))


def _z_from_log(code, logp, lo, hi):
    """Inverse of :func:`_log_values` (NumPy)."""
    logp, lo, hi = np.asarray(logp, float), np.asarray(lo, float), np.asarray(hi, float)
    z = logp.copy()
    with np.errstate(all="ignore"):
        s = (logp - lo) / (hi - lo)
        z = np.where(code == 1, np.log(s) - np.log1p(-s), z)
        z = np.where(code == 2, np.log(np.expm1(logp - lo)), z)
        z = np.where(code == 3, np.log(np.expm1(hi - logp)), z)
    return z


def _dlog_dz(code, z, lo, hi):
    """d log p / d z (NumPy)."""
    code, z = np.asarray(code), np.asarray(z, float)
    e = np.exp(-np.abs(z))
    sig = np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))  # stable logistic
    with np.errstate(invalid="ignore"):
        d = np.where(code == 1, (hi - lo) * e / (1.0 + e) ** 2, 1.0)
    d = np.where(code == 2, sig, d)
    return np.where(code == 3, -sig, d)


def _predict(spec: _Spec, params, data_in):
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
    from .frf import frf_matrix

    H = frf_matrix(topo, params, data_in, spec.frf_inputs, spec.frf_outputs)
    io = np.array(spec.pair_idx).reshape(-1, 2)
    return H[:, io[:, 0], io[:, 1]]


def _residuals(spec: _Spec, base, data, z):
    logp = _log_values(spec, z, data["lo"], data["hi"])
    params = _set(base, spec.params, jnp.exp(logp))
    y = _predict(spec, params, data["input"])
    d = (y - data["measured"]) / data["scale"]
    if spec.kind == "time":
        return d.ravel()
    return jnp.concatenate([d.real.ravel(), d.imag.ravel()])


class Problem:
    """A fit's residual function, for inspection and tests: ``residuals(z)`` and ``jacobian(z)``
    (NumPy, float64) over the unconstrained coordinates z (:attr:`z0` = the model's values;
    without bounds ``z = log p``)."""

    def __init__(self, model: Model, data, free, bounds=None):
        self.data = load_data(data, model)
        self.names = select(model, free)
        self._spec, self._base, self._arrays, self.z0 = _problem(model, self.names, self.data, bounds)

    def log_values(self, z) -> np.ndarray:
        with jax.enable_x64(True):
            return np.asarray(
                _log_values(self._spec, jnp.asarray(z, jnp.float64), self._arrays["lo"], self._arrays["hi"])
            )

    def residuals(self, z) -> np.ndarray:
        with jax.enable_x64(True):
            return np.asarray(_res_jit(self._spec, self._base, self._arrays, jnp.asarray(z, jnp.float64)))

    def jacobian(self, z) -> np.ndarray:
        with jax.enable_x64(True):
            return np.asarray(_jac_jit(self._spec, self._base, self._arrays, jnp.asarray(z, jnp.float64)))


_res_jit = jax.jit(_residuals, static_argnums=0)
_jac_jit = jax.jit(jax.jacfwd(_residuals, argnums=3), static_argnums=0)


def _bounds(model: Model, names, bounds) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per free parameter (lo, hi) in parameter units (0 / inf where none) and a note per bound
    source: user ``bounds`` ({pattern: (lo, hi)}, None for a free side) and semi-active ranges."""
    topo = model.topology
    plist = _lookup(topo, names)
    lo, hi = np.zeros(len(names)), np.full(len(names), np.inf)
    why = [""] * len(names)
    sa = {(s.mount, s.axis): j for j, s in enumerate(topo.semi_active)}
    for k, p in enumerate(plist):
        if p.leaf == "damping" and p.index in sa:
            j = sa[p.index]
            lo[k], hi[k] = float(model.params["semi_active"]["min"][j]), float(model.params["semi_active"]["max"][j])
            why[k] = "semi-active range"
    for pattern, (b_lo, b_hi) in (bounds or {}).items():
        hits = [k for k, n in enumerate(names) if _matches(n, pattern)]
        if not hits:
            raise ValueError(f"bounds '{pattern}': matches no free parameter (free: {', '.join(names)})")
        b_lo = 0.0 if b_lo is None else float(b_lo)
        b_hi = math.inf if b_hi is None else float(b_hi)
        if not (0 <= b_lo < b_hi) or math.isnan(b_hi):
            raise ValueError(f"bounds '{pattern}': need 0 <= lo < hi, got [{b_lo:g}, {b_hi:g}]")
        for k in hits:
            lo[k], hi[k] = max(lo[k], b_lo), min(hi[k], b_hi)
            why[k] = "bounds" if not why[k] else why[k] + " and bounds"
            if not lo[k] < hi[k]:
                raise ValueError(f"bounds '{pattern}': empty range for '{names[k]}' ({why[k]}: [{lo[k]:g}, {hi[k]:g}])")
    for k, n in enumerate(names):
        p0 = _value(model.params, plist[k])
        if not lo[k] <= p0 <= hi[k]:
            raise ValueError(
                f"bounds for '{n}': the starting value {p0:g} lies outside [{lo[k]:g}, {hi[k]:g}] ({why[k]})"
            )
    return lo, hi, why


def _problem(model: Model, names, data, bounds):
    lo, hi, _ = _bounds(model, names, bounds)
    with np.errstate(divide="ignore"):
        llo, lhi = np.log(lo), np.log(hi)
    code = np.where(
        np.isfinite(llo) & np.isfinite(lhi), 1, np.where(np.isfinite(llo), 2, np.where(np.isfinite(lhi), 3, 0))
    )
    spec = _spec(model, names, data, code)
    p0 = np.array([_value(model.params, p) for p in spec.params])
    logp0 = np.log(p0)
    # a start on a bound would sit at z = ±inf, where the map is flat: move it 2 % inside
    span = np.where(code == 1, lhi - llo, 1.0)
    logp0 = np.where(np.isfinite(llo), np.maximum(logp0, llo + 0.02 * span), logp0)
    logp0 = np.where(np.isfinite(lhi), np.minimum(logp0, lhi - 0.02 * span), logp0)
    z0 = _z_from_log(code, logp0, llo, lhi)
    with jax.enable_x64(True):
        base = as_jax(model.params, jnp.float64)
        arrays = _data_arrays(spec, data, llo, lhi)
    n_res = int(np.prod(arrays["measured"].shape)) * (2 if spec.kind == "frf" else 1)
    if n_res <= len(names):
        raise ValueError(
            f"{data.source}: {n_res} residuals for {len(names)} free parameters: need more data than parameters"
        )
    return spec, base, arrays, z0


def _data_arrays(spec: _Spec, data, llo, lhi) -> dict:
    if spec.kind == "time":
        if not spec.topology.road_channels:
            raise ValueError(
                f"{data.source}: the model has no road channels: a time record needs a model excited through road inputs (or use FRF data)"
            )
        measured = np.asarray(data.values, float)
        scale = np.sqrt(np.mean(measured**2, axis=0))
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


# ---------------------------------------------------------------------------------------------
# Levenberg–Marquardt, one jitted step for a batch


class _LM(NamedTuple):
    z: jnp.ndarray  # (p,) the accepted point
    r: jnp.ndarray  # (m,) residuals there
    J: jnp.ndarray  # (m, p) their Jacobian
    cost: jnp.ndarray  # 0.5 |r|^2 (inf before the first evaluation)
    z_try: jnp.ndarray  # the point to evaluate next
    pred: jnp.ndarray  # predicted decrease of the cost at z_try
    lam: jnp.ndarray
    nu: jnp.ndarray
    done: jnp.ndarray
    converged: jnp.ndarray
    n_iter: jnp.ndarray


def _lm_init(z0, m: int, lam0=1e-3):
    z0 = jnp.asarray(z0)
    p = z0.shape[-1]
    batch = z0.shape[:-1]
    f = lambda shape, v, dt=z0.dtype: jnp.full(batch + shape, v, dt)
    return _LM(
        z=z0,
        r=f((m,), 0.0),
        J=f((m, p), 0.0),
        cost=f((), jnp.inf),
        z_try=z0,
        pred=f((), jnp.inf),
        lam=f((), lam0),
        nu=f((), 2.0),
        done=f((), False, bool),
        converged=f((), False, bool),
        n_iter=f((), 0, jnp.int32),
    )


def _lm_step(spec: _Spec, tol, base, data, s: _LM) -> _LM:
    xtol, ftol, gtol = tol
    fun = lambda z: _residuals(spec, base, data, z)
    J_t, r_t = jax.jacfwd(lambda z: (fun(z), fun(z)), has_aux=True)(s.z_try)
    cost_t = 0.5 * jnp.sum(r_t**2)
    ok = jnp.isfinite(cost_t) & jnp.all(jnp.isfinite(J_t))
    first = ~jnp.isfinite(s.cost)
    accept = ok & (first | (cost_t < s.cost))
    rho = jnp.where(first, 1.0, (s.cost - cost_t) / s.pred)
    lam = jnp.where(first, s.lam, jnp.where(accept, s.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), s.lam * s.nu))
    nu = jnp.where(accept, 2.0, s.nu * 2)
    z = jnp.where(accept, s.z_try, s.z)
    r = jnp.where(accept, r_t, s.r)
    J = jnp.where(accept, J_t, s.J)
    cost = jnp.where(accept, cost_t, s.cost)
    # the next proposal: (JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr, solved as (Jₙᵀ Jₙ + λ I) δₙ = −Jₙᵀ r with
    # unit-norm columns Jₙ through the SVD, without the directions the data do not see (columns of
    # no sensitivity, singular values below _RCOND): those parameters stay where they are
    g = J.T @ r
    H = J.T @ J
    dg = jnp.diag(H)
    norms = jnp.sqrt(dg)
    # sensitivity per log p (not per z, which a bound's logistic map can flatten)
    _, dlog = jax.jvp(lambda z_: _log_values(spec, z_, data["lo"], data["hi"]), (z,), (jnp.ones_like(z),))
    sens = norms / jnp.maximum(jnp.abs(dlog), 1e-300)
    alive = sens > _DEAD_SENSITIVITY * jnp.max(sens)
    inv = jnp.where(alive, 1.0 / jnp.where(alive, norms, 1.0), 0.0)
    # SVD of the tall Jₙ as QR, then the SVD of the small R (Jₙ = Q U_R S Vᵀ; what LAPACK does for
    # a tall matrix anyway). Written out because a tall gesdd inside this program deadlocked XLA's
    # CPU runtime when two devices ran it at once (2-CPU-device sharded fit_batch, jax 0.10.2)
    Q, R = jnp.linalg.qr(J * inv[None, :])
    UR, S, Vt = jnp.linalg.svd(R, full_matrices=False)
    coef = jnp.where(S > _RCOND * S[0], S / (S**2 + lam), 0.0)
    delta = -(Vt.T @ (coef * (UR.T @ (Q.T @ r)))) * inv
    pred = -(g @ delta + 0.5 * delta @ H @ delta)
    cosine = jnp.max(jnp.abs(g) / (jnp.sqrt(dg) * jnp.sqrt(2 * cost) + 1e-300))
    small_step = accept & ~first & (jnp.max(jnp.abs(s.z_try - s.z)) < xtol)
    small_gain = accept & ~first & (s.cost - cost_t <= ftol * cost)
    converged = small_step | small_gain | (pred <= ftol * cost) | (cosine <= gtol) | (cost == 0)
    failed = ~jnp.isfinite(cost) | (lam > 1e16)
    new = _LM(
        z=z,
        r=r,
        J=J,
        cost=cost,
        z_try=z + delta,
        pred=pred,
        lam=lam,
        nu=nu,
        done=converged | failed,
        converged=converged & ~failed,
        n_iter=s.n_iter + 1,
    )
    return jax.tree.map(lambda old, n: jnp.where(s.done, old, n), s, new)


@functools.lru_cache(maxsize=16)
def _sharded_step(spec, tol, mesh):
    """The batched LM step split over the devices of ``mesh`` (None: every device; one device: a
    plain jitted vmap). Takes and returns batches padded to the device count."""
    return sharding.sharded_vmap(functools.partial(_lm_step, spec, tol), mesh=mesh, cut=False)


_single_step_jit = jax.jit(_lm_step, static_argnums=(0, 1))  # a batch of one: no vmap (compiles faster)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


# ---------------------------------------------------------------------------------------------
# Results


class Estimate(NamedTuple):
    """One fitted parameter: ``initial`` (the model file's), ``value``, ``stderr`` (inf when not
    identifiable) and ``ci95`` (lo, hi), in the parameter's units."""

    initial: float
    value: float
    stderr: float
    ci95: tuple[float, float]


@dataclasses.dataclass
class FitResult:
    """What :func:`fit` found. Arrays follow :attr:`names`; ``correlation`` is the parameters'
    correlation matrix (NaN rows for unidentifiable ones); ``nrmse`` per measured channel is
    r.m.s.(fitted − measured) / r.m.s.(measured); ``model`` has the fitted values (write it with
    :func:`write_model`)."""

    names: tuple[str, ...]
    initial: np.ndarray
    value: np.ndarray
    stderr: np.ndarray
    ci95: np.ndarray  # (n, 2)
    correlation: np.ndarray
    nrmse: dict
    iterations: int
    converged: bool
    warnings: list
    cost: float
    model: Model
    data: object = dataclasses.field(repr=False, default=None)
    starts: int = 1

    @property
    def parameters(self) -> dict:
        return {
            n: Estimate(
                float(self.initial[k]),
                float(self.value[k]),
                float(self.stderr[k]),
                (float(self.ci95[k, 0]), float(self.ci95[k, 1])),
            )
            for k, n in enumerate(self.names)
        }

    def to_dict(self) -> dict:
        """The JSON of ``vehjax fit --json`` (strict JSON: null where a number is not finite)."""
        num = lambda x: float(x) if np.isfinite(x) else None
        pars = {}
        for k, n in enumerate(self.names):
            ci = [num(self.ci95[k, 0]), num(self.ci95[k, 1])]
            pars[n] = {
                "initial": float(self.initial[k]),
                "value": float(self.value[k]),
                "stderr": num(self.stderr[k]),
                "ci95": None if None in ci else ci,
            }
        return {
            "parameters": pars,
            "nrmse": {c: float(v) for c, v in self.nrmse.items()},
            "converged": bool(self.converged),
            "warnings": list(self.warnings),
            "iterations": int(self.iterations),
            "correlation": {"names": list(self.names), "matrix": [[num(x) for x in row] for row in self.correlation]},
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    def table(self) -> str:
        """The readable summary of ``vehjax fit``."""
        w = max([9] + [len(n) for n in self.names])
        lines = [f"{'parameter':<{w}}  {'initial':>11}  {'fitted':>11}  {'change':>7}  {'std err':>9}  95 % interval"]
        for k, n in enumerate(self.names):
            v, p0, se = self.value[k], self.initial[k], self.stderr[k]
            ci = f"[{self.ci95[k, 0]:.5g}, {self.ci95[k, 1]:.5g}]" if np.all(np.isfinite(self.ci95[k])) else "unbounded"
            se_text = f"{se:9.3g}" if np.isfinite(se) else f"{'inf':>9}"
            lines.append(f"{n:<{w}}  {p0:11.5g}  {v:11.5g}  {100 * (v / p0 - 1):+6.1f}%  {se_text}  {ci}")
        lines.append("")
        wc = max([7] + [len(c) for c in self.nrmse])
        lines.append(f"{'channel':<{wc}}  NRMSE")
        lines += [f"{c:<{wc}}  {v:6.4f}" for c, v in self.nrmse.items()]
        lines.append("")
        starts = f", best of {self.starts} starts" if self.starts > 1 else ""
        lines.append(f"{'converged' if self.converged else 'NOT converged'} after {self.iterations} iterations{starts}")
        lines += [f"warning: {w_}" for w_ in self.warnings]
        return "\n".join(lines)

    def comment(self) -> str:
        """A header for the fitted model file: what was fitted to what, with the uncertainties."""
        source = self.data.source if self.data is not None else "data"
        lines = [f"Fitted by vehjax fit to {source}, starting from {self.model.source}.", ""]
        for k, n in enumerate(self.names):
            ci = (
                f"95 % [{self.ci95[k, 0]:.6g}, {self.ci95[k, 1]:.6g}]"
                if np.all(np.isfinite(self.ci95[k]))
                else "not identifiable"
            )
            lines.append(f"{n} = {self.value[k]:.6g} (was {self.initial[k]:.6g}; {ci})")
        lines.append("NRMSE: " + ", ".join(f"{c} {v:.4f}" for c, v in self.nrmse.items()))
        lines += [f"warning: {w_}" for w_ in self.warnings]
        return "\n".join(lines)


def _statistics(J_theta, r, channels_of_residual, n_channels, max_rse):
    """Standard errors of θ = log p, correlation and identifiability from the Jacobian at the
    optimum (see the module docstring)."""
    m, p = J_theta.shape
    norms = np.linalg.norm(J_theta, axis=0)
    top = norms.max() if norms.size else 0.0
    dead = norms <= _DEAD_SENSITIVITY * max(top, 1e-300)
    Jn = J_theta / np.where(dead, 1.0, norms)
    Jn[:, dead] = 0.0
    U, S, Vt = np.linalg.svd(Jn, full_matrices=False)
    keep = S > _RCOND * (S.max() if S.size else 0.0)
    null = Vt[~keep]  # directions the data do not see
    lost = dead | (np.sqrt(np.sum(null**2, axis=0)) > 0.1)
    # sandwich covariance in the scaled coordinates, on the identified subspace
    Sinv = np.where(keep, 1.0 / np.where(keep, S, 1.0), 0.0)
    A = Vt.T * Sinv  # (p, k): (Jn^T Jn)^+ Jn^T = A @ U.T
    dof_scale = m / max(m - p, 1)
    var_c = np.array([np.mean(r[channels_of_residual == c] ** 2) for c in range(n_channels)]) * dof_scale
    W = U * np.sqrt(var_c[channels_of_residual])[:, None]  # Σ^{1/2} U
    B = A @ (W.T @ W) @ A.T  # V S^-1 U^T Σ U S^-1 V^T
    scale = np.where(dead, 1.0, norms)
    cov = B / np.outer(scale, scale)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    se[lost] = np.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr[lost, :] = np.nan
    corr[:, lost] = np.nan
    np.fill_diagonal(corr, np.where(lost, np.nan, 1.0))
    weak = ~lost & (se > max_rse)
    return se, corr, lost, dead, weak, null


def _finish(
    model: Model, names, data, spec, arrays_b, z, r, J, p0, n_iter, converged, lo, hi, why, max_rse, starts_note
):
    code = np.asarray(spec.bound_code)
    llo, lhi = np.asarray(arrays_b["lo"]), np.asarray(arrays_b["hi"])
    with jax.enable_x64(True):
        logp = np.asarray(_log_values(spec, jnp.asarray(z), jnp.asarray(llo), jnp.asarray(lhi)))
    value = np.clip(p0 * np.exp(logp - np.log(p0)), lo, hi)  # exactly the start where a parameter did not move
    dlog = _dlog_dz(code, z, llo, lhi)
    # a parameter pressed against a bound, where the logistic map has gone flat: no statistics
    pinned = (code != 0) & (np.abs(dlog) <= 1e-9 * np.where(code == 1, lhi - llo, 1.0))
    J_theta = np.where(pinned[None, :], 0.0, J / np.where(pinned, 1.0, dlog)[None, :])
    n_ch = len(data.channels)
    if spec.kind == "time":
        ch_of_r = np.tile(np.arange(n_ch), len(data.t))
    else:
        ch_of_r = np.concatenate([np.tile(np.arange(n_ch), len(data.f_hz))] * 2)
    se_log, corr, lost, dead, weak, null = _statistics(J_theta, r, ch_of_r, n_ch, max_rse)
    stderr = value * se_log
    with np.errstate(over="ignore", invalid="ignore"):
        ci = np.column_stack([value * np.exp(-Z95 * se_log), value * np.exp(Z95 * se_log)])
    ci[lost] = np.nan
    stderr[lost] = np.inf
    # per-channel NRMSE: the residuals are already divided by each channel's measured r.m.s.
    if spec.kind == "time":
        rr = r.reshape(len(data.t), n_ch)
        nrmse = np.sqrt(np.mean(rr**2, axis=0))
    else:
        nf = len(data.f_hz)
        re, im = r[: nf * n_ch].reshape(nf, n_ch), r[nf * n_ch :].reshape(nf, n_ch)
        nrmse = np.sqrt(np.mean(re**2 + im**2, axis=0))
    warnings = []
    if not converged:
        warnings.append(
            f"not converged after {n_iter} iterations: the values are the best found, the uncertainties may be wrong"
        )
    for k, n in enumerate(names):
        if pinned[k]:
            continue  # reported with its bound below
        if dead[k] and value[k] < 1e-6 * p0[k]:
            warnings.append(
                f"not identifiable: '{n}': the fit drove it towards 0 (from {p0[k]:.6g} to {value[k]:.3g}): the data are matched as well or better without it; its interval is unbounded"
            )
        elif dead[k] and value[k] > 1e6 * p0[k]:
            warnings.append(
                f"not identifiable: '{n}': the fit drove it towards infinity (from {p0[k]:.6g} to {value[k]:.3g}): the data cannot tell it from a rigid connection; its interval is unbounded"
            )
        elif dead[k]:
            warnings.append(
                f"not identifiable: '{n}': no measured channel responds to it (nothing in the data excites the motion it acts on), so the data say nothing about its value; its interval is unbounded"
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
            warnings.append(
                f"not identifiable: '{n}': relative standard error {100 * se_log[k]:.0f} % (95 % interval [{ci[k, 0]:.4g}, {ci[k, 1]:.4g}]); the data barely constrain it"
            )
    for k, n in enumerate(names):
        at_lo = lo[k] > 0 and value[k] <= lo[k] * (1 + 1e-4)
        at_hi = np.isfinite(hi[k]) and value[k] >= hi[k] * (1 - 1e-4)
        if at_lo or at_hi:
            warnings.append(
                f"'{n}' ended at its {'lower' if at_lo else 'upper'} bound {lo[k] if at_lo else hi[k]:g} ({why[k]}): the best fit may lie beyond it"
            )
    if spec.kind == "time" and len(data.t) > 20:
        rr = r.reshape(len(data.t), n_ch)
        rho1 = np.sum(rr[1:] * rr[:-1], axis=0) / np.maximum(np.sum(rr**2, axis=0), 1e-300)
        worst = int(np.argmax(rho1))
        if rho1[worst] > 0.5:
            warnings.append(
                f"residuals are correlated in time (lag-1 autocorrelation {rho1[worst]:.2f} in '{data.channels[worst]}'): the model does not reproduce the data to the noise level, so the intervals are too narrow"
            )
    warnings += starts_note
    fitted = set_parameters(model, {n: float(v) for n, v in zip(names, value)})
    return FitResult(
        names=tuple(names),
        initial=np.asarray(p0, float),
        value=value,
        stderr=stderr,
        ci95=ci,
        correlation=corr,
        nrmse={c: float(v) for c, v in zip(data.channels, nrmse)},
        iterations=int(n_iter),
        converged=bool(converged),
        warnings=warnings,
        cost=float(0.5 * r @ r),
        model=fitted,
        data=data,
    )


# ---------------------------------------------------------------------------------------------
# The fits


def fit(
    model: Model,
    data,
    free: Sequence[str],
    *,
    bounds: dict | None = None,
    n_starts: int = 1,
    spread: float = 2.0,
    seed: int = 0,
    max_iter: int = 100,
    xtol: float = 1e-8,
    ftol: float = 1e-10,
    gtol: float = 1e-10,
    max_rse: float = 0.5,
    progress: Callable | None = None,
) -> FitResult:
    """Fit the ``free`` parameters of ``model`` (its values are the start) to ``data`` (a path,
    a table or a loaded dataset, see :func:`load_data`).

    ``bounds``: ``{pattern: (lo, hi)}`` in parameter units (None for an open side); semi-active
    dampings are kept in their ``[min, max]``. ``n_starts`` > 1 adds random starts, log-uniform
    within a factor ``spread`` of the model's values (and inside the bounds), all run in one
    batch; the best is kept. ``progress(iteration, cost, n_done, n_total)`` is called after each
    iteration. ``max_rse``: relative standard error above which a parameter is reported as not
    identifiable. Returns a :class:`FitResult`."""
    return fit_batch(
        model,
        [data],
        free,
        bounds=bounds,
        n_starts=n_starts,
        spread=spread,
        seed=seed,
        max_iter=max_iter,
        xtol=xtol,
        ftol=ftol,
        gtol=gtol,
        max_rse=max_rse,
        progress=progress,
    )[0]


def fit_batch(
    model: Model | Sequence[Model],
    datasets: Sequence,
    free: Sequence[str],
    *,
    bounds: dict | None = None,
    n_starts: int = 1,
    spread: float = 2.0,
    seed: int = 0,
    max_iter: int = 100,
    xtol: float = 1e-8,
    ftol: float = 1e-10,
    gtol: float = 1e-10,
    max_rse: float = 0.5,
    progress: Callable | None = None,
    mesh=None,
) -> list[FitResult]:
    """:func:`fit` for many datasets at once (a fleet of trucks), in one vmapped computation:
    every dataset of the same kind and shape (channels, samples, time step or frequencies).
    ``model`` is one model (the common start) or one per dataset (same topology). ``mesh``: a
    ``jax.sharding.Mesh`` to split the batch (datasets × starts) over (default: every device,
    :mod:`vehjax.sharding`; results equal the unsharded fit). Returns one :class:`FitResult` per
    dataset."""
    datasets = list(datasets)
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
    if not (isinstance(n_starts, int) and n_starts >= 1):
        raise ValueError(f"n_starts must be an integer >= 1, got {n_starts!r}")
    if not spread > 1:
        raise ValueError(f"spread must be > 1, got {spread}")
    loaded = [load_data(d, m) for d, m in zip(datasets, models)]
    names = select(models[0], free)
    problems = [_problem(m, names, d, bounds) for m, d in zip(models, loaded)]
    spec = problems[0][0]
    for d, pr in zip(loaded[1:], problems[1:]):
        if pr[0] != spec or pr[2]["measured"].shape != problems[0][2]["measured"].shape:
            raise ValueError(
                f"{d.source}: a batch needs datasets of the same kind, channels, length and time step (or frequencies) as {loaded[0].source}"
            )
    rng = np.random.default_rng(seed)
    code = np.asarray(spec.bound_code)
    starts = []  # (dataset, z0) per batch member
    for b, (_, _, arrays, z0) in enumerate(problems):
        llo, lhi = np.asarray(arrays["lo"]), np.asarray(arrays["hi"])
        logp0 = np.asarray(_log_values_np(code, z0, llo, lhi))
        starts.append((b, z0))
        for _ in range(n_starts - 1):
            lo_s = np.maximum(logp0 - np.log(spread), np.where(np.isfinite(llo), llo, -np.inf))
            hi_s = np.minimum(logp0 + np.log(spread), np.where(np.isfinite(lhi), lhi, np.inf))
            span = hi_s - lo_s
            logp = lo_s + span * (0.02 + 0.96 * rng.uniform(size=len(names)))
            starts.append((b, _z_from_log(code, logp, llo, lhi)))
    m = int(np.prod(problems[0][2]["measured"].shape)) * (2 if spec.kind == "frf" else 1)
    tol = (float(xtol), float(ftol), float(gtol))
    with jax.enable_x64(True):
        single = len(starts) == 1
        if single:
            base, data_b = problems[0][1], problems[0][2]
            state = _lm_init(jnp.asarray(starts[0][1]), m)
        else:
            base = _stack([problems[b][1] for b, _ in starts])
            data_b = _stack([problems[b][2] for b, _ in starts])
            state = _lm_init(jnp.asarray(np.stack([z for _, z in starts])), m)
            # split the batch over the devices (no-op on one device); padded members repeat the last
            (base, data_b, state), _ = sharding.shard_batch((base, data_b, state), mesh)
        n_members = len(starts)
        it = 0
        while it <= max_iter:  # the first call evaluates the starts
            state = (
                _single_step_jit(spec, tol, base, data_b, state)
                if single
                else _sharded_step(spec, tol, mesh)(base, data_b, state)[0]
            )
            done = sharding.gather(state.done).reshape(-1)[:n_members]
            if progress is not None and it > 0:
                progress(
                    it, float(np.min(sharding.gather(state.cost).reshape(-1)[:n_members])), int(done.sum()), len(done)
                )
            if done.all():
                break
            it += 1
        st = jax.tree.map(lambda x: np.asarray(x)[None], state) if single else sharding.gather(state, n_members)
    results = []
    for b, (mdl, d) in enumerate(zip(models, loaded)):
        members = [k for k, (bb, _) in enumerate(starts) if bb == b]
        costs = np.array([st.cost[k] for k in members])
        ok = [k for k in members if st.converged[k]]
        pool = ok if ok else members
        best = min(pool, key=lambda k: st.cost[k])
        if not np.isfinite(st.cost[best]):
            raise ValueError(
                f"{d.source}: the model's response at the starting values is not finite (e.g. an FRF at a frequency where a rigid-body mode responds without bound)"
            )
        note = []
        if len(members) > 1:
            reached = [k for k in members if st.cost[k] <= st.cost[best] * (1 + 1e-6) + 1e-12]
            if len(reached) < len(members):
                note.append(
                    f"multi-start: {len(reached)} of {len(members)} starts reached the best cost {st.cost[best]:.6g}; the others stopped at higher costs (up to {np.max(costs):.6g}): local minima"
                )
        lo, hi, why = _bounds(mdl, names, bounds)
        p0 = np.array([_value(mdl.params, p) for p in spec.params])
        res = _finish(
            mdl,
            names,
            d,
            spec,
            problems[b][2],
            st.z[best],
            st.r[best],
            st.J[best],
            p0,
            int(st.n_iter[best]) - 1,
            bool(st.converged[best]),
            lo,
            hi,
            why,
            max_rse,
            note,
        )
        res.starts = len(members)
        results.append(res)
    return results


def _log_values_np(code, z, llo, lhi):
    a = np.where(np.isfinite(llo), llo, 0.0)
    b = np.where(np.isfinite(lhi), lhi, 0.0)
    z = np.asarray(z, float)
    e = np.exp(-np.abs(z))
    sig = np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    sp = np.logaddexp(0.0, z)
    return np.where(code == 1, a + (b - a) * sig, np.where(code == 2, a + sp, np.where(code == 3, b - sp, z)))


def predict(model: Model, data) -> np.ndarray:
    """The model's response for a dataset's channels: (N, n_channels) for a time record, complex
    (n_f, n_pairs) for FRF data (e.g. ``predict(result.model, result.data)`` against the data)."""
    data = load_data(data, model)
    spec = _spec(model, (), data, ())
    with jax.enable_x64(True):
        inp = jnp.asarray(data.road if isinstance(data, Measurements) else data.f_hz, jnp.float64)
        return np.asarray(_predict_jit(spec, as_jax(model.params, jnp.float64), inp))


_predict_jit = jax.jit(_predict, static_argnums=0)
