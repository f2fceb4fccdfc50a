"""The benchmark: ``python -m train.bench --quick --json`` (every row: the library's, ``bench.library``,
and the environments', ``envs.bench``) runs and prints the documented schema (speeds are not tested:
the machine is shared and noisy), and its references are right."""

import json
import math
import subprocess
import sys

import jax
import numpy as np
import pytest

import vehjax
from bench import library, reference, runner, timing
from envs import bench as env_bench
from train import bench as full_bench
from vehjax.assembly import assemble

GROUPS = ("assembly/", "sim/", "limit/", "env/", "grad/", "compile/")


@pytest.fixture(scope="module")
def quick():
    proc = subprocess.run(
        [sys.executable, "-m", "train.bench", "--quick", "--json"], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_quick_benchmark_schema(quick):
    assert set(quick) >= {"machine", "rows", "targets"} and all(
        set(t) == {"target", "measured", "pass", "limit"} for t in quick["targets"]
    )
    m = quick["machine"]
    for key in ("cpu", "cores", "devices", "versions", "mode", "date"):
        assert key in m
    assert m["mode"] == "quick" and m["versions"]["jax"] == jax.__version__
    rows = quick["rows"]
    assert rows and all(set(timing.SCHEMA_KEYS) <= set(r) for r in rows)
    keys = {f"{r['name']}@{r['n']}" for r in rows}
    assert len(keys) == len(rows), "row names are unique per n"
    for r in rows:
        assert isinstance(r["name"], str) and isinstance(r["n"], int) and r["n"] >= 1
        assert isinstance(r["seconds"], float) and r["seconds"] > 0 and math.isfinite(r["seconds"])
        assert r["steps_per_s"] is None or (isinstance(r["steps_per_s"], float) and r["steps_per_s"] > 0)
        if r["vs"] is None:
            assert r["ratio"] is None
        else:
            assert r["vs"] in keys and isinstance(r["ratio"], float) and r["ratio"] > 0
    for g in GROUPS:
        assert any(r["name"].startswith(g) for r in rows), g


@pytest.mark.slow
def test_quick_ratios_are_consistent(quick):
    """ratio = work rate of the `vs` row over this row's (compile rows: seconds over seconds)."""
    by_key = {f"{r['name']}@{r['n']}": r for r in quick["rows"]}
    for r in quick["rows"]:
        if r["vs"] is None:
            continue
        other = by_key[r["vs"]]
        expected = (
            other["steps_per_s"] / r["steps_per_s"] if r["steps_per_s"] is not None else r["seconds"] / other["seconds"]
        )
        assert np.isclose(r["ratio"], expected, rtol=1e-9)
    names = {r["name"] for r in quick["rows"]}
    assert {
        "sim/jax",
        "sim/jax-state-only",
        "sim/numpy-loop",
        "sim/solve_ivp",
        "sim/jax-stops",
        "sim/jax-no-stops",
        "limit/bare-product",
        "env/make_vec",
        "env/sb3",
        "env/SyncVectorEnv",
        "grad/forward",
        "grad/reverse",
        "assembly/jax-vmap",
        "assembly/numpy-loop",
    } <= names
    md = runner.markdown(quick)
    rows_md, _, targets_md = md.partition("\n\n| target")
    assert rows_md.count("\n|") == len(quick["rows"]) + 2 and "| row | n | seconds |" in rows_md
    assert targets_md.count("\n|") + 1 == len(quick["targets"]) + 2
    assert "its targets do not count" in md and "**fail**" not in md and "| pass |" not in md  # quick mode


def test_numpy_assembly_matches_jax():
    model = vehjax.load_model("truck48")
    for got, want in zip(reference.numpy_matrices(model.topology, model.params), assemble(model)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9 * np.abs(want).max())


def test_numpy_reference_matches_the_jax_rollout():
    reference.check_numpy_reference(steps=50)  # raises if the NumPy step differs from vehjax.simulate.step


def test_measure_interleaves_and_takes_the_best():
    calls = []
    best = timing.measure({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3, min_sample_s=0.0)
    assert set(best) == {"a", "b"} and all(t >= 0 for t in best.values())
    assert calls[2:] == ["a", "b"] * 3  # after one warm-up call each, interleaved rounds


def test_unknown_group_is_an_error():
    for module in ("vehjax.bench", "train.bench"):
        proc = subprocess.run(
            [sys.executable, "-m", module, "--only", "nope"], capture_output=True, text=True, timeout=300
        )
        assert proc.returncode == 2 and "unknown benchmark group" in proc.stderr, module
    # the library's benchmark knows no environment rows (vehjax does not import envs)
    proc = subprocess.run(
        [sys.executable, "-m", "vehjax.bench", "--only", "env"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 2 and "valid: assembly, sim, stops, grad, f64" in proc.stderr


def test_fleet_targets_at_4096():
    """The fleet's two targets, read off made-up rows: the step's slowdown against CabRide-v0's
    and the reset's share of a 1000-step episode (reset seconds over 1000 step seconds)."""

    def row(name, rate):
        return {"name": name, "n": 4096, "seconds": 1.0, "steps_per_s": rate, "ratio": None, "vs": None, "note": ""}

    rows = [row("env/make_vec", 100.0), row("env/make_vec-fleet", 60.0), row("env/reset-fleet", 2.0)]
    got = {t["target"]: (t["measured"], t["pass"]) for t in env_bench.targets({"machine": {}, "rows": rows})}
    step = "N = 4096: CabRideFleet-v0's vector step (the default trucks_per_batch) <= 2x CabRide-v0's"
    assert got[step] == (pytest.approx(100 / 60), True)
    share = "N = 4096: CabRideFleet-v0's reset < 5 % of a 1000-step episode (its share)"
    assert got[share] == (pytest.approx(60 / 2 / 1000), True)
    rows[2] = row("env/reset-fleet", 1.0)  # a reset of 60 steps' time: 6 % of an episode
    got = {t["target"]: (t["measured"], t["pass"]) for t in env_bench.targets({"machine": {}, "rows": rows})}
    assert got[share] == (pytest.approx(0.06), False)


def test_targets_read_the_ratios_off_the_rows():
    def row(name, n, rate):
        return {"name": name, "n": n, "seconds": 1.0, "steps_per_s": rate, "ratio": None, "vs": None, "note": ""}

    rows = [
        row("limit/bare-product", 1024, 9.0),
        row("limit/bare-product+store", 1024, 4.0),
        row("sim/jax", 1024, 2.0),
        row("sim/jax-state-only", 1024, 4.0),
        row("sim/numpy-loop", 1024, 0.03),
        row("sim/numpy-loop-open", 1024, 0.05),
        row("env/make_vec", 64, 100.0),
        row("env/sb3", 64, 100.0),
        row("env/SyncVectorEnv", 64, 4.0),
        row("grad/forward", 1, 10.0),
        row("grad/reverse", 1, 1.5),
        row("grad/forward-unroll8", 1, 10.0),
        row("grad/reverse-unroll8", 1, 2.5),
    ]
    result = {"machine": {}, "rows": rows}
    checks = full_bench.targets(result)
    assert checks == library.targets(result) + env_bench.targets(result) and len(env_bench.targets(result)) == 2
    got = {t["target"]: (t["measured"], t["pass"]) for t in checks}
    limit = {t["target"]: t["limit"] for t in checks}
    assert len(got) == 10  # the N = 4096 rows are missing: left out
    assert got[
        "N = 1024: simulation within 3x of the bare product (whole trajectory returned, vs the bare product)"
    ] == (4.5, False)
    assert got[
        "N = 1024: simulation within 3x of the bare product (whole trajectory returned, vs the bare product "
        "storing its trajectory)"
    ] == (2.0, True)
    assert got[
        "N = 1024: simulation within 3x of the bare product (stepping (final state returned), vs the bare product)"
    ] == (2.25, True)
    assert got["N = 1024: >= 100x the NumPy per-environment loop (whole trajectory)"][1] is False
    assert got["N = 1024: >= 100x the NumPy per-environment loop (stepping)"] == (pytest.approx(4.0 / 0.03), True)
    like = (
        "N = 1024: >= 100x the NumPy per-environment loop (stepping; like for like: the loop given the rollout's "
        "precomputation)"
    )
    assert got[like] == (pytest.approx(4.0 / 0.05), False)
    # the most each NumPy target can show: the bare product (storing, for a trajectory) against the loop
    assert limit["N = 1024: >= 100x the NumPy per-environment loop (whole trajectory)"] == pytest.approx(4.0 / 0.03)
    assert limit["N = 1024: >= 100x the NumPy per-environment loop (stepping)"] == pytest.approx(9.0 / 0.03)
    assert limit[like] == pytest.approx(9.0 / 0.05)
    assert limit["N = 64: vector env >= 20x Gymnasium's SyncVectorEnv"] is None
    assert got["N = 64: vector env >= 20x Gymnasium's SyncVectorEnv"] == (25.0, True)
    assert got["gradient <= 5x the forward run (default SimConfig)"] == (pytest.approx(10 / 1.5), False)
    assert got["gradient <= 5x the forward run (SimConfig(unroll=8), both)"] == (pytest.approx(10 / 2.5), True)
