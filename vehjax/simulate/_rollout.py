"""The rollout (:func:`rollout`, :func:`rollout_from`): a ``lax.scan`` of the step under a
controller, and for a controller that does not observe the open loop (:func:`_rollout_open_loop`),
its loop with a derivative rule of its own (:func:`_open_loop`)."""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..controller import Observation
from ._config import SimConfig, SimState, damper_coefficients, initial_state
from ._discretize import Discrete
from ._dynamics import accelerations, observe
from ._linalg import _small_solve, _thin_product
from ._step import _advance, _input_row, step_matrices
from ._system import LinearSystem


class Trajectory(NamedTuple):
    """A simulated run, sampled at t_k, k = 0..N: states x (N+1, 2n), road u (N+1, n_road), road
    slopes udot (N+1, n_road) and damper coefficients c (N+1, ns) in force just after each sample
    (t_k⁺; the last row repeats the last step's slope, and holds the coefficient reached at t_N)."""

    x: jnp.ndarray
    u: jnp.ndarray
    udot: jnp.ndarray
    c: jnp.ndarray


def rollout(sys: LinearSystem, disc: Discrete, config: SimConfig, road, controller, ctrl_params, c0=None) -> Trajectory:
    """Simulate from rest over the road samples ``road`` (N+1, n_road) with a controller
    (:class:`vehjax.controller.Controller`) and its parameters. Pure: jit with sys/disc/params
    traced (passed as arguments: closed over as constants, XLA compiles the matrices into the
    program, which runs a batched rollout markedly slower; docs/performance.md, "Design
    measurements")."""
    state = initial_state(sys, c0)
    traj, _, _ = rollout_from(
        sys, disc, config, road, controller, ctrl_params, state, controller.init(ctrl_params, sys.b.shape[0])
    )
    return traj


def rollout_from(sys, disc, config, road, controller, ctrl_params, state: SimState, cstate):
    """:func:`rollout` from a given simulator and controller state; also returns the final ones
    (so a long run can go in chunks).

    A controller that does not observe (``controller.observes`` False: passive, open-loop
    schedules) runs open loop (:func:`_rollout_open_loop`): the same trajectory, faster; the
    sensor signals are not tracked (``a_end``, ``v_est`` NaN in the final state)."""
    if not controller.observes and road.shape[0] > 1 and not sys.bs.shape[0]:
        return _rollout_open_loop(sys, disc, config, road, controller, ctrl_params, state, cstate)
    mats = step_matrices(sys, disc, config.dt)

    def body(carry, u_pair):
        state, cstate = carry
        u0, u1 = u_pair
        obs = observe(sys, config, state, u0)
        command, cstate = controller.apply(ctrl_params, obs, cstate)
        c0, c1 = damper_coefficients(sys, config, state.c, command)
        new = _advance(sys, disc, config, state, u0, u1, c0, c1, mats)
        # q̈ is not carried (nothing in the loop reads it): _trajectory computes the last one
        return (new._replace(qdd=state.qdd), cstate), (state.x, c0, new.udot)

    if config.checkpoint:
        body = jax.checkpoint(body)
    (last, cstate), (xs, cs, udots) = jax.lax.scan(body, (state, cstate), (road[:-1], road[1:]), unroll=config.unroll)
    return (*_trajectory(sys, road, jnp.concatenate([xs, last.x[None]]), cs, udots, last), cstate)


def _trajectory(sys, road, xs, cs, udots, last):
    """The :class:`Trajectory` of a rollout from its states xs (N+1, 2n), per-step coefficients and
    slopes and last state, and that state with its q̈ (not carried through the loop: computed here,
    once)."""
    last = last._replace(qdd=accelerations(sys, last.x, road[-1], last.udot, last.c))
    traj = Trajectory(
        x=xs,
        u=road,
        udot=jnp.concatenate([udots, udots[-1:]]),
        c=jnp.concatenate([cs, last.c[None]]),
    )
    return traj, last


def _rollout_open_loop(sys, disc, config, road, controller, ctrl_params, state, cstate):
    """:func:`rollout_from` for a controller whose commands do not depend on the state. Its
    commands, the damper lag and the inverse of every step's ns × ns matrix are computed first, for
    all steps at once (once for a whole batch that shares the commands); the loop over the states
    (:func:`_open_loop`) then carries the product's input row ``v`` (:class:`StepMatrices`), the
    next one written in the same pass that completes :math:`x_{k+1}` (the next step's road and
    coefficients being known), and the step's matrices leave out the sensor columns. The arithmetic
    of :func:`step`, but for a product with each step's precomputed inverse in place of its solve
    (equal to rounding)."""
    mats = step_matrices(sys, disc, config.dt, sensors=False)
    n_steps, ns = road.shape[0] - 1, sys.b.shape[0]
    blind = Observation(*(jnp.full((ns,), jnp.nan, sys.M.dtype),) * 6, c_min=sys.c_min, c_max=sys.c_max)

    def schedule(carry, _):
        c, cstate = carry
        command, cstate = controller.apply(ctrl_params, blind, cstate)
        c0, c1 = damper_coefficients(sys, config, c, command)
        return (c1, cstate), (c0, c1)

    (_, cstate), (c0s, c1s) = jax.lax.scan(schedule, (state.c, cstate), None, length=n_steps)
    dc0s, dc1s = c0s - sys.c_nom, c1s - sys.c_nom
    eye = jnp.eye(ns, dtype=sys.M.dtype)
    inverses = jax.vmap(lambda dc1: _small_solve(eye - disc.S * dc1[None, :], eye))(dc1s)
    udots = (road[1:] - road[:-1]) / config.dt
    after = tuple(
        jnp.concatenate([a[1:], a[-1:]]) for a in (road[:-1], udots, dc0s, dc1s)
    )  # step k+1's (the last: a copy)
    v0 = _input_row(mats.lT, state.x, state.vx, road[0], udots[0], dc0s[0], dc1s[0])
    v_last, xs = _open_loop(config.unroll, v0, mats.big, mats.corr, mats.lT, dc1s, inverses, after)
    x_last = v_last[: disc.Phi.shape[0]]
    nan = jnp.full_like(state.a_end, jnp.nan)
    # V x of the last state from x (equal to the loop's z to rounding: carrying z out of the loop
    # beside the row slowed the passive stepping; docs/performance.md, "Design measurements")
    last = state._replace(x=x_last, c=c1s[-1], udot=udots[-1], vx=disc.V @ x_last, a_end=nan, v_est=nan)
    return (*_trajectory(sys, road, xs, c0s, udots, last), cstate)


def _open_step(big, corr, v, dc1, inverse):
    """One open-loop step's state and ``z = V x1`` from its input row ``v``: ``x1 = y + E1 (dc1 z)``."""
    m = corr.shape[1]
    yy = v @ big
    z = _thin_product(yy[m:], inverse.T)  # = V x1
    return yy[:m] + _thin_product(dc1 * z, corr), z


def _open_loop_rows(unroll, v0, big, corr, lT, dc1s, inverses, after):
    """The open loop as a scan: the last row v_N and every row before it, v_0..v_{N-1}."""

    def body(v, xs):
        dc1, inverse, next_inputs = xs
        x1, z = _open_step(big, corr, v, dc1, inverse)
        return _input_row(lT, x1, z, *next_inputs), v

    return jax.lax.scan(body, v0, (dc1s, inverses, after), unroll=unroll)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _open_loop(unroll, v0, big, corr, lT, dc1s, inverses, after):
    r"""The loop of :func:`_rollout_open_loop`: the last row v_N and the states x_0..x_N.

    Each state is written into the trajectory in place, as the loop makes it: stacked as the
    scan's outputs instead, a batch's states were written time-major, then transposed to the
    batch's layout and copied again to append the last one: two more passes over the whole
    trajectory's memory, which a large batch pays for in time (docs/performance.md, "Design
    measurements").

    Its derivative is a rule of its own (:func:`_open_loop_jvp`), which also keeps that in-place
    write out of differentiation (reverse mode copied the cotangent buffer at every step): the step
    is linear in the row, :math:`v_{k+1} = L_k v_k + c_k`, so a tangent obeys the same recursion,
    :math:`\dot v_{k+1} = L_k \dot v_k + f_k`, where the forcing :math:`f_k` (the tangents of the
    step's matrices, inverses and inputs, applied to the primal rows) is computed for all steps at
    once, outside the loop. The tangent loop so holds the step's matrices constant, and reverse
    mode, transposing it, never sums the cotangent of the (2n + 2 n_road + 2 ns) × (2n + ns) map
    in its carry step by step (what differentiating the scan did): one product over all steps
    after it instead."""
    m = corr.shape[1]

    def body(carry, xs):
        v, traj = carry
        k, dc1, inverse, next_inputs = xs
        x1, z = _open_step(big, corr, v, dc1, inverse)
        traj = jax.lax.dynamic_update_slice(traj, x1[None], (k + 1, 0))
        return (_input_row(lT, x1, z, *next_inputs), traj), None

    n_steps = dc1s.shape[0]
    traj = jnp.zeros((n_steps + 1, m), v0.dtype).at[0].set(v0[:m])
    (v_last, traj), _ = jax.lax.scan(body, (v0, traj), (jnp.arange(n_steps), dc1s, inverses, after), unroll=unroll)
    return v_last, traj


@_open_loop.defjvp
def _open_loop_jvp(unroll, primals, tangents):
    v0, big, corr, lT, dc1s, inverses, after = primals
    dv0, dbig, dcorr, dlT, ddc1s, dinverses, dafter = tangents
    m, n_road = corr.shape[1], lT.shape[0]
    v_last, vs = _open_loop_rows(unroll, v0, big, corr, lT, dc1s, inverses, after)  # vs: v_0..v_{N-1}
    # the primal step, for all steps at once (as _open_step and _input_row)
    yy = vs @ big
    z = jnp.einsum("kij,kj->ki", inverses, yy[:, m:])
    u0a, udota, dc0a, dc1a = after
    du0a, dudota, ddc0a, ddc1a = dafter
    # the forcing: every term of the step's tangent but L_k applied to the row's
    e = vs @ dbig
    ez = jnp.einsum("kij,kj->ki", inverses, e[:, m:]) + jnp.einsum("kij,kj->ki", dinverses, yy[:, m:])
    dx1 = e[:, :m] + (ddc1s * z + dc1s * ez) @ corr + (dc1s * z) @ dcorr
    r, dr = udota @ lT, dudota @ lT + udota @ dlT
    forcing = jnp.concatenate([dx1, du0a, dudota, ddc0a * (z - r) + dc0a * (ez - dr), ddc1a * r + dc1a * dr], axis=1)
    zeros = jnp.zeros(2 * n_road, forcing.dtype)

    def body(dv, xs):  # dv_{k+1} = L_k dv_k + f_k, L_k: the step with the road's terms left out
        dc1, inverse, dc0_next, f = xs
        dx1_, dz = _open_step(big, corr, dv, dc1, inverse)
        return jnp.concatenate([dx1_, zeros, dc0_next * dz, jnp.zeros_like(dz)]) + f, dv[:m]

    dv_last, dxs = jax.lax.scan(body, dv0, (dc1s, inverses, dc0a, forcing), unroll=unroll)
    states = jnp.concatenate([vs[:, :m], v_last[None, :m]])
    return (v_last, states), (dv_last, jnp.concatenate([dxs, dv_last[None, :m]]))
