"""The episode: :func:`reset` (on an ISO 8608 road) or :func:`reset_with_road` (on given road
channels), :func:`step`, and :func:`rollout`, the scan of the step under a policy."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vehjax import bumpstop, comfort
from vehjax.simulate import initial_state, stop_forces
from vehjax.simulate import step as sim_step

from ._actions import action_to_damping, damping_to_action, preview_slopes
from ._config import DIVERGED
from ._estimator import estimate_init, estimate_update
from ._kinds import ACTIONS
from ._objective import reward
from ._observations import observation, signals
from ._roads import road_channels
from ._sensors import noise_init, noise_step, reading
from ._spec import EnvParams, EnvSpec, EnvState, sim_config


def reset(spec: EnvSpec, params: EnvParams, key, gd0, speed):
    """Pure: a new episode on the road of its draw (road ``key``, Gd(n0) = ``gd0`` m³ of its class,
    ``speed`` m/s) by the config's road spec (:func:`road_channels`: ISO 8608 by default), from
    rest. Returns ``(obs, state)``."""
    road = road_channels(spec, params, key, gd0, speed)
    return reset_with_road(spec, params, road, speed, jax.random.fold_in(key, 1))


def reset_with_road(spec: EnvSpec, params: EnvParams, road, speed, noise_key=None):
    """Pure: a new episode on given road channels (n_steps + 1, n_road) (m, starting at 0) at
    ``speed`` (m/s), e.g. a deterministic bump; ``noise_key`` (default ``PRNGKey(0)``) draws the
    sensors' errors where the config has them. A road shorter than ``spec.road_steps + 1`` (the
    preview's look-ahead) is extended holding its last sample. Returns ``(obs, state)``."""
    road = jnp.asarray(road, jnp.float32)
    if road.shape[0] < spec.road_steps + 1:
        road = jnp.concatenate([road, jnp.repeat(road[-1:], spec.road_steps + 1 - road.shape[0], axis=0)])
    sys = params.sys
    wk, wd, we = params.filters
    state = EnvState(
        sim=initial_state(sys),
        road=road,
        speed=jnp.asarray(speed, jnp.float32),
        k=jnp.zeros((), jnp.int32),
        filt=tuple(comfort.filter_init(f, (), jnp.float32) for f in (wk, wd, we, we)),
        last_action=damping_to_action(params, sys.c_nom),
        sum_aw2=jnp.zeros((), jnp.float32),
        diverged=jnp.zeros((), bool),
        history=jnp.zeros((spec.config.history, spec.frame_size), jnp.float32),
        estimate=(),
        contact_steps=jnp.zeros(sys.bs.shape[0], jnp.int32),
        peak_stop_force=jnp.zeros(sys.bs.shape[0], jnp.float32),
    )
    if spec.noisy:
        key = jax.random.PRNGKey(0) if noise_key is None else noise_key
        state = state._replace(noise=noise_init(spec, key))
    if spec.config.latency:
        state = state._replace(delayed=reading(spec, params, state))
    if spec.estimates:
        state = state._replace(estimate=estimate_init(spec, params, state))
    if ACTIONS[spec.config.action].preview:
        state = state._replace(preview_past=jnp.zeros((spec.preview_memory, len(spec.front)), jnp.float32))
    return observation(spec, params, state), state


class StepInfo(NamedTuple):
    """Per-step diagnostics (arrays): seat Wk-weighted vertical acceleration (m/s²), semi-active
    strokes (m) and damper forces (N), the running weighted r.m.s. (m/s²), divergence flag, the
    seat's acceleration (vehicle axes, unweighted, m/s²), the action as applied (clipped, the
    LQG's command added for ``lqg_residual``) and the model's bump-stop forces, all at the end of
    the step."""

    weighted_acceleration: jnp.ndarray
    strokes: jnp.ndarray
    damper_forces: jnp.ndarray
    running_weighted_rms: jnp.ndarray
    diverged: jnp.ndarray
    seat_acceleration: jnp.ndarray
    action: jnp.ndarray
    stop_forces: jnp.ndarray  # (n_stops,) N, each bump stop's force (resisting extension; 0 out of contact)


def step(spec: EnvSpec, params: EnvParams, state: EnvState, action):
    """Pure: one control step. Returns ``(obs, state, reward, truncated, info)``."""
    config = spec.config
    sys = params.sys
    k = state.k
    u0, u1 = state.road[k], state.road[k + 1]
    action = jnp.clip(ACTIONS[config.action].apply(spec, params, state, action), -1.0, 1.0)
    command = action_to_damping(params, action)
    sim = sim_step(sys, params.disc, sim_config(config), state.sim, u0, u1, command, params.mats)
    diverged = state.diverged | ~jnp.all(jnp.isfinite(sim.x)) | (jnp.max(jnp.abs(sim.x)) > DIVERGED)
    # a diverged episode runs on from a zero state: its overflow never enters the arithmetic below,
    # where the reward's mask would pass 0 x inf = NaN into the gradient (the "double where")
    sim = jax.tree_util.tree_map(lambda x: jnp.where(diverged, jnp.zeros_like(x), x), sim)
    seat_acc = params.seat_rows @ sim.qdd
    rot_acc = params.rot_rows @ sim.qdd
    wk, wd, we = params.filters
    fz, az = comfort.filter_step(wk, state.filt[0], seat_acc[2])
    fy, ay = comfort.filter_step(wd, state.filt[1], seat_acc[1])
    fr, ar = comfort.filter_step(we, state.filt[2], rot_acc[0])
    fp, ap = comfort.filter_step(we, state.filt[3], rot_acc[1])
    n = spec.n_dof
    stroke = sys.b @ sim.x[:n] - sys.l @ u1
    force = sim.c * (sys.b @ sim.x[n:] - sys.l @ sim.udot)
    r = reward(params.reward, params.a_ref, (az, ay, ar, ap), stroke, params.stroke_limits)
    stop_force = stop_forces(sys, sim.x, u1, sim.udot)  # at the step's end (t_{k+1}^-)
    r = jnp.where(diverged, 0.0, r)
    sum_aw2 = state.sum_aw2 + az**2
    history = state.history
    if config.history > 0:
        history = jnp.concatenate([signals(spec, params, state)[None], history[:-1]])
    new = EnvState(
        sim=sim,
        road=state.road,
        speed=state.speed,
        k=k + 1,
        filt=(fz, fy, fr, fp),
        last_action=action.astype(jnp.float32),
        sum_aw2=sum_aw2,
        diverged=diverged,
        history=history,
        estimate=state.estimate,
        # (a diverged episode's zeroed state touches no stop: its metrics stop where it diverged)
        contact_steps=state.contact_steps
        + jnp.where(diverged, 0, bumpstop.in_contact(sys.stop, sys.bs @ sim.x[:n] - sys.ls @ u1)),
        peak_stop_force=jnp.where(
            diverged, state.peak_stop_force, jnp.maximum(state.peak_stop_force, jnp.abs(stop_force))
        ),
        noise=noise_step(spec, state.noise) if spec.noisy else (),
        delayed=reading(spec, params, state) if config.latency else (),
    )
    if spec.estimates:
        new = new._replace(estimate=estimate_update(spec, params, state, new, command))
    if ACTIONS[config.action].preview:
        now = preview_slopes(spec, state)[1]
        new = new._replace(preview_past=jnp.concatenate([now[None], state.preview_past[:-1]]))
    truncated = (k + 1 >= config.n_steps) | diverged
    info = StepInfo(az, stroke, force, jnp.sqrt(sum_aw2 / (k + 1)), diverged, seat_acc, new.last_action, stop_force)
    return observation(spec, params, new), new, r.astype(jnp.float32), truncated, info


class Rollout(NamedTuple):
    """An episode under a policy: per-step rewards (T,) and :class:`StepInfo` (each field (T, …)),
    the last observation, environment state and policy state, and (``keep_states``) the
    environment state after every step (an :class:`EnvState` with a leading T axis), else None."""

    rewards: jnp.ndarray
    info: StepInfo
    obs: jnp.ndarray
    state: EnvState
    policy_state: object
    states: EnvState | None


def rollout(
    spec, params, policy, policy_params, policy_state, obs, state, key=None, *, n_steps=None, keep_states=False
):
    """Pure: ``n_steps`` steps (default the episode's, ``config.n_steps``) from ``(obs, state)`` (a
    reset's output) under ``policy(policy_params, obs, policy_state, key) -> (action,
    policy_state)``, one ``lax.scan``; ``key`` (default ``PRNGKey(0)``) is split into one key per
    step for a stochastic policy. ``jit``, ``vmap`` (over roads, params, policy params) and ``grad``
    (through the environment and the policy) apply. A diverged episode runs on with zero reward."""
    n_steps = spec.config.n_steps if n_steps is None else n_steps
    keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, n_steps)

    def body(carry, key_t):
        obs, state, pstate = carry
        action, pstate = policy(policy_params, obs, pstate, key_t)
        obs, state, r, _, info = step(spec, params, state, action)
        return (obs, state, pstate), (r, info, state if keep_states else None)

    (obs, state, policy_state), (rewards, info, states) = jax.lax.scan(body, (obs, state, policy_state), keys)
    return Rollout(rewards, info, obs, state, policy_state, states)
