r"""The causal reference: receding-horizon optimisation through the simulator (MPC).

Certainty-equivalent model-predictive control of the damper commands, a residual on a base
controller (the environment's ``action="lqg_residual"``: the LQG with its Kalman filter, so a zero
plan is that controller). Every ``every`` steps, from the simulator's true state at t_k, a plan of
``horizon`` residuals :math:`\delta_{k..k+H-1}` is optimised by Adam (:func:`train.optim.keep_best_adam`;
``iters`` steps of size ``lr``, the gradient through the simulator, the filter and the clips) on the
predicted cost

.. math:: J_k(\delta) = -\frac{1}{H+T}\sum_{j=0}^{H+T-1} r_{k+j}(\delta),

over the plan and ``tail`` = T steps of the base controller after it (the cost the plan leaves
behind: without it a short plan is myopic), on the road as the controller can know it at t_k
(:func:`predicted_road`): the road the truck has driven over, which for a rear tyre reaches a
wheelbase ahead of it (the front tyre on its wheel track has been there), then what the variant's
preview shows of the road ahead of the front tyres (as observed, with its noise; linear between
its points), then held at the last height known (the expectation of a road whose height is a
random walk). The plan starts from the last plan shifted by ``every`` steps (zeros appended), and
the best of its iterates and of the zero plan (the base controller) is kept, so the plan is never
predicted worse than the base controller; its first ``every`` residuals are applied to the true
truck on the true road, and the rest warm-starts the next plan. The true state (with noisy
sensors, their present errors too; the white noise to come is drawn independently, see
:func:`predicting`) of the episode's own truck (on a fleet its payload and mounts, which the
LQG's design and the policies do not know), the road ahead known only as far as the truck's own
wheels and preview have seen it: what a causal controller with a perfect observer, a perfect
model and that information could do, against the bound's full knowledge of the road.

Two settings take that knowledge away, to measure what it is worth (``docs/bench/mpc_information.py``):
``estimated`` plans from the Kalman filter's estimate (:func:`estimated_state`) where the default
plans from the true state, and ``nominal`` predicts with the nominal truck where the default
predicts with the episode's own (the same on a single truck). With both the plan knows what a
policy of the observation knows: the estimate, the preview, the nominal model.

The plan's residuals are unbounded (only the applied sum is clipped, as the environment clips
it), so from any LQG command a plan reaches every damper command, where a policy's action, in
[-1, 1], reaches only as far as ``residual_scale`` (:mod:`envs.core`) takes it; ``bounded``
clips the plan to [-1, 1], a policy's range.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import core
from vehjax import simulate
from vehjax.extras import needs_extra

with needs_extra("train", "the MPC controller needs optax"):
    from . import optim


class MpcSettings(NamedTuple):
    horizon: int = 20  # steps of a plan (0.2 s at 100 Hz)
    tail: int = 80  # steps of the base controller after it in the predicted cost
    every: int = 5  # steps between plans (divides the episode's)
    iters: int = 8  # Adam steps per plan
    lr: float = 0.1  # Adam step (residual action units)
    rear_road: bool = True  # a rear tyre's road ahead known from its front tyre's (False: held, as a front's)
    estimated: bool = False  # plan from the Kalman filter's estimate (estimated_state), not the true state
    nominal: bool = False  # predict with the nominal truck, not the episode's own (a fleet's)
    bounded: bool = False  # the plan's residuals clipped to ±1, a policy's action's range (default: unbounded)


DEFAULT = MpcSettings()
PREDICTION_SEED = 8608  # of the sensors' predicted white noise (independent of the episode's)


def predicted_road(spec: core.EnvSpec, state: core.EnvState, rear_road: bool = True, now=None):
    """The episode's road (road_steps + 1, n_road) as known at step k (``state.k``). At step j a
    tyre is ``(j - k) v dt`` ahead of where it is now. As far as its track's foremost tyre has
    already been (the past, and for a rear tyre a wheelbase ahead), the true road; beyond, a point
    e m ahead of that foremost tyre as the variant previews it (:func:`envs.core.preview`, as observed:
    linear from the height under the tyre now through the previewed points, held beyond the
    farthest), or without a preview the height under it now, held. ``rear_road=False``: every
    tyre its own foremost (a rear tyre's road ahead held at its height now, the front's
    knowledge and preview not carried back a wheelbase). ``now`` (n_road,): the height under
    each tyre as the controller estimates it, the road known no further (the past held at it,
    ``rear_road`` False); the preview, relative to it, as observed."""
    road, k = state.road, state.k
    observed = core.preview(spec, state) if spec.config.preview else None  # (n_front, n_points) m
    if now is not None:
        road, rear_road = jnp.broadcast_to(now, road.shape), False
    lead, gap = spec.leads if rear_road else (np.arange(spec.n_road), np.zeros(spec.n_road))
    ahead = (jnp.arange(road.shape[0]) - k)[:, None] * (state.speed * spec.config.dt)  # (T, 1) m
    now = road[k, lead]  # (n_road,) the height under each channel's foremost tyre now
    points = np.asarray(spec.config.preview, float)
    seen = points > 0  # the height 0 m ahead is known exactly: the road under the tyre
    previewed = np.isin(lead, spec.front)
    if not (seen.any() and previewed.any()):
        return jnp.where(ahead <= gap, road, now)
    rows = np.array([spec.front.index(i) if i in spec.front else 0 for i in lead])
    rise = jnp.where(previewed[:, None], observed[rows][:, seen], 0.0)  # (n_road, n_seen)
    xp = jnp.asarray(np.concatenate([[0.0], points[seen]]), road.dtype)
    fp = now[:, None] + jnp.concatenate([jnp.zeros_like(now)[:, None], rise], axis=1)
    beyond = jax.vmap(jnp.interp, in_axes=(1, None, 0), out_axes=1)(ahead - gap, xp, fp)
    return jnp.where(ahead <= gap, road, beyond)


def estimated_state(spec: core.EnvSpec, params: core.EnvParams, state: core.EnvState) -> core.EnvState:
    r"""The state as the controller's Kalman filter knows it at t_k⁻ (``spec`` an estimating
    environment): its estimate :math:`X_k = [x, u, \dot u, z]` taken for the simulator's state x
    and the road slope under the tyres (u, their road, is :func:`predicted_road`'s ``now``); the
    damper coefficients the filter expects; the accelerations and damper-end rows those give
    (:func:`vehjax.simulate.accelerations` on ``params``' truck); the velocity estimates as the
    sensors read them now; the sensors' errors zero (their expectation: the biases unknown). The
    road and the cost's filter states (functions of the seat's past motion, not of the truck's
    state) are the true state's."""
    X, c = state.estimate
    n, nr, sys = spec.n_dof, spec.n_road, params.sys
    x, u, udot = X[: 2 * n], X[2 * n : 2 * n + nr], X[2 * n + nr : 2 * n + 2 * nr]
    qdd = simulate.accelerations(sys, x, u, udot, c)
    if spec.config.velocity_tau > 0:
        read = core.sensors(spec, params, state)
        v_est = jnp.stack([read.v_body, read.v_to])
    else:
        v_est = state.sim.v_est
    sim = simulate.SimState(x, c, qdd, v_est, udot, params.disc.V @ x, simulate.damper_end_accelerations(sys, qdd))
    state = state._replace(sim=sim)
    if spec.noisy:
        state = state._replace(noise=jax.tree_util.tree_map(jnp.zeros_like, state.noise))
    return state


def predicting(
    spec: core.EnvSpec, state: core.EnvState, rear_road: bool = True, estimated_with: core.EnvParams | None = None
) -> core.EnvState:
    """The state a plan is predicted from: the road of :func:`predicted_road` and, with noisy
    sensors, their future errors drawn from a key of the step alone (the present errors and the
    episode's biases are the true state's; the white noise to come is not known). With
    ``estimated_with`` (the truck the plan predicts with), from :func:`estimated_state` instead
    of the true state: the road ahead from the estimated road under the tyres and the preview, a
    rear tyre's held at it."""
    if estimated_with is None:
        state = state._replace(road=predicted_road(spec, state, rear_road))
    else:
        n, nr = spec.n_dof, spec.n_road
        road = predicted_road(spec, state, False, state.estimate[0][2 * n : 2 * n + nr])
        state = estimated_state(spec, estimated_with, state)._replace(road=road)
    if not spec.noisy:
        return state
    key = jax.random.fold_in(jax.random.PRNGKey(PREDICTION_SEED), state.k)
    return state._replace(noise=state.noise._replace(key=key))


def _steps(spec, params, obs, state, plan):
    def body(carry, a):
        obs, state = carry
        obs, state, r, _, info = core.step(spec, params, state, a)
        return (obs, state), (r, info)

    return jax.lax.scan(body, (obs, state), plan)


def plan_cost(spec, params, obs, state, plan, tail: int, rear_road: bool = True, estimated: bool = False):
    """J_k of the module docstring: the mean cost per step on the predicted road of the plan
    followed by ``tail`` steps of the base controller (a zero residual), predicted with truck
    ``params`` from the true ``state`` or (``estimated``) its Kalman estimate."""
    plan = jnp.concatenate([plan, jnp.zeros((tail, plan.shape[1]), plan.dtype)])
    start = predicting(spec, state, rear_road, params if estimated else None)
    _, (r, _) = _steps(spec, params, obs, start, plan)
    return -jnp.mean(r)


def replan(spec, model, obs, state, start, settings: MpcSettings):
    """The best plan (horizon, n_dampers) of the Adam iterates from ``start`` and the zero plan,
    predicted with truck ``model``."""
    bound = (lambda p: jnp.clip(p, -1.0, 1.0)) if settings.bounded else (lambda p: p)  # noqa: E731
    cost = lambda p: plan_cost(spec, model, obs, state, bound(p), settings.tail, settings.rear_road, settings.estimated)  # noqa: E731
    value_grad = jax.value_and_grad(cost)
    zero = jnp.zeros_like(start)
    optimiser = optim.keep_best_adam(settings.lr)

    def adam(kept, _):
        return optimiser.step(kept, *value_grad(kept.x)), None

    kept, _ = jax.lax.scan(adam, optimiser.init(start, zero, cost(zero)), None, length=settings.iters)
    return bound(optimiser.offer(kept, cost(kept.x)).best_x)


def episode(spec: core.EnvSpec, params: core.EnvParams, obs, state, settings: MpcSettings = DEFAULT, model=None):
    """Pure: one episode from a reset's ``(obs, state)`` under the MPC on truck ``params``, its
    plans predicted with truck ``model`` (default ``params``); ``spec`` an
    ``action="lqg_residual"`` environment. Returns a :class:`envs.core.Rollout` (no policy state)."""
    n, h, every = spec.config.n_steps, settings.horizon, settings.every
    if spec.config.action != "lqg_residual":
        raise ValueError("the MPC plans a residual on the LQG: it needs action='lqg_residual'")
    if n % every or h < every:
        raise ValueError(f"MPC: every={every} must divide the episode's {n} steps and be at most horizon={h}")

    def segment(carry, _):
        obs, state, plan = carry
        plan = replan(spec, params if model is None else model, obs, state, plan, settings)
        (obs, state), (r, info) = _steps(spec, params, obs, state, plan[:every])
        shifted = jnp.concatenate([plan[every:], jnp.zeros_like(plan[:every])])
        return (obs, state, shifted), (r, info)

    start = jnp.zeros((h, spec.n_dampers), jnp.float32)
    (obs, state, _), (r, info) = jax.lax.scan(segment, (obs, state, start), None, length=n // every)
    flat = lambda x: x.reshape((n,) + x.shape[2:])  # noqa: E731
    return core.Rollout(flat(r), jax.tree_util.tree_map(flat, info), obs, state, (), None)


def episodes(spec, params, keys, gd0, speed, settings: MpcSettings = DEFAULT, trucks=None):
    """Pure: :func:`episode` on each road (vmapped; ``trucks`` as :func:`train.common.episodes`;
    ``settings.nominal``: the plans predicted with ``params``' truck)."""

    def one(key, g, s, truck):
        p = params if truck is None else params._replace(**truck)
        obs, state = core.reset(spec, p, key, g, s)
        return episode(spec, p, obs, state, settings, params if settings.nominal else None)

    return jax.vmap(one, in_axes=(0, 0, 0, None if trucks is None else 0))(keys, gd0, speed, trucks)


run_episodes = jax.jit(episodes, static_argnums=(0, 5))
