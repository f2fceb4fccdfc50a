"""The damper map (an action in [-1, 1] to a damping coefficient and back) and the built-in
action kinds: ``damping`` (the action itself) and the residuals that add the agent's action to
the LQG's or the preview LQ controller's command."""

from __future__ import annotations

import jax.numpy as jnp

from vehjax import control

from ._kinds import register_action
from ._sensors import preview, road_ahead_slopes, sensors
from ._spec import EnvParams


def action_to_damping(params: EnvParams, action):
    """``c = c_min + (a + 1)/2 (c_max - c_min)`` (N s/m) for a clipped to [-1, 1]."""
    a = jnp.clip(action, -1.0, 1.0)
    return params.sys.c_min + 0.5 * (a + 1.0) * (params.sys.c_max - params.sys.c_min)


def damping_to_action(params: EnvParams, c):
    """The inverse map, for reference controllers that compute a damping coefficient."""
    return jnp.clip(2.0 * (c - params.sys.c_min) / (params.sys.c_max - params.sys.c_min) - 1.0, -1.0, 1.0)


def _lqg_residual(spec, params, state, action):
    """The agent's action added to the clipped-optimal LQG command from the current estimate."""
    command = control.lqg_command(params.lqg, sensors(spec, params, state), state.estimate[0])
    return damping_to_action(params, command) + spec.config.residual_scale * action


def preview_slopes(spec, state):
    """The preview LQ controller's road slopes to come (:func:`road_ahead_slopes`) and this
    step's front slopes, from the preview as observed and the front slopes passed."""
    return road_ahead_slopes(spec, preview(spec, state), state.speed, state.preview_past)


def _lqg_preview_residual(spec, params, state, action):
    """The agent's action added to the preview LQ controller's command from the current estimate
    and the road ahead as previewed (:func:`envs.policies.lqg_preview`'s law, its gains
    ``params.lqg``'s ``K`` and ``Kw``)."""
    slopes, _ = preview_slopes(spec, state)
    command = control.lqg_command(params.lqg, sensors(spec, params, state), state.estimate[0], slopes)
    return damping_to_action(params, command) + spec.config.residual_scale * action


register_action("damping", lambda spec, params, state, action: action)
register_action("lqg_residual", _lqg_residual, estimated=True)
register_action("lqg_preview_residual", _lqg_preview_residual, estimated=True, preview=True)
