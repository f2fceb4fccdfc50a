"""CabRide's road preview: the block equals the road each front tyre meets distance / speed later."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core

POINTS = (0.0, 2.0, 3.1, 5.0, 10.0)  # m; at 20 m/s and 0.01 s: 0, 10, 15.5, 25 and 50 steps ahead
SPEED = 20.0  # m/s


@pytest.fixture(scope="module")
def previewed():
    config = core.CabRideConfig(duration=2.0, preview=POINTS)
    spec, params = core.make(config)
    obs, state = core.reset(spec, params, jax.random.PRNGKey(9), 2.56e-4, SPEED)
    run = core.rollout(
        spec, params, lambda p, o, s, k: (jnp.zeros(spec.n_dampers), s), None, None, obs, state, keep_states=True
    )
    return spec, params, state, run


def test_preview_is_the_road_the_front_tyre_meets_later(previewed):
    """At step k, point d, each front channel: road[k + d / (v dt)] - road[k] (linear between
    samples for 3.1 m: the simulator's hold), in the observation's last block / ROAD_SCALE, up to
    the episode's last step (the road holds the look-ahead of the lowest speed)."""
    spec, params, state0, run = previewed
    road = np.asarray(state0.road, np.float64)
    assert spec.front == (0, 1) and road.shape[0] == spec.road_steps + 1
    assert spec.road_steps >= spec.config.n_steps + max(POINTS) / (spec.config.speed_range[0] * core.KMH * 0.01)
    assert np.abs(road[100:, :2]).max() > 1e-3  # a real road, not the fade-in's level start
    for k in (0, 1, 57, 150, spec.config.n_steps - 1):
        state = state0 if k == 0 else jax.tree_util.tree_map(lambda a, k=k: a[k - 1], run.states)
        assert int(state.k) == k
        obs = np.asarray(core.observation(spec, params, state), np.float64)
        got = obs[-spec.preview_size :].reshape(2, len(POINTS)) * core.ROAD_SCALE
        for j, d in enumerate(POINTS):
            m = d / (SPEED * 0.01)
            i, f = int(np.floor(m + 1e-9)), m - np.floor(m + 1e-9)
            want = road[k + i, :2] * (1 - f) + road[k + i + 1, :2] * f - road[k, :2]
            np.testing.assert_allclose(got[:, j], want, atol=3e-6, err_msg=f"step {k}, {d} m")


def test_preview_noise_and_bad_points():
    config = core.CabRideConfig(duration=0.5, preview=(0.0, 5.0), preview_noise=0.002)
    spec, params = core.make(config)
    _, state = core.reset(spec, params, jax.random.PRNGKey(1), 2.56e-4, SPEED)
    clean = dataclasses.replace(spec, config=dataclasses.replace(spec.config, preview_noise=0.0))
    assert spec.noisy and not clean.noisy
    err = np.asarray(core.preview(spec, state)) - np.asarray(core.preview(clean, state._replace(noise=())))
    assert 0 < np.abs(err).max() < 0.01
    np.testing.assert_array_equal(err, np.asarray(state.noise.preview))
    for bad in ((5.0, 2.0), (-1.0,), (float("nan"),)):
        with pytest.raises(ValueError, match="preview must be increasing distances"):
            core.validate(dataclasses.replace(config, preview=bad), core.make_cached(core.CabRideConfig())[0])


def test_preview_slopes_are_the_roads_coming_slopes():
    """With a point every step (0.2 m at 20 m/s), the preview controller's slopes of the coming
    steps are the road's: the front tyres' from the preview, the rear tyres' (the same side's
    front road 4.2 m = 21 steps later) from it or from the front slopes already passed, 0 beyond
    what the preview reaches."""
    from envs import policies

    points = tuple(np.round(np.arange(1, 51) * 0.2, 6))
    config = core.CabRideConfig(duration=2.0, preview=points)
    spec, params = core.make(config)
    obs, state = core.reset(spec, params, jax.random.PRNGKey(4), 2.56e-4, SPEED)
    k = 120
    road = np.asarray(state.road, np.float64)
    state = state._replace(k=jnp.asarray(k, jnp.int32))
    obs = core.observation(spec, params, state)
    slope = np.diff(road, axis=0) / 0.01  # slope[i]: over step i
    memory = spec.preview_memory
    past = jnp.asarray(slope[k - 1 : k - 1 - memory : -1, :2], jnp.float32)  # newest first
    slopes, now = policies.preview_slopes(spec, obs, past)
    slopes = np.asarray(slopes)
    np.testing.assert_allclose(np.asarray(now), slope[k, :2], atol=1e-3)
    np.testing.assert_allclose(slopes[:49, :2], slope[k : k + 49, :2], atol=1e-3)  # the front tyres
    np.testing.assert_allclose(slopes[:70, 2:], slope[k : k + 70, 2:], atol=1e-3)  # the rear: 21 steps more
    assert np.all(slopes[50:, :2] == 0) and np.all(slopes[71:, 2:] == 0)
    assert np.abs(slope[k : k + 70]).max() > 0.05  # a road that moves


def test_each_road_channel_leads_to_the_foremost_tyre_on_its_wheel_track():
    """``EnvSpec.leads`` on a three-axle layout with a centre channel behind: a tyre's road is the
    one its own track's foremost tyre drove over (x_lead - x) m earlier; the centre track, with no
    tyre ahead on it, leads to itself (the left and right tracks' fronts are not its road)."""
    from types import SimpleNamespace

    layout = SimpleNamespace(
        x_tyre=(4.0, 4.0, 0.0, 0.0, -1.4, -1.4, -3.0),
        y_tyre=(1.0, -1.0, 1.0, -1.0, 0.9, -0.9, 0.0),
    )
    lead, gap = core.EnvSpec.leads.fget(layout)
    np.testing.assert_array_equal(lead, [0, 1, 0, 1, 0, 1, 6])
    np.testing.assert_allclose(gap, [0.0, 0.0, 4.0, 4.0, 5.4, 5.4, 0.0])
