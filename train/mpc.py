r"""The causal reference: receding-horizon optimisation through the simulator (MPC).

Certainty-equivalent model-predictive control of the damper commands, a residual on a base
controller (the environment's ``action="lqg_residual"``: the LQG with its Kalman filter, so a zero
plan is that controller). Every ``every`` steps, from the simulator's true state at t_k, a plan of
``horizon`` residuals :math:`\delta_{k..k+H-1}` is optimised by Adam (``iters`` steps of size
``lr``, the gradient through the simulator, the filter and the clips) on the predicted cost

.. math:: J_k(\delta) = -\frac{1}{H+T}\sum_{j=0}^{H+T-1} r_{k+j}(\delta),

over the plan and ``tail`` = T steps of the base controller after it (the cost the plan leaves
behind: without it a short plan is myopic), on the road as the controller can know it: the road
already driven over, then held at its present height (the expectation of a road whose height is a
random walk; the rear tyres' road a wheelbase behind the front's is not used, nor any preview). The
plan starts from the last plan shifted by ``every`` steps (zeros appended), and the best of its
iterates and of the zero plan (the base controller) is kept, so the plan is never predicted worse
than the base controller; its first ``every`` residuals are applied to the true truck on the true
road, and the rest warm-starts the next plan. The true state, unknown road: what a causal controller
with a perfect observer could do, against the bound's full knowledge of the road.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import core


class MpcSettings(NamedTuple):
    horizon: int = 20  # steps of a plan (0.2 s at 100 Hz)
    tail: int = 80  # steps of the base controller after it in the predicted cost
    every: int = 5  # steps between plans (divides the episode's)
    iters: int = 8  # Adam steps per plan
    lr: float = 0.1  # Adam step (residual action units)


DEFAULT = MpcSettings()


def predicted_road(spec: core.EnvSpec, state: core.EnvState):
    """The episode's road as known at step k: the samples up to k, then held at the k-th."""
    road = state.road
    known = jnp.arange(road.shape[0]) <= state.k
    return jnp.where(known[:, None], road, road[state.k][None, :])


def _steps(spec, params, obs, state, plan):
    def body(carry, a):
        obs, state = carry
        obs, state, r, _, info = core.step(spec, params, state, a)
        return (obs, state), (r, info)

    return jax.lax.scan(body, (obs, state), plan)


def plan_cost(spec, params, obs, state, plan, tail: int):
    """J_k of the module docstring: the mean cost per step on the predicted road of the plan
    followed by ``tail`` steps of the base controller (a zero residual)."""
    plan = jnp.concatenate([plan, jnp.zeros((tail, plan.shape[1]), plan.dtype)])
    _, (r, _) = _steps(spec, params, obs, state._replace(road=predicted_road(spec, state)), plan)
    return -jnp.mean(r)


def replan(spec, params, obs, state, start, settings: MpcSettings):
    """The best plan (horizon, n_dampers) of the Adam iterates from ``start`` and the zero plan."""
    cost = lambda p: plan_cost(spec, params, obs, state, p, settings.tail)  # noqa: E731
    value_grad = jax.value_and_grad(cost)
    zero = jnp.zeros_like(start)

    def adam(carry, i):
        p, m, v, best_p, best_c = carry
        c, g = value_grad(p)
        better = c < best_c
        best_p, best_c = jnp.where(better, p, best_p), jnp.where(better, c, best_c)
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        t = i + 1.0
        p = p - settings.lr * (m / (1 - 0.9**t)) / (jnp.sqrt(v / (1 - 0.999**t)) + 1e-8)
        return (p, m, v, best_p, best_c), None

    c0 = cost(zero)
    carry = (start, zero, zero, zero, c0)
    (p, _, _, best_p, best_c), _ = jax.lax.scan(adam, carry, jnp.arange(settings.iters, dtype=jnp.float32))
    c_last = cost(p)
    return jnp.where(c_last < best_c, p, best_p)


def episode(spec: core.EnvSpec, params: core.EnvParams, obs, state, settings: MpcSettings = DEFAULT):
    """Pure: one episode from a reset's ``(obs, state)`` under the MPC; ``spec`` an
    ``action="lqg_residual"`` environment. Returns a :class:`envs.core.Rollout` (no policy state)."""
    n, h, every = spec.config.n_steps, settings.horizon, settings.every
    if spec.config.action != "lqg_residual":
        raise ValueError("the MPC plans a residual on the LQG: it needs action='lqg_residual'")
    if n % every or h < every:
        raise ValueError(f"MPC: every={every} must divide the episode's {n} steps and be at most horizon={h}")

    def segment(carry, _):
        obs, state, plan = carry
        plan = replan(spec, params, obs, state, plan, settings)
        (obs, state), (r, info) = _steps(spec, params, obs, state, plan[:every])
        shifted = jnp.concatenate([plan[every:], jnp.zeros_like(plan[:every])])
        return (obs, state, shifted), (r, info)

    start = jnp.zeros((h, spec.n_dampers), jnp.float32)
    (obs, state, _), (r, info) = jax.lax.scan(segment, (obs, state, start), None, length=n // every)
    flat = lambda x: x.reshape((n,) + x.shape[2:])  # noqa: E731
    return core.Rollout(flat(r), jax.tree_util.tree_map(flat, info), obs, state, (), None)


def episodes(spec, params, keys, gd0, speed, settings: MpcSettings = DEFAULT, trucks=None):
    """Pure: :func:`episode` on each road (vmapped; ``trucks`` as :func:`train.common.episodes`)."""

    def one(key, g, s, truck):
        p = params if truck is None else params._replace(**truck)
        obs, state = core.reset(spec, p, key, g, s)
        return episode(spec, p, obs, state, settings)

    return jax.vmap(one, in_axes=(0, 0, 0, None if trucks is None else 0))(keys, gd0, speed, trucks)


run_episodes = jax.jit(episodes, static_argnums=(0, 5))
