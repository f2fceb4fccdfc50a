"""Model files (TOML, schema v1): the reader (validation, one-line errors) and the writer.

The schema, its coordinates (vehicle axes, x forward, y left, z up; SI units) and the parameter
pytree a file becomes are described in :mod:`vehjax.model`; docs/model-files.md lists every field.

Reading: :func:`load_model` (a path or a preset name) and :func:`parse_model` (text) validate the
whole document, then check that the mounts carry the weight where ``gravity = true``
(:func:`vehjax.assembly.check_weight_carried`); any problem is a :class:`~vehjax.model.ModelError`
whose message is one line, ``<file>: <entry>: <field>: <problem>``.

Writing: :func:`dumps_model` is a small TOML writer for the schema (the library's runtime needs only
jax + numpy) and :func:`write_model` writes ``model.document`` atomically after checking that it
parses back to the model's parameters (``vehjax.sysid.set_parameters`` keeps the two in step).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .assembly import check_weight_carried
from .model import AXES, GROUND, SCHEMA_VERSION, BumpStop, Model, ModelError, SemiActive, Topology

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_\-]*\Z")
_RESERVED = (GROUND, "road")
# Tolerances for checks on user-written numbers (relative to the quantity's scale).
_ORTHO_TOL = 1e-6
_SYM_TOL = 1e-9


# ---------------------------------------------------------------------------------------------
# Reading


def preset_names() -> tuple[str, ...]:
    """Names of the models shipped inside the package (``vehjax/presets/*.toml``)."""
    files = resources.files("vehjax") / "presets"
    return tuple(sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml")))


def load_model(path_or_name: str | Path) -> Model:
    """Load a model from a TOML file path or a preset name (``"cab6"``, ``"cabframe12"``, ``"truck48"``).

    Raises :class:`ModelError` (one line naming the file, entry and field) for any invalid input.
    """
    path = Path(path_or_name)
    if path.is_file():
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as err:
            raise ModelError(f"{path}: cannot read: {err}") from None
        return parse_model(text, source=str(path))
    name = str(path_or_name)
    if name in preset_names():
        text = (resources.files("vehjax") / "presets" / f"{name}.toml").read_text(encoding="utf-8")
        return parse_model(text, source=f"preset:{name}")
    raise ModelError(f"{name}: no such model file or preset (presets: {', '.join(preset_names())})")


def parse_model(text: str, source: str = "<string>") -> Model:
    """Parse and validate the text of a TOML model file. ``source`` names it in error messages."""
    try:
        doc = tomllib.loads(text)
    except (ValueError, RecursionError) as err:  # TOMLDecodeError, an integer over 4300 digits, deep nesting
        raise ModelError.at(source, "invalid TOML", _toml_error(text, str(err))) from None
    model = dataclasses.replace(_Parser(source).model(doc), text=text)
    check_weight_carried(model)
    return model


def _toml_error(text: str, msg: str) -> str:
    """tomllib's message with the line it means, quoted. An unclosed array or inline table is
    reported where the parser gave up, at the start of the next statement: it is pointed at the
    end of the last line before that which holds anything but a comment."""
    found = re.search(r"\s*\(at line (\d+), column (\d+)\)$", msg)
    if not found:
        return msg
    lines = text.splitlines()
    line, column = int(found.group(1)), int(found.group(2))
    problem = msg[: found.start()]
    if problem.startswith("Unclosed") and column == 1 and line > 1:
        line -= 1
        while line > 1 and not lines[line - 1].split("#")[0].strip():
            line -= 1
        where = f"at the end of line {line}"
    else:
        where = f"at line {line}, column {column}"
    quoted = repr(lines[line - 1].strip()) if line <= len(lines) else ""
    return f"{problem} ({where}: {quoted})" if quoted else f"{problem} ({where})"


class _Parser:
    """Validates one document; every error names ``source: entry: field``."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, where: str, msg: str):
        raise ModelError.at(self.source, where, msg)

    # -- generic field readers ------------------------------------------------------------

    def keys(self, where: str, table: Any, required: set[str], optional: set[str]):
        if not isinstance(table, dict):
            self.fail(where, f"must be a table, got {type(table).__name__}")
        allowed = sorted(required | optional)
        if where.endswith("]") and isinstance(table.get("name"), str):  # the entry by its name too
            where = f"{where} '{table['name']}'"
        for key in table:
            if key not in allowed:
                close = difflib.get_close_matches(str(key), allowed, n=1)
                hint = f": did you mean '{close[0]}'?" if close else ""
                self.fail(where, f"unknown key '{key}'{hint} (allowed: {', '.join(allowed)})")
        for key in sorted(required):
            if key not in table:
                self.fail(where, f"missing required field '{key}'")

    def number(self, where: str, field: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(where, f"field '{field}': must be a number, got {_show(value)}")
        try:
            finite = math.isfinite(value)
        except OverflowError:  # a TOML integer too large for a float
            finite = False
        if not finite:
            self.fail(where, f"field '{field}': must be finite, got {_show(value)}")
        return float(value)

    def vector(self, where: str, field: str, value: Any, n: int = 3) -> np.ndarray:
        if not isinstance(value, list) or len(value) != n:
            self.fail(where, f"field '{field}': must be a list of {n} numbers, got {_show(value)}")
        return np.array([self.number(where, f"{field}[{i}]", v) for i, v in enumerate(value)])

    def matrix3(self, where: str, field: str, value: Any) -> np.ndarray:
        if not isinstance(value, list) or len(value) != 3:
            self.fail(where, f"field '{field}': must be a 3x3 list of lists, got {_show(value)}")
        return np.stack([self.vector(where, f"{field}[{i}]", row) for i, row in enumerate(value)])

    def name(self, where: str, value: Any, field: str = "name") -> str:
        if not isinstance(value, str):
            self.fail(where, f"field '{field}': must be a string, got {_show(value)}")
        return value

    def entries(self, doc: dict, key: str) -> list:
        value = doc.get(key, [])
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            self.fail(key, f"must be an array of tables ([[{key}]])")
        return value

    # -- the schema -----------------------------------------------------------------------

    def model(self, doc: dict) -> Model:
        self.keys("top level", doc, set(), {"schema", "name", "description", "gravity", "body", "mount", "point"})
        if "schema" in doc and (isinstance(doc["schema"], bool) or doc["schema"] != SCHEMA_VERSION):
            self.fail(
                "top level", f"field 'schema': only schema {SCHEMA_VERSION} is supported, got {_show(doc['schema'])}"
            )
        for key in ("name", "description"):
            if key in doc and not isinstance(doc[key], str):
                self.fail("top level", f"field '{key}': must be a string, got {_show(doc[key])}")
        gravity = doc.get("gravity", False)
        if not isinstance(gravity, bool):
            self.fail("top level", f"field 'gravity': must be true or false, got {_show(gravity)}")

        names: dict[str, str] = {}  # every name -> the entry that defined it (names are global)

        def claim(where: str, value: Any) -> str:
            name = self.name(where, value)
            if not _NAME_RE.match(name):
                self.fail(
                    where,
                    f"field 'name': '{name}' must start with a letter or '_' and contain only "
                    "letters, digits, '_' or '-'",
                )
            if name in _RESERVED:
                self.fail(where, f"field 'name': '{name}' is reserved")
            if name in names:
                self.fail(where, f"field 'name': duplicate name '{name}' (already used by {names[name]})")
            names[name] = where
            return name

        bodies = self.entries(doc, "body")
        if not bodies:
            self.fail("top level", "a model needs at least one [[body]]")
        body_names, mass, cg, inertia = [], [], [], []
        prescribed = None  # (index, where) of the body with prescribed motion
        for i, b in enumerate(bodies):
            where = f"body[{i}]"
            driven = isinstance(b, dict) and "prescribed" in b
            if driven:  # its motion is measured: its mass and inertia do not enter (optional)
                self.keys(where, b, {"name", "cg", "prescribed"}, {"mass", "inertia"})
            else:
                self.keys(where, b, {"name", "mass", "cg", "inertia"}, set())
            where = f"body[{i}] '{b['name']}'" if isinstance(b["name"], str) else where
            body_names.append(claim(where, b["name"]))
            if driven:
                if b["prescribed"] != "measured":
                    self.fail(where, f"field 'prescribed': must be \"measured\", got {_show(b['prescribed'])}")
                if prescribed is not None:
                    self.fail(where, f"field 'prescribed': only one body can be prescribed ({prescribed[1]} is)")
                prescribed = (i, where)
            m = self.number(where, "mass", b.get("mass", 1.0))
            if m <= 0:
                self.fail(where, f"field 'mass': must be > 0 kg, got {m}")
            mass.append(m)
            cg.append(self.vector(where, "cg", b["cg"]))
            inertia.append(self.inertia(where, b.get("inertia", [1.0, 1.0, 1.0])))
        body_index = {n: i for i, n in enumerate(body_names)}
        if prescribed is not None:
            if gravity:
                self.fail(
                    "top level",
                    f"field 'gravity': not with a prescribed body ({prescribed[1]}): the preload's moment on "
                    "a tilting support needs its absolute rotation, which measured accelerations do not give",
                )
            if len(bodies) < 2:
                self.fail(prescribed[1], "field 'prescribed': the model needs a body besides the prescribed one")

        mounts = self.entries(doc, "mount")
        m_names, m_body, m_to, m_road, roads = [], [], [], [], []
        at, axes, stiff, damp, semi, smin, smax = [], [], [], [], [], [], []
        stops, stop_rows = [], []
        attached = set()
        for i, m in enumerate(mounts):
            where = f"mount[{i}]"
            self.keys(
                where,
                m,
                {"name", "body", "to", "at", "stiffness"},
                {"damping", "axes", "semi_active", "road", "bump_stop"},
            )
            where = f"mount[{i}] '{m['name']}'" if isinstance(m["name"], str) else where
            m_names.append(claim(where, m["name"]))
            body = self.name(where, m["body"], "body")
            if body not in body_index:
                self.fail(where, f"field 'body': unknown body '{body}' (bodies: {', '.join(body_names)})")
            to = self.name(where, m["to"], "to")
            if to != GROUND and to not in body_index:
                self.fail(where, f"field 'to': unknown body '{to}' (bodies: {', '.join(body_names)}, or \"ground\")")
            if to == body:
                self.fail(where, f"field 'to': a mount cannot join body '{body}' to itself")
            if prescribed is not None and (to == GROUND or "road" in m):
                self.fail(
                    where,
                    f"field '{'to' if to == GROUND else 'road'}': a model with a prescribed body "
                    f"('{body_names[prescribed[0]]}') has no ground or road: its mounts join two bodies",
                )
            m_body.append(body_index[body])
            m_to.append(-1 if to == GROUND else body_index[to])
            attached.update({body, to})
            at.append(self.vector(where, "at", m["at"]))
            k = self.vector(where, "stiffness", m["stiffness"])
            c = self.vector(where, "damping", m.get("damping", [0.0, 0.0, 0.0]))
            for field, v in (("stiffness", k), ("damping", c)):
                for j in np.flatnonzero(v < 0):
                    self.fail(where, f"field '{field}[{j}]': must be >= 0, got {v[j]}")
            stiff.append(k)
            damp.append(c)
            axes.append(self.axes(where, m["axes"]) if "axes" in m else np.eye(3))
            if "road" in m:
                road = self.name(where, m["road"], "road")
                if to != GROUND:
                    self.fail(where, "field 'road': only a mount with to = \"ground\" can have a road input")
                if not _NAME_RE.match(road):
                    self.fail(where, f"field 'road': '{road}' must contain only letters, digits, '_' or '-'")
                if road not in roads:
                    roads.append(road)
                m_road.append(roads.index(road))
            else:
                m_road.append(-1)
            if "semi_active" in m:
                sa = m["semi_active"]
                self.keys(f"{where}: field 'semi_active'", sa, {"axis", "min", "max"}, set())
                if sa["axis"] not in AXES:
                    self.fail(where, f"field 'semi_active.axis': must be one of x, y, z, got {_show(sa['axis'])}")
                axis = AXES.index(sa["axis"])
                lo = self.number(where, "semi_active.min", sa["min"])
                hi = self.number(where, "semi_active.max", sa["max"])
                if not 0 <= lo <= hi:
                    self.fail(where, f"field 'semi_active': need 0 <= min <= max, got min={lo}, max={hi}")
                if not lo <= c[axis] <= hi:
                    self.fail(
                        where,
                        f"field 'damping': passive setting {c[axis]} along {sa['axis']} must "
                        f"lie in semi_active [min, max] = [{lo}, {hi}]",
                    )
                semi.append(SemiActive(mount=i, axis=axis))
                smin.append(lo)
                smax.append(hi)
            if "bump_stop" in m:
                axis, row = self.bump_stop(where, m["bump_stop"])
                stops.append(BumpStop(mount=i, axis=axis))
                stop_rows.append(row)

        for i, name in enumerate(body_names):
            if name not in attached:
                self.fail(f"body[{i}] '{name}'", "nothing is attached to this body (no mount has it as 'body' or 'to')")

        points = self.entries(doc, "point")
        p_names, p_body, p_at = [], [], []
        for i, p in enumerate(points):
            where = f"point[{i}]"
            self.keys(where, p, {"name", "body", "at"}, set())
            where = f"point[{i}] '{p['name']}'" if isinstance(p["name"], str) else where
            p_names.append(claim(where, p["name"]))
            body = self.name(where, p["body"], "body")
            if body not in body_index:
                self.fail(where, f"field 'body': unknown body '{body}' (bodies: {', '.join(body_names)})")
            p_body.append(body_index[body])
            p_at.append(self.vector(where, "at", p["at"]))

        driven_name, free = None, list(range(len(body_names)))
        if prescribed is not None:  # its DOFs leave the model: its ends and points become index -1
            driven_name, driven_cg = body_names[prescribed[0]], cg[prescribed[0]]
            free.remove(prescribed[0])
            index = {i: j for j, i in enumerate(free)}
            m_body, m_to, p_body = ([index.get(i, -1) for i in ends] for ends in (m_body, m_to, p_body))
        topology = Topology(
            body_names=tuple(body_names[i] for i in free),
            mount_names=tuple(m_names),
            mount_body=tuple(m_body),
            mount_to=tuple(m_to),
            mount_road=tuple(m_road),
            road_channels=tuple(roads),
            point_names=tuple(p_names),
            point_body=tuple(p_body),
            semi_active=tuple(semi),
            gravity=gravity,
            bump_stops=tuple(stops),
            prescribed=driven_name,
        )
        pick = np.asarray(free, dtype=int)
        params = {
            "body": {
                "mass": np.array(mass)[pick],
                "cg": _stack(cg, (3,))[pick],
                "inertia": _stack(inertia, (3, 3))[pick],
            },
            "mount": {
                "at": _stack(at, (3,)),
                "axes": _stack(axes, (3, 3)),
                "stiffness": _stack(stiff, (3,)),
                "damping": _stack(damp, (3,)),
            },
            "point": {"at": _stack(p_at, (3,))},
            "semi_active": {"min": np.array(smin, dtype=float), "max": np.array(smax, dtype=float)},
            "bump_stop": _stop_params(stop_rows),
        }
        if driven_name is not None:
            params["prescribed"] = {"cg": np.asarray(driven_cg, dtype=float)}
        return Model(topology=topology, params=params, source=self.source, document=doc)

    def bump_stop(self, where: str, bs: Any) -> tuple[int, dict]:
        """A mount's ``bump_stop`` table: its axis index and its values (clearances, curve, damping)."""
        field = "bump_stop"
        if not isinstance(bs, dict):
            self.fail(where, f"field '{field}': must be a table {{ axis = ..., clearance = ..., stiffness = ... }}")
        self.keys(f"{where}: field '{field}'", bs, {"axis", "clearance"}, {"stiffness", "curve", "damping", "scale"})
        if bs["axis"] not in AXES:
            self.fail(where, f"field '{field}.axis': must be one of x, y, z, got {_show(bs['axis'])}")
        clearance = bs["clearance"]
        if isinstance(clearance, list):
            if len(clearance) != 2:
                self.fail(
                    where,
                    f"field '{field}.clearance': must be one number or [compression, rebound], got {_show(clearance)}",
                )
            compression, rebound = (self.number(where, f"{field}.clearance[{j}]", v) for j, v in enumerate(clearance))
        else:
            compression = rebound = self.number(where, f"{field}.clearance", clearance)
        if not (compression > 0 and rebound > 0):
            self.fail(where, f"field '{field}.clearance': must be > 0 m, got {_show(clearance)}")
        if ("stiffness" in bs) == ("curve" in bs):
            self.fail(where, f"field '{field}': needs exactly one of 'stiffness' (N/m) and 'curve' ([[p, F], ...])")
        if "stiffness" in bs:
            k = self.number(where, f"{field}.stiffness", bs["stiffness"])
            if k <= 0:
                self.fail(where, f"field '{field}.stiffness': must be > 0 N/m, got {k}")
            points = np.array([[0.0, 0.0], [1.0, k]])
        else:
            points = self.curve(where, f"{field}.curve", bs["curve"])
        damping = self.number(where, f"{field}.damping", bs.get("damping", 0.0))
        if damping < 0:
            self.fail(where, f"field '{field}.damping': must be >= 0 N s/m, got {damping}")
        scale = self.number(where, f"{field}.scale", bs.get("scale", 1.0))
        if scale <= 0:
            self.fail(where, f"field '{field}.scale': must be > 0, got {scale}")
        row = {"compression": compression, "rebound": rebound, "damping": damping, "scale": scale, "points": points}
        return AXES.index(bs["axis"]), row

    def curve(self, where: str, field: str, value: Any) -> np.ndarray:
        """A force–deflection curve ``[[p0, F0], [p1, F1], ...]``: from [0, 0], p increasing, F
        non-decreasing, at least two points, the last slope > 0 (it extends the curve)."""
        if not isinstance(value, list) or len(value) < 2:
            self.fail(where, f"field '{field}': must be a list of at least two [p, F] pairs, got {_show(value)}")
        points = np.stack([self.vector(where, f"{field}[{j}]", pair, 2) for j, pair in enumerate(value)])
        p, f = points[:, 0], points[:, 1]
        if p[0] != 0 or f[0] != 0:
            self.fail(where, f"field '{field}[0]': must be [0, 0] (no force at first contact), got {_show(value[0])}")
        for j in range(1, len(p)):
            if not p[j] > p[j - 1]:
                self.fail(where, f"field '{field}[{j}]': penetrations must increase, got {p[j]} after {p[j - 1]}")
            if not f[j] >= f[j - 1]:
                self.fail(where, f"field '{field}[{j}]': forces must not decrease, got {f[j]} after {f[j - 1]}")
        if not f[-1] > f[-2]:
            self.fail(where, f"field '{field}': the last segment's slope must be > 0 (it extends the curve)")
        return points

    def inertia(self, where: str, value: Any) -> np.ndarray:
        if isinstance(value, list) and len(value) == 3 and all(not isinstance(v, list) for v in value):
            moments = self.vector(where, "inertia", value)
            J = np.diag(moments)
        else:
            J = self.matrix3(where, "inertia", value)
            scale = np.max(np.abs(J))
            if np.max(np.abs(J - J.T)) > _SYM_TOL * scale:
                self.fail(where, "field 'inertia': 3x3 tensor must be symmetric")
        moments = np.linalg.eigvalsh(J)
        if moments[0] <= 0:
            self.fail(where, f"field 'inertia': must be positive definite (principal moments {_fmt(moments)} kg m^2)")
        i1, i2, i3 = moments
        if i1 + i2 < i3 * (1 - 1e-9):
            self.fail(
                where,
                f"field 'inertia': principal moments {_fmt(moments)} violate the triangle inequality "
                "(I1 + I2 >= I3): not a physical body",
            )
        return J

    def axes(self, where: str, value: Any) -> np.ndarray:
        R = self.matrix3(where, "axes", value)
        if np.max(np.abs(R @ R.T - np.eye(3))) > _ORTHO_TOL:
            self.fail(
                where,
                "field 'axes': rows must be orthonormal unit vectors (to 1e-6; write at least 7 significant digits)",
            )
        if np.linalg.det(R) < 0:
            self.fail(where, "field 'axes': rows must form a right-handed set (det = +1), got det = -1")
        return R


def _stop_params(rows: list[dict]) -> dict:
    """The ``bump_stop`` parameter group: curves padded to one length by extending each with its
    last slope (the same function: :func:`vehjax.bumpstop.curve_force` extends it so too)."""
    m = max([len(r["points"]) for r in rows], default=2)
    curves = []
    for r in rows:
        pts = r["points"]
        slope = (pts[-1, 1] - pts[-2, 1]) / (pts[-1, 0] - pts[-2, 0])
        extra = np.arange(1, m - len(pts) + 1, dtype=float)
        pad = np.stack([pts[-1, 0] + extra, pts[-1, 1] + slope * extra], axis=1)
        curves.append(np.concatenate([pts, pad]))
    curves = np.stack(curves) if curves else np.zeros((0, m, 2))
    return {
        "compression": np.array([r["compression"] for r in rows], dtype=float),
        "rebound": np.array([r["rebound"] for r in rows], dtype=float),
        "damping": np.array([r["damping"] for r in rows], dtype=float),
        "scale": np.array([r["scale"] for r in rows], dtype=float),
        "curve_p": curves[..., 0],
        "curve_f": curves[..., 1],
    }


def _stack(rows: list, shape: tuple) -> np.ndarray:
    return np.stack(rows) if rows else np.zeros((0, *shape))


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# ---------------------------------------------------------------------------------------------
# Writing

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


def without_bump_stops(model: Model) -> Model:
    """The model with every ``bump_stop`` removed: its linear, free-stroke part (what modes, FRFs
    and PSDs analyse), to simulate beside the model itself. Every other value is unchanged."""
    document = {k: ([dict(e) for e in v] if k == "mount" else v) for k, v in model.document.items()}
    for mount in document.get("mount", []):
        mount.pop("bump_stop", None)
    return parse_model(dumps_model(document), source=f"{model.source} (bump stops removed)")


def edit_model_text(text: str, document: dict, comment: str | None = None, marks: dict | None = None) -> str:
    """``text``, a model file, edited to hold ``document`` (the parsed form of a file, changed):
    every value that differs is set in place (tomlkit), keys it lacks are added and keys it has
    not removed, so the comments and the layout stay; ``marks`` and ``comment`` as
    :func:`write_model` has them."""
    import tomlkit

    tdoc = tomlkit.parse(text)
    _sync(tdoc, document)
    for (table, index, field), note in (marks or {}).items():
        item = tdoc[table][index][field]
        old = item.trivia.comment.lstrip("#").strip()
        item.comment(f"{old}; {note}" if old else note)
    out = tomlkit.dumps(tdoc)
    if comment:
        out = "\n".join(f"# {line}" if line else "#" for line in comment.splitlines()) + "\n\n" + out
    return out


def _sync(tdoc, doc: dict) -> None:
    """Make the tomlkit table ``tdoc`` hold the plain table ``doc`` (:func:`edit_model_text`)."""
    for key in [k for k in tdoc if k not in doc]:
        del tdoc[key]
    for key, value in doc.items():
        if key not in tdoc:
            tdoc[key] = value
        elif isinstance(value, dict):
            _sync(tdoc[key], value)
        elif (
            isinstance(value, list)
            and value
            and all(isinstance(e, dict) for e in value)
            and len(value) == len(tdoc[key])
        ):
            for t, d in zip(tdoc[key], value):
                _sync(t, d)
        elif tdoc[key].unwrap() != value:
            _set_value(tdoc, key, value)


def _set_value(container, key, value) -> None:
    """Set ``container[key] = value``, a list element by element where the shapes agree (an
    array's layout and comments stay)."""
    current = container[key]
    if isinstance(value, list) and isinstance(current, list) and len(current) == len(value):
        for j, v in enumerate(value):
            if current[j] != v:
                _set_value(current, j, v)
    else:
        container[key] = value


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


def write_model(path: str | Path, model: Model, comment: str | None = None, marks: dict | None = None) -> None:
    """Write ``model.document`` as a model file (atomically), after checking that it parses back to
    the same parameters. A model read from a file (``model.text``) keeps that file's comments and
    layout: only the values that differ are rewritten (:func:`edit_model_text`), ``marks``
    (``{(table, index, field): note}``, e.g. ``{("mount", 0, "stiffness"): "fitted"}``) appended
    to their lines' comments; ``comment`` becomes the file's header comment either way. A model
    with no file behind it is written afresh (:func:`dumps_model`; no marks)."""
    if model.text is not None:
        text = edit_model_text(model.text, model.document, comment, marks)
    else:
        text = dumps_model(model.document, comment)
    back = parse_model(text, source=str(path))
    for group in ("body", "mount"):
        for leaf, arr in model.params[group].items():
            if not np.allclose(np.asarray(back.params[group][leaf]), np.asarray(arr), rtol=1e-12, atol=0):
                raise ModelError(
                    f"{path}: the document does not hold the model's {group} {leaf} (set values "
                    "with sysid.set_parameters)"
                )
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)
