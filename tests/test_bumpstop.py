"""Bump stops: the model file's ``bump_stop`` (parsed, written back) and the stop force and energy
against their definitions, point by point (vehjax.bumpstop's docstring)."""

import copy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vehjax
from vehjax import bumpstop
from vehjax.model import BumpStop

CURVE = [[0.0, 0.0], [0.005, 600.0], [0.015, 4000.0], [0.025, 14000.0]]  # N at m of penetration


def cab_on_frame(stops: dict) -> dict:
    """Two bodies, four mounts; ``stops``: mount index -> its bump_stop table."""
    doc = {
        "body": [
            {"name": "cab", "mass": 1300.0, "cg": [0.3, 0.0, 1.9], "inertia": [900.0, 1100.0, 950.0]},
            {"name": "frame", "mass": 4000.0, "cg": [-1.5, 0.0, 1.0], "inertia": [3000.0, 20000.0, 21000.0]},
        ],
        "mount": [
            {
                "name": "cab_F",
                "body": "cab",
                "to": "frame",
                "at": [0.9, 0.0, 1.3],
                "stiffness": [1e5, 4e4, 9e4],
                "damping": [1e3, 1e3, 3e3],
            },
            {
                "name": "cab_R",
                "body": "cab",
                "to": "frame",
                "at": [-0.6, 0.0, 1.3],
                "stiffness": [1e5, 4e4, 9e4],
                "damping": [1e3, 1e3, 3e3],
            },
            {
                "name": "fr_L",
                "body": "frame",
                "to": "ground",
                "at": [-1.5, 0.8, 0.6],
                "stiffness": [1e6, 1e6, 6e5],
                "damping": [5e3, 5e3, 8e3],
                "road": "L",
            },
            {
                "name": "fr_R",
                "body": "frame",
                "to": "ground",
                "at": [-1.5, -0.8, 0.6],
                "stiffness": [1e6, 1e6, 6e5],
                "damping": [5e3, 5e3, 8e3],
                "road": "R",
            },
        ],
    }
    for i, table in stops.items():
        doc["mount"][i]["bump_stop"] = copy.deepcopy(table)
    return doc


def parse(doc):
    from conftest import model_from

    return model_from(doc)


def test_bump_stops_parse_into_topology_and_params():
    model = parse(
        cab_on_frame(
            {
                0: {"axis": "z", "clearance": 0.05, "stiffness": 4e5},
                1: {"axis": "z", "clearance": [0.04, 0.06], "curve": CURVE, "damping": 500.0},
                2: {"axis": "y", "clearance": 0.02, "curve": [[0, 0], [0.01, 2e4]]},
            }
        )
    )
    assert model.topology.bump_stops == (BumpStop(0, 2), BumpStop(1, 2), BumpStop(2, 1))
    p = model.params["bump_stop"]
    np.testing.assert_array_equal(p["compression"], [0.05, 0.04, 0.02])
    np.testing.assert_array_equal(p["rebound"], [0.05, 0.06, 0.02])
    np.testing.assert_array_equal(p["damping"], [0.0, 500.0, 0.0])
    assert p["curve_p"].shape == p["curve_f"].shape == (3, len(CURVE))
    np.testing.assert_array_equal(p["curve_p"][1], np.asarray(CURVE)[:, 0])  # the longest curve as written


def test_no_stops_is_an_empty_group_and_presets_parse_unchanged(presets):
    for model in presets.values():
        assert all(v.shape[0] == len(model.topology.bump_stops) for v in model.params["bump_stop"].values())


def _definition(curve, p):
    """F(p) written out: linear interpolation, the last slope beyond the last point, 0 at p <= 0."""
    c = np.asarray(curve, float)
    slope = (c[-1, 1] - c[-2, 1]) / (c[-1, 0] - c[-2, 0])
    return np.where(
        p <= 0, 0.0, np.where(p <= c[-1, 0], np.interp(p, c[:, 0], c[:, 1]), c[-1, 1] + slope * (p - c[-1, 0]))
    )


def test_force_against_its_definition_point_by_point(x64):
    """Three stops (linear, a curve with asymmetric clearances and damping, a two-point curve padded
    to the others' length) over strokes through both clearances and past the last curve point, with
    stroke rates of both signs: h = max(F(p_r) + c ṡ, 0) in rebound, min(-F(p_c) + c ṡ, 0) in
    compression, 0 between."""
    model = parse(
        cab_on_frame(
            {
                0: {"axis": "z", "clearance": 0.05, "stiffness": 4e5},
                1: {"axis": "z", "clearance": [0.04, 0.06], "curve": CURVE, "damping": 3e4},
                2: {"axis": "y", "clearance": 0.02, "curve": [[0, 0], [0.01, 2e4]]},
            }
        )
    )
    stop = vehjax.assembly.as_jax(model.params)["bump_stop"]
    curves = [[[0, 0], [1.0, 4e5]], CURVE, [[0, 0], [0.01, 2e4]]]
    comp, reb, damp = (np.asarray(model.params["bump_stop"][k]) for k in ("compression", "rebound", "damping"))
    rng = np.random.default_rng(0)
    s = rng.uniform(-0.12, 0.12, (400, 3))
    sdot = rng.uniform(-1.0, 1.0, (400, 3))
    got = np.asarray(jax.vmap(lambda a, b: bumpstop.force(stop, a, b))(jnp.asarray(s), jnp.asarray(sdot)))
    energy = np.asarray(jax.vmap(lambda a: bumpstop.energy(stop, a))(jnp.asarray(s)))
    for j in range(3):
        pr, pc = np.maximum(s[:, j] - reb[j], 0), np.maximum(-comp[j] - s[:, j], 0)
        want = np.where(
            pr > 0,
            np.maximum(_definition(curves[j], pr) + damp[j] * sdot[:, j], 0),
            np.where(pc > 0, np.minimum(-_definition(curves[j], pc) + damp[j] * sdot[:, j], 0), 0.0),
        )
        np.testing.assert_allclose(got[:, j], want, rtol=1e-12, atol=1e-9)
        # the stored energy: ∫ F dp by the trapezoid rule on a fine grid of the definition
        for k in range(0, 400, 37):
            p = max(pr[k], pc[k])
            grid = np.linspace(0, p, 20001)
            f = _definition(curves[j], grid)
            assert energy[k, j] == pytest.approx(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(grid)), rel=1e-6, abs=1e-9)
    assert np.any(got[:, 1] == 0) and np.any(got[:, 1] > 0) and np.any(got[:, 1] < 0)
    # a separating pair in contact: the damping would pull; the stop does not
    h = bumpstop.force(stop, jnp.asarray([0.051, 0.061, 0.0]), jnp.asarray([0.0, -10.0, 0.0]))
    assert float(h[1]) == 0.0 and float(h[0]) == pytest.approx(4e5 * 0.001, rel=1e-9)


def test_energy_gradient_is_the_elastic_force(x64):
    model = parse(cab_on_frame({1: {"axis": "z", "clearance": [0.04, 0.06], "curve": CURVE}}))
    stop = vehjax.assembly.as_jax(model.params)["bump_stop"]
    for s in (-0.09, -0.055, -0.041, 0.0, 0.063, 0.07, 0.1):
        dU = jax.grad(lambda x: bumpstop.energy(stop, x).sum())(jnp.asarray([s]))
        h = bumpstop.force(stop, jnp.asarray([s]), jnp.zeros(1))
        assert float(dU[0]) == pytest.approx(float(h[0]), rel=1e-12, abs=1e-12), s


def test_bump_stops_write_back_and_parse_the_same():
    model = parse(
        cab_on_frame(
            {
                0: {"axis": "z", "clearance": 0.05, "stiffness": 4e5},
                1: {"axis": "z", "clearance": [0.04, 0.06], "curve": CURVE, "damping": 500.0},
            }
        )
    )
    back = vehjax.parse_model(vehjax.dumps_model(model.document))
    assert back.topology == model.topology
    for leaf, arr in model.params["bump_stop"].items():
        np.testing.assert_array_equal(back.params["bump_stop"][leaf], arr)


def test_without_bump_stops_keeps_everything_else():
    """``vehjax.without_bump_stops`` on the preset truck48 (eight stops) gives the linear truck the
    system-identification example measures (examples/sysid_truck48/truck48_linear.toml, a file of
    its own) exactly: the same topology and every parameter, no stops."""
    from pathlib import Path

    stops = vehjax.load_model("truck48")
    assert len(stops.topology.bump_stops) == 8
    linear = vehjax.load_model(Path(__file__).parents[1] / "examples" / "sysid_truck48" / "truck48_linear.toml")
    plain = vehjax.without_bump_stops(stops)
    assert not plain.topology.bump_stops and plain.topology == linear.topology
    for group in ("body", "mount", "semi_active"):
        for leaf, value in linear.params[group].items():
            np.testing.assert_array_equal(np.asarray(plain.params[group][leaf]), np.asarray(value))
    assert len(stops.topology.bump_stops) == 8  # the input is left as it was
