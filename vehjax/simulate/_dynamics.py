"""What the equations of motion give at a state: the accelerations (:func:`accelerations`, and
their rows), the bump stops' forces, the motion of each damper's two ends, and the sensors a
controller sees (:func:`observe`)."""

from __future__ import annotations

import jax.numpy as jnp

from .. import bumpstop
from ..controller import Observation
from ._config import SimConfig, SimState
from ._system import LinearSystem


def damper_end_rows(sys: LinearSystem):
    """(2, ns, n): each damper's body end and to end, along its axis, from the DOFs (rows
    ``b + b_to`` and ``b_to``; times q̇ their velocities, times q̈ their accelerations)."""
    return jnp.stack([sys.b + sys.b_to, sys.b_to])


def damper_end_accelerations(sys: LinearSystem, qdd):
    """(2, ns): acceleration of each damper's body end and to end along its axis."""
    return damper_end_rows(sys) @ qdd


def accelerations(sys: LinearSystem, x, u, udot, c):
    """q̈ (n,) from the EOM at state x with road u, road slope udot and damper coefficients c."""
    n = sys.M.shape[0]
    q, qd = x[:n], x[n:]
    g = (c - sys.c_nom) * (sys.b @ qd - sys.l @ udot)
    force = -sys.K @ q - sys.C @ qd + sys.Kr @ u + sys.Cr @ udot - sys.b.T @ g
    if sys.bs.shape[0]:
        force = force - sys.bs.T @ stop_forces(sys, x, u, udot)
    return sys.Minv @ force


def stop_forces(sys: LinearSystem, x, u, udot):
    """The bump stops' forces resisting extension h (nst,) (N; :func:`vehjax.bumpstop.force`) at
    state x, road u and road slope udot."""
    n = sys.M.shape[0]
    return bumpstop.force(sys.stop, sys.bs @ x[:n] - sys.ls @ u, sys.bs @ x[n:] - sys.ls @ udot)


def observe(sys: LinearSystem, config: SimConfig, state: SimState, u) -> Observation:
    """The sensors at t_k⁻ (see :class:`Observation`)."""
    n = sys.M.shape[0]
    q, qd = state.x[:n], state.x[n:]
    if config.velocity_tau > 0:
        v_body, v_to = state.v_est[0], state.v_est[1]
    else:
        v_body, v_to = damper_end_rows(sys) @ qd
    return Observation(
        d_rel=sys.b @ q - sys.l @ u,
        v_rel=sys.b @ qd - sys.l @ state.udot,
        v_body=v_body,
        v_to=v_to,
        a_body=state.a_end[0],
        a_to=state.a_end[1],
        c_min=sys.c_min,
        c_max=sys.c_max,
    )


def _acceleration_rows(sys: LinearSystem):
    """``(A_x, A_u, A_u̇, A_g)``: q̈ = A_x x + A_u u + A_u̇ u̇ + A_g g, the rows of
    :func:`accelerations` (g the dampers' deviations; without the stops' forces)."""
    Minv = sys.Minv
    return jnp.concatenate([-Minv @ sys.K, -Minv @ sys.C], axis=1), Minv @ sys.Kr, Minv @ sys.Cr, -Minv @ sys.b.T
