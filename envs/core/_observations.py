"""The built-in observation kinds (the package docstring's sensor table, ``full``,
``privileged`` and ``estimated``) and the observation vector (:func:`observation`): a kind's
signal blocks, the previous action, the speed, the history and the preview."""

from __future__ import annotations

import jax.numpy as jnp

from ._config import ACC_SCALE, OBS_BOUND, ROAD_SCALE, SPEED_SCALE, VEL_SCALE
from ._kinds import OBSERVATIONS, register_observation
from ._sensors import preview, sensors
from ._spec import EnvParams, EnvSpec, EnvState


def _sensor_blocks(spec, params, state):
    o = sensors(spec, params, state)
    return [
        o.a_body / ACC_SCALE,
        o.a_to / ACC_SCALE,
        o.d_rel / spec.config.stroke_limit,
        o.v_rel / VEL_SCALE,
        o.v_body / VEL_SCALE,
        o.v_to / VEL_SCALE,
    ]


def _encode_full(spec, params, state):
    n = spec.n_dof
    return [state.sim.x[:n] / 0.05, state.sim.x[n:] / VEL_SCALE]


def _encode_privileged(spec, params, state):
    x, n = state.sim.x, spec.n_dof
    return _sensor_blocks(spec, params, state) + [
        x[:n] / 0.05,
        x[n:] / VEL_SCALE,
        state.road[state.k] / ROAD_SCALE,
        state.sim.udot / VEL_SCALE,
        state.filt[0].reshape(-1),
    ]


def _encode_estimated(spec, params, state):  # the privileged quantities, as the Kalman filter estimates them
    X, n, nr = state.estimate[0], spec.n_dof, spec.n_road
    return _sensor_blocks(spec, params, state) + [
        X[:n] / 0.05,
        X[n : 2 * n] / VEL_SCALE,
        X[2 * n : 2 * n + nr] / ROAD_SCALE,
        X[2 * n + nr : 2 * n + 2 * nr] / VEL_SCALE,
        X[2 * n + 2 * nr :],
    ]


def _everything(spec):
    return 6 * spec.n_dampers + 2 * spec.n_dof + 2 * spec.n_road + spec.n_filter_states


register_observation("sensors", lambda spec: 6 * spec.n_dampers, _sensor_blocks)
register_observation("full", lambda spec: 2 * spec.n_dof, _encode_full)
register_observation("privileged", _everything, _encode_privileged)
register_observation("estimated", _everything, _encode_estimated, estimated=True)


def signals(spec: EnvSpec, params: EnvParams, state: EnvState):
    """The signal blocks of the observation (``frame_size``,), scaled, before clipping."""
    return jnp.concatenate(OBSERVATIONS[spec.config.observation].encode(spec, params, state))


def observation(spec: EnvSpec, params: EnvParams, state: EnvState):
    """The observation vector (float32) of the module docstring."""
    speed = jnp.reshape(state.speed / SPEED_SCALE, (1,))
    blocks = [signals(spec, params, state), state.last_action, speed, state.history.reshape(-1)]
    if spec.config.preview:
        blocks.append(preview(spec, state).reshape(-1) / ROAD_SCALE)
    obs = jnp.concatenate(blocks)
    return jnp.clip(jnp.where(state.diverged, 0.0, obs), -OBS_BOUND, OBS_BOUND).astype(jnp.float32)
