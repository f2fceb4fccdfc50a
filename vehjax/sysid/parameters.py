r"""The free parameters of a fit: their names, their log-parametrisation, setting them in a model.

Names: ``<mount>.stiffness.<x|y|z>`` (N/m), ``<mount>.damping.<x|y|z>`` (N s/m), both along the
mount's local axes, ``<body>.mass`` (kg), ``<body>.inertia.<xx|yy|zz>`` (kg m², the diagonal of
the body's inertia block), ``<body>.cg.<x|y|z>`` (m, vehicle axes: where a payload puts the
centre of gravity; the mounts and points stay where they are), a bump stop's clearances
``<mount>.bump_stop.clearance.<compression|rebound>`` (m) and ``<mount>.bump_stop.scale`` (its
force law's factor: a linear stop's stiffness, a curve's forces, times it). ``free`` takes shell patterns of
these (``"cab_*.stiffness.z"``; a pattern without the last part takes every axis:
``"cab_FL.damping"``); the model file's values are the starting point.

Parametrisation. Each free parameter :math:`p_i > 0` is fitted as :math:`\theta_i = \log p_i`
(positive, and every parameter on the same relative scale); a centre-of-gravity coordinate or a
product of inertia, of either sign, as :math:`\theta_i = p_i` (a *linear* parameter: its bounds,
its standard error and its interval are in its unit, m or kg m²). θ comes from an unconstrained
coordinate :math:`z_i`: a logistic map where bounded on both sides, :math:`\log p = a + (b - a)\,\sigma(z)` for bounds
:math:`[e^a, e^b]` (:math:`[a, b]` for a linear one), a softplus where bounded on one
(:math:`a + \mathrm{softplus}(z)`, :math:`b - \mathrm{softplus}(z)`), :math:`\theta = z` where
free. The bound code of a parameter is 0 (no bound), 1 (both), 2 (lower only) or 3 (upper only).
The damping of a semi-active damper is bounded by its ``[min, max]`` (the model file requires its
passive setting there).
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..model import AXES, Model

_INERTIA_AXES = ("xx", "yy", "zz")
_PRODUCT_AXES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
FITTABLE_FORMS = (
    "<mount>.stiffness.<x|y|z>, <mount>.damping.<x|y|z>, <body>.mass, <body>.inertia.<xx|yy|zz>, "
    "<body>.inertia_product.<xy|xz|yz>, <body>.cg.<x|y|z>, <mount>.bump_stop.clearance.<compression|rebound>, "
    "<mount>.bump_stop.scale"
)
BODY_LEAVES = ("mass", "inertia", "cg")
STOP_LEAVES = ("compression", "rebound", "scale")


# ---------------------------------------------------------------------------------------------
# Names, selection, values


@dataclasses.dataclass(frozen=True)
class Param:
    """One fittable parameter: its name and where it lives in the params pytree."""

    name: str
    leaf: str  # "mass" | "inertia" | "cg" | "stiffness" | "damping"
    index: tuple[int, ...]  # into params["body"][leaf] or params["mount"][leaf]

    @property
    def group(self) -> str:
        return "body" if self.leaf in BODY_LEAVES else "bump_stop" if self.leaf in STOP_LEAVES else "mount"

    @property
    def linear(self) -> bool:
        """Fitted as its value, not its logarithm: a position or a product of inertia, of either sign."""
        return self.leaf == "cg" or (self.leaf == "inertia" and self.index[1] != self.index[2])


def _all_params(topology) -> list[Param]:
    out = []
    for i, m in enumerate(topology.mount_names):
        for leaf in ("stiffness", "damping"):
            out += [Param(f"{m}.{leaf}.{ax}", leaf, (i, j)) for j, ax in enumerate(AXES)]
    for i, b in enumerate(topology.body_names):
        out.append(Param(f"{b}.mass", "mass", (i,)))
        out += [Param(f"{b}.inertia.{ax}", "inertia", (i, j, j)) for j, ax in enumerate(_INERTIA_AXES)]
        out += [Param(f"{b}.inertia_product.{ax}", "inertia", (i, *jk)) for ax, jk in _PRODUCT_AXES.items()]
        out += [Param(f"{b}.cg.{ax}", "cg", (i, j)) for j, ax in enumerate(AXES)]
    for k, st in enumerate(topology.bump_stops):
        m = topology.mount_names[st.mount]
        out += [Param(f"{m}.bump_stop.clearance.{side}", side, (k,)) for side in ("compression", "rebound")]
        out.append(Param(f"{m}.bump_stop.scale", "scale", (k,)))
    return out


def change_text(p: Param, value: float, reference: float) -> str:
    """``value`` against ``reference`` in ``p``'s terms: mm for a centre of gravity, kg m² for a
    product of inertia (signed, often from 0), per cent for every other (positive) parameter."""
    if p.leaf == "cg":
        return f"{1000 * (value - reference):+.1f} mm"
    if p.linear:
        return f"{value - reference:+.3g}"
    return f"{100 * (value / reference - 1):+.2f} %"


def linear_mask(plist) -> np.ndarray:
    """Which of the parameters are linear (:attr:`Param.linear`), as a bool array."""
    return np.array([p.linear for p in plist], dtype=bool)


def theta_of(plist, p) -> np.ndarray:
    """θ of values ``p``: log p, or p itself for a linear parameter (NumPy)."""
    p = np.asarray(p, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(linear_mask(plist), p, np.log(np.where(linear_mask(plist), 1.0, p)))


def values_of(plist, theta):
    """The values of θ: exp θ, or θ itself for a linear parameter (JAX; traced θ ok)."""
    return jnp.where(linear_mask(plist), theta, jnp.exp(theta))


def parameter_names(topology) -> tuple[str, ...]:
    """Every parameter :func:`vehjax.sysid.fit` can free, in model-file order."""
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
    chosen: list[Param] = []
    for pattern in free:
        hits = [p for p in params if _matches(p.name, pattern)]
        if not hits:
            example = model.topology.mount_names[0] if model.topology.mount_names else "m"
            raise ValueError(
                f"free parameter '{pattern}': matches no parameter of the model (parameters are "
                f"{FITTABLE_FORMS}; e.g. {example}.stiffness.z)"
            )
        chosen += [p for p in hits if p not in chosen]
    for p in chosen:
        if not p.linear and not value(model.params, p) > 0:
            raise ValueError(
                f"free parameter '{p.name}': starts at {value(model.params, p):g}; the fit works "
                "on log(value), so give it a positive starting value in the model file"
            )
    return tuple(p.name for p in chosen)


def lookup(topology, names) -> tuple[Param, ...]:
    """The :class:`Param` of each name. Raises ValueError for a name that is no parameter."""
    by_name = {p.name: p for p in _all_params(topology)}
    for n in names:
        if n not in by_name:
            raise ValueError(f"unknown parameter '{n}' (parameters are {FITTABLE_FORMS})")
    return tuple(by_name[n] for n in names)


def value(params, p: Param) -> float:
    """Parameter ``p``'s value in the params pytree ``params``."""
    return float(np.asarray(params[p.group][p.leaf])[p.index])


def with_values(params, plist: tuple[Param, ...], values):
    """The params pytree with the listed parameters replaced by ``values`` (pure; traced values ok)."""
    params = {k: dict(v) for k, v in params.items()}
    for leaf in ("mass", "inertia", "cg", "stiffness", "damping", *STOP_LEAVES):
        sel = [(j, p) for j, p in enumerate(plist) if p.leaf == leaf]
        if not sel:
            continue
        group = sel[0][1].group
        idx = tuple(np.array([p.index[d] for _, p in sel]) for d in range(len(sel[0][1].index)))
        arr = jnp.asarray(params[group][leaf])
        v = values[np.array([j for j, _ in sel])].astype(arr.dtype)
        arr = arr.at[idx].set(v)
        if leaf == "inertia":  # the tensor is symmetric: a product of inertia is set on both sides
            arr = arr.at[idx[0], idx[2], idx[1]].set(v)
        params[group][leaf] = arr
    return params


def set_parameters(model: Model, values: dict) -> Model:
    """``model`` with parameters set by name (``{"cab_FL.stiffness.z": 5e4, …}``): the params
    pytree and the TOML document both (so :func:`vehjax.modelfile.write_model` writes them)."""
    plist = lookup(model.topology, list(values))
    vals = np.array([float(values[p.name]) for p in plist])
    params = jax.tree.map(np.array, model.params)
    for p, v in zip(plist, vals):
        params[p.group][p.leaf][p.index] = v
        if p.leaf == "inertia":
            params["body"]["inertia"][p.index[0], p.index[2], p.index[1]] = v
    doc = copy.deepcopy(model.document)
    for p, v in zip(plist, vals):
        if p.group == "bump_stop":  # its table's scale, or clearance: one number or [compression, rebound]
            stop = doc["mount"][model.topology.bump_stops[p.index[0]].mount]["bump_stop"]
            if p.leaf == "scale":
                stop["scale"] = v
            else:
                both = stop["clearance"] if isinstance(stop["clearance"], list) else [stop["clearance"]] * 2
                stop["clearance"] = [float(x) for x in both]
                stop["clearance"][STOP_LEAVES.index(p.leaf)] = v
        elif p.group == "body":
            entry = doc["body"][_file_index(model, p.index[0])]
            if p.leaf == "mass":
                entry["mass"] = v
            elif p.leaf == "cg":
                entry["cg"][p.index[1]] = v
            else:
                j, k = p.index[1:]
                inertia = entry["inertia"]
                if j != k and not isinstance(inertia[0], list):  # principal moments become the tensor
                    inertia = entry["inertia"] = [
                        [float(inertia[a]) if a == b else 0.0 for b in range(3)] for a in range(3)
                    ]
                if isinstance(inertia[0], list):
                    inertia[j][k] = inertia[k][j] = v
                else:
                    inertia[j] = v
        else:
            entry = doc["mount"][p.index[0]]
            entry.setdefault(p.leaf, [0.0, 0.0, 0.0])[p.index[1]] = v
    return dataclasses.replace(model, params=params, document=doc)


def _file_index(model: Model, body: int) -> int:
    """The ``[[body]]`` entry of body ``body`` (the file lists a prescribed body too)."""
    name = model.topology.body_names[body]
    return next(i for i, b in enumerate(model.document["body"]) if b.get("name") == name)


# ---------------------------------------------------------------------------------------------
# Bounds and the log-parametrisation


class Bounds(NamedTuple):
    """Per free parameter: ``lo``, ``hi`` in parameter units (0 / inf where none) and ``why``, a
    note on where each came from ("bounds", "semi-active range", both or "")."""

    lo: np.ndarray
    hi: np.ndarray
    why: list[str]


def parameter_bounds(model: Model, names, bounds) -> Bounds:
    """The :class:`Bounds` of the free parameters ``names``: user ``bounds`` ({pattern: (lo, hi)}
    in parameter units, None for a free side) and semi-active ranges. Raises ValueError for a
    pattern that matches no free parameter, an empty range or a start outside its range."""
    topo = model.topology
    plist = lookup(topo, names)
    linear = linear_mask(plist)
    lo, hi = np.where(linear, -np.inf, 0.0), np.full(len(names), np.inf)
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
        signed = all(linear[k] for k in hits)  # positions: bounds of either sign
        b_lo = (-math.inf if signed else 0.0) if b_lo is None else float(b_lo)
        b_hi = math.inf if b_hi is None else float(b_hi)
        if not ((signed or 0 <= b_lo) and b_lo < b_hi) or math.isnan(b_hi):
            need = "lo < hi" if signed else "0 <= lo < hi"
            raise ValueError(f"bounds '{pattern}': need {need}, got [{b_lo:g}, {b_hi:g}]")
        for k in hits:
            lo[k], hi[k] = max(lo[k], b_lo), min(hi[k], b_hi)
            why[k] = "bounds" if not why[k] else why[k] + " and bounds"
            if not lo[k] < hi[k]:
                raise ValueError(f"bounds '{pattern}': empty range for '{names[k]}' ({why[k]}: [{lo[k]:g}, {hi[k]:g}])")
    for k, n in enumerate(names):
        p0 = value(model.params, plist[k])
        if not lo[k] <= p0 <= hi[k]:
            raise ValueError(
                f"bounds for '{n}': the starting value {p0:g} lies outside [{lo[k]:g}, {hi[k]:g}] ({why[k]})"
            )
    return Bounds(lo, hi, why)


def log_bounds(lo, hi, linear=False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(θ lo, θ hi, bound code)`` of bounds in parameter units (±inf where none): their logs,
    and the bounds themselves where ``linear`` (a bool per parameter)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        llo = np.where(linear, lo, np.log(np.where(linear, 1.0, lo)))
        lhi = np.where(linear, hi, np.log(np.where(linear, 1.0, hi)))
    code = np.where(
        np.isfinite(llo) & np.isfinite(lhi), 1, np.where(np.isfinite(llo), 2, np.where(np.isfinite(lhi), 3, 0))
    )
    return llo, lhi, code


def log_values(code, z, lo, hi):
    """log p from the unconstrained z (JAX; ``lo``/``hi``: log bounds, ±inf where none)."""
    code = np.asarray(code)
    a = jnp.where(jnp.isfinite(lo), lo, 0.0)
    b = jnp.where(jnp.isfinite(hi), hi, 0.0)
    both = a + (b - a) * jax.nn.sigmoid(z)
    lower = a + jax.nn.softplus(z)
    upper = b - jax.nn.softplus(z)
    return jnp.where(code == 1, both, jnp.where(code == 2, lower, jnp.where(code == 3, upper, z)))


def log_values_np(code, z, llo, lhi):
    """:func:`log_values` in NumPy (a stable logistic and ``logaddexp`` for the softplus)."""
    a = np.where(np.isfinite(llo), llo, 0.0)
    b = np.where(np.isfinite(lhi), lhi, 0.0)
    z = np.asarray(z, float)
    e = np.exp(-np.abs(z))
    sig = np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    sp = np.logaddexp(0.0, z)
    return np.where(code == 1, a + (b - a) * sig, np.where(code == 2, a + sp, np.where(code == 3, b - sp, z)))


def z_from_log(code, logp, lo, hi):
    """Inverse of :func:`log_values` (NumPy)."""
    logp, lo, hi = np.asarray(logp, float), np.asarray(lo, float), np.asarray(hi, float)
    z = logp.copy()
    with np.errstate(all="ignore"):
        s = (logp - lo) / (hi - lo)
        z = np.where(code == 1, np.log(s) - np.log1p(-s), z)
        z = np.where(code == 2, np.log(np.expm1(logp - lo)), z)
        z = np.where(code == 3, np.log(np.expm1(hi - logp)), z)
    return z


def dlog_dz(code, z, lo, hi):
    """d log p / d z (NumPy)."""
    code, z = np.asarray(code), np.asarray(z, float)
    e = np.exp(-np.abs(z))
    sig = np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))  # stable logistic
    with np.errstate(invalid="ignore"):
        d = np.where(code == 1, (hi - lo) * e / (1.0 + e) ** 2, 1.0)
    d = np.where(code == 2, sig, d)
    return np.where(code == 3, -sig, d)
