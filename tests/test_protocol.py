"""The benchmark's protocol (train.protocol, train.registry, train.bound, train.evaluate): a
registered controller's row, the kept bound that moves with no evaluated policy and lies under
every row, the paired bootstrap against an independent resampling."""

import hashlib
import json
import types
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from envs import core, policies
from envs.cabride import make_config
from train import bound, protocol, registry
from train.common import provenance, roads_by_seed
from train.evaluate import evaluate

LINEAR = str(Path(__file__).parents[1] / "examples" / "sysid_truck48" / "truck48_linear.toml")
SEEDS = [1000, 1001, 1002]
DURATION = 0.5


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    """A baselines file for the linear truck: every law at its untuned gains (what the rows are
    does not matter here, only that every one runs), the LQG at the default weights."""
    config = make_config(model=LINEAR, duration=DURATION)
    _, spec, params = core.make_cached(config)
    controllers = {
        law: {"gains": {k: np.asarray(v).tolist() for k, v in policies.default_gains(spec, params, law).items()}}
        for law in policies.NAMES
    }
    controllers["lqg"] = {"gains": {"stroke_weight": 0.3, "force_weight": 0.3}}
    path = tmp_path_factory.mktemp("tuned") / "tuned.json"
    path.write_text(json.dumps({**provenance(config), "controllers": controllers}))
    return path


def constant(name, level):
    """A toy registered controller: every damper commanded ``level`` (in [-1, 1]) all the time."""

    def build(ctx):
        n = ctx.config.n_steps
        actions = jnp.full((n, ctx.spec.n_dampers), level, jnp.float32)
        return registry.Controller(ctx.spec, ctx.params, policies.open_loop, actions, jnp.zeros((), jnp.int32))

    return registry.Entry(name, "classical", f"every damper at {level}", build=build, roster=False)


@pytest.fixture
def toy():
    """Register toy controllers for one test, unregistered after it."""
    names = []

    def add(entry):
        names.append(registry.register(entry).name)
        return entry

    yield add
    for name in names:
        registry.unregister(name)


def run(tuned, bound_dir, **kw):
    result, runs, _ = evaluate(
        (),
        SEEDS,
        baselines_path=tuned,
        fitted_path=bound_dir / "no_fitted_gain.json",
        model=LINEAR,
        duration=DURATION,
        log=lambda m: None,
        bound_dir=bound_dir,
        **kw,
    )
    return result, runs


def test_a_registered_toy_controller_is_a_row_and_the_bound_does_not_move_with_it(tuned, toy, tmp_path):
    """Two evaluations of the same roads, each of another 'policy' under test (a toy controller
    registered here, not in evaluate's code), each computing its bound afresh: the bound is the
    same to the bit, lies at or under every row on every road, and states its convergence."""
    results = []
    for i, level in enumerate((-0.4, 0.6)):
        entry = toy(constant(f"toy_{i}", level))
        result, runs = run(tuned, tmp_path / f"bounds_{i}")
        assert entry.name in result["controllers"]  # the toy's row, with the protocol's figures
        row = result["controllers"][entry.name]
        assert {"score", "weighted_rms", "vs_lqg_fitted", "vs_passive_tuned", "gap_closed"} - {"vs_lqg_fitted"} <= set(
            row
        )
        registry.unregister(entry.name)
        results.append((result, runs))
    (a, runs_a), (b, runs_b) = results
    assert a["controllers"]["bound"]["per_road"]["score"] == b["controllers"]["bound"]["per_road"]["score"]
    np.testing.assert_array_equal(runs_a["bound"]["action"], runs_b["bound"]["action"])
    for result in (a, b):
        scores = np.array(result["controllers"]["bound"]["per_road"]["score"])
        for name, c in result["controllers"].items():
            assert np.all(scores <= np.array(c["per_road"]["score"])), name
        assert result["bound_violations"] == {}
        record = result["controllers"]["bound"]["record"]["convergence"]
        assert record["optimiser"] == "scipy L-BFGS-B" and record["iterations"] > 0 and "criterion" in record
        assert np.isfinite(record["last_improvement"])
        # the bound improves on its warm start: it is an optimum, not a copy of the best controller
        assert result["controllers"]["bound"]["score"] < min(
            c["score"] for n, c in result["controllers"].items() if n != "bound"
        )


def test_a_kept_bound_is_read_back_not_recomputed(tuned, tmp_path, monkeypatch):
    first, _ = run(tuned, tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1 and len(list(tmp_path.glob("*.json"))) == 1

    def no(*a, **k):
        raise AssertionError("recomputed a kept bound")

    monkeypatch.setattr(bound, "compute", no)
    again, _ = run(tuned, tmp_path)
    assert again["controllers"]["bound"]["per_road"]["score"] == first["controllers"]["bound"]["per_road"]["score"]
    # a kept bound that no longer reproduces its scores is an error naming its file, not a silent figure
    meta = next(tmp_path.glob("*.json"))
    record = json.loads(meta.read_text())
    record["scores"] = [s * 0.9 for s in record["scores"]]
    meta.write_text(json.dumps(record))
    with pytest.raises(ValueError, match=f"{meta.name}.*no longer reproduces"):
        run(tuned, tmp_path)


def test_the_bound_is_kept_per_road_set_environment_and_roster():
    config = make_config(model=LINEAR, duration=DURATION)
    assert bound.name(config, SEEDS) == bound.name(
        make_config(model=LINEAR, duration=DURATION, observation="estimated", history=2), SEEDS
    )  # what only a controller reads leaves the bound as it is
    assert bound.name(config, SEEDS) != bound.name(config, SEEDS[:2])
    assert bound.name(config, SEEDS) != bound.name(make_config(model=LINEAR, duration=2 * DURATION), SEEDS)
    assert bound.name(config, SEEDS) != bound.name(make_config(duration=DURATION), SEEDS)  # another model
    roster = {"tuned": "a", "fitted": None, "preview_fitted": None}  # (bound.roster_files: the roster's sources)
    assert bound.name(config, SEEDS, roster) != bound.name(config, SEEDS, {**roster, "tuned": "b"})  # another roster


def test_contexts_on_one_environment_share_their_compiled_episodes():
    """Two contexts on one environment (an evaluation and its bound's warm start, or a second
    evaluation) run a law through one policy function and one compiled episode; another
    environment gets its own."""
    from train.common import run_episodes

    config = make_config(model=LINEAR, duration=DURATION)
    _, spec, params = core.make_cached(config)
    law = policies.NAMES[0]
    gains = policies.gains_array(spec, policies.default_gains(spec, params, law))
    roads = roads_by_seed(config, SEEDS[:1])
    contexts = [registry.Context(config, spec, params) for _ in range(2)]
    assert contexts[0].policy(law) is contexts[1].policy(law)
    before = run_episodes._cache_size()
    for ctx in contexts:
        registry.run(registry.Controller(spec, params, ctx.policy(law), gains), roads)
    assert run_episodes._cache_size() - before <= 1  # (none where another test compiled it already)
    other = make_config(model=LINEAR, duration=2 * DURATION)
    _, spec2, params2 = core.make_cached(other)
    assert registry.Context(other, spec2, params2).policy(law) is not contexts[0].policy(law)


def test_the_preview_gain_file_keys_only_a_bound_whose_roster_runs_it(tmp_path):
    """``lqg_preview_fitted`` is a row only with preview: refitting it names another bound there
    and leaves the other environments' kept bounds where they are."""
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    one.write_text("1")
    two.write_text("2")

    def roster(preview, preview_fitted):
        config = make_config(model=LINEAR, duration=DURATION, preview=preview)
        ctx = types.SimpleNamespace(config=config, tuned=None, fitted=one, preview_fitted=preview_fitted)
        return bound.roster_files(ctx)

    assert roster((), one) == roster((), two) == {"tuned": None, "fitted": hashlib.sha256(b"1").hexdigest()}
    assert roster((1.0, 2.0), one) != roster((1.0, 2.0), two)


def test_paired_change_is_the_ratio_of_means_with_an_independent_bootstraps_interval():
    rng = np.random.default_rng(3)
    y = rng.uniform(0.3, 2.5, 100)  # per-road figures of the reference
    x = y * rng.normal(0.95, 0.03, 100)  # a controller about 5 % better, road by road
    out = protocol.paired_change(x, y)
    assert out["change"] == pytest.approx(100 * (x.mean() / y.mean() - 1), rel=1e-12)
    idx = rng.integers(0, 100, (20_000, 100))  # resampling the roads, both rows together
    resampled = 100 * (x[idx].mean(axis=1) / y[idx].mean(axis=1) - 1)
    lo, hi = np.percentile(resampled, [2.5, 97.5])
    np.testing.assert_allclose(out["ci95"], [lo, hi], atol=0.05)
    assert out["ci95"][0] < out["change"] < out["ci95"][1] < 0
    same = protocol.paired_change(y, y)
    assert same["change"] == 0 and same["ci95"] == [0.0, 0.0]
    # the gap closed: a controller halfway from the reference to the bound closes half of it
    b = 0.8 * y
    gap = protocol.gap_closed(0.9 * y, y, b)
    assert gap["value"] == pytest.approx(0.5) and gap["ci95"][0] == pytest.approx(0.5) == gap["ci95"][1]
    assert protocol.gap_closed(x, y, y) is None  # no gap to close


def test_an_interrupted_bound_resumes_from_its_kept_parts(tuned, tmp_path, monkeypatch):
    """The bound is optimised a part of the roads at a time, each part kept as it is done: a
    computation stopped after its first part optimises only the rest when run again, and gives
    the commands an uninterrupted one gives."""
    monkeypatch.setattr(bound, "PART_ROADS", 2)  # (3 roads: two parts)
    config = make_config(model=LINEAR, duration=DURATION)
    _, spec, params = core.make_cached(config)
    ctx = registry.Context(config, spec, params, tuned=json.loads(tuned.read_text())["controllers"])
    roads = roads_by_seed(config, SEEDS)
    whole, record = bound.compute(ctx, roads, SEEDS, log=lambda m: None, max_iter=20)
    assert len(record["convergence"]["parts"]) == 2
    parts = tmp_path / "parts"
    optimise, calls = bound.optimise, []

    def stop_after_one(*a, **k):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return optimise(*a, **k)

    monkeypatch.setattr(bound, "optimise", stop_after_one)
    with pytest.raises(KeyboardInterrupt):
        bound.compute(ctx, roads, SEEDS, log=lambda m: None, max_iter=20, parts=parts)
    assert sorted(p.name for p in parts.iterdir()) == ["part0.json", "part0.npz", "warm_start.npz"]
    counted = []
    monkeypatch.setattr(bound, "optimise", lambda *a, **k: counted.append(1) or optimise(*a, **k))
    resumed, again = bound.compute(ctx, roads, SEEDS, log=lambda m: None, max_iter=20, parts=parts)
    assert counted == [1]  # the second part only
    np.testing.assert_array_equal(resumed, whole)
    assert again["scores"] == record["scores"]
