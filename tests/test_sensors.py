"""CabRide's sensor errors: the accelerometers' white noise against its density (Welch PSD), their
per-episode bias, the stroke sensors' noise and the velocity estimates integrating the measured
accelerations; the Kalman filter told the noise."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from envs import core

DENSITY = 3e-3  # (m/s²)/√Hz
BIAS = 0.1  # m/s²
STROKE = 2e-4  # m
N_EPISODES = 64


@pytest.fixture(scope="module")
def quiet_road_runs():
    """64 episodes of 20 s on a flat road (the truck at rest: what the sensors read is their error)."""
    config = core.CabRideConfig(
        duration=20.0, accel_noise=DENSITY, accel_bias=BIAS, stroke_noise=STROKE, observation="sensors"
    )
    spec, params = core.make(config)

    def one(key):
        road = jnp.zeros((config.n_steps + 1, spec.n_road))
        obs, state = core.reset_with_road(spec, params, road, 20.0, key)

        def body(state, _):
            o = core.sensors(spec, params, state)
            _, state, *_ = core.step(spec, params, state, jnp.zeros(spec.n_dampers))
            return state, (o.a_body, o.a_to, o.d_rel, o.v_rel, o.v_body, state.noise.bias)

        return jax.lax.scan(body, state, None, length=config.n_steps)[1]

    keys = jax.random.split(jax.random.PRNGKey(3), N_EPISODES)
    return config, jax.tree_util.tree_map(np.asarray, jax.jit(jax.vmap(one))(keys))


def test_accelerometer_noise_has_its_density(quiet_road_runs):
    """The one-sided PSD of the cab-end accelerometer's reading about its mean (Welch) is the
    density squared within 10 % over 1-45 Hz; the bias is constant within an episode and its
    r.m.s. over the episodes' 512 sensors is BIAS within 10 %."""
    config, (a_body, a_to, *_, bias) = quiet_road_runs
    x = np.concatenate([a_body, a_to], axis=-1)  # (episodes, T, 2 n)
    f, p = signal.welch(x - x.mean(axis=1, keepdims=True), fs=1 / config.dt, nperseg=256, axis=1)
    band = (f > 1) & (f < 45)
    level = p[:, band].mean()
    assert level == pytest.approx(DENSITY**2, rel=0.10)
    assert np.all(bias == bias[:, :1])
    np.testing.assert_allclose(x.mean(axis=1), bias[:, 0].reshape(N_EPISODES, -1), atol=5 * DENSITY)
    assert np.sqrt(np.mean(bias**2)) == pytest.approx(BIAS, rel=0.10)


def test_stroke_noise_and_its_rate(quiet_road_runs):
    """Stroke readings have STROKE r.m.s. (white: lag-one correlation near 0), their rate the
    readings' difference per step."""
    config, (_, _, d_rel, v_rel, *_) = quiet_road_runs
    assert np.sqrt(np.mean(d_rel**2)) == pytest.approx(STROKE, rel=0.05)
    lag1 = np.mean(d_rel[:, 1:] * d_rel[:, :-1]) / np.mean(d_rel**2)
    assert abs(lag1) < 0.03
    np.testing.assert_allclose(v_rel[:, 1:], np.diff(d_rel, axis=1) / config.dt, rtol=1e-4, atol=1e-6)


def test_velocity_estimate_integrates_the_measured_acceleration(quiet_road_runs):
    """The cab end's velocity estimate is the leaky trapezoidal integral of the accelerometer's
    reading, bias and noise included (at rest the true part is zero)."""
    config, (a_body, _, _, _, v_body, _) = quiet_road_runs
    alpha = np.exp(-config.dt / config.velocity_tau)
    v = np.zeros_like(v_body[:, 0])
    for k in range(1, 200):
        v = alpha * v + config.velocity_tau * (1 - alpha) * 0.5 * (a_body[:, k - 1] + a_body[:, k])
        np.testing.assert_allclose(v_body[:, k], v, atol=1e-6)


def test_noiseless_config_has_no_noise_state():
    spec, params = core.make(core.CabRideConfig(duration=0.1))
    assert not spec.noisy
    _, state = core.reset(spec, params, jax.random.PRNGKey(0), 1e-5, 10.0)
    assert state.noise == ()


def test_kalman_filter_is_told_the_noise():
    """The noise r.m.s. the filter is told follows the density, bias and stroke noise, and on noisy
    sensors (class C, 60 km/h) the filter told it estimates the cab's velocities better than the
    noiseless design's filter does on the same readings."""
    quiet = core.CabRideConfig(observation="estimated", duration=5.0)
    noisy = dataclasses.replace(quiet, accel_noise=DENSITY, accel_bias=BIAS, stroke_noise=STROKE)
    a, d, v = core.kalman_sensor_noise(noisy)
    assert a == pytest.approx(np.sqrt(0.01**2 + DENSITY**2 * 50 + BIAS**2))
    assert d == pytest.approx(np.hypot(1e-4, STROKE))
    assert v == pytest.approx(np.hypot(1e-3, STROKE * np.sqrt(2) / 0.01))
    spec, told = core.make(noisy)
    untold = told._replace(lqg=core.make(quiet)[1].lqg)
    n = spec.n_dof

    def cab_velocity_error(params):
        obs, state = core.reset(spec, params, jax.random.PRNGKey(4), 2.56e-4, 60 * core.KMH)
        run = core.rollout(
            spec, params, lambda p, o, s, k: (jnp.zeros(spec.n_dampers), s), None, None, obs, state, keep_states=True
        )
        x, est = run.states.sim.x, run.states.estimate[0]
        return float(jnp.sqrt(jnp.mean((x[100:, n : n + 6] - est[100:, n : n + 6]) ** 2)))

    err_told, err_untold = cab_velocity_error(told), cab_velocity_error(untold)
    assert err_told < 0.8 * err_untold, (err_told, err_untold)


def test_latency_delays_every_reading_by_one_step():
    """With latency = 1 the observation's sensor blocks at step k + 1 are those of step k without
    it (the same noise, the same actions, the same truck motion), the first step's its own."""
    base = core.CabRideConfig(duration=0.3, accel_noise=DENSITY, accel_bias=BIAS, stroke_noise=STROKE)
    rng = np.random.default_rng(2)
    actions = jnp.asarray(rng.uniform(-1, 1, (30, 4)), jnp.float32)
    out = {}
    for latency in (0, 1):
        spec, params = core.make(dataclasses.replace(base, latency=latency))
        obs, state = core.reset(spec, params, jax.random.PRNGKey(8), 2.56e-4, 20.0)
        seen, rewards = [np.asarray(obs)], []
        step = jax.jit(lambda st, a: core.step(spec, params, st, a))  # noqa: B023 (used in this iteration only)
        for a in actions:
            obs, state, r, _, _ = step(state, a)
            seen.append(np.asarray(obs))
            rewards.append(float(r))
        out[latency] = np.array(seen)[:, : 6 * spec.n_dampers], np.array(rewards)
    (now, r0), (late, r1) = out[0], out[1]
    np.testing.assert_array_equal(r0, r1)  # the truck's motion is the same
    np.testing.assert_allclose(late[0], now[0], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(late[1:], now[:-1], rtol=1e-6, atol=1e-7)
    assert np.abs(now[1:] - now[:-1]).max() > 1e-3  # the readings change from step to step
    with pytest.raises(ValueError, match="latency must be 0 or 1"):
        core.validate(dataclasses.replace(base, latency=2), core.make_cached(core.CabRideConfig())[0])
