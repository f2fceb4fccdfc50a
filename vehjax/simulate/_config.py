"""The settings of a simulation (:class:`SimConfig`) and the state its loop carries
(:class:`SimState`), from rest (:func:`initial_state`); the damper lag (:func:`damper_coefficients`)
and the velocity estimators' leaky integral, which those settings set."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp

from ._system import LinearSystem

DEFAULT_DAMPER_LAG = 0.015  # s: response time of an MR damper

DEFAULT_VELOCITY_TAU = 1.0  # s: leak of the integrator that estimates absolute velocity


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings of a simulation. ``damper_lag`` (s): time constant of the first-order lag
    from command to damping coefficient, 0 for none. ``velocity_tau`` (s): leak time constant of the
    integrators that estimate each damper end's absolute velocity from its accelerometer (what a
    real controller has), 0 to give controllers the true velocities. ``checkpoint``: rematerialise
    each step of the closed loop (a controller that observes) in reverse mode (less memory for long
    gradients); the open loop (:func:`_open_loop`) keeps its rows, about the trajectory's size,
    either way. ``unroll``: steps per iteration of the rollout's loops (``lax.scan``'s ``unroll``):
    the same results to rounding, at a longer compile time (the loop body is copied). In the closed
    loop 4-8 make reverse-mode gradients faster (the cotangents of the step's matrices, the same at
    every step, are summed once per iteration instead of once per step); the open loop's derivative
    holds them constant anyway, and unrolling gains nothing there. Forward runs: batched ones gain
    a little from a small unroll, a single environment loses. The figures behind each of these:
    docs/performance.md, "Design measurements" (``python -m vehjax.bench --only grad`` measures the
    gradient's and the compile times)."""

    dt: float = 0.01
    damper_lag: float = DEFAULT_DAMPER_LAG
    velocity_tau: float = DEFAULT_VELOCITY_TAU
    checkpoint: bool = False
    unroll: int = 1


class SimState(NamedTuple):
    """Carry of the scan: state x = [q, qdot], actual damper coefficients c, the DOF
    accelerations q̈ at t_k⁻, the velocity estimates of each damper's two ends (rows: body, to),
    the last road slope, ``vx = V x`` (each semi-active damper's ``b q̇``) and ``a_end``, the
    accelerations of each damper's two ends (:func:`damper_end_accelerations` of ``qdd``). ``vx``
    and ``a_end`` are carried because the step's fused product yields them (saving products per
    step); a hand-made state must set them to ``disc.V @ x`` and
    ``damper_end_accelerations(sys, qdd)``."""

    x: jnp.ndarray
    c: jnp.ndarray
    qdd: jnp.ndarray
    v_est: jnp.ndarray
    udot: jnp.ndarray
    vx: jnp.ndarray
    a_end: jnp.ndarray


def initial_state(sys: LinearSystem, c0=None) -> SimState:
    """At rest (every mount at its static length, velocities zero); dampers at ``c0`` (default nominal)."""
    n, ns, nr = sys.M.shape[0], sys.b.shape[0], sys.Kr.shape[1]
    dtype = sys.M.dtype
    c = sys.c_nom if c0 is None else jnp.asarray(c0, dtype)
    return SimState(
        jnp.zeros(2 * n, dtype),
        c,
        jnp.zeros(n, dtype),
        jnp.zeros((2, ns), dtype),
        jnp.zeros(nr, dtype),
        jnp.zeros(ns, dtype),
        jnp.zeros((2, ns), dtype),
    )


def leaky_integral_step(config: SimConfig, v, a0, a1):
    """The velocity estimators' integral ``v`` one step on from accelerations ``a0`` (before) and
    ``a1`` (after): leaky (time constant ``velocity_tau``), trapezoidal. ``v`` unchanged when
    ``velocity_tau <= 0`` (no estimator)."""
    if config.velocity_tau <= 0:
        return v
    alpha = jnp.exp(-config.dt / config.velocity_tau)
    return alpha * v + config.velocity_tau * (1 - alpha) * 0.5 * (a0 + a1)


def _velocity_estimates(config: SimConfig, state: SimState, a_end):
    """The leaky-integrated velocities of the damper ends (``SimState.v_est``) one step on, from
    the end accelerations before (``state.a_end``) and after it (``a_end``)."""
    return leaky_integral_step(config, state.v_est, state.a_end, a_end)


def damper_coefficients(sys: LinearSystem, config: SimConfig, c, command):
    """``(c0, c1)``: the damper coefficients (N s/m) at the start and end of a step from actual
    coefficients ``c`` under ``command`` (clipped to [min, max]): through the exact first-order lag,
    or both the command without one."""
    command = jnp.clip(command, sys.c_min, sys.c_max)
    if config.damper_lag > 0:
        return c, command + (c - command) * jnp.exp(-config.dt / config.damper_lag)
    return command, command
