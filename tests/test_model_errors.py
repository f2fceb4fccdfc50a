"""Bad model files: every invalid input gives ONE ModelError, on one line, naming the file, the entry
and the field, and no Model; the CLI prints exactly that one line on stderr and exits with status 2.

Each bad case is a small edit of a valid two-body document (``base_doc``) written to a TOML file in
``tmp_path``, so the file name must appear in the message. The message format is
``<file>: <entry>: field '<field>': <problem>`` (see ``vehjax.model.ModelError``).
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from vehjax import cli
from vehjax.model import Model, ModelError
from vehjax.modelfile import load_model, parse_model, preset_names

PRESETS = ("cab6", "cabframe12", "truck48")
SQRT1_2 = 0.70710678  # cos 45 deg, 8 significant digits


def base_doc() -> dict:
    """A valid model using every feature. Entries (file order):
    body[0] 'cab', body[1] 'frame'; mount[0] 'm1' (frame -> ground, road FL),
    mount[1] 'm2' (cab -> frame, semi-active z damper), mount[2] 'm3' (frame -> ground, no damping,
    so the default); point[0] 'seat'."""
    return {
        "schema": 1,
        "name": "two_body",
        "description": "cab on frame on ground",
        "gravity": False,
        "body": [
            {"name": "cab", "mass": 1300.0, "cg": [0.3, 0.0, 2.0], "inertia": [900.0, 1100.0, 950.0]},
            {"name": "frame", "mass": 9000.0, "cg": [-2.3, 0.0, 1.2], "inertia": [6000.0, 35000.0, 37000.0]},
        ],
        "mount": [
            {
                "name": "m1",
                "body": "frame",
                "to": "ground",
                "at": [0.0, 0.5, 0.7],
                "stiffness": [1.0e6, 5.0e5, 2.5e5],
                "damping": [2.0e3, 2.0e3, 8.0e3],
                "road": "FL",
            },
            {
                "name": "m2",
                "body": "cab",
                "to": "frame",
                "at": [0.9, 0.0, 1.3],
                "stiffness": [5.0e4, 3.0e4, 3.3e4],
                "damping": [1.0e3, 1.0e3, 1.8e3],
                "axes": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                "semi_active": {"axis": "z", "min": 200.0, "max": 8000.0},
            },
            {"name": "m3", "body": "frame", "to": "ground", "at": [-4.2, 0.0, 0.7], "stiffness": [1.0e6, 5.0e5, 4.0e5]},
        ],
        "point": [{"name": "seat", "body": "cab", "at": [0.4, 0.45, 2.1]}],
    }


# -- edits of the base document -----------------------------------------------------------------


def put(*path_and_value):
    """Edit: set doc[path...] = value (creating nothing but the last key)."""
    *path, value = path_and_value

    def edit(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = copy.deepcopy(value)

    return edit


def drop(*path):
    """Edit: delete doc[path...]."""

    def edit(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return edit


def rename(*path_and_new):
    """Edit: rename the key at doc[path...] (keeps its value)."""
    *path, new = path_and_new

    def edit(doc):
        target = doc
        for key in path[:-1]:
            target = target[key]
        target[new] = target.pop(path[-1])

    return edit


def append(key, entry):
    """Edit: append an entry to the array of tables doc[key]."""

    def edit(doc):
        doc.setdefault(key, []).append(copy.deepcopy(entry))

    return edit


def both(*edits):
    def edit(doc):
        for e in edits:
            e(doc)

    return edit


def rotated(R, moments):
    R = np.asarray(R, float)
    return (R @ np.diag(moments) @ R.T).tolist()


ROT45_Z = [[SQRT1_2, -SQRT1_2, 0.0], [SQRT1_2, SQRT1_2, 0.0], [0.0, 0.0, 1.0]]
LONELY = {"name": "lonely", "mass": 10.0, "cg": [0.0, 0.0, 0.0], "inertia": [1.0, 1.0, 1.0]}


def case(case_id, edit, entry, *needles):
    """A bad document: ``edit`` breaks base_doc; the error's entry and message fragments follow."""
    return pytest.param(edit, entry, needles, id=case_id)


REQUIRED = {
    "body": (1, ["name", "mass", "cg", "inertia"]),
    "mount": (1, ["name", "body", "to", "at", "stiffness"]),
    "point": (0, ["name", "body", "at"]),
}

BAD_DOCS = [
    # -- unknown keys --------------------------------------------------------------------------
    case("unknown-key-top", put("colour", "red"), "top level", "unknown key 'colour'", "allowed: body"),
    case("unknown-key-top-table", put("solver", {"dt": 0.01}), "top level", "unknown key 'solver'"),
    case(
        "unknown-key-body",
        put("body", 1, "colour", "red"),
        "body[1]",
        "unknown key 'colour'",
        "allowed: cg, inertia, mass, name",
    ),
    case(
        "unknown-key-body-typo",
        rename("body", 0, "inertia", "inertial"),
        "body[0] 'cab'",
        "unknown key 'inertial': did you mean 'inertia'?",
    ),
    case(
        "unknown-key-mount",
        put("mount", 1, "stifness", [1.0, 1.0, 1.0]),
        "mount[1] 'm2'",
        "unknown key 'stifness': did you mean 'stiffness'?",
        "semi_active",
    ),
    case("unknown-key-point", put("point", 0, "on", "cab"), "point[0]", "unknown key 'on'", "allowed: at, body, name"),
    case(
        "unknown-key-semi-active",
        put("mount", 1, "semi_active", "mode", "skyhook"),
        "mount[1] 'm2'",
        "field 'semi_active'",
        "unknown key 'mode'",
        "allowed: axis, max, min",
    ),
    # -- missing required fields ---------------------------------------------------------------
    *[
        case(f"missing-{kind}-{field}", drop(kind, i, field), f"{kind}[{i}]", f"missing required field '{field}'")
        for kind, (i, fields) in REQUIRED.items()
        for field in fields
    ],
    *[
        case(
            f"missing-semi-active-{field}",
            drop("mount", 1, "semi_active", field),
            "mount[1] 'm2'",
            "field 'semi_active'",
            f"missing required field '{field}'",
        )
        for field in ("axis", "min", "max")
    ],
    # -- wrong types ---------------------------------------------------------------------------
    case("mass-string", put("body", 0, "mass", "1300"), "body[0] 'cab'", "field 'mass'", "must be a number", "'1300'"),
    case("mass-bool", put("body", 0, "mass", True), "body[0] 'cab'", "field 'mass'", "must be a number", "True"),
    case("mass-list", put("body", 1, "mass", [9000.0]), "body[1] 'frame'", "field 'mass'", "must be a number"),
    case("cg-scalar", put("body", 1, "cg", 0.0), "body[1] 'frame'", "field 'cg'", "list of 3 numbers", "0.0"),
    case("cg-string", put("body", 1, "cg", "0 0 0"), "body[1] 'frame'", "field 'cg'", "list of 3 numbers"),
    case(
        "at-element-string",
        put("mount", 1, "at", [0.9, "0", 1.3]),
        "mount[1] 'm2'",
        "field 'at[1]'",
        "must be a number",
    ),
    case(
        "stiffness-element-bool",
        put("mount", 1, "stiffness", [True, 1.0, 1.0]),
        "mount[1] 'm2'",
        "field 'stiffness[0]'",
        "must be a number",
    ),
    case(
        "stiffness-scalar",
        put("mount", 2, "stiffness", 1.0e6),
        "mount[2] 'm3'",
        "field 'stiffness'",
        "list of 3 numbers",
    ),
    case("damping-scalar", put("mount", 0, "damping", 5.0), "mount[0] 'm1'", "field 'damping'", "list of 3 numbers"),
    case("inertia-string", put("body", 0, "inertia", "900"), "body[0] 'cab'", "field 'inertia'"),
    case("inertia-scalar", put("body", 0, "inertia", 900.0), "body[0] 'cab'", "field 'inertia'"),
    case("point-at-scalar", put("point", 0, "at", 1.0), "point[0] 'seat'", "field 'at'", "list of 3 numbers"),
    case("body-name-int", put("body", 0, "name", 5), "body[0]", "field 'name'", "must be a string"),
    case("mount-name-int", put("mount", 1, "name", 5), "mount[1]", "field 'name'", "must be a string"),
    case("point-name-bool", put("point", 0, "name", True), "point[0]", "field 'name'", "must be a string"),
    case("mount-body-int", put("mount", 1, "body", 1), "mount[1] 'm2'", "field 'body'", "must be a string"),
    case("mount-to-bool", put("mount", 1, "to", True), "mount[1] 'm2'", "field 'to'", "must be a string"),
    case("point-body-list", put("point", 0, "body", ["cab"]), "point[0] 'seat'", "field 'body'", "must be a string"),
    case("road-int", put("mount", 0, "road", 1), "mount[0] 'm1'", "field 'road'", "must be a string"),
    case(
        "semi-active-string",
        put("mount", 1, "semi_active", "z"),
        "mount[1] 'm2'",
        "field 'semi_active'",
        "must be a table",
    ),
    case(
        "semi-active-min-string",
        put("mount", 1, "semi_active", "min", "200"),
        "mount[1] 'm2'",
        "field 'semi_active.min'",
        "must be a number",
    ),
    case(
        "semi-active-max-bool",
        put("mount", 1, "semi_active", "max", True),
        "mount[1] 'm2'",
        "field 'semi_active.max'",
        "must be a number",
    ),
    case("top-name-int", put("name", 5), "top level", "field 'name'", "must be a string"),
    case("top-description-list", put("description", ["x"]), "top level", "field 'description'", "must be a string"),
    case("gravity-yes", put("gravity", "yes"), "top level", "field 'gravity'", "true or false", "'yes'"),
    case("gravity-int", put("gravity", 1), "top level", "field 'gravity'", "true or false"),
    case("schema-2", put("schema", 2), "top level", "field 'schema'", "only schema 1", "got 2"),
    case("schema-string", put("schema", "1"), "top level", "field 'schema'", "only schema 1", "'1'"),
    case("schema-bool", put("schema", True), "top level", "field 'schema'", "only schema 1", "True"),
    case("body-single-table", put("body", {"name": "cab"}), "body", "array of tables", "[[body]]"),
    case("mount-string", put("mount", "m1"), "mount", "array of tables", "[[mount]]"),
    case("point-list-of-numbers", put("point", [1, 2]), "point", "array of tables", "[[point]]"),
    # -- wrong shapes --------------------------------------------------------------------------
    case(
        "cg-2-vector",
        put("body", 0, "cg", [0.3, 0.0]),
        "body[0] 'cab'",
        "field 'cg'",
        "list of 3 numbers",
        "[0.3, 0.0]",
    ),
    case("cg-4-vector", put("body", 0, "cg", [0.3, 0.0, 2.0, 1.0]), "body[0] 'cab'", "field 'cg'", "list of 3 numbers"),
    case("at-2-vector", put("mount", 1, "at", [0.9, 0.0]), "mount[1] 'm2'", "field 'at'", "list of 3 numbers"),
    case(
        "stiffness-2-vector",
        put("mount", 1, "stiffness", [1.0, 1.0]),
        "mount[1] 'm2'",
        "field 'stiffness'",
        "list of 3 numbers",
    ),
    case(
        "damping-nested",
        put("mount", 1, "damping", [[1.0], [1.0], [1.0]]),
        "mount[1] 'm2'",
        "field 'damping[0]'",
        "must be a number",
    ),
    case("point-at-2-vector", put("point", 0, "at", [0.0, 0.0]), "point[0] 'seat'", "field 'at'", "list of 3 numbers"),
    case("inertia-2-vector", put("body", 0, "inertia", [900.0, 1100.0]), "body[0] 'cab'", "field 'inertia'"),
    case(
        "inertia-4-vector", put("body", 0, "inertia", [900.0, 1100.0, 950.0, 0.0]), "body[0] 'cab'", "field 'inertia'"
    ),
    case(
        "inertia-3x2",
        put("body", 0, "inertia", [[900.0, 0.0], [0.0, 1100.0], [0.0, 0.0]]),
        "body[0] 'cab'",
        "field 'inertia[0]'",
        "list of 3 numbers",
    ),
    case(
        "inertia-2x3",
        put("body", 0, "inertia", [[900.0, 0.0, 0.0], [0.0, 1100.0, 0.0]]),
        "body[0] 'cab'",
        "field 'inertia'",
        "3x3",
    ),
    case(
        "inertia-mixed",
        put("body", 0, "inertia", [900.0, [0.0, 1100.0, 0.0], 950.0]),
        "body[0] 'cab'",
        "field 'inertia[0]'",
    ),
    case(
        "axes-vector", put("mount", 1, "axes", [1.0, 0.0, 0.0]), "mount[1] 'm2'", "field 'axes[0]'", "list of 3 numbers"
    ),
    case("axes-3x2", put("mount", 1, "axes", [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]), "mount[1] 'm2'", "field 'axes[0]'"),
    case(
        "axes-2x3", put("mount", 1, "axes", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), "mount[1] 'm2'", "field 'axes'", "3x3"
    ),
    # -- non-finite numbers (TOML nan / inf) and numbers too large for a float -----------------
    case("mass-nan", put("body", 0, "mass", math.nan), "body[0] 'cab'", "field 'mass'", "must be finite", "nan"),
    case("mass-inf", put("body", 1, "mass", math.inf), "body[1] 'frame'", "field 'mass'", "must be finite", "inf"),
    case(
        "cg-minus-inf", put("body", 0, "cg", [0.3, 0.0, -math.inf]), "body[0] 'cab'", "field 'cg[2]'", "must be finite"
    ),
    case(
        "inertia-nan",
        put("body", 0, "inertia", [900.0, math.nan, 950.0]),
        "body[0] 'cab'",
        "field 'inertia[1]'",
        "must be finite",
    ),
    case(
        "inertia-tensor-inf",
        put("body", 0, "inertia", [[900.0, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, 950.0]]),
        "body[0] 'cab'",
        "field 'inertia[1][1]'",
        "must be finite",
    ),
    case("at-nan", put("mount", 1, "at", [math.nan, 0.0, 1.3]), "mount[1] 'm2'", "field 'at[0]'", "must be finite"),
    case(
        "stiffness-nan",
        put("mount", 1, "stiffness", [5.0e4, math.nan, 3.3e4]),
        "mount[1] 'm2'",
        "field 'stiffness[1]'",
        "must be finite",
    ),
    case(
        "damping-inf",
        put("mount", 0, "damping", [2.0e3, 2.0e3, math.inf]),
        "mount[0] 'm1'",
        "field 'damping[2]'",
        "must be finite",
    ),
    case(
        "axes-nan",
        put("mount", 1, "axes", [[1.0, 0.0, 0.0], [0.0, math.nan, 0.0], [0.0, 0.0, 1.0]]),
        "mount[1] 'm2'",
        "field 'axes[1][1]'",
        "must be finite",
    ),
    case(
        "semi-active-max-inf",
        put("mount", 1, "semi_active", "max", math.inf),
        "mount[1] 'm2'",
        "field 'semi_active.max'",
        "must be finite",
    ),
    case(
        "point-at-inf",
        put("point", 0, "at", [0.4, math.inf, 2.1]),
        "point[0] 'seat'",
        "field 'at[1]'",
        "must be finite",
    ),
    case("mass-huge-integer", put("body", 0, "mass", 10**400), "body[0] 'cab'", "field 'mass'", "must be finite"),
    case(
        "stiffness-huge-integer",
        put("mount", 1, "stiffness", [1, -(10**400), 1]),
        "mount[1] 'm2'",
        "field 'stiffness[1]'",
        "must be finite",
    ),
    # -- out-of-range values -------------------------------------------------------------------
    case("mass-zero", put("body", 0, "mass", 0.0), "body[0] 'cab'", "field 'mass'", "must be > 0"),
    case("mass-zero-int", put("body", 1, "mass", 0), "body[1] 'frame'", "field 'mass'", "must be > 0"),
    case("mass-negative-zero", put("body", 0, "mass", -0.0), "body[0] 'cab'", "field 'mass'", "must be > 0"),
    case("mass-negative", put("body", 1, "mass", -9000.0), "body[1] 'frame'", "field 'mass'", "must be > 0", "-9000"),
    case(
        "stiffness-negative",
        put("mount", 1, "stiffness", [5.0e4, -3.0e4, 3.3e4]),
        "mount[1] 'm2'",
        "field 'stiffness[1]'",
        ">= 0",
        "-30000",
    ),
    case(
        "damping-negative", put("mount", 2, "damping", [0.0, 0.0, -1.0]), "mount[2] 'm3'", "field 'damping[2]'", ">= 0"
    ),
    # -- names ---------------------------------------------------------------------------------
    case(
        "mount-body-unknown",
        put("mount", 1, "body", "cabb"),
        "mount[1] 'm2'",
        "field 'body'",
        "unknown body 'cabb'",
        "cab, frame",
    ),
    case(
        "mount-body-ground", put("mount", 1, "body", "ground"), "mount[1] 'm2'", "field 'body'", "unknown body 'ground'"
    ),
    case("mount-body-is-mount", put("mount", 1, "body", "m1"), "mount[1] 'm2'", "field 'body'", "unknown body 'm1'"),
    case(
        "mount-to-unknown",
        put("mount", 1, "to", "grnd"),
        "mount[1] 'm2'",
        "field 'to'",
        "unknown body 'grnd'",
        "ground",
    ),
    case("mount-to-Ground", put("mount", 0, "to", "Ground"), "mount[0] 'm1'", "field 'to'", "unknown body 'Ground'"),
    case(
        "point-body-unknown",
        put("point", 0, "body", "seat_frame"),
        "point[0] 'seat'",
        "field 'body'",
        "unknown body 'seat_frame'",
    ),
    case(
        "point-body-ground",
        put("point", 0, "body", "ground"),
        "point[0] 'seat'",
        "field 'body'",
        "unknown body 'ground'",
    ),
    case(
        "duplicate-body-body",
        put("body", 1, "name", "cab"),
        "body[1] 'cab'",
        "field 'name'",
        "duplicate name 'cab'",
        "already used by body[0] 'cab'",
    ),
    case(
        "duplicate-mount-mount",
        put("mount", 2, "name", "m1"),
        "mount[2] 'm1'",
        "field 'name'",
        "duplicate name 'm1'",
        "already used by mount[0] 'm1'",
    ),
    case(
        "duplicate-body-mount",
        put("mount", 1, "name", "cab"),
        "mount[1] 'cab'",
        "field 'name'",
        "duplicate name 'cab'",
        "already used by body[0] 'cab'",
    ),
    case(
        "duplicate-point-body",
        put("point", 0, "name", "frame"),
        "point[0] 'frame'",
        "field 'name'",
        "duplicate name 'frame'",
        "already used by body[1] 'frame'",
    ),
    case(
        "duplicate-point-mount",
        put("point", 0, "name", "m3"),
        "point[0] 'm3'",
        "field 'name'",
        "duplicate name 'm3'",
        "already used by mount[2] 'm3'",
    ),
    case(
        "duplicate-point-point",
        append("point", {"name": "seat", "body": "frame", "at": [0.0, 0.0, 0.0]}),
        "point[1] 'seat'",
        "field 'name'",
        "duplicate name 'seat'",
        "already used by point[0] 'seat'",
    ),
    case(
        "reserved-body-ground",
        put("body", 0, "name", "ground"),
        "body[0] 'ground'",
        "field 'name'",
        "'ground' is reserved",
    ),
    case("reserved-body-road", put("body", 0, "name", "road"), "body[0] 'road'", "field 'name'", "'road' is reserved"),
    case(
        "reserved-mount-ground",
        put("mount", 1, "name", "ground"),
        "mount[1] 'ground'",
        "field 'name'",
        "'ground' is reserved",
    ),
    case(
        "reserved-point-ground",
        put("point", 0, "name", "ground"),
        "point[0] 'ground'",
        "field 'name'",
        "'ground' is reserved",
    ),
    *[
        case(
            f"bad-name-{kind}-{label}",
            put(kind, i, "name", bad),
            f"{kind}[{i}] '{shown}'",
            "field 'name'",
            "must start with a letter",
        )
        for kind, i in (("body", 0), ("mount", 1), ("point", 0))
        for label, bad, shown in (
            ("dot", "a.b", "a.b"),
            ("space", "a b", "a b"),
            ("digit-first", "1cab", "1cab"),
            ("empty", "", ""),
            ("bang", "cab!", "cab!"),
            ("umlaut", "kabinë", "kabinë"),
        )
    ],
    # A trailing newline must not slip through the name check (re "$" matches before a final "\n"),
    # and a name with a newline must still give a one-line message (the newline shown as \n).
    case(
        "bad-name-trailing-newline",
        put("body", 0, "name", "cab\n"),
        "body[0] 'cab\\n'",
        "field 'name'",
        "must start with a letter",
    ),
    case(
        "bad-name-inner-newline",
        put("mount", 1, "name", "m\n2"),
        "mount[1] 'm\\n2'",
        "field 'name'",
        "must start with a letter",
    ),
    case("bad-name-tab", put("point", 0, "name", "se\tat"), "point[0] 'se\\tat'", "field 'name'"),
    case("unknown-key-with-newline", put("bad\nkey", 1), "top level", "unknown key 'bad\\nkey'"),
    case("bad-road-space", put("mount", 0, "road", "F L"), "mount[0] 'm1'", "field 'road'", "'F L'"),
    case("bad-road-trailing-newline", put("mount", 0, "road", "FL\n"), "mount[0] 'm1'", "field 'road'"),
    case(
        "mount-joins-itself",
        put("mount", 1, "to", "cab"),
        "mount[1] 'm2'",
        "field 'to'",
        "cannot join body 'cab' to itself",
    ),
    # -- mount axes ----------------------------------------------------------------------------
    case(
        "axes-not-unit",
        put("mount", 1, "axes", [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
        "mount[1] 'm2'",
        "field 'axes'",
        "orthonormal",
    ),
    case(
        "axes-not-orthogonal",
        put("mount", 1, "axes", [[1.0, 0.0, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]]),
        "mount[1] 'm2'",
        "field 'axes'",
        "orthonormal",
    ),
    case(
        "axes-4-digits",
        put("mount", 1, "axes", [[0.7071, -0.7071, 0.0], [0.7071, 0.7071, 0.0], [0.0, 0.0, 1.0]]),
        "mount[1] 'm2'",
        "field 'axes'",
        "orthonormal",
        "significant digits",
    ),
    case("axes-zero", put("mount", 1, "axes", [[0.0] * 3] * 3), "mount[1] 'm2'", "field 'axes'", "orthonormal"),
    case(
        "axes-left-handed-flip",
        put("mount", 1, "axes", [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]),
        "mount[1] 'm2'",
        "field 'axes'",
        "right-handed",
    ),
    case(
        "axes-left-handed-swap",
        put("mount", 2, "axes", [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),
        "mount[2] 'm3'",
        "field 'axes'",
        "right-handed",
    ),
    # -- inertia -------------------------------------------------------------------------------
    case(
        "inertia-not-symmetric",
        put("body", 0, "inertia", [[900.0, 10.0, 0.0], [0.0, 1100.0, 0.0], [0.0, 0.0, 950.0]]),
        "body[0] 'cab'",
        "field 'inertia'",
        "symmetric",
    ),
    case(
        "inertia-negative-moment",
        put("body", 0, "inertia", [900.0, 1100.0, -950.0]),
        "body[0] 'cab'",
        "field 'inertia'",
        "positive definite",
    ),
    case(
        "inertia-zero-moment",
        put("body", 1, "inertia", [0.0, 35000.0, 37000.0]),
        "body[1] 'frame'",
        "field 'inertia'",
        "positive definite",
    ),
    case(
        "inertia-tensor-indefinite",
        put("body", 0, "inertia", [[900.0, 1000.0, 0.0], [1000.0, 900.0, 0.0], [0.0, 0.0, 950.0]]),
        "body[0] 'cab'",
        "field 'inertia'",
        "positive definite",
    ),
    case(
        "inertia-triangle",
        put("body", 0, "inertia", [100.0, 100.0, 1000.0]),
        "body[0] 'cab'",
        "field 'inertia'",
        "triangle inequality",
    ),
    case(
        "inertia-triangle-rotated-tensor",
        put("body", 1, "inertia", rotated(ROT45_Z, [100.0, 1000.0, 100.0])),
        "body[1] 'frame'",
        "field 'inertia'",
        "triangle inequality",
    ),
    # -- connectivity --------------------------------------------------------------------------
    case(
        "body-nothing-attached", append("body", LONELY), re.compile(r"body(\[2\])? 'lonely': "), "nothing is attached"
    ),
    case(
        "body-only-a-point",
        both(append("body", LONELY), append("point", {"name": "p", "body": "lonely", "at": [0.0] * 3})),
        re.compile(r"body(\[2\])? 'lonely': "),
        "nothing is attached",
    ),
    case("road-on-body-body-mount", put("mount", 1, "road", "FL"), "mount[1] 'm2'", "field 'road'", 'to = "ground"'),
    # -- semi-active ---------------------------------------------------------------------------
    case(
        "semi-active-axis-w",
        put("mount", 1, "semi_active", "axis", "w"),
        "mount[1] 'm2'",
        "field 'semi_active.axis'",
        "one of x, y, z",
        "'w'",
    ),
    case(
        "semi-active-axis-upper",
        put("mount", 1, "semi_active", "axis", "Z"),
        "mount[1] 'm2'",
        "field 'semi_active.axis'",
    ),
    case(
        "semi-active-axis-int", put("mount", 1, "semi_active", "axis", 2), "mount[1] 'm2'", "field 'semi_active.axis'"
    ),
    case(
        "semi-active-axis-list",
        put("mount", 1, "semi_active", "axis", ["z"]),
        "mount[1] 'm2'",
        "field 'semi_active.axis'",
    ),
    case(
        "semi-active-min-gt-max",
        put("mount", 1, "semi_active", "min", 9000.0),
        "mount[1] 'm2'",
        "field 'semi_active'",
        "min <= max",
        "min=9000",
        "max=8000",
    ),
    case(
        "semi-active-min-negative",
        put("mount", 1, "semi_active", "min", -1.0),
        "mount[1] 'm2'",
        "field 'semi_active'",
        "0 <= min",
    ),
    case(
        "semi-active-passive-below",
        put("mount", 1, "damping", [1.0e3, 1.0e3, 100.0]),
        "mount[1] 'm2'",
        "field 'damping'",
        "semi_active",
        "[200.0, 8000.0]",
    ),
    case(
        "semi-active-passive-above",
        put("mount", 1, "damping", [1.0e3, 1.0e3, 9000.0]),
        "mount[1] 'm2'",
        "field 'damping'",
        "semi_active",
    ),
    case(
        "semi-active-default-damping",
        put("mount", 2, "semi_active", {"axis": "z", "min": 200.0, "max": 8000.0}),
        "mount[2] 'm3'",
        "field 'damping'",
        "semi_active",
    ),
    case(
        "semi-active-wrong-axis-damping",
        put("mount", 1, "semi_active", {"axis": "x", "min": 1500.0, "max": 8000.0}),
        "mount[1] 'm2'",
        "field 'damping'",
        "along x",
    ),
    # -- bump stops ----------------------------------------------------------------------------
    case("stop-not-a-table", put("mount", 1, "bump_stop", 0.05), "mount[1] 'm2'", "field 'bump_stop'", "table"),
    case(
        "stop-unknown-key",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "stifness": 4e5}),
        "mount[1] 'm2'",
        "unknown key 'stifness'",
    ),
    case(
        "stop-no-clearance",
        put("mount", 1, "bump_stop", {"axis": "z", "stiffness": 4e5}),
        "mount[1] 'm2'",
        "missing required field 'clearance'",
    ),
    case(
        "stop-bad-axis",
        put("mount", 1, "bump_stop", {"axis": "w", "clearance": 0.05, "stiffness": 4e5}),
        "mount[1] 'm2'",
        "field 'bump_stop.axis'",
    ),
    case(
        "stop-zero-clearance",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": [0.0, 0.05], "stiffness": 4e5}),
        "mount[1] 'm2'",
        "field 'bump_stop.clearance'",
        "> 0",
    ),
    case(
        "stop-three-clearances",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": [0.04, 0.05, 0.06], "stiffness": 4e5}),
        "mount[1] 'm2'",
        "field 'bump_stop.clearance'",
        "[compression, rebound]",
    ),
    case(
        "stop-clearance-not-a-number",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": "5 cm", "stiffness": 4e5}),
        "mount[1] 'm2'",
        "field 'bump_stop.clearance'",
        "must be a number",
    ),
    case(
        "stop-both-stiffness-and-curve",
        put(
            "mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "stiffness": 4e5, "curve": [[0, 0], [0.01, 1e3]]}
        ),
        "mount[1] 'm2'",
        "exactly one of 'stiffness'",
    ),
    case(
        "stop-neither-stiffness-nor-curve",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05}),
        "mount[1] 'm2'",
        "exactly one of 'stiffness'",
    ),
    case(
        "stop-negative-stiffness",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "stiffness": -4e5}),
        "mount[1] 'm2'",
        "field 'bump_stop.stiffness'",
        "> 0",
    ),
    case(
        "stop-negative-damping",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "stiffness": 4e5, "damping": -1.0}),
        "mount[1] 'm2'",
        "field 'bump_stop.damping'",
    ),
    case(
        "stop-curve-not-from-origin",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "curve": [[0.0, 10.0], [0.01, 1e3]]}),
        "mount[1] 'm2'",
        "field 'bump_stop.curve[0]'",
        "[0, 0]",
    ),
    case(
        "stop-curve-p-not-increasing",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "curve": [[0, 0], [0.02, 1e3], [0.01, 2e3]]}),
        "mount[1] 'm2'",
        "field 'bump_stop.curve[2]'",
        "must increase",
    ),
    case(
        "stop-curve-force-decreasing",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "curve": [[0, 0], [0.01, 2e3], [0.02, 1e3]]}),
        "mount[1] 'm2'",
        "field 'bump_stop.curve[2]'",
        "must not decrease",
    ),
    case(
        "stop-curve-one-point",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "curve": [[0, 0]]}),
        "mount[1] 'm2'",
        "field 'bump_stop.curve'",
        "at least two",
    ),
    case(
        "stop-curve-flat-end",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "curve": [[0, 0], [0.01, 1e3], [0.02, 1e3]]}),
        "mount[1] 'm2'",
        "field 'bump_stop.curve'",
        "last segment",
    ),
    case(
        "stop-curve-bad-pair",
        put("mount", 1, "bump_stop", {"axis": "z", "clearance": 0.05, "curve": [[0, 0], [0.01, 1e3, 5.0]]}),
        "mount[1] 'm2'",
        "field 'bump_stop.curve[1]'",
        "2 numbers",
    ),
    # -- no bodies -----------------------------------------------------------------------------
    case("no-bodies-empty-list", put("body", []), "top level", "at least one [[body]]"),
    case("no-bodies-key-missing", drop("body"), "top level", "at least one [[body]]"),
]

# Files that are not a document base_doc can be edited into.
BAD_FILES = [
    pytest.param("[[body]\nname = 'cab'\n", "invalid TOML", ("line 1",), id="toml-unclosed-header"),
    pytest.param(
        "[[body]]\nname = 'cab'\nmass = 1300 kg\n",
        "invalid TOML",
        ("line 3, column 13: 'mass = 1300 kg'",),
        id="toml-unit-after-number",
    ),
    pytest.param("[[body]]\nname = 'cab'\nname = 'frame'\n", "invalid TOML", (), id="toml-duplicate-key"),
    pytest.param("schema = 1\ngravity = yes\n", "invalid TOML", (), id="toml-bare-word"),
    pytest.param("cg = [0.0, 0.0,\n", "invalid TOML", (), id="toml-unclosed-array"),
    pytest.param(  # tomllib gives up at line 5, column 1; the mistake is line 3's
        "[[body]]\nname = 'cab'\ncg = [0.0, 0.0, 1.0\n\n# inertia\ninertia = [1.0, 1.0, 1.0]\n",
        "invalid TOML",
        ("Unclosed array (at the end of line 3: 'cg = [0.0, 0.0, 1.0')",),
        id="toml-unclosed-array-points-at-its-line",
    ),
    pytest.param("mass = " + "1" * 5000 + "\n", "invalid TOML", ("4300",), id="toml-integer-5000-digits"),
    pytest.param("cg = " + "[" * 50_000 + "]" * 50_000 + "\n", "invalid TOML", (), id="toml-deep-nesting"),
    pytest.param(b'name = "cab\xff"\n', "cannot read", (), id="not-utf8"),
    pytest.param("", "top level", ("at least one [[body]]",), id="empty-file"),
    pytest.param("# only a comment\nschema = 1\n", "top level", ("at least one [[body]]",), id="comment-only"),
]


# -- helpers ------------------------------------------------------------------------------------


def write_doc(tmp_path: Path, doc: dict, name: str = "bad_model.toml") -> Path:
    path = tmp_path / name
    path.write_text(tomli_w.dumps(doc), encoding="utf-8")
    return path


def write_bad(tmp_path: Path, edit) -> Path:
    doc = base_doc()
    edit(doc)
    return write_doc(tmp_path, doc)


def write_raw(tmp_path: Path, content: str | bytes) -> Path:
    path = tmp_path / "bad_model.toml"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content, encoding="utf-8")
    return path


def load_error(path_or_name) -> ModelError:
    """Load and return the single ModelError; fails if anything else happens (a Model, another error)."""
    result = None
    with pytest.raises(ModelError) as info:
        result = load_model(path_or_name)
    assert result is None  # nothing half-loaded comes back
    err = info.value
    assert type(err) is ModelError
    # ONE error: not a chain ("During handling of the above exception, another exception occurred")
    assert err.__cause__ is None
    assert err.__context__ is None or err.__suppress_context__
    return err


def check_message(message: str, source: str, entry, needles):
    """``message`` is one line ``<source>: <entry>: ...`` holding every needle after the entry."""
    assert "\n" not in message and "\r" not in message, message
    assert len(message.splitlines()) == 1, message
    prefix = f"{source}: "
    assert message.startswith(prefix), message
    rest = message[len(prefix) :]
    if isinstance(entry, re.Pattern):
        match = entry.match(rest)
    else:
        # an entry written as just "body[1]" may also carry its name: "body[1] 'frame'"
        optional_name = "( '[^']*')?" if entry.endswith("]") else ""
        match = re.match(re.escape(entry) + optional_name + ": ", rest)
    assert match, f"entry {entry!r} not at the start of {rest!r}"
    tail = rest[match.end() :]
    for needle in needles:
        assert needle in tail, f"{needle!r} not in {tail!r}"


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def check_cli_error(rc: int, out: str, err: str, command: str, expected: str):
    assert rc == 2
    assert out == ""
    assert err.endswith("\n")
    assert err.splitlines() == [f"vehjax {command}: error: {expected}"]
    assert "Traceback" not in err


# -- the base document is valid (so each bad case fails because of its edit) ---------------------


def test_base_doc_loads(tmp_path):
    path = write_doc(tmp_path, base_doc(), "good.toml")
    model = load_model(path)
    assert isinstance(model, Model)
    assert model.source == str(path)
    topo = model.topology
    assert topo.body_names == ("cab", "frame")
    assert topo.mount_names == ("m1", "m2", "m3")
    assert topo.mount_body == (1, 0, 1)
    assert topo.mount_to == (-1, 1, -1)
    assert topo.mount_road == (0, -1, -1)
    assert topo.road_channels == ("FL",)
    assert topo.point_names == ("seat",) and topo.point_body == (0,)
    assert len(topo.semi_active) == 1 and topo.semi_active[0].mount == 1 and topo.semi_active[0].axis == 2
    assert topo.gravity is False
    np.testing.assert_array_equal(model.params["mount"]["damping"][2], [0.0, 0.0, 0.0])  # default
    np.testing.assert_array_equal(model.params["mount"]["axes"][0], np.eye(3))  # default
    np.testing.assert_array_equal(model.params["body"]["inertia"][0], np.diag([900.0, 1100.0, 950.0]))


def test_edit_helpers_roundtrip_through_toml(tmp_path):
    doc = base_doc()
    put("mount", 1, "semi_active", "axis", "x")(doc)
    assert tomllib.loads(tomli_w.dumps(doc)) == doc
    assert doc != base_doc()


# -- bad inputs: one ModelError naming file, entry and field --------------------------------------


@pytest.mark.parametrize("edit, entry, needles", BAD_DOCS)
def test_bad_document(tmp_path, edit, entry, needles):
    path = write_bad(tmp_path, edit)
    err = load_error(path)
    check_message(str(err), str(path), entry, needles)
    assert "bad_model.toml" in str(err)


@pytest.mark.parametrize("content, entry, needles", BAD_FILES)
def test_bad_file(tmp_path, content, entry, needles):
    path = write_raw(tmp_path, content)
    err = load_error(path)
    check_message(str(err), str(path), entry, needles)
    assert "bad_model.toml" in str(err)


@pytest.mark.parametrize("edit, entry, needles", BAD_DOCS[:: len(BAD_DOCS) // 10])
def test_parse_model_names_its_source(edit, entry, needles):
    doc = base_doc()
    edit(doc)
    with pytest.raises(ModelError) as info:
        parse_model(tomli_w.dumps(doc), source="my/vehicle.toml")
    check_message(str(info.value), "my/vehicle.toml", entry, needles)


def test_parse_model_default_source():
    with pytest.raises(ModelError, match=r"^<string>: top level: a model needs at least one \[\[body\]\]$"):
        parse_model("schema = 1\n")


def test_missing_file(tmp_path):
    path = tmp_path / "no_such_model.toml"
    err = load_error(path)
    check_message(str(err), str(path), re.compile(""), ("no such model file or preset",))


def test_directory_is_not_a_model(tmp_path):
    err = load_error(tmp_path)
    assert str(err).startswith(f"{tmp_path}: ")
    assert "no such model file or preset" in str(err)


@pytest.mark.parametrize("name", ["cab7", "Cab6", "cab6.toml", ""])
def test_unknown_preset(name):
    err = load_error(name)
    msg = str(err)
    assert msg.startswith(f"{name}: no such model file or preset")
    for preset in PRESETS:
        assert preset in msg  # tells the user what the presets are
    assert "\n" not in msg


# -- valid inputs load (positive controls) ---------------------------------------------------------


def test_minimal_model_loads(tmp_path):
    path = tmp_path / "minimal.toml"
    path.write_text(
        '[[body]]\nname = "b"\nmass = 1\ncg = [0, 0, 0]\ninertia = [1, 1, 1]\n\n'
        '[[mount]]\nname = "k"\nbody = "b"\nto = "ground"\nat = [0, 0, 0]\nstiffness = [0, 0, 1]\n'
    )
    model = load_model(path)
    assert model.topology.body_names == ("b",)
    assert model.topology.n_dof == 6
    assert model.topology.gravity is False
    assert model.params["point"]["at"].shape == (0, 3)
    assert model.params["semi_active"]["min"].shape == (0,)
    assert model.params["body"]["mass"].dtype == np.float64


def test_inertia_tensor_with_products_loads(tmp_path):
    J = [[900.0, -40.0, 120.0], [-40.0, 1100.0, 15.0], [120.0, 15.0, 950.0]]
    doc = base_doc()
    put("body", 0, "inertia", J)(doc)
    put("body", 1, "inertia", rotated(ROT45_Z, [6000.0, 35000.0, 37000.0]))(doc)
    model = load_model(write_doc(tmp_path, doc, "products.toml"))
    np.testing.assert_array_equal(model.params["body"]["inertia"][0], J)


def test_axes_with_8_significant_digits_load(tmp_path):
    doc = base_doc()
    put("mount", 1, "axes", ROT45_Z)(doc)
    put("mount", 2, "axes", [[SQRT1_2, 0.0, -SQRT1_2], [0.0, 1.0, 0.0], [SQRT1_2, 0.0, SQRT1_2]])(doc)
    model = load_model(write_doc(tmp_path, doc, "axes.toml"))
    np.testing.assert_array_equal(model.params["mount"]["axes"][1], ROT45_Z)


def test_semi_active_at_its_limits_loads(tmp_path):
    doc = base_doc()
    put("mount", 1, "semi_active", {"axis": "z", "min": 1800.0, "max": 1800.0})(doc)
    put("mount", 2, "semi_active", {"axis": "y", "min": 0.0, "max": 10.0})(doc)  # default damping 0 is in range
    model = load_model(write_doc(tmp_path, doc, "limits.toml"))
    assert [(s.mount, s.axis) for s in model.topology.semi_active] == [(1, 2), (2, 1)]


def test_optional_top_level_fields_may_be_omitted(tmp_path):
    doc = base_doc()
    for key in ("schema", "name", "description", "gravity", "point"):
        del doc[key]
    model = load_model(write_doc(tmp_path, doc, "bare.toml"))
    assert model.topology.point_names == ()


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load(name):
    assert name in preset_names()
    model = load_model(name)
    assert isinstance(model, Model)
    assert model.source == f"preset:{name}"
    assert model.topology.n_bodies >= 1


# -- gravity on a model that cannot carry its weight ----------------------------------------------


def four_mount_doc(gravity: bool, kz: float) -> dict:
    """One cab on four ground mounts in its CG plane; with kz = 0 only horizontal springs hold it,
    so nothing carries its weight along z."""
    return {
        "gravity": gravity,
        "body": [{"name": "cab", "mass": 1300.0, "cg": [0.0, 0.0, 0.0], "inertia": [900.0, 1100.0, 950.0]}],
        "mount": [
            {"name": f"m{i}", "body": "cab", "to": "ground", "at": at, "stiffness": [5.0e4, 3.0e4, kz]}
            for i, at in enumerate(([0.9, 0.75, 0.0], [0.9, -0.75, 0.0], [-0.6, 0.75, 0.0], [-0.6, -0.75, 0.0]))
        ],
    }


def test_horizontal_only_model_without_gravity_loads(tmp_path):
    model = load_model(write_doc(tmp_path, four_mount_doc(gravity=False, kz=0.0), "horizontal.toml"))
    assert model.topology.gravity is False


def test_gravity_with_vertical_support_loads(tmp_path):
    model = load_model(write_doc(tmp_path, four_mount_doc(gravity=True, kz=3.3e4), "gravity.toml"))
    assert model.topology.gravity is True


# This was to be xfail(strict=True, reason="gravity check pending"), but the model file reader gained
# the weight check (vehjax.assembly.check_weight_carried, called by vehjax.modelfile.parse_model)
# while these tests were written, so it is a plain test now.
@pytest.mark.parametrize(
    "doc, dof",
    [
        pytest.param(four_mount_doc(gravity=True, kz=0.0), "cab.z", id="horizontal-springs-only"),
        # Only the first axis's springs: the cab is free along y, yaw (no gravity work) and z (weight).
        pytest.param(
            {
                **four_mount_doc(gravity=True, kz=0.0),
                "mount": [{**m, "stiffness": [5.0e4, 0.0, 0.0]} for m in four_mount_doc(gravity=True, kz=0.0)["mount"]],
            },
            "cab.z",
            id="longitudinal-springs-only",
        ),
    ],
)
def test_gravity_on_model_that_cannot_carry_its_weight(tmp_path, doc, dof):
    path = write_doc(tmp_path, doc)
    err = load_error(path)
    check_message(str(err), str(path), "top level", ("field 'gravity'", "cannot carry"))
    if dof is not None:
        assert f"holds {dof} " in str(err)


# -- the CLI: one line on stderr, exit status 2 ----------------------------------------------------


@pytest.mark.parametrize("edit, entry, needles", BAD_DOCS)
def test_cli_bad_document(tmp_path, capsys, edit, entry, needles):
    path = write_bad(tmp_path, edit)
    expected = str(load_error(path))
    rc, out, err = run_cli(capsys, "matrices", str(path))
    check_cli_error(rc, out, err, "matrices", expected)
    check_message(err[len("vehjax matrices: error: ") : -1], str(path), entry, needles)


@pytest.mark.parametrize("content, entry, needles", BAD_FILES)
@pytest.mark.parametrize("command", ["matrices", "modes"])
def test_cli_bad_file(tmp_path, capsys, command, content, entry, needles):
    path = write_raw(tmp_path, content)
    expected = str(load_error(path))
    rc, out, err = run_cli(capsys, command, "--json", str(path))
    check_cli_error(rc, out, err, command, expected)


@pytest.mark.parametrize("command", ["matrices", "modes"])
@pytest.mark.parametrize("target", ["missing-file", "unknown-preset"])
def test_cli_missing_model(tmp_path, capsys, command, target):
    model = str(tmp_path / "nope.toml") if target == "missing-file" else "cab7"
    rc, out, err = run_cli(capsys, command, model)
    check_cli_error(rc, out, err, command, str(load_error(model)))
    assert model in err


def test_cli_valid_model_exits_0(tmp_path, capsys):
    path = write_doc(tmp_path, base_doc(), "good.toml")
    rc, out, err = run_cli(capsys, "matrices", "--json", str(path))
    assert rc == 0
    assert err == ""
    data = json.loads(out)
    assert len(data["dofs"]) == 12
    assert np.asarray(data["M"]).shape == (12, 12)


def test_console_script_prints_one_line_no_traceback(tmp_path):
    script = Path(sys.executable).parent / "vehjax"
    script = str(script) if script.exists() else shutil.which("vehjax")
    assert script, "the vehjax console script is not installed (pip install -e .)"
    path = write_bad(tmp_path, put("mount", 1, "stiffness", [5.0e4, -3.0e4, 3.3e4]))
    proc = subprocess.run(
        [script, "modes", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"vehjax modes: error: {path}: mount[1] 'm2': field 'stiffness[1]': must be >= 0")
