"""The causal reference (train.mpc): its road prediction, and never worse than the LQG it plans a residual on."""

import json

import jax.numpy as jnp
import numpy as np

from envs import core, policies
from envs.cabride import make_config
from train import mpc
from train.common import LQG_FITTED, roads_by_seed, run_episodes


def test_predicted_road_holds_the_present_height():
    config = make_config(duration=0.2)
    _, spec, params = core.make_cached(config)
    road = jnp.arange(21.0)[:, None] * jnp.ones((1, spec.n_road))
    _, state = core.reset_with_road(spec, params, road, 10.0)
    got = mpc.predicted_road(spec, state._replace(k=jnp.asarray(5)))
    np.testing.assert_array_equal(got[:, 0], [0, 1, 2, 3, 4, 5] + [5] * 15)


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
