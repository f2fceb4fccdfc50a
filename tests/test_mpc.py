"""The causal reference (train.mpc): its road prediction, and never worse than the LQG it plans a residual on."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import core, policies
from envs.cabride import make_config
from train import mpc
from train.common import LQG_FITTED, roads_by_seed, run_episodes


def _ramp(spec, slope, n, speed):
    """Channels (n + 1, n_road) of a road rising ``slope`` per metre, each tyre meeting it at its own x."""
    x = np.asarray(spec.x_tyre)
    s = speed * spec.config.dt * np.arange(n + 1)[:, None] + (x - x.max())[None, :]  # m past the front's start
    return slope * s


def test_predicted_road_knows_what_the_front_tyres_drove_over_then_holds():
    config = make_config(duration=1.0)
    _, spec, params = core.make_cached(config)
    speed, k = 10.0, 30
    road = _ramp(spec, 0.01, spec.road_steps, speed)
    _, state = core.reset_with_road(spec, params, road, speed)
    got = np.asarray(mpc.predicted_road(spec, state._replace(k=jnp.asarray(k))))
    known = k + int(np.floor(spec.wheelbase / (speed * config.dt) + 1e-6))  # the rear tyres' known steps
    front, rear = list(spec.front), [i for i in range(spec.n_road) if i not in spec.front]
    assert rear and 20 < known - k < 60
    np.testing.assert_allclose(got[: k + 1], road[: k + 1], atol=1e-6)  # the past
    np.testing.assert_allclose(
        got[k + 1 :, front], np.broadcast_to(road[k, front], got[k + 1 :, front].shape), atol=1e-6
    )
    np.testing.assert_allclose(got[: known + 1, rear], road[: known + 1, rear], atol=1e-6)  # a wheelbase ahead
    # beyond it, the height under the front tyre on the same track now (y's sign: left, right)
    for i in rear:
        lead = next(j for j in front if np.sign(spec.y_tyre[j]) == np.sign(spec.y_tyre[i]))
        np.testing.assert_allclose(got[known + 1 :, i], road[k, lead], atol=1e-6)
    held = np.asarray(mpc.predicted_road(spec, state._replace(k=jnp.asarray(k)), rear_road=False))
    np.testing.assert_allclose(held[k + 1 :], np.broadcast_to(road[k], held[k + 1 :].shape), atol=1e-6)  # each its own


def test_predicted_road_reads_the_preview():
    points = (0.5, 1.0, 2.0, 4.0)
    config = make_config(duration=1.0, preview=points, speed_range=(30.0, 60.0))
    _, spec, params = core.make_cached(config)
    speed, k = 10.0, 30
    road = _ramp(spec, 0.01, spec.road_steps, speed)  # linear: the preview's interpolation is exact on it
    _, state = core.reset_with_road(spec, params, road, speed)
    got = np.asarray(mpc.predicted_road(spec, state._replace(k=jnp.asarray(k))))
    step = speed * config.dt
    seen = k + int(np.floor((spec.wheelbase + max(points)) / step + 1e-6))  # the rear tyres reach the farthest point
    rear = [i for i in range(spec.n_road) if i not in spec.front]
    front_seen = k + int(np.floor(max(points) / step + 1e-6))
    np.testing.assert_allclose(
        got[: front_seen + 1, list(spec.front)], road[: front_seen + 1, list(spec.front)], atol=1e-5
    )
    np.testing.assert_allclose(got[: seen + 1, rear], road[: seen + 1, rear], atol=1e-5)
    far = road[k, list(spec.front)] + 0.01 * max(points)  # held at the farthest previewed height
    np.testing.assert_allclose(
        got[front_seen + 1 :, list(spec.front)],
        np.broadcast_to(far, got[front_seen + 1 :, list(spec.front)].shape),
        atol=1e-5,
    )
    assert np.all(np.abs(got[seen + 1 :, rear] - 0.01 * (k * step + max(points))) < 1e-5)


def test_the_plan_does_not_know_the_sensors_future_noise():
    config = make_config(duration=0.5, accel_noise=1e-3, stroke_noise=1e-4)
    _, spec, params = core.make_cached(config)
    road = _ramp(spec, 0.01, spec.road_steps, 10.0)
    _, state = core.reset_with_road(spec, params, road, 10.0, jax.random.PRNGKey(3))
    other = state._replace(noise=state.noise._replace(key=jax.random.PRNGKey(4)))  # another future, the same present
    a, b = (mpc.predicting(spec, s) for s in (state, other))
    np.testing.assert_array_equal(a.noise.key, b.noise.key)
    assert not np.array_equal(np.asarray(a.noise.key), np.asarray(state.noise.key))


def _exact_estimate(spec, state):
    """The state with its Kalman estimate replaced by the truth: [x, u, u̇, z] and the coefficients."""
    X, _ = state.estimate
    truth = jnp.concatenate([state.sim.x, state.road[state.k], state.sim.udot, state.filt[0].reshape(-1)])
    assert truth.shape == X.shape
    return state._replace(estimate=(truth.astype(X.dtype), state.sim.c))


def test_a_plan_from_an_exact_estimate_starts_from_the_true_state():
    config = make_config(
        duration=1.0,
        observation="estimated",
        action="lqg_residual",
        accel_noise=1e-3,
        accel_bias=0.02,
        stroke_noise=1e-4,
    )
    _, spec, params = core.make_cached(config)
    roads = roads_by_seed(config, [1005])
    obs, state = core.reset(spec, params, roads.keys[0], roads.gd0[0], roads.speed[0])
    step = jax.jit(lambda s, a: core.step(spec, params, s, a)[:2])
    for _ in range(37):
        obs, state = step(state, jnp.zeros(spec.n_dampers))
    exact = _exact_estimate(spec, state)
    planned = mpc.estimated_state(spec, params, exact)
    got = planned.sim
    for field in ("x", "c", "udot"):
        np.testing.assert_array_equal(getattr(got, field), getattr(state.sim, field))
    # the rows the simulator carries, recomputed from x, u, u̇, c (float32: the tyres' stiff terms round)
    for field in ("qdd", "vx", "a_end"):
        want = np.asarray(getattr(state.sim, field))
        np.testing.assert_allclose(getattr(got, field), want, rtol=0, atol=1e-3 * np.max(np.abs(want)))
    read, known = core.sensors(spec, params, state), core.sensors(spec, params, planned)
    # the velocities as the sensors read them now; the errors to come from zero (biases unknown)
    np.testing.assert_allclose(np.stack([known.v_body, known.v_to]), np.stack([read.v_body, read.v_to]), atol=1e-7)
    assert np.any(np.asarray(state.noise.bias) != 0)
    assert all(np.all(np.asarray(leaf) == 0) for leaf in jax.tree_util.tree_leaves(planned.noise._replace(key=0)))
    # an estimate off the truth: the plan starts from it, its road held at the estimated road now
    X = exact.estimate[0].at[0].add(0.01).at[2 * spec.n_dof].add(0.01)
    off = mpc.predicting(spec, exact._replace(estimate=(X, exact.estimate[1])), estimated_with=params)
    np.testing.assert_allclose(off.sim.x, state.sim.x.at[0].add(0.01), atol=1e-7)
    road = np.asarray(off.road)
    want = np.asarray(state.road[state.k]).copy()
    want[0] += 0.01
    np.testing.assert_allclose(road, np.broadcast_to(want, road.shape), atol=1e-7)


def test_a_plan_from_the_estimate_reads_the_preview_from_the_estimated_road():
    points = (0.5, 1.0, 2.0, 4.0)
    config = make_config(duration=1.0, preview=points, observation="estimated", action="lqg_residual")
    _, spec, params = core.make_cached(config)
    speed, k = 10.0, 30
    road = _ramp(spec, 0.01, spec.road_steps, speed)
    _, state = core.reset_with_road(spec, params, road, speed)
    state = _exact_estimate(spec, state._replace(k=jnp.asarray(k)))
    lift = 0.02  # the estimate's road under the tyres, off the truth by 2 cm
    state = state._replace(
        estimate=(state.estimate[0].at[2 * spec.n_dof : 2 * spec.n_dof + spec.n_road].add(lift),) + state.estimate[1:]
    )
    got = np.asarray(mpc.predicting(spec, state, estimated_with=params).road)
    front = list(spec.front)
    rear = [i for i in range(spec.n_road) if i not in front]
    front_seen = k + int(np.floor(max(points) / (speed * config.dt) + 1e-6))
    np.testing.assert_allclose(got[k : front_seen + 1, front], road[k : front_seen + 1, front] + lift, atol=1e-5)
    np.testing.assert_allclose(
        got[: k + 1, front], np.broadcast_to(road[k, front] + lift, (k + 1, len(front))), atol=1e-5
    )
    np.testing.assert_allclose(got[:, rear], np.broadcast_to(road[k, rear] + lift, got[:, rear].shape), atol=1e-5)


@pytest.mark.slow
def test_mpc_is_never_worse_than_the_lqg_it_starts_from():
    weights = tuple(json.loads(LQG_FITTED.read_text())["lqg_weights"])
    config = make_config(
        duration=1.0, observation="estimated", action="lqg_residual", lqg_gain=str(LQG_FITTED), lqg_weights=weights
    )
    _, spec, params = core.make_cached(config)
    roads = roads_by_seed(config, [1001, 1005])  # classes C and D, 40 and 60 km/h
    base = run_episodes(spec, params, policies.zero(spec), (), (), roads.keys, roads.gd0, roads.speed)
    settings = mpc.MpcSettings(horizon=10, tail=30, every=5, iters=4, lr=0.1)
    out = mpc.run_episodes(spec, params, roads.keys, roads.gd0, roads.speed, settings)
    cost = lambda r: np.asarray(core.episode_cost(r.rewards, r.state.road, config.dt))  # noqa: E731
    assert np.all(cost(out) <= cost(base))
    assert np.all(cost(out) < 0.99 * cost(base))  # and it does something: at least 1 % better on each
    assert not np.allclose(np.asarray(out.info.action), np.asarray(base.info.action))


def test_a_bounded_plan_keeps_to_a_policys_range(linear_truck48):
    """``MpcSettings.bounded``: the plan is clipped to [-1, 1] (a policy's residual), where the
    unbounded plan from the same state goes beyond it, and it is still never predicted worse than
    the zero plan (the LQG). (Truck48 without its stops: the plan's bounds are the subject.)"""
    # an LQG that hardly asks for force commands nearly the softest damping, so that a plan reaching
    # firmer dampers needs a residual beyond +1 (where the bound and the free plan part)
    config = make_config(
        model=linear_truck48, duration=0.5, observation="estimated", action="lqg_residual", lqg_weights=(0.3, 1e4)
    )
    _, spec, params = core.make_cached(config)
    roads = roads_by_seed(config, [1005])  # class D
    obs, state = core.reset(spec, params, roads.keys[0], roads.gd0[0], roads.speed[0])
    step = jax.jit(lambda s, a: core.step(spec, params, s, a))
    for _ in range(20):
        obs, state, *_ = step(state, jnp.zeros(spec.n_dampers))
    settings = mpc.MpcSettings(horizon=5, tail=5, every=5, iters=8, lr=0.4)
    start = jnp.zeros((settings.horizon, spec.n_dampers))
    replan = jax.jit(mpc.replan, static_argnums=(0, 5))
    free = np.asarray(replan(spec, params, obs, state, start, settings))
    bounded = replan(spec, params, obs, state, start, settings._replace(bounded=True))
    assert np.abs(free).max() > 1.0 and float(jnp.abs(bounded).max()) <= 1.0
    # optimised inside the bound, not the free plan clipped afterwards
    assert not np.allclose(np.asarray(bounded), np.clip(free, -1.0, 1.0), atol=1e-3)
    cost = jax.jit(lambda p: mpc.plan_cost(spec, params, obs, state, p, settings.tail))
    assert float(cost(bounded)) <= float(cost(start))
