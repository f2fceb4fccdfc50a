r"""A fleet: trucks drawn around a model, for controllers that must hold up on every truck of a
type (its loads, tolerances and wear), not on one.

A fleet file (TOML) has two tables, both optional::

    [spread]                              # factors of the model's values, each drawn in [lo, hi]
    "cab_*.stiffness" = [0.85, 1.15]
    "cab_*.semi_active.max" = [0.85, 1.15]
    [payload]                             # a uniform block rigidly added to a body
    body = "frame"
    mass = [0.0, 5800.0]                  # kg
    x = [-3.3, -2.7]                      # m, its centre (vehicle axes)
    y = [-0.2, 0.2]
    z = [1.6, 2.0]
    size = [5.0, 2.3, 1.0]                # m, its length, width and height (for its inertia)

Spreads. A key is a pattern (shell-style) of the parameter names of ``vehjax fit --free``
(:mod:`vehjax.sysid.parameters`: ``<mount>.stiffness.<x|y|z>``, ``<mount>.damping.<x|y|z>``,
``<body>.mass``, ``<body>.inertia.<xx|yy|zz>``; without the last part, every axis; not the
positions ``<body>.cg.<x|y|z>``) and
``<mount>.semi_active.<min|max>`` (a semi-active damper's range). Every parameter a pattern
matches is its model value times a factor drawn uniformly in [lo, hi], each parameter on its own
(four mounts' tolerances are four draws); parameters at 0 stay 0 and are not listed. A parameter
matched by two patterns takes the later one.

Payload. A block of mass m (uniform in ``mass``) whose centre r is drawn uniformly in the ``x``,
``y``, ``z`` ranges, added to ``body`` (mass :math:`M`, CG :math:`c_0`, inertia :math:`J_0`): the
composite has mass :math:`M + m`, CG :math:`c = (M c_0 + m r)/(M + m)` and inertia
:math:`J_0 + M\,S(c_0 - c) + J_p + m\,S(r - c)`, :math:`S(d) = |d|^2 I - d d^T` (parallel axes),
:math:`J_p = \tfrac{m}{12}\mathrm{diag}(b^2 + h^2, l^2 + h^2, l^2 + b^2)` the block's own. The
body's DOFs are then those of the composite's CG.

Ride height. Spreads are taken about the model's ride height (leaf packs are built to their arc
height, air springs are levelled); the payload's weight deflects the truck from it, so each bump
stop's clearances move by its stroke under that weight, :math:`s = b_s K^{+} f_p` (:math:`f_p`
the payload's weight on the body's DOFs, :math:`K^{+}` the drawn truck's compliance, both on the
unladen truck's DOFs: a stroke is the same on any):
compression :math:`c_c + s`, rebound :math:`c_r - s`. The deflection :math:`K^{+} f_p` is solved
by refining :math:`x \leftarrow x + K_0^{+}(f_p - K x)` from :math:`x = 0`, :math:`K_0^{+}` the
model's compliance (:func:`nominal`, float64 pseudo-inverse): it stays accurate in float32, where
a pseudo-inverse of the drawn K would not be (the bearings' 5e8 N/m beside the cab mounts'
4.5e4 N/m), and converges by the spreads' size :math:`\|K_0^{+}(K - K_0)\|` per step. A laden
leaf-sprung axle sits closer to its jounce stops; the cab's mounts carry none of the payload and
keep their clearances.

A :class:`Fleet` resolved on a model (:func:`resolve`) is static and hashable; :func:`draw` (a
PRNG key to the drawn values, ``Fleet.names`` order) and :func:`truck_params` (the values to the
truck's parameter pytree) are pure JAX (jit, vmap); :func:`truck_model` is the same truck as a
:class:`~vehjax.model.Model` whose document :func:`vehjax.write_model` writes.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import tomllib
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .assembly import STANDARD_GRAVITY, as_jax
from .model import Model
from .modelfile import dumps_model, parse_model
from .simulate import linear_system
from .sysid import parameters as names_mod

PAYLOAD_FIELDS = ("mass", "x", "y", "z")
_SEMI_ACTIVE = ("min", "max")


@dataclasses.dataclass(frozen=True)
class Fleet:
    """A fleet resolved on a model (hashable: a static argument of ``jax.jit``).

    ``names`` are the drawn quantities, each drawn uniformly in ``[lo, hi]`` (their units): the
    spread parameters (model-file order within a pattern), then, with a payload, ``payload.mass``
    (kg) and ``payload.x``, ``payload.y``, ``payload.z`` (m)."""

    source: str
    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    targets: tuple[tuple, ...]  # per spread parameter: ("param", Param) or ("semi_active", side, index)
    payload_body: int = -1  # -1: no payload
    payload_size: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def n_spread(self) -> int:
        return len(self.targets)

    @property
    def max_payload(self) -> float:
        """The heaviest payload (kg; 0 without one)."""
        return self.hi[self.names.index("payload.mass")] if self.payload_body >= 0 else 0.0


def fleet_file(name_or_path: str, model: Model) -> Path:
    """The fleet file of ``name_or_path``: ``"default"`` is the preset fleet of a preset model
    (``vehjax/presets/fleets/<preset>.toml``), anything else a path."""
    if name_or_path != "default":
        return Path(name_or_path)
    preset = model.source.removeprefix("preset:") if model.source.startswith("preset:") else ""
    path = resources.files("vehjax") / "presets" / "fleets" / f"{preset}.toml"
    if not preset or not path.is_file():
        raise ValueError(f"fleet 'default': {model.source} has no default fleet (give a fleet file)")
    return Path(str(path))


def load_fleet(name_or_path: str, model: Model) -> Fleet:
    """Read a fleet file (or ``"default"``, :func:`fleet_file`) and :func:`resolve` it on ``model``;
    ``ValueError`` naming the file and entry for anything invalid."""
    path = fleet_file(name_or_path, model)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ValueError(f"{path}: cannot read fleet file: {err.strerror or err}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    return resolve(doc, model, str(path))


def _range(source: str, where: str, value, positive: bool = False) -> tuple[float, float]:
    ok = (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in value)
    )
    if not ok or value[0] > value[1] or (positive and value[0] <= 0):
        need = "0 < lo <= hi" if positive else "lo <= hi"
        raise ValueError(f"{source}: {where}: must be a range [lo, hi] of finite numbers with {need}, got {value!r}")
    return float(value[0]), float(value[1])


def _spread_targets(model: Model) -> dict:
    """Every spreadable parameter of ``model`` by name: its target and model value."""
    topo, p = model.topology, model.params
    out = {}
    for name in names_mod.parameter_names(topo):
        (param,) = names_mod.lookup(topo, [name])
        if not param.linear:  # a factor scales a positive value: a payload moves a centre of gravity
            out[name] = (("param", param), names_mod.value(p, param))
    for i, sa in enumerate(topo.semi_active):
        for side in _SEMI_ACTIVE:
            out[f"{topo.mount_names[sa.mount]}.semi_active.{side}"] = (
                ("semi_active", side, i),
                float(p["semi_active"][side][i]),
            )
    return out


def resolve(doc: dict, model: Model, source: str = "<fleet>") -> Fleet:
    """The :class:`Fleet` of a parsed fleet document on ``model`` (see the module docstring)."""
    unknown = sorted(set(doc) - {"spread", "payload"})
    if unknown:
        raise ValueError(f"{source}: unknown table(s) {', '.join(unknown)} (a fleet has [spread] and [payload])")
    targets = _spread_targets(model)
    chosen: dict[str, tuple] = {}
    spread = doc.get("spread", {})
    if not isinstance(spread, dict):
        raise ValueError(f"{source}: [spread] must be a table of pattern = [lo, hi]")
    for pattern, rng in spread.items():
        lo, hi = _range(source, f"spread '{pattern}'", rng, positive=True)
        hits = [n for n in targets if fnmatch.fnmatchcase(n, pattern) or fnmatch.fnmatchcase(n, pattern + ".*")]
        if not hits:
            raise ValueError(
                f"{source}: spread '{pattern}': matches no parameter of {model.source} (parameters are "
                f"{names_mod.FITTABLE_FORMS}, <mount>.semi_active.<min|max>)"
            )
        for n in hits:
            chosen.pop(n, None)
            if targets[n][1] != 0:
                chosen[n] = (lo * targets[n][1], hi * targets[n][1])
    order = [n for n in targets if n in chosen]  # model-file order
    names, lo, hi = list(order), [chosen[n][0] for n in order], [chosen[n][1] for n in order]
    body, size = -1, (0.0, 0.0, 0.0)
    if "payload" in doc:
        pl = doc["payload"]
        where = "[payload]"
        if not isinstance(pl, dict):
            raise ValueError(f"{source}: {where} must be a table")
        extra = sorted(set(pl) - {"body", "size", *PAYLOAD_FIELDS})
        missing = sorted({"body", "size", *PAYLOAD_FIELDS} - set(pl))
        if extra or missing:
            raise ValueError(
                f"{source}: {where}: "
                + "; ".join(
                    ([f"unknown key(s) {', '.join(extra)}"] if extra else [])
                    + ([f"missing {', '.join(missing)}"] if missing else [])
                )
                + " (keys: body, mass, x, y, z, size)"
            )
        if pl["body"] not in model.topology.body_names:
            raise ValueError(
                f"{source}: {where}: body {pl['body']!r} is not a body of {model.source} "
                f"(bodies: {', '.join(model.topology.body_names)})"
            )
        body = model.topology.body_names.index(pl["body"])
        m_lo, m_hi = _range(source, f"{where} mass", pl["mass"])
        if m_lo < 0:
            raise ValueError(f"{source}: {where} mass: must be >= 0 kg, got {pl['mass']!r}")
        s = pl["size"]
        if not (isinstance(s, list) and len(s) == 3 and all(isinstance(v, (int, float)) and v >= 0 for v in s)):
            raise ValueError(f"{source}: {where} size: must be [length, width, height] >= 0 m, got {s!r}")
        size = tuple(float(v) for v in s)
        names += [f"payload.{f}" for f in PAYLOAD_FIELDS]
        lo.append(m_lo)
        hi.append(m_hi)
        for f in ("x", "y", "z"):
            a, b = _range(source, f"{where} {f}", pl[f])
            lo.append(a)
            hi.append(b)
    fleet = Fleet(
        source,
        tuple(names),
        tuple(lo),
        tuple(hi),
        tuple(targets[n][0] for n in order),
        body,
        size,
    )
    _check_extremes(fleet, model)
    return fleet


def _check_extremes(fleet: Fleet, model: Model) -> None:
    """Every semi-active damper's passive setting inside its range, and every bump stop's
    clearances positive under the heaviest payload, for every truck the fleet can draw."""
    topo, p = model.topology, model.params
    lo = dict(zip(fleet.names, fleet.lo))
    hi = dict(zip(fleet.names, fleet.hi))
    for i, sa in enumerate(topo.semi_active):
        mount = topo.mount_names[sa.mount]
        c = f"{mount}.damping.{'xyz'[sa.axis]}"
        c_nom = float(p["mount"]["damping"][sa.mount, sa.axis])
        c_lo, c_hi = lo.get(c, c_nom), hi.get(c, c_nom)
        smin = hi.get(f"{mount}.semi_active.min", float(p["semi_active"]["min"][i]))
        smax = lo.get(f"{mount}.semi_active.max", float(p["semi_active"]["max"][i]))
        if not smin <= c_lo <= c_hi <= smax:
            raise ValueError(
                f"{fleet.source}: a truck of this fleet can have {mount}'s passive damping [{c_lo:g}, {c_hi:g}] N s/m "
                f"outside its semi-active range (min up to {smin:g}, max down to {smax:g}): narrow the spreads"
            )
    if fleet.payload_body < 0 or not topo.bump_stops or fleet.max_payload == 0:
        return
    values = np.array(fleet.lo)
    k = fleet.names.index("payload.mass")
    values[k] = fleet.max_payload
    with jax.enable_x64(True):
        for corner in np.ndindex(2, 2):  # the payload's x and y extremes (z moves no stop)
            for f, side in zip(("x", "y"), corner):
                j = fleet.names.index(f"payload.{f}")
                values[j] = (fleet.lo, fleet.hi)[side][j]
            stop = truck_params(fleet, model.topology, nominal(model), jnp.asarray(values))["bump_stop"]
            short = np.flatnonzero((np.asarray(stop["compression"]) <= 0) | (np.asarray(stop["rebound"]) <= 0))
            if short.size:
                mount = topo.mount_names[topo.bump_stops[short[0]].mount]
                raise ValueError(
                    f"{fleet.source}: under a {fleet.max_payload:g} kg payload the bump stop of {mount} has no "
                    "clearance left (the truck would sit on it): lower the payload's maximum"
                )


REFINEMENTS = 8  # of the payload's static deflection: relative error about spread^8 (3e-7 for +-15 % rates)


class Nominal(NamedTuple):
    """The model's parameter pytree and its compliance :math:`K_0^{+}` (n_dof, n_dof), the arrays
    :func:`truck_params` builds a truck from."""

    params: dict
    compliance: jnp.ndarray


def nominal(model: Model, dtype=None) -> Nominal:
    """:class:`Nominal` of ``model``: its params and compliance (computed in float64), as JAX
    arrays of ``dtype`` (default: the default float)."""
    with jax.enable_x64(True):
        K = np.asarray(linear_system(model.topology, as_jax(model.params)).K)
    compliance = np.linalg.pinv(K, hermitian=True)
    return Nominal(as_jax(model.params, dtype), jnp.asarray(compliance, dtype))


def draw(fleet: Fleet, key) -> jnp.ndarray:
    """Pure: the drawn values (``fleet.names`` order) of the truck of PRNG ``key``, each uniform in
    its ``[lo, hi]``, in the default float precision."""
    lo, hi = jnp.asarray(fleet.lo), jnp.asarray(fleet.hi)
    return lo + (hi - lo) * jax.random.uniform(key, lo.shape, dtype=lo.dtype)


def _payload(fleet: Fleet, body: dict, m, r):
    """``body`` (mass, cg, inertia arrays) with the payload of mass m at r added to fleet.payload_body."""
    b = fleet.payload_body
    M0, c0, J0 = body["mass"][b], body["cg"][b], body["inertia"][b]
    Mt = M0 + m
    c = (M0 * c0 + m * r) / Mt
    eye = jnp.eye(3, dtype=J0.dtype)

    def parallel(d):
        return jnp.dot(d, d) * eye - jnp.outer(d, d)

    ln, wd, ht = fleet.payload_size
    Jp = (m / 12) * jnp.diag(jnp.array([wd**2 + ht**2, ln**2 + ht**2, ln**2 + wd**2], J0.dtype))
    J = J0 + M0 * parallel(c0 - c) + Jp + m * parallel(r - c)
    return {
        **body,
        "mass": body["mass"].at[b].set(Mt),
        "cg": body["cg"].at[b].set(c),
        "inertia": body["inertia"].at[b].set(J),
    }


def truck_params(fleet: Fleet, topology, base: Nominal, values) -> dict:
    """Pure: the parameter pytree of the truck with drawn ``values`` (:func:`draw`) from the
    model's :func:`nominal` arrays ``base``: spreads set, payload added, bump-stop clearances moved
    by the payload's static stroke (module docstring). In the precision of ``base``."""
    params = {g: dict(v) for g, v in base.params.items()}
    values = jnp.asarray(values, params["body"]["mass"].dtype)
    plist = [(j, t[1]) for j, t in enumerate(fleet.targets) if t[0] == "param"]
    if plist:
        params = names_mod.with_values(
            params, tuple(p for _, p in plist), values[np.array([j for j, _ in plist], dtype=int)]
        )
    for j, t in enumerate(fleet.targets):
        if t[0] == "semi_active":
            _, side, i = t
            params["semi_active"] = {**params["semi_active"], side: params["semi_active"][side].at[i].set(values[j])}
    if fleet.payload_body < 0:
        return params
    n = fleet.n_spread
    m, r = values[n], values[n + 1 : n + 4]
    b = fleet.payload_body
    if topology.bump_stops:  # on the unladen truck's DOFs (about the body's own CG): K - K0 is the spreads' only
        w = m * STANDARD_GRAVITY
        arm = r - params["body"]["cg"][b]
        f = jnp.zeros(topology.n_dof, values.dtype)
        f = f.at[6 * b + 2].set(-w).at[6 * b + 3].set(-w * arm[1]).at[6 * b + 4].set(w * arm[0])
        sys = linear_system(topology, params)
        x = jnp.zeros_like(f)
        for _ in range(REFINEMENTS):
            x = x + base.compliance @ (f - sys.K @ x)
        s = sys.bs @ x  # the stops' strokes under the payload
        stop = params["bump_stop"]
        params["bump_stop"] = {**stop, "compression": stop["compression"] + s, "rebound": stop["rebound"] - s}
    params["body"] = _payload(fleet, params["body"], m, r)
    return params


def values_by_name(fleet: Fleet, values) -> dict[str, float]:
    """``{name: value}`` of drawn values (NumPy or JAX, ``fleet.names`` order)."""
    return {n: float(v) for n, v in zip(fleet.names, np.asarray(values, np.float64))}


def truck_model(fleet: Fleet, model: Model, values, name: str | None = None) -> Model:
    """The truck of drawn ``values`` as a model: its document holds every drawn value (body mass,
    CG and inertia tensor with the payload, mount values, damper ranges, stop clearances), parsed
    back (so :func:`vehjax.write_model` writes a file that loads to this truck). Computed in float64."""
    with jax.enable_x64(True):
        params = truck_params(fleet, model.topology, nominal(model), jnp.asarray(values, jnp.float64))
        params = jax.tree_util.tree_map(np.asarray, params)
    doc = copy.deepcopy(model.document)
    topo = model.topology
    for i, entry in enumerate(doc.get("body", [])):
        entry["mass"] = float(params["body"]["mass"][i])
        entry["cg"] = [float(v) for v in params["body"]["cg"][i]]
        entry["inertia"] = [[float(v) for v in row] for row in params["body"]["inertia"][i]]
    for i, entry in enumerate(doc.get("mount", [])):
        entry["stiffness"] = [float(v) for v in params["mount"]["stiffness"][i]]
        entry["damping"] = [float(v) for v in params["mount"]["damping"][i]]
    for i, sa in enumerate(topo.semi_active):
        table = doc["mount"][sa.mount]["semi_active"]
        table["min"], table["max"] = (float(params["semi_active"][s][i]) for s in _SEMI_ACTIVE)
    for j, st in enumerate(topo.bump_stops):
        table = doc["mount"][st.mount]["bump_stop"]
        table["clearance"] = [float(params["bump_stop"][s][j]) for s in ("compression", "rebound")]
    if name is not None:
        doc["name"] = name
    doc["description"] = f"A truck of the fleet {fleet.source} on {doc.get('name', model.source)}"
    return parse_model(dumps_model(doc), source=name or f"{model.source} (fleet truck)")
