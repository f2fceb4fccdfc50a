r"""A prescribed body's motion from measured accelerations (the equations: :mod:`vehjax.model`),
and the part of a model such a body drives (:func:`substructure`).

A record drives a model with a prescribed body through its six accelerations
:math:`a_p = [\ddot t, \ddot\theta]` at the body's CG, given either

- as the columns ``<body>.ax``, ``.ay``, ``.az`` (m/s²), ``.aroll``, ``.apitch``, ``.ayaw``
  (rad/s²), all six; or
- as accelerometers: ``<point>.ax``, ``.ay``, ``.az`` (vehicle axes, m/s², the names ``vehjax
  simulate`` writes) at three or more non-collinear points of the body, each with all three
  axes. A point at :math:`p` reads :math:`G(p - c_p)\,a_p` (small motion, the rigid-body
  kinematics of :mod:`vehjax.assembly`), so :math:`a_p` is the least-squares solution of the
  stacked equations at each sample: exact for exact data, and the noise's best linear unbiased
  estimate for white noise of one level on every channel.

The accelerations are used as they are (first-order hold between samples): the equations take no
displacement or velocity of the body, so nothing is integrated and nothing drifts. The record's
first sample is taken as rest: the other bodies start in their static position relative to it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .assembly import lever_jacobian
from .data import DataError, _check_finite, read_table, uniform_time_step
from .model import AXES, Model, ModelError, prescribed_channels

# the smallest singular value of the points' kinematics, relative to the largest, that still
# gives the six accelerations (collinear points give 0: the rotation about their line is lost)
_RANK_TOL = 1e-6


def point_channels(model: Model) -> dict[str, tuple[str, str, str]]:
    """``{point: (<point>.ax, .ay, .az)}`` for the points of the prescribed body."""
    topo = model.topology
    return {p: tuple(f"{p}.a{ax}" for ax in AXES) for p, b in zip(topo.point_names, topo.point_body) if b < 0}


def motion_columns(model: Model, columns) -> tuple[str, ...]:
    """The columns of a table that give the prescribed body's motion (see the module docstring)."""
    body = prescribed_channels(model.topology.prescribed)
    points = {c for cols in point_channels(model).values() for c in cols}
    return tuple(c for c in columns if c in body or c in points)


def body_accelerations(path, model: Model, columns, values) -> np.ndarray:
    """The prescribed body's six accelerations (N, 6) from a table's motion columns (the module
    docstring's two forms). Raises :class:`vehjax.data.DataError`, one line naming the column,
    for a missing axis, too few or collinear points, a mix of the two forms or a value that is
    not finite."""
    A, y = _motion_equations(path, model, columns, values)
    return y if A is None else np.linalg.lstsq(A, y.T, rcond=None)[0].T


def body_motion(path, model: Model, columns, values) -> tuple[np.ndarray, np.ndarray | None]:
    """``(accelerations, noise)``: :func:`body_accelerations` and :func:`motion_noise` of one
    record, its columns read and checked once."""
    A, y = _motion_equations(path, model, columns, values)
    if A is None:
        return y, None
    return np.linalg.lstsq(A, y.T, rcond=None)[0].T, _noise_of(A, y)


def motion_noise(path, model: Model, columns, values) -> np.ndarray | None:
    r"""The covariance (6, 6) of the noise in :func:`body_accelerations`' estimate at each sample,
    from the accelerometers' redundancy, or None where the record gives the six accelerations
    themselves (their noise cannot be seen). With :math:`A` the stacked kinematics (3 per point)
    and :math:`A^+` its pseudo-inverse, :math:`\mathrm{Cov}(\hat a_p) = A^+ D A^{+T}`; :math:`D`
    holds each channel's noise variance, white and independent between channels, from the
    least-squares residuals :math:`e_k` over the record as :math:`\overline{e_k^2}/(1 - h_{kk})`
    (:math:`h` the hat matrix :math:`A A^+`): unbiased where the channels share one noise level;
    where their levels differ, the redundancy does not show them all (four triaxial points: 9
    combinations of 12), and the covariance is approximate. A channel the
    fit reproduces exactly (:math:`h_{kk} = 1`) shows nothing of its noise and takes the largest of
    the others'."""
    A, y = _motion_equations(path, model, columns, values)
    return None if A is None else _noise_of(A, y)


def _noise_of(A: np.ndarray, y: np.ndarray) -> np.ndarray | None:
    """:func:`motion_noise` of the stacked kinematics ``A`` and readings ``y``."""
    pinv = np.linalg.pinv(A)
    hat = A @ pinv
    e = y - y @ hat.T
    free = 1.0 - np.diag(hat)
    seen = free > 1e-6
    if not seen.any():
        return None
    var = np.mean(e**2, axis=0) / np.where(seen, free, 1.0)
    var = np.where(seen, var, var[seen].max())
    return pinv @ (var[:, None] * pinv.T)


def _motion_equations(path, model: Model, columns, values) -> tuple[np.ndarray | None, np.ndarray]:
    """``(A, y)``: the accelerometers' stacked kinematics (3 n_points, 6) and their columns
    (N, 3 n_points), :math:`y^T = A a_p^T`; or ``(None, a_p)`` where the record gives the six
    accelerations. The errors of :func:`body_accelerations`."""
    topo = model.topology
    columns = [str(c) for c in columns]
    values = np.asarray(values, dtype=float).reshape(len(values), len(columns))
    body = prescribed_channels(topo.prescribed)
    given = [c for c in body if c in columns]
    points = point_channels(model)
    used = {p: cols for p, cols in points.items() if any(c in columns for c in cols)}
    if given and used:
        raise DataError(
            f"{path}: column '{given[0]}': give the motion of '{topo.prescribed}' either as its six accelerations "
            f"or by accelerometers on it, not both (accelerometer columns: {', '.join(_flat(used))})"
        )
    if given:
        for c in body:
            if c not in columns:
                raise DataError(f"{path}: header: missing column '{c}' (the six accelerations {', '.join(body)})")
        picked = values[:, [columns.index(c) for c in body]]
        _check_finite(path, list(body), picked)
        return None, picked
    if not used:
        names = ", ".join(points) or "none: add [[point]] entries on it"
        raise DataError(
            f"{path}: header: no motion of the prescribed body '{topo.prescribed}' (columns <point>.ax, .ay, .az "
            f"at three or more non-collinear points of it, its points: {names}; or {', '.join(body)})"
        )
    for cols in used.values():
        for c in cols:
            if c not in columns:
                raise DataError(f"{path}: header: missing column '{c}' (each accelerometer needs all three axes)")
    cols = _flat(used)
    if len(used) < 3:
        raise DataError(
            f"{path}: column '{cols[0]}': {len(used)} accelerometer point(s) on '{topo.prescribed}'; its six "
            "accelerations need three or more non-collinear points"
        )
    at = np.asarray(model.params["point"]["at"], dtype=float)
    idx = [topo.point_names.index(p) for p in used]
    ref = np.asarray(model.params["prescribed"]["cg"], dtype=float)
    with jax.enable_x64(True):
        A = np.asarray(lever_jacobian(jnp.asarray(at[idx] - ref))).reshape(3 * len(idx), 6)
    s = np.linalg.svd(A, compute_uv=False)
    if s[-1] < _RANK_TOL * s[0]:
        raise DataError(
            f"{path}: columns {', '.join(cols)}: the points lie on one line, so their accelerations do not give "
            f"the rotation of '{topo.prescribed}' about it (need three or more non-collinear points)"
        )
    y = values[:, [columns.index(c) for c in cols]]
    _check_finite(path, cols, y)
    return A, y


def _flat(used: dict) -> list[str]:
    return [c for cols in used.values() for c in cols]


def read_motion(path, model: Model) -> tuple[np.ndarray, np.ndarray]:
    """``(t, a)`` from a record for ``vehjax simulate --input`` on a model with a prescribed body:
    ``t`` (uniform) and its motion columns; any other column must be an output channel of the
    model (a measurement the simulation leaves alone)."""
    from .simulate import output_names

    columns, values = read_table(path)
    if "t" not in columns:
        raise DataError(f"{path}: header: missing column 't'")
    motion = set(motion_columns(model, columns))
    outputs = set(output_names(model.topology))
    for c in columns:
        if c != "t" and c not in motion and c not in outputs:
            raise DataError(
                f"{path}: header: unknown column '{c}' (expected 't', the motion of '{model.topology.prescribed}' "
                "and the model's output channels)"
            )
    t = values[:, columns.index("t")]
    _check_finite(path, ["t"], t[:, None])
    uniform_time_step(path, t)
    return t, body_accelerations(path, model, columns, values)


def substructure(model: Model, bodies, prescribed: str) -> Model:
    """The part of ``model`` made of ``bodies`` (names) driven by body ``prescribed`` (another of
    its bodies, made ``prescribed = "measured"``): those bodies, the mounts among them and to it,
    the points on them, every value as in ``model`` (the cab of a full truck on its measured frame,
    for road-test identification). Raises :class:`~vehjax.model.ModelError` where a kept body has
    a mount to a body left out (its force would be lost)."""
    from .modelfile import dumps_model, parse_model

    keep = set(bodies) | {prescribed}
    names = [b["name"] for b in model.document["body"]]
    unknown = sorted(keep - set(names))
    if unknown:
        raise ModelError(f"{model.source}: no body {', '.join(map(repr, unknown))} (bodies: {', '.join(names)})")
    if model.topology.gravity:
        raise ModelError(f"{model.source}: gravity = true: a model with a prescribed body has no gravity term")
    doc = {k: v for k, v in model.document.items() if k not in ("body", "mount", "point", "gravity")}
    doc["name"] = f"{model.document.get('name', 'model')}_{'_'.join(bodies)}_on_{prescribed}"
    doc["body"] = []
    for b in model.document["body"]:
        if b["name"] == prescribed:
            doc["body"].append({"name": b["name"], "cg": list(b["cg"]), "prescribed": "measured"})
        elif b["name"] in keep:
            doc["body"].append(dict(b))
    doc["mount"] = []
    for i, m in enumerate(model.document.get("mount", [])):
        ends = {m["body"], m["to"]}
        if ends <= keep and ends != {prescribed}:
            doc["mount"].append(dict(m))
        elif ends & (keep - {prescribed}):
            raise ModelError.at(
                model.source, f"mount[{i}] '{m['name']}'", f"joins {sorted(ends & keep)[0]!r} to a body left out"
            )
    doc["point"] = [dict(p) for p in model.document.get("point", []) if p["body"] in keep]
    return parse_model(dumps_model(doc), source=f"{model.source} ({', '.join(bodies)} on {prescribed})")
