"""Observation and action kinds registered from outside the environment's package: a kind defined
here, in the test file alone, makes an environment that steps (envs.core's registries)."""

from pathlib import Path

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs  # noqa: F401  (registers CabRide-v0)
from envs import core

RIDE12 = str(Path(__file__).parent / "data" / "ride12.toml")  # the tests' small CabRide model


def _stroke_and_speed_blocks(spec, params, state):
    """The true strokes (m / stroke_limit) and the cab's vertical velocity: a kind of this file."""
    n = spec.n_dof
    stroke = params.sys.b @ state.sim.x[:n]
    return [stroke / spec.config.stroke_limit, state.sim.x[n + 6 + 2 : n + 6 + 3] / core.VEL_SCALE]


def _halved(spec, params, state, action):
    return 0.5 * action


core.register_observation("test_kinds_strokes", lambda spec: spec.n_dampers + 1, _stroke_and_speed_blocks)
core.register_action("test_kinds_halved", _halved)


def test_a_registered_observation_and_action_kind_step_an_env():
    kinds = dict(observation="test_kinds_strokes", action="test_kinds_halved")
    env = gym.make("CabRide-v0", model=RIDE12, **kinds, duration=0.2, history=1)
    spec, params = env.unwrapped.core_spec, env.unwrapped.params
    n, m = spec.n_dof, spec.n_dampers
    frame = m + 1
    assert env.observation_space.shape == (2 * frame + m + 1,)  # blocks, previous action, speed, history
    obs, _ = env.reset(seed=0, options={"road_class": "D", "speed": 80.0, "road_seed": 1})
    assert np.allclose(obs[:frame], 0.0)  # at rest
    action = np.array([1.0, -1.0, 0.5, 0.0], np.float32)
    for _ in range(10):
        before = jax.tree_util.tree_map(np.array, env.unwrapped.state)  # (the step donates its state)
        obs, reward, terminated, truncated, info = env.step(action)
        assert np.isfinite(reward) and not terminated and not truncated
    state = env.unwrapped.state
    stroke = np.asarray(params.sys.b @ state.sim.x[:n])
    np.testing.assert_allclose(obs[:m] * spec.config.stroke_limit, stroke, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(obs[m], np.asarray(state.sim.x[n + 8]) / core.VEL_SCALE, rtol=1e-5, atol=1e-9)
    # the previous action is the one applied; the history block holds the previous step's signals
    np.testing.assert_array_equal(obs[frame : frame + m], 0.5 * action)
    previous = np.asarray(core.signals(spec, params, before))
    np.testing.assert_allclose(obs[frame + m + 1 :], previous, rtol=1e-6, atol=1e-9)
    assert np.abs(stroke).max() > 1e-5  # the road moved the cab


def test_a_kind_name_is_registered_once_and_an_unknown_kind_is_named():
    with pytest.raises(ValueError, match="observation kind 'sensors' is registered already"):
        core.register_observation("sensors", lambda spec: 1, lambda spec, params, state: [jnp.zeros(1)])
    with pytest.raises(ValueError, match="action kind 'test_kinds_halved' is registered already"):
        core.register_action("test_kinds_halved", _halved)
    with pytest.raises(ValueError, match="observation must be one of .*'test_kinds_strokes'"):
        core.make(core.CabRideConfig(model=RIDE12, observation="nope"))
