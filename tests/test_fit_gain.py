"""python -m train.fit_gain: the LQG gain fitted to the clipped closed loop through the simulator."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import VARIANTS, core, policies
from envs.cabride import make_config
from train.common import LQG_FITTED as DEFAULT_OUT
from train.common import LQG_PREVIEW_FITTED, episodes, roads_by_seed
from train.fit_gain import closed_loop_cost, fit, main, preview_loop_cost
from train.registry import fitted_arrays

WEIGHTS = (0.42, 0.22)
CONFIG = make_config(
    observation="estimated", action="lqg_residual", lqg_weights=WEIGHTS, duration=0.5, stroke_penalty=25.0
)


@pytest.fixture(scope="module")
def problem(linear_truck48):
    """J(K) on truck48 without its bump stops: the stops' contact switches are kinks of J that
    central differences in float32 straddle (2.5 % off along a random direction with them); the
    gradient through contacts is checked in float64 in tests/test_bumpstop_sim.py."""
    config = dataclasses.replace(CONFIG, model=linear_truck48)
    _, spec, params = core.make_cached(config)
    roads = roads_by_seed(config, [20000, 20001])
    cost = jax.jit(lambda K: closed_loop_cost(spec, params, K, roads))
    return spec, params, cost


def test_gradient_matches_finite_differences(problem):
    """The gradient of J(K) through the simulator, filter and clip against central differences
    along random directions and along the gradient. J is only piecewise smooth (every switch of a
    damper between clipped and free is a kink; at steps of 1e-3 |K| the differences already
    straddle kinks and swing in sign), so the steps are 1e-4 |K|."""
    spec, params, cost = problem
    K = params.lqg["K"]
    g = jax.jit(jax.grad(lambda K: cost(K)))(K)
    rng = np.random.default_rng(0)
    scale = jnp.mean(jnp.abs(K))
    directions = [jnp.asarray(rng.standard_normal(K.shape), jnp.float32) * scale for _ in range(3)]
    directions.append(g / jnp.linalg.norm(g) * jnp.linalg.norm(directions[0]))
    h = 1e-4
    for D in directions:
        fd = (float(cost(K + h * D)) - float(cost(K - h * D))) / (2 * h)
        assert float(jnp.sum(g * D)) == pytest.approx(fd, rel=0.02)


def test_zero_residual_cost_is_the_lqg_episode(problem):
    """J at the design's K is the LQG controller's road-scaled episode cost, computed here from the
    environment's rewards step by step in a Python loop (the damping env driven by the LQG running its
    own filter), the road severity computed here."""
    from conftest import step_loop

    spec, params, cost = problem
    plain_config = make_config(observation="estimated", duration=0.5, stroke_penalty=25.0, model=spec.config.model)
    _, pspec, pparams = core.make_cached(plain_config)
    roads = roads_by_seed(CONFIG, [20000, 20001])
    lqg = policies.LqgPolicy(
        pspec, pparams, policies.lqg_params(pspec, pparams, {"stroke_weight": WEIGHTS[0], "force_weight": WEIGHTS[1]})
    )
    out = step_loop(pspec, pparams, lqg, roads)
    sev = []
    for k, g, s in zip(roads.keys, roads.gd0, roads.speed):
        road = np.asarray(core.reset(pspec, pparams, k, g, s)[1].road, np.float64)
        sev.append(np.mean((np.diff(road, axis=0) / 0.01) ** 2))
    expected = np.mean(-out["reward"].mean(axis=1) / np.sqrt(sev))
    assert float(cost(params.lqg["K"])) == pytest.approx(expected, rel=2e-3)


@pytest.mark.slow
def test_fit_lowers_the_cost_and_the_cli_writes_the_gain(tmp_path, capsys):
    gains, start, costs = fit(CONFIG, roads=2, iters=5, log=None)
    K, K0 = gains["K"], start["K"]
    assert set(gains) == {"K"} and K.shape == K0.shape and min(costs) < costs[0] and not np.allclose(K, K0)
    out = tmp_path / "fitted.json"
    assert main(["--iters", "2", "--roads", "2", "--duration", "0.3", "--out", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert np.asarray(saved["K"]).shape == K.shape and saved["cost_best"] <= saved["cost_start"]
    # what it was fitted for (loading it for another model or variant is an error), on the environment's objective
    assert saved["model"] == "truck48" and saved["model_sha256"] == core.model_sha256("truck48")
    assert saved["variant"] == core.provenance(make_config())["variant"] and saved["settings"]["stroke_penalty"] == 10.0
    capsys.readouterr()
    assert main(["--roads", "0", "--out", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fit_gain: error: --roads") and "\n" not in err and not (tmp_path / "bad.json").exists()


def test_the_shipped_gain_fits_the_preset():
    saved = json.loads(DEFAULT_OUT.read_text())
    _, spec, params = core.make_cached(make_config(observation="estimated"))
    assert np.asarray(saved["K"]).shape == params.lqg["K"].shape and saved["cost_best"] < saved["cost_start"]


# --- the preview LQ controller's gains (fit_gain --preview) ------------------------------------

PREVIEW = (0.5, 2.0, 5.0, 10.0)  # m ahead of the front tyres


@pytest.fixture(scope="module")
def preview_problem(linear_truck48):
    """J(K, Kw) of the preview LQ controller on truck48 without its stops, exact sensors and preview."""
    config = make_config(preview=PREVIEW, lqg_weights=WEIGHTS, duration=0.5, stroke_penalty=25.0)
    config = dataclasses.replace(config, model=linear_truck48)
    _, spec, params = core.make_cached(config)
    arrays = policies.lqg_params(spec, params, {"stroke_weight": WEIGHTS[0], "force_weight": WEIGHTS[1]}, preview=True)
    roads = roads_by_seed(config, [20000, 20001])
    cost = jax.jit(lambda gains: preview_loop_cost(spec, params, arrays, gains, roads))
    return spec, params, arrays, roads, cost


def test_preview_gradient_matches_finite_differences(preview_problem):
    """The gradient of J(K, Kw) against central differences along random directions of both
    gains (each scaled by its mean |·|) and along the gradient, steps of 1e-4 as for K alone."""
    spec, params, arrays, roads, cost = preview_problem
    gains = {"K": arrays["K"], "Kw": arrays["Kw"]}
    g = jax.jit(jax.grad(cost))(gains)
    assert float(jnp.max(jnp.abs(g["Kw"]))) > 0  # the preview gains act on these roads
    rng = np.random.default_rng(1)

    def direction():
        return {
            k: jnp.asarray(rng.standard_normal(v.shape), jnp.float32) * jnp.mean(jnp.abs(v)) for k, v in gains.items()
        }

    def norm(d):
        return float(jnp.sqrt(sum(jnp.sum(v * v) for v in d.values())))

    directions = [direction() for _ in range(3)]
    directions.append({k: v / norm(g) * norm(directions[0]) for k, v in g.items()})
    h = 1e-4
    for D in directions:
        plus = {k: gains[k] + h * D[k] for k in gains}
        minus = {k: gains[k] - h * D[k] for k in gains}
        fd = (float(cost(plus)) - float(cost(minus))) / (2 * h)
        assert sum(float(jnp.sum(g[k] * D[k])) for k in gains) == pytest.approx(fd, rel=0.02)


def test_preview_cost_is_the_preview_controllers_episode(preview_problem):
    """J at the design's gains is the preview LQ controller's road-scaled episode cost, from the
    environment's rewards stepped in a Python loop (the controller acting step by step on the
    observations, its filter and past slopes carried here), the road severity computed here; with
    Kw = 0 it is the LQG's (its own policy, :func:`envs.policies.lqg`)."""
    from conftest import step_loop

    spec, params, arrays, roads, cost = preview_problem

    class PreviewLq:
        def reset(self, n):
            init = policies.lqg_preview_init(spec, arrays)
            self.state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *x.shape)), init)
            self._act = jax.jit(jax.vmap(lambda o, s: policies.lqg_preview(spec, params)(arrays, o, s, None)))

        def __call__(self, obs):
            action, self.state = self._act(jnp.asarray(obs), self.state)
            return np.asarray(action)

    out = step_loop(spec, params, PreviewLq(), roads)
    sev = []
    for k, g, s in zip(roads.keys, roads.gd0, roads.speed):
        road = np.asarray(core.reset(spec, params, k, g, s)[1].road, np.float64)[: spec.config.n_steps + 1]
        sev.append(np.mean((np.diff(road, axis=0) / 0.01) ** 2))
    expected = np.mean(-out["reward"].mean(axis=1) / np.sqrt(sev))
    assert float(cost({"K": arrays["K"], "Kw": arrays["Kw"]})) == pytest.approx(expected, rel=2e-3)
    lqg = episodes(
        spec,
        params,
        policies.lqg(spec, params),
        arrays,
        policies.lqg_init(spec, arrays),
        roads.keys,
        roads.gd0,
        roads.speed,
    )
    lqg = jnp.mean(core.episode_cost(lqg.rewards, lqg.state.road, spec.config.dt))  # the LQG on the same roads
    no_preview = float(cost({"K": arrays["K"], "Kw": jnp.zeros_like(arrays["Kw"])}))
    assert no_preview == pytest.approx(float(lqg), rel=1e-5)


@pytest.mark.slow
def test_preview_fit_lowers_the_cost_and_the_cli_writes_both_gains(tmp_path, capsys):
    out = tmp_path / "preview.json"
    args = ["--env", "CabRidePreview-v0", "--preview", "--iters", "2", "--roads", "2", "--duration", "0.3"]
    assert main([*args, "--out", str(out)]) == 0
    saved = json.loads(out.read_text())
    assert saved["cost_best"] < saved["cost_start"] and saved["settings"]["preview"] is True
    _, spec, params = core.make_cached(make_config(**VARIANTS["CabRidePreview-v0"]))

    arrays = fitted_arrays(spec, params, out, preview=True)
    np.testing.assert_array_equal(np.asarray(arrays["Kw"]), np.asarray(saved["Kw"], np.float32))
    capsys.readouterr()
    assert main(["--preview", "--iters", "1", "--roads", "1", "--out", str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fit_gain: error: --preview") and "\n" not in err and not (tmp_path / "bad.json").exists()


def test_the_shipped_preview_gains_fit_the_preview_variant(tmp_path):
    """train/lqg_preview_fitted.json: K and Kw of CabRidePreview-v0's preview LQ design's shapes,
    fitted lower than its start; for another preview, or of other shapes, a one-line error naming it."""
    saved = json.loads(LQG_PREVIEW_FITTED.read_text())
    assert saved["cost_best"] < saved["cost_start"] and saved["settings"]["env"] == "CabRidePreview-v0"
    _, spec, params = core.make_cached(make_config(**VARIANTS["CabRidePreview-v0"]))
    arrays = fitted_arrays(spec, params, LQG_PREVIEW_FITTED, preview=True)
    np.testing.assert_array_equal(np.asarray(arrays["Kw"]), np.asarray(saved["Kw"], np.float32))
    _, short, short_params = core.make_cached(make_config(**{**VARIANTS["CabRidePreview-v0"], "preview": (0.5, 5.0)}))
    with pytest.raises(
        ValueError, match=r"lqg_preview_fitted.json: fitted on preview=\[0.5, 1.0, .*has preview=\[0.5, 5.0\]"
    ):
        fitted_arrays(short, short_params, LQG_PREVIEW_FITTED, preview=True)
    relabelled = tmp_path / "short.json"  # (recorded for the short preview: its shapes are checked too)
    relabelled.write_text(json.dumps({**saved, **core.provenance(short.config)}))
    with pytest.raises(ValueError, match=r"short.json: Kw must be finite with shape"):
        fitted_arrays(short, short_params, relabelled, preview=True)
