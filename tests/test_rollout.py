"""The one episode loop (``envs.core.rollout``) and the one objective (``envs.core.episode_cost``):
against a Python step loop, differentiated, and reproducing the figures that evaluation, the bound,
baseline tuning and ``fit_gain`` gave before they shared them (tests/data/refactor_reference.json,
written by the code before the refactor, commit 14b66ab)."""

import json
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import step_loop

from envs import core, policies
from envs.cabride import make_config
from train.common import roads_by_seed, roads_spread, run_episodes

DATA = Path(__file__).parent / "data"
REFERENCE = json.loads((DATA / "refactor_reference.json").read_text())
SHORT = make_config(duration=0.5)


@pytest.fixture(scope="module")
def linear_truck(linear_truck48):
    """The truck the reference figures were computed on, without bump stops whether or not the
    preset has them by then (with the tuned baselines and fitted gain of that time,
    tests/data/refactor_*.json)."""
    return linear_truck48


@pytest.fixture(scope="module")
def short():
    _, spec, params = core.make_cached(SHORT)
    return spec, params, roads_by_seed(SHORT, [1000, 1001, 1002])


@pytest.mark.slow
def test_rollout_equals_the_python_step_loop(short):
    spec, params, roads = short
    gains = policies.gains_array(spec, {"c_sky": 5000.0})
    got = run_episodes(spec, params, policies.reference(spec, params, "skyhook"), gains, (), *roads[:3])
    act = jax.jit(lambda obs: policies.policy_action(spec, params, "skyhook", gains, obs))
    want = step_loop(spec, params, lambda obs: np.asarray(act(jnp.asarray(obs))), roads)
    np.testing.assert_allclose(np.asarray(got.rewards), want["reward"], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.asarray(got.info.strokes), want["stroke"], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(np.asarray(got.info.seat_acceleration[..., 2]), want["az"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(got.info.action), want["action"], rtol=0, atol=1e-5)  # float32 programs
    assert got.rewards.shape == (3, SHORT.n_steps) and int(got.state.k[0]) == SHORT.n_steps


def test_keep_states_and_a_stochastic_policy(short):
    spec, params, roads = short

    def noisy(scale, obs, state, key):
        return scale * jax.random.normal(key, (spec.n_dampers,)), state

    obs, state = core.reset(spec, params, roads.keys[0], roads.gd0[0], roads.speed[0])
    a = core.rollout(spec, params, noisy, 0.3, (), obs, state, jax.random.PRNGKey(1), keep_states=True)
    b = core.rollout(spec, params, noisy, 0.3, (), obs, state, jax.random.PRNGKey(2))
    assert a.states.k.shape == (SHORT.n_steps,) and np.array_equal(
        np.asarray(a.states.k), np.arange(1, SHORT.n_steps + 1)
    )
    np.testing.assert_array_equal(np.asarray(a.states.sim.x[-1]), np.asarray(a.state.sim.x))
    assert b.states is None and not np.allclose(np.asarray(a.info.action), np.asarray(b.info.action))


def test_episode_cost_is_the_road_scaled_mean_reward(short):
    spec, params, roads = short
    r = run_episodes(spec, params, policies.zero(spec), (), (), *roads[:3])
    road = np.asarray(r.state.road, np.float64)
    severity = np.mean((np.diff(road, axis=1) / SHORT.dt) ** 2, axis=(1, 2))
    want = -np.asarray(r.rewards, np.float64).mean(axis=1) / np.sqrt(severity)
    np.testing.assert_allclose(np.asarray(core.episode_cost(r.rewards, r.state.road, SHORT.dt)), want, rtol=1e-5)


def test_reward_weights_are_traced_and_their_gradient_is_the_penalty(short, linear_truck48):
    """Configs differing only in the reward's weights share one spec (one compiled step); the mean
    reward's derivative with respect to the bump-stop penalty is minus the mean penalty term. (On
    the truck without stops: its stroke limit is the config's, here a tight one, where the preset's
    are its stops' clearances.)"""
    spec, params, roads = short
    _, spec2, params2 = core.make_cached(make_config(duration=0.5, stroke_penalty=3.0, w_roll=0.5))
    assert spec2 == spec and hash(spec2) == hash(spec) and float(params2.reward.stroke_penalty) == 3.0
    # a 2 mm limit: strokes past it within 0.5 s
    tight = make_config(duration=0.5, stroke_limit=0.002, model=linear_truck48)
    _, spec, params = core.make_cached(tight)
    ones = jnp.ones((SHORT.n_steps, spec.n_dampers), jnp.float32) * -1.0  # soft dampers

    def mean_reward(penalty):
        p = params._replace(reward=params.reward._replace(stroke_penalty=penalty))
        r = run_episodes(spec, p, policies.open_loop, ones, jnp.zeros((), jnp.int32), *roads[:3])
        return r.rewards.mean(), r.info.strokes

    (value, strokes), grad = jax.value_and_grad(mean_reward, has_aux=True)(jnp.float32(10.0))
    over = np.maximum(np.abs(np.asarray(strokes)) / tight.stroke_limit - 1.0, 0.0)
    assert over.max() > 0, "the test needs strokes past the limit"
    assert float(grad) == pytest.approx(-np.mean(np.sum(over**2, axis=-1)), rel=1e-4)
    swept = jax.vmap(lambda p: mean_reward(p)[0])(jnp.asarray([0.0, 10.0, 20.0]))
    assert float(swept[1]) == pytest.approx(float(value), rel=1e-6)
    np.testing.assert_allclose(np.diff(np.asarray(swept)), float(grad) * 10.0, rtol=1e-3)


# --- the figures before the refactor ------------------------------------------------------------


def _close(got, want, what):
    assert got == pytest.approx(want, rel=2e-5, abs=1e-7), what


@pytest.fixture(scope="module")
def reference_files(linear_truck, tmp_path_factory) -> dict:
    """The reference's tuned baselines and fitted gain, relabelled for the linear truck they were
    made on (they predate the files' record of their model: tests/test_provenance.py)."""
    from train.common import provenance

    folder = tmp_path_factory.mktemp("reference_files")
    record = provenance(make_config(model=linear_truck))
    files = {}
    for key, name in (("baselines", "refactor_tuned_baselines.json"), ("fitted", "refactor_lqg_fitted.json")):
        files[key] = folder / name
        files[key].write_text(json.dumps({**json.loads((DATA / name).read_text()), **record}))
    return files


@pytest.mark.slow
def test_evaluate_gives_the_figures_before(linear_truck, reference_files):
    """The rows that are still rows (the bound is now :mod:`train.bound`'s, tests/test_protocol.py;
    ``lqg_teacher`` is no longer a row: one objective, one tuned LQG)."""
    from train import evaluate

    res, _, _ = evaluate.evaluate(
        None,
        [1000, 1001, 1002, 1004],
        baselines_path=reference_files["baselines"],
        bound=False,
        log=lambda m: None,
        duration=2.0,
        fitted_path=reference_files["fitted"],
        model=linear_truck,
    )
    rows = set(REFERENCE["evaluate"]) - {"bound", "lqg_teacher"}
    assert rows <= set(res["controllers"])
    for name in rows:
        for key, value in REFERENCE["evaluate"][name].items():
            _close(res["controllers"][name][key], value, f"{name}.{key}")
    for cls, value in REFERENCE["evaluate_max_damping"].items():
        _close(res["max_stroke_at_max_damping"][cls], value, cls)


@pytest.mark.slow
def test_tuning_objective_gives_the_figures_before(linear_truck):
    """train.tune_baselines' objective (every damper at each point's gains, one coordinate for
    all) at the reference's grid points: its mean reward, Wk r.m.s. and score (the reference's
    ``scaled``, minus the score)."""
    from train import registry, tune_baselines

    config = make_config(duration=2.0, model=linear_truck)
    spec, params = core.make(config)
    ctx = registry.Context(config, spec, params)
    roads = roads_spread(config, 3)
    for name in ("passive", "skyhook", "hybrid", "lqg"):
        ref = REFERENCE["tune"][name]
        entry = registry.REGISTRY[f"{name}_tuned"]
        space = tune_baselines.Space(entry.space(ctx), [("all", list(range(spec.n_dampers)))], spec.n_dampers)
        for g, values in ref["grid"].items():  # (every reference point inside the ranges: none is widened)
            assert space.ranges[g].lo <= min(values) and max(values) <= space.ranges[g].hi, (name, g)
        n = len(next(iter(ref["grid"].values())))
        points = np.array([[space.coordinate(g, ref["grid"][g][i]) for g in space.ranges] for i in range(n)])
        score, rms, reward, _ = tune_baselines.Objective(ctx, entry, space, roads)(points)
        for values, key in ((reward, "reward"), (rms, "rms"), (-score, "scaled")):
            np.testing.assert_allclose(values, ref[key], rtol=2e-5, err_msg=f"{name}.{key}")


@pytest.mark.slow
def test_fit_gain_cost_and_gradient_are_the_figures_before(linear_truck):
    from train import fit_gain

    config = make_config(
        observation="estimated",
        action="lqg_residual",
        lqg_weights=(0.5, 0.2),
        duration=2.0,
        stroke_penalty=25.0,
        model=linear_truck,
    )
    _, spec, params = core.make_cached(config)
    roads = roads_by_seed(config, [20000, 20001, 20002])
    J, dJ = jax.value_and_grad(lambda K: fit_gain.closed_loop_cost(spec, params, K, roads))(params.lqg["K"])
    _close(float(J), REFERENCE["fit_cost"], "J")
    assert float(jnp.linalg.norm(dJ)) == pytest.approx(REFERENCE["fit_grad_norm"], rel=1e-4)
    np.testing.assert_allclose(np.asarray(dJ[:, :5]), REFERENCE["fit_grad_sample"], rtol=1e-3, atol=1e-7)


# --- the SB3 policy in JAX ----------------------------------------------------------------------


@pytest.mark.parametrize("algo_name", ["ppo", "sac"])
def test_sb3_policy_in_jax_acts_as_sb3_predict(algo_name, tmp_path):
    """``train.networks.from_sb3``: the same actions as ``predict(normalize_obs(obs),
    deterministic=True)`` on random observations (normalisation statistics made non-trivial), and
    the same episodes as stepping the environment with SB3's own predict in a Python loop."""
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import VecNormalize

    from envs.sb3 import CabRideVecEnv
    from train import policy_files
    from train.evaluate import Controller, run
    from train.networks import from_sb3

    spec, params, roads = (*core.make_cached(SHORT)[1:], roads_by_seed(SHORT, [1000, 1001]))
    venv = VecNormalize(CabRideVecEnv(num_envs=2, duration=0.5))
    rng = np.random.default_rng(0)
    venv.obs_rms.mean = rng.normal(size=spec.obs_size) * 0.1
    venv.obs_rms.var = rng.uniform(0.2, 3.0, size=spec.obs_size)
    cls = PPO if algo_name == "ppo" else SAC
    kwargs = {"policy_kwargs": {"net_arch": [16, 8]}}
    if cls is PPO:
        kwargs["policy_kwargs"]["log_std_init"] = -1.0
    algo = cls("MlpPolicy", venv, seed=0, device="cpu", **kwargs)
    out = algo.policy.action_net if cls is PPO else algo.policy.actor.mu
    for p in out.parameters():  # larger weights than the initialisation's, so the clip is exercised
        p.data.mul_(100.0)
    policy, pparams = from_sb3(algo, venv)
    # its data-only files (train.policy_files, SB3's pickles gone) give the same JAX policy, to the bit
    policy_files.save(algo, venv, tmp_path / "policy.zip")
    (tmp_path / "policy.zip").unlink()
    (tmp_path / "vecnormalize.pkl").unlink()
    loaded, lparams = from_sb3(*policy_files.load(tmp_path / "policy.zip"))
    assert loaded is policy
    for a, b in zip(jax.tree_util.tree_leaves(lparams), jax.tree_util.tree_leaves(pparams), strict=True):
        np.testing.assert_array_equal(a, b)
    obs = rng.normal(size=(64, spec.obs_size)).astype(np.float32) * 2
    want = algo.predict(venv.normalize_obs(obs), deterministic=True)[0]
    got = np.asarray(jax.vmap(lambda o: policy(pparams, o, (), None)[0])(jnp.asarray(obs)))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)  # float32 sums of terms up to ~100
    assert 0.1 < np.mean(np.abs(want) >= 0.999) < 0.9, "the test should reach the action bound, not always"
    episodes = run(Controller(spec, params, policy, pparams), roads)
    loop = step_loop(spec, params, lambda o: algo.predict(venv.normalize_obs(o), deterministic=True)[0], roads)
    for key in ("reward", "aw", "stroke"):
        np.testing.assert_allclose(episodes[key], loop[key], rtol=1e-3, atol=1e-5, err_msg=key)


def test_from_sb3_refuses_what_it_cannot_run():
    from stable_baselines3 import PPO

    from envs.sb3 import CabRideVecEnv
    from train.networks import from_sb3

    algo = PPO(
        "MlpPolicy",
        CabRideVecEnv(num_envs=1, duration=0.5),
        device="cpu",
        policy_kwargs={"activation_fn": __import__("torch").nn.ELU},
    )
    with pytest.raises(ValueError, match="ELU"):
        from_sb3(algo)


# --- the shells ---------------------------------------------------------------------------------


def test_ppo_learns_on_the_adapter_with_warnings_as_errors():
    """No warning from SB3 or torch on the adapter (it hands SB3 writable arrays)."""
    from stable_baselines3 import PPO

    from envs.sb3 import CabRideVecEnv

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = CabRideVecEnv(num_envs=16)
        # SB3's defaults but for the rollout's length and the epochs: two rollouts of 16 x 64 steps and
        # their updates (the defaults' 2048-step rollout is 5120 minibatch steps of torch, minutes here)
        PPO("MlpPolicy", venv, n_steps=64, n_epochs=2, device="cpu").learn(2048)  # on the CPU, as SB3 advises
        obs = venv.reset()
        assert obs.flags.writeable
        obs2, reward, done, infos = venv.step(np.zeros((16, 4), np.float32))
        assert obs2.flags.writeable and reward.flags.writeable


def test_vector_env_reset_mask_resets_only_those():
    from envs.cabride import CabRideVectorEnv

    vec = CabRideVectorEnv(num_envs=3, duration=0.5)
    obs, _ = vec.reset(seed=5)
    for _ in range(5):
        vec.step(np.zeros((3, 4), np.float32))
    obs, *_ = vec.step(np.zeros((3, 4), np.float32))
    before = jax.tree_util.tree_map(np.asarray, vec.state)
    mask = np.array([False, True, False])
    obs2, info = vec.reset(options={"reset_mask": mask})
    after = jax.tree_util.tree_map(np.asarray, vec.state)
    assert list(after.k) == [6, 0, 6] and obs2.flags.writeable
    np.testing.assert_array_equal(after.sim.x[[0, 2]], before.sim.x[[0, 2]])
    np.testing.assert_array_equal(obs2[[0, 2]], obs[[0, 2]])  # the others' observations as they were
    assert not np.array_equal(obs2[1], obs[1])
    # Gymnasium vector infos: one entry per sub-env, with its mask
    assert info["road_seed"].shape == (3,) and list(info["_road_seed"]) == [False, True, False]
    assert info["road_seed"][1] >= 100_000  # a random draw: above the named road sets' seeds
    with pytest.raises(ValueError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.zeros(3, bool)})


def test_same_step_autoreset_returns_the_new_episode_and_the_final_observation():
    """SAME_STEP (the SB3 adapter's mode): the step that ends an episode returns the next one's first
    observation, the last one in info["final_obs"]; NEXT_STEP returns the last one and resets on
    the next step, with reward 0."""
    from gymnasium.vector import AutoresetMode

    from envs.cabride import CabRideVectorEnv

    same = CabRideVectorEnv(num_envs=2, duration=0.05, autoreset_mode=AutoresetMode.SAME_STEP)
    nxt = CabRideVectorEnv(num_envs=2, duration=0.05)
    a = np.zeros((2, 4), np.float32)
    o_same, _ = same.reset(seed=1)
    o_next, _ = nxt.reset(seed=1)
    np.testing.assert_array_equal(o_same, o_next)
    for _ in range(4):
        o_same, r_same, _, t_same, _ = same.step(a)
        o_next, r_next, _, t_next, _ = nxt.step(a)
        assert not t_same.any() and not t_next.any()
        np.testing.assert_array_equal(o_same, o_next)
    o_same, r_same, _, t_same, info = same.step(a)
    o_next, r_next, _, t_next, _ = nxt.step(a)
    assert t_same.all() and t_next.all() and np.array_equal(r_same, r_next)
    np.testing.assert_array_equal(info["final_obs"], o_next)  # the episodes' last observations
    assert info["_final_obs"].all() and list(np.asarray(same.state.k)) == [0, 0]
    o_after, r_after, _, t_after, _ = nxt.step(a)  # NEXT_STEP: now the reset
    assert np.all(r_after == 0) and not t_after.any()
    np.testing.assert_array_equal(o_after, o_same)  # the same new episodes (same generators)
