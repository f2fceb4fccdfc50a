"""CabRide-v0: checkers, determinism, vector env = single envs, SB3 adapter, errors, divergence, render."""

import json
import warnings

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs  # noqa: F401  (registers CabRide-v0)
from envs import core
from envs.policies import ReferencePolicy
from envs.sb3 import CabRideVecEnv

SHORT = dict(duration=0.5)  # 50 steps: fast episodes for the tests


@pytest.fixture(scope="module")
def env():
    return gym.make("CabRide-v0", render_mode="rgb_array")


def test_both_env_checkers_pass_without_warnings(env):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
        sb3_check_env(gym.make("CabRide-v0", **SHORT))
    assert [str(w.message) for w in caught] == []


def test_spaces_and_documented_observation(env):
    obs, info = env.reset(seed=0, options={"road_class": "C", "speed": 60.0, "road_seed": 5})
    assert env.observation_space.shape == (29,) and obs.dtype == np.float32
    assert env.action_space.shape == (4,) and env.action_space.low.min() == -1
    assert info == {"road_class": "C", "speed_kmh": 60.0, "road_seed": 5}
    assert np.isclose(obs[-1], (60 / 3.6) / core.SPEED_SCALE)  # the speed element
    assert np.allclose(obs[:24], 0) and np.allclose(obs[24:28], obs[24])  # at rest; the passive setting
    for _ in range(200):
        obs, *_ = env.step(np.zeros(4, np.float32))
    # block 3 (relative velocity) equals the cab-minus-frame velocity difference of blocks 4-5 only
    # loosely (estimates leak), but the stroke block matches the simulator's true stroke exactly
    state = env.unwrapped.state
    spec, params = env.unwrapped.core_spec, env.unwrapped.params
    n = spec.n_dof
    stroke = np.asarray(params.sys.b @ state.sim.x[:n])
    np.testing.assert_allclose(obs[8:12] * spec.config.stroke_limit, stroke, rtol=1e-4, atol=1e-7)
    # blocks 0-1: the accelerometers along each damper, = the ends' rows times q̈ (float32 paths)
    qdd = np.asarray(state.sim.qdd, np.float64)
    ends = np.stack(
        [np.asarray(params.sys.b + params.sys.b_to, np.float64) @ qdd, np.asarray(params.sys.b_to, np.float64) @ qdd]
    )
    assert np.abs(ends).max() > 0.05
    np.testing.assert_allclose(obs[:8] * core.ACC_SCALE, ends.reshape(-1), rtol=0, atol=1e-4 * np.abs(ends).max())


def test_history_appends_the_previous_steps_signals_newest_first():
    """``history=2``: the observation is the plain one followed by the signal blocks (0-5) of the two
    previous steps, zeros before the first; the dynamics and the reward are the plain env's."""
    plain, hist = gym.make("CabRide-v0", **SHORT), gym.make("CabRide-v0", history=2, **SHORT)
    assert hist.observation_space.shape == (29 + 2 * 24,)
    actions = np.random.default_rng(1).uniform(-1, 1, (30, 4)).astype(np.float32)
    obs_p, rew_p, _ = rollout(plain, 3, actions)
    obs_h, rew_h, _ = rollout(hist, 3, actions)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # noqa: E731 (two compiled programs)
    close(obs_h[:, :29], obs_p)
    close(rew_h, rew_p)
    assert np.abs(obs_p[1:, :24]).max() > 0.01
    zeros = np.zeros((1, 24), np.float32)
    close(obs_h[:, 29:53], np.concatenate([zeros, obs_p[:-1, :24]]))  # one step back
    close(obs_h[:, 53:77], np.concatenate([zeros, zeros, obs_p[:-2, :24]]))  # two back
    # a new episode starts with an empty history
    obs0, _ = hist.reset(seed=4)
    np.testing.assert_array_equal(obs0[29:], 0.0)
    for bad in (-1, 1.5, True):
        with pytest.raises(ValueError, match="history must be an integer >= 0"):
            gym.make("CabRide-v0", history=bad)


def test_privileged_observation_is_the_sensors_then_the_state_road_and_filter():
    """``observation="privileged"`` (diagnostic): the sensor blocks, then q, q̇, the road under the
    tyres and its last slope, the Wk filter state, scaled as documented, then the previous action
    and the speed; the dynamics, the reward and a reference policy's actions are the sensor env's."""
    plain, priv = gym.make("CabRide-v0", **SHORT), gym.make("CabRide-v0", observation="privileged", **SHORT)
    spec = priv.unwrapped.core_spec
    n, n_f = spec.n_dof, spec.n_filter_states
    assert n_f > 0 and spec.n_road == 4
    assert priv.observation_space.shape == (24 + 2 * n + 8 + n_f + 5,)
    actions = np.random.default_rng(2).uniform(-1, 1, (30, 4)).astype(np.float32)
    obs_p, rew_p, _ = rollout(plain, 3, actions)
    obs_v, rew_v, _ = rollout(priv, 3, actions)
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)  # noqa: E731 (two compiled programs)
    close(rew_v, rew_p)
    close(obs_v[:, :24], obs_p[:, :24])
    close(obs_v[:, -5:], obs_p[:, -5:])
    state = priv.unwrapped.state  # after the last step
    x = np.asarray(state.sim.x)
    k = int(state.k)
    last = obs_v[-1]
    assert np.abs(x).max() > 1e-4
    np.testing.assert_allclose(last[24 : 24 + n] * 0.05, x[:n], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(last[24 + n : 24 + 2 * n] * core.VEL_SCALE, x[n:], rtol=1e-6, atol=1e-9)
    road = np.asarray(state.road)
    np.testing.assert_allclose(last[24 + 2 * n : 28 + 2 * n] * core.ROAD_SCALE, road[k], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(
        last[28 + 2 * n : 32 + 2 * n] * core.VEL_SCALE, (road[k] - road[k - 1]) / 0.01, rtol=1e-3, atol=1e-6
    )
    np.testing.assert_allclose(
        last[32 + 2 * n : 32 + 2 * n + n_f], np.asarray(state.filt[0]).reshape(-1), rtol=1e-6, atol=1e-9
    )
    sky = {"c_sky": 4000.0}
    np.testing.assert_allclose(
        ReferencePolicy("skyhook", priv, sky).predict(obs_v)[0],
        ReferencePolicy("skyhook", plain, sky).predict(obs_p)[0],
        rtol=1e-4,
        atol=1e-4,
    )
    with pytest.raises(ValueError, match="observation must be one of"):
        gym.make("CabRide-v0", observation="camera")


def test_estimated_observation_is_the_kalman_filter_of_the_lqg_controller():
    """``observation="estimated"``: the sensor blocks, then the Kalman filter's estimates of what the
    privileged observation shows (same layout and scales), then the previous action and the speed.
    The environment carries the filter of vehjax.control.lqg: the clipped-optimal command computed
    from its estimate block equals the command of the controller running its own filter
    (envs.policies.LqgPolicy) on the sensor blocks, step after step."""
    from envs.policies import LqgPolicy

    plain, est = gym.make("CabRide-v0", **SHORT), gym.make("CabRide-v0", observation="estimated", **SHORT)
    spec, params = est.unwrapped.core_spec, est.unwrapped.params
    n, nr = spec.n_dof, spec.n_road
    assert est.observation_space.shape == (24 + 2 * n + 2 * nr + spec.n_filter_states + 5,)
    policy = LqgPolicy(spec, params, params.lqg)
    policy.reset(1)
    obs, _ = est.reset(seed=4)
    obs_plain, _ = plain.reset(seed=4)
    moved = 0.0
    for _ in range(40):
        np.testing.assert_allclose(obs[:24], obs_plain[:24], rtol=1e-5, atol=1e-6)
        action = policy(obs[None])[0]
        np.testing.assert_allclose(_lqg_action_from_estimate(spec, params, params.lqg, obs), action, rtol=0, atol=2e-4)
        moved = max(moved, float(np.abs(action - action.mean()).max()))
        obs, r, *_ = est.step(action)
        obs_plain, r_plain, *_ = plain.step(action)
        assert r == pytest.approx(r_plain, rel=1e-5, abs=1e-7)
    assert moved > 0.01  # the commands differ between dampers: the test saw the controller act


def rollout(e, seed, actions, options=None):
    obs, _ = e.reset(seed=seed, options=options)
    out = [obs]
    rewards = []
    for a in actions:
        obs, r, term, trunc, info = e.step(a)
        out.append(obs)
        rewards.append(r)
        assert not term
    return np.array(out), np.array(rewards), trunc


def _lqg_action_from_estimate(spec, params, lqg, obs):
    """The LQG action computed from an "estimated" observation's estimate block (unscaled)."""
    from envs.policies import decode
    from vehjax import control

    n, nr = spec.n_dof, spec.n_road
    e = obs[6 * spec.n_dampers : spec.frame_size]
    X = np.concatenate(
        [
            e[:n] * 0.05,
            e[n : 2 * n] * core.VEL_SCALE,
            e[2 * n : 2 * n + nr] * core.ROAD_SCALE,
            e[2 * n + nr : 2 * n + 2 * nr] * core.VEL_SCALE,
            e[2 * n + 2 * nr :],
        ]
    )
    return np.asarray(core.damping_to_action(params, control.lqg_command(lqg, decode(spec, params, obs), X)))


@pytest.mark.parametrize("scale", [1.0, 2.0])
def test_lqg_residual_action_adds_to_the_lqg_command(scale):
    """``action="lqg_residual"``: the applied action (the observation's previous-action block) is the
    LQG command at the config's ``lqg_weights`` plus the agent's action times ``residual_scale``,
    clipped to [-1, 1]; the
    dynamics, estimate and reward are those of the damping environment driven with that applied
    action. Zero residual is the LQG controller (envs.policies.LqgPolicy running its own filter);
    with a residual, the command is the LQG's from the damping environment's estimate block."""
    from envs.policies import LqgPolicy, lqg_params

    weights = (0.8, 0.2)
    res = gym.make(
        "CabRide-v0",
        observation="estimated",
        action="lqg_residual",
        lqg_weights=weights,
        **SHORT,
        **({} if scale == 1.0 else {"residual_scale": scale}),
    )
    plain = gym.make("CabRide-v0", observation="estimated", **SHORT)
    spec, params = res.unwrapped.core_spec, res.unwrapped.params
    lqg = LqgPolicy(spec, params, lqg_params(spec, params, {"stroke_weight": weights[0], "force_weight": weights[1]}))
    lqg.reset(1)
    rng = np.random.default_rng(3)
    obs, _ = res.reset(seed=5)
    obs_plain, _ = plain.reset(seed=5)
    clipped = 0
    for k in range(40):
        residual = (
            np.zeros(spec.n_dampers, np.float32)
            if k < 20
            else rng.uniform(-0.6, 0.6, spec.n_dampers).astype(np.float32)
        )
        base = lqg(obs[None])[0]  # (its filter assumes its own commands: used while the residual is zero)
        if k >= 20:
            base = _lqg_action_from_estimate(spec, params, lqg.lqg, obs_plain)
        applied = np.clip(base + scale * residual, -1.0, 1.0)
        clipped += int(np.any(np.abs(base + scale * residual) > 1.0))  # the sum clipped, not the LQG's own
        obs, r, *_ = res.step(residual)
        obs_plain, r_plain, *_ = plain.step(applied)
        last = obs[spec.frame_size : spec.frame_size + spec.n_dampers]
        np.testing.assert_allclose(last, applied, rtol=0, atol=2e-4)
        np.testing.assert_allclose(obs, obs_plain, rtol=2e-3, atol=2e-3)
        assert r == pytest.approx(r_plain, rel=2e-3, abs=1e-6)
    assert clipped > 0  # the test saw the clip act
    with pytest.raises(ValueError, match="needs observation='estimated'"):
        gym.make("CabRide-v0", action="lqg_residual")
    with pytest.raises(ValueError, match="action must be one of"):
        gym.make("CabRide-v0", action="force")
    for bad in ((0.3, -1.0), 0.3, ("a", 1.0)):
        with pytest.raises(ValueError, match="lqg_weights"):
            gym.make("CabRide-v0", observation="estimated", lqg_weights=bad)
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="residual_scale must be finite and > 0"):
            gym.make("CabRide-v0", observation="estimated", action="lqg_residual", residual_scale=bad)
    with pytest.raises(ValueError, match="residual_scale is a residual action's gain: action='damping' has none"):
        gym.make("CabRide-v0", residual_scale=2.0)


def test_lqg_preview_residual_adds_to_the_preview_lq_command(tmp_path):
    """``action="lqg_preview_residual"``: a zero residual applies the preview LQ controller's law
    (``envs.policies.lqg_preview``: its command from the environment's estimate, the slopes of
    the preview as observed and the front slopes passed), noisy sensors and preview included;
    the episode is the one that controller, running its own filter and past slopes on the
    observations, drives (its rewards; the actions step by step agree but where a damper's
    relative velocity is near zero, the clipped-optimal law's 1/v amplifies the two filters'
    rounding); a residual adds to the command, the sum clipped; the gains of an ``lqg_gain``
    file (K and Kw) replace the design's; without a preview, or with a file without Kw, a clear
    error."""
    from envs.policies import decode, lqg_params, lqg_preview, lqg_preview_init, preview_slopes
    from vehjax import control

    weights = (0.42, 0.22)
    options = dict(observation="estimated", action="lqg_preview_residual", lqg_weights=weights, fleet="", **SHORT)
    env = gym.make("CabRidePreview-v0", **options)  # (the nominal truck: the law's damper ranges are the episode's)
    spec, params = env.unwrapped.core_spec, env.unwrapped.params
    arrays = lqg_params(spec, params, {"stroke_weight": weights[0], "force_weight": weights[1]}, preview=True)
    np.testing.assert_allclose(np.asarray(params.lqg["Kw"]), np.asarray(arrays["Kw"]), rtol=1e-4, atol=1e-6)

    @jax.jit
    def law(obs, st):  # the preview LQ controller's command from the environment's estimate
        slopes, _ = preview_slopes(spec, obs, st.preview_past)
        command = control.lqg_command(params.lqg, decode(spec, params, obs), st.estimate[0], slopes)
        return core.damping_to_action(params, command)

    policy = jax.jit(lambda o, st: lqg_preview(spec, params)(arrays, o, st, None))
    state = lqg_preview_init(spec, arrays)
    obs, _ = env.reset(seed=7)
    plain = gym.make("CabRidePreview-v0", observation="estimated", fleet="", **SHORT)
    obs_plain, _ = plain.reset(seed=7)
    rewards, rewards_plain = [], []
    for _ in range(spec.config.n_steps - 1):  # (the episode's last step is the residual's, below)
        expected = np.clip(np.asarray(law(jnp.asarray(obs), env.unwrapped.state)), -1, 1)
        obs, r, *_ = env.step(np.zeros(spec.n_dampers, np.float32))
        np.testing.assert_allclose(obs[spec.frame_size : spec.frame_size + spec.n_dampers], expected, atol=2e-4)
        action, state = policy(jnp.asarray(obs_plain), state)
        obs_plain, r_plain, *_ = plain.step(np.asarray(action))
        rewards.append(r)
        rewards_plain.append(r_plain)
    np.testing.assert_allclose(np.asarray(state[1]), np.asarray(env.unwrapped.state.preview_past), atol=1e-6)
    assert np.max(np.abs(np.asarray(state[1]))) > 0  # the past slopes were carried
    assert np.mean(rewards) == pytest.approx(np.mean(rewards_plain), rel=2e-3)
    base = core.ACTIONS["lqg_preview_residual"].apply
    st = env.unwrapped.state
    residual = np.array([0.9, -0.9, 0.3, -0.3], np.float32)[: spec.n_dampers]
    expected = np.clip(np.asarray(base(spec, params, st, jnp.asarray(residual))), -1, 1)
    obs, *_ = env.step(residual)
    np.testing.assert_allclose(obs[spec.frame_size : spec.frame_size + spec.n_dampers], expected, atol=1e-6)
    gains = tmp_path / "gains.json"
    K, Kw = 1.5 * np.asarray(arrays["K"]), 0.5 * np.asarray(arrays["Kw"])
    record = core.provenance(spec.config)  # (a train.fit_gain file's: fitted for this model and variant)
    gains.write_text(json.dumps({**record, "K": K.tolist(), "Kw": Kw.tolist(), "lqg_weights": list(weights)}))
    fitted = gym.make("CabRidePreview-v0", lqg_gain=str(gains), **options).unwrapped.params
    np.testing.assert_allclose(np.asarray(fitted.lqg["K"]), K, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(fitted.lqg["Kw"]), Kw, rtol=1e-6)
    with pytest.raises(ValueError, match="lqg_preview_residual' feeds the previewed road forward: it needs preview"):
        gym.make("CabRide-v0", **options)
    k_only = tmp_path / "k_only.json"  # (another path: environments are built once per config)
    k_only.write_text(json.dumps({**record, "K": K.tolist(), "lqg_weights": list(weights)}))
    with pytest.raises(ValueError, match="k_only.json: not a train.fit_gain gain file .KeyError: 'Kw'"):
        gym.make("CabRidePreview-v0", lqg_gain=str(k_only), **options)


def test_lqg_gain_file_replaces_the_regulator_gain(tmp_path):
    """``lqg_gain``: the K of a train.fit_gain file replaces the design's (the filter unchanged);
    a missing file, a wrong shape or a non-estimated observation is a one-line error naming it."""
    import json

    base = gym.make("CabRide-v0", observation="estimated", **SHORT).unwrapped.params.lqg
    K = np.asarray(base["K"]) * 1.5
    path = tmp_path / "gain.json"
    record = core.provenance(core.CabRideConfig())  # (a train.fit_gain file's: fitted for truck48, CabRide-v0)
    path.write_text(json.dumps({**record, "K": K.tolist(), "lqg_weights": [0.3, 0.3]}))
    got = gym.make("CabRide-v0", observation="estimated", lqg_gain=str(path), **SHORT).unwrapped.params.lqg
    np.testing.assert_allclose(np.asarray(got["K"]), K, rtol=1e-6)
    for name in ("A", "L", "Cy"):
        np.testing.assert_array_equal(np.asarray(got[name]), np.asarray(base[name]))
    with pytest.raises(ValueError, match="needs observation='estimated'"):
        gym.make("CabRide-v0", lqg_gain=str(path))
    with pytest.raises(ValueError, match="missing.json: not a train.fit_gain gain file"):
        gym.make("CabRide-v0", observation="estimated", lqg_gain=str(tmp_path / "missing.json"), **SHORT)
    bad = tmp_path / "narrow.json"  # (a new name: environments are cached by config, the file read once)
    bad.write_text(json.dumps({**record, "K": K[:, :5].tolist()}))
    with pytest.raises(ValueError, match="narrow.json: K must be finite with shape"):
        gym.make("CabRide-v0", observation="estimated", lqg_gain=str(bad), **SHORT)


def test_reset_and_step_are_deterministic():
    e = gym.make("CabRide-v0", **SHORT)
    actions = np.random.default_rng(0).uniform(-1, 1, (50, 4)).astype(np.float32)
    a = rollout(e, 7, actions)
    b = rollout(e, 7, actions)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] and b[2]  # truncated after duration / dt steps
    c = rollout(e, 8, actions)
    assert not np.allclose(a[0], c[0])
    # options fix the road: same road seed, class and speed give the same episode whatever the seed
    opts = {"road_class": "D", "speed": 45.0, "road_seed": 3}
    np.testing.assert_array_equal(rollout(e, 1, actions, opts)[0], rollout(e, 2, actions, opts)[0])


def test_episode_length_in_the_spec_and_no_step_past_the_end():
    assert gym.make("CabRide-v0").spec.max_episode_steps == 1000  # 10 s at 100 Hz
    e = gym.make("CabRide-v0", **SHORT)
    assert e.spec.max_episode_steps == 50 and e.spec.kwargs["duration"] == 0.5
    e.reset(seed=0)
    truncated = [e.step(e.action_space.sample())[3] for _ in range(50)]
    assert truncated == [False] * 49 + [True]
    with pytest.raises(RuntimeError, match=r"the episode ended \(truncated after 50 steps\): call reset\(\)"):
        e.step(e.action_space.sample())
    e.reset(seed=1)
    assert not e.step(e.action_space.sample())[3]


def test_async_vector_env_refuses_to_fork_in_one_line():
    """Gymnasium's async vector env forks its workers by default, and JAX cannot run after a fork
    (the workers hang): the first environment, made in the parent, says so before anything forks."""
    with pytest.raises(RuntimeError, match="forked process") as err:
        gym.make_vec("CabRide-v0", num_envs=2, vectorization_mode="async", **SHORT)
    assert "\n" not in str(err.value) and "vector_kwargs={'context': 'spawn'}" in str(err.value)


@pytest.mark.slow
def test_async_vector_env_with_spawned_workers_steps():
    """The error's advice works: spawned workers import JAX afresh (about 25 s on two cores)."""
    spawn = {"context": "spawn"}
    vec = gym.make_vec("CabRide-v0", num_envs=2, vectorization_mode="async", vector_kwargs=spawn, **SHORT)
    try:
        vec.reset(seed=0)
        obs, reward, _, truncated, _ = vec.step(np.zeros((2, 4), np.float32))
    finally:
        vec.close()
    assert obs.shape == (2, 29) and np.isfinite(reward).all() and not truncated.any()


def test_vector_env_equals_single_envs():
    n = 3
    vec = gym.make_vec("CabRide-v0", num_envs=n, **SHORT)
    assert isinstance(vec, envs.CabRideVectorEnv)
    singles = [gym.make("CabRide-v0", **SHORT) for _ in range(n)]
    obs_v, _ = vec.reset(seed=10)
    obs_s = np.stack([e.reset(seed=10 + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(obs_v, obs_s)
    rng = np.random.default_rng(1)
    ended = np.zeros(n, bool)
    for _ in range(120):  # crosses two autoresets
        a = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
        ov, rv, tv, trv, _ = vec.step(a)
        for i, e in enumerate(singles):
            if ended[i]:  # next-step autoreset: the sub-env resets, its action is ignored
                o, _ = e.reset()
                r, tr = 0.0, False
            else:
                o, r, _, tr, _ = e.step(a[i])
            np.testing.assert_allclose(ov[i], o, rtol=1e-5, atol=1e-5)
            assert np.isclose(rv[i], r, rtol=1e-5, atol=1e-6) and trv[i] == tr
        ended = trv


@pytest.mark.slow
def test_sb3_adapter_runs_ppo_under_monitor_and_normalize(tmp_path):
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    venv = VecNormalize(VecMonitor(CabRideVecEnv(num_envs=8, **SHORT)))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, seed=0, device="cpu")
    model.learn(total_timesteps=8 * 32 * 3)
    assert model.num_timesteps >= 8 * 32 * 3
    assert len(model.ep_info_buffer) > 0  # VecMonitor saw episodes end through the adapter
    raw = CabRideVecEnv(num_envs=2, **SHORT)
    assert raw.env_is_wrapped(gym.Wrapper) == [False, False]
    raw.seed(3)
    raw.reset()
    for _ in range(50):
        obs, rew, done, infos = raw.step(np.zeros((2, 4), np.float32))
    assert done.all() and infos[0]["TimeLimit.truncated"] and infos[0]["terminal_observation"].shape == (29,)
    assert not np.allclose(obs, infos[0]["terminal_observation"])  # the returned obs is the new episode's


def test_sb3_adapter_leaves_jax_its_cores():
    """torch's threads set to one by the adapter (None: left as they are), as python -m train does."""
    import torch

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        CabRideVecEnv(num_envs=1, torch_threads=None, **SHORT)
        assert torch.get_num_threads() == 2
        CabRideVecEnv(num_envs=1, **SHORT)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_sb3_adapter_matches_vector_env():
    a = CabRideVecEnv(num_envs=2, **SHORT)
    a.seed(5)
    obs_a = a.reset()
    b = envs.CabRideVectorEnv(num_envs=2, **SHORT)
    obs_b, _ = b.reset(seed=5)
    np.testing.assert_array_equal(obs_a, obs_b)
    act = np.full((2, 4), 0.3, np.float32)
    for _ in range(10):
        oa, ra, _, _ = a.step(act)
        ob, rb, _, _, _ = b.step(act)
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ra, rb)


def test_bad_actions(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0], np.float32))
    with pytest.raises(ValueError, match="NaN or inf"):
        env.step(np.array([np.inf, 0.0, 0.0, 0.0], np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))
    # out of range is clipped: +5 acts as +1
    e1, e2 = gym.make("CabRide-v0", **SHORT), gym.make("CabRide-v0", **SHORT)
    o1 = rollout(e1, 4, np.full((10, 4), 5.0, np.float32))[0]
    o2 = rollout(e2, 4, np.full((10, 4), 1.0, np.float32))[0]
    np.testing.assert_array_equal(o1, o2)


def test_bad_config_and_options():
    with pytest.raises(TypeError, match="unknown option"):
        gym.make("CabRide-v0", speeds=(1, 2))
    with pytest.raises(ValueError, match="semi-active"):
        gym.make("CabRide-v0", model=_model_without_dampers())
    with pytest.raises(ValueError, match="stroke_penalty must be finite"):
        gym.make("CabRide-v0", stroke_penalty=float("inf"))
    e = gym.make("CabRide-v0", **SHORT)
    with pytest.raises(ValueError, match="outside speed_range"):
        e.reset(options={"speed": 200.0})
    with pytest.raises(ValueError, match="unknown reset option"):
        e.reset(options={"sped": 50.0})
    with pytest.raises(ValueError, match="road class"):
        e.reset(options={"road_class": "Z"})


def _model_without_dampers():
    import tempfile
    from pathlib import Path

    text = Path(envs.__file__).parent.parent.joinpath("vehjax", "presets", "truck48.toml").read_text()
    text = text.replace('semi_active = { axis = "z", min = 200.0, max = 8000.0 }\n', "")
    path = Path(tempfile.mkdtemp()) / "passive_truck.toml"
    path.write_text(text)
    return str(path)


def _unstable_model(tmp_path) -> str:
    """A model that runs away: a body balanced on soft springs 0.5 m below its CG with gravity on
    (roll stiffness minus m g h < 0, an inverted pendulum growing as e^{4 t}); its file's path."""
    text = (
        """
gravity = true
[[body]]
name = "cab"
mass = 1000.0
cg = [0.0, 0.0, 1.0]
inertia = [10.0, 10.0, 10.0]
[[body]]
name = "base"
mass = 100.0
cg = [0.0, 0.0, 0.2]
inertia = [10.0, 10.0, 10.0]
"""
        + "".join(
            f"""
[[mount]]
name = "cab_{n}"
body = "cab"
to = "base"
at = [{x}, {y}, 0.5]
stiffness = [100.0, 100.0, 100.0]
damping = [10.0, 10.0, 50.0]
semi_active = {{ axis = "z", min = 10.0, max = 100.0 }}
"""
            for n, x, y in (("FL", 0.5, 0.5), ("FR", 0.5, -0.5), ("RL", -0.5, 0.5), ("RR", -0.5, -0.5))
        )
        + "".join(
            f"""
[[mount]]
name = "tyre_{n}"
body = "base"
to = "ground"
at = [{x}, {y}, 0.0]
stiffness = [1.0e6, 1.0e6, 1.0e6]
road = "{n}"
"""
            for n, x, y in (("FL", 0.5, 0.5), ("FR", 0.5, -0.5), ("RL", -0.5, 0.5), ("RR", -0.5, -0.5))
        )
        + """
[[point]]
name = "driver_seat"
body = "cab"
at = [0.0, 0.0, 1.0]
"""
    )
    path = tmp_path / "unstable.toml"
    path.write_text(text)
    return str(path)


def test_divergence_is_truncated_never_nan(tmp_path):
    """The unstable model runs away; the episode ends with diverged, finite obs, zero reward."""
    e = gym.make("CabRide-v0", model=_unstable_model(tmp_path), duration=10.0)
    e.reset(seed=0)
    for k in range(1000):  # noqa: B007 (k is read after the loop)
        obs, r, term, trunc, info = e.step(np.zeros(4, np.float32))
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        if trunc:
            break
    assert info["diverged"] and trunc and k < 999 and r == 0.0 and np.all(obs == 0)


def test_a_diverged_episode_passes_no_nan_into_the_gradient(tmp_path):
    """The gradient of an episode's return through a run-away (the unstable model, past its
    divergence) is finite: the diverged state is zeroed before the reward is computed from it, so
    the reward's mask never multiplies an overflow (0 x inf = NaN would make the trainers'
    ``apply_if_finite`` drop the whole batch's update). The return's gradient before the
    divergence is not zero: the mask does not cut it."""
    config = core.CabRideConfig(model=_unstable_model(tmp_path), duration=30.0)  # (long enough to overflow)
    spec, params = core.make(config)
    obs, state = core.reset(spec, params, jax.random.PRNGKey(0), 1e-5, 15.0)

    def episode_return(level):
        out = core.rollout(spec, params, lambda p, o, s, k: (jnp.full(spec.n_dampers, p), s), level, (), obs, state)
        return jnp.sum(out.rewards), out.info.diverged

    (ret, diverged), grad = jax.value_and_grad(episode_return, has_aux=True)(jnp.float32(0.3))
    assert bool(diverged[-1]) and not bool(diverged[0])  # it ran away within the episode
    assert np.isfinite(float(ret)) and np.isfinite(float(grad)) and float(grad) != 0.0


def test_render_returns_documented_frame(env):
    env.reset(seed=1)
    for _ in range(20):
        env.step(env.action_space.sample())
    frame = env.render()
    from envs.render import FRAME_HEIGHT, FRAME_WIDTH

    assert frame.shape == (FRAME_HEIGHT, FRAME_WIDTH, 3) and frame.dtype == np.uint8
    assert frame.std() > 10  # something is drawn


def test_reference_policies_act_on_the_estimated_signals():
    e = gym.make("CabRide-v0", **SHORT)
    obs, _ = e.reset(seed=2)
    for _ in range(30):
        obs, *_ = e.step(np.zeros(4, np.float32))
    sky = ReferencePolicy("skyhook", e, {"c_sky": 4000.0})
    a, state = sky.predict(obs)
    assert a.shape == (4,) and state is None and np.all(np.abs(a) <= 1)
    # skyhook by hand from the observation blocks: v_body = block 4, v_rel = block 3
    v_rel, v_cab = obs[12:16] * core.VEL_SCALE, obs[16:20] * core.VEL_SCALE
    c = np.where(v_cab * v_rel > 0, np.clip(4000.0 * v_cab / v_rel, 200, 8000), 200.0)
    np.testing.assert_allclose(a, 2 * (c - 200) / 7800 - 1, atol=1e-4)
    batch = np.stack([obs, obs])
    assert ReferencePolicy("passive", e).predict(batch)[0].shape == (2, 4)
    with pytest.raises(ValueError, match="unknown reference policy"):
        ReferencePolicy("magic", e)


def test_passive_reward_scale_is_about_minus_one_on_class_c_at_60():
    e = gym.make("CabRide-v0")
    p = ReferencePolicy("passive", e)
    rewards = []
    for seed in range(4):
        obs, _ = e.reset(options={"road_class": "C", "speed": 60.0, "road_seed": 500 + seed})
        total = 0.0
        for _ in range(1000):
            obs, r, _, trunc, info = e.step(p.predict(obs)[0])
            total += r
        rewards.append(total / 1000)
    assert -1.4 < np.mean(rewards) < -0.7, rewards
