"""The reward (the package docstring's) and the training objective :func:`episode_cost`: minus
the mean reward per step over the root of the road's severity."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._config import RewardWeights


def road_severity(road, dt: float):
    """Mean-square road velocity of each episode's road channels, (…, T+1, n_road) -> (…) (m²/s²):
    what drives the ride (ISO 8608 roads: ∝ Gd(n0)·v), so r.m.s. responses scale with its root.
    NumPy or JAX arrays."""
    slope = (road[..., 1:, :] - road[..., :-1, :]) / dt
    return (slope**2).mean(axis=(-2, -1))


def road_scale(road, dt: float):
    """The root of :func:`road_severity` (m/s, floored at 1e-6): the divisor of the training
    objective. The environment's reward weighs a road by its r.m.s.², so class-D roads would
    dominate a plain mean 16:1 over class B at one speed; divided by this root each road counts
    with its r.m.s., as the evaluation's mean r.m.s. weighs them (d rms = d(rms²) / (2 rms))."""
    xp = jnp if isinstance(road, jax.Array) else np
    return xp.sqrt(xp.maximum(road_severity(road, dt), 1e-12))


def episode_road_scale(road, n_steps: int, dt: float):
    """:func:`road_scale` (m/s) of an episode's road (…, ≥ T+1, n_road): of its first T + 1 samples
    (T = ``n_steps``), the episode's own; a preview's look-ahead beyond them is not its road. The
    divisor of :func:`episode_cost` and of every trainer's reward."""
    return road_scale(road[..., : n_steps + 1, :], dt)


def episode_cost(rewards, road, dt: float):
    """The training objective of one episode (or a batch, leading axes): minus the mean reward per
    step (``rewards`` (…, T)) divided by :func:`episode_road_scale` of its road."""
    return -rewards.mean(axis=-1) / episode_road_scale(road, rewards.shape[-1], dt)


def reward(weights: RewardWeights, a_ref, weighted, strokes, limits):
    """The module docstring's reward from the weighted accelerations ``(a_wz, a_wy, roll, pitch)``
    and the semi-active strokes (m) against their ``limits`` (2, n_dampers) [compression, rebound]."""
    az, ay, ar, ap = weighted
    comfort_cost = (az**2 + weights.w_lateral * ay**2 + (weights.w_roll * ar) ** 2 + (weights.w_pitch * ap) ** 2) / (
        a_ref**2
    )
    over = jnp.maximum(jnp.maximum(strokes / limits[1], -strokes / limits[0]) - 1.0, 0.0)
    return -(comfort_cost + weights.stroke_penalty * jnp.sum(over**2))
