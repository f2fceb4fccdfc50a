"""The continuous-time system of a model: :class:`LinearSystem`, its matrices with every
semi-active damper at its nominal (passive) coefficient."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..assembly import (
    _quadratic,
    gravity_stiffness,
    lever_jacobian,
    mass_matrix,
    mount_end_jacobians,
    point_jacobians,
    road_coupling,
    road_lift,
)
from ..model import Topology


class LinearSystem(NamedTuple):
    """Continuous-time matrices of a model, semi-active dampers at their passive setting (a pytree)."""

    M: jnp.ndarray  # (n, n)
    Minv: jnp.ndarray  # (n, n) its inverse (block-diagonal; precomputed: a batched solve per step is slow)
    C: jnp.ndarray  # (n, n) every damper, semi-active ones at c_nom
    K: jnp.ndarray  # (n, n)
    Kr: jnp.ndarray  # (n, n_road) force per m of road displacement
    Cr: jnp.ndarray  # (n, n_road) force per m/s of road velocity
    b: jnp.ndarray  # (ns, n) damper relative-velocity rows: v = b @ qdot - l @ udot
    l: jnp.ndarray  # (ns, n_road)
    b_to: jnp.ndarray  # (ns, n) absolute velocity of each damper's `to` end along its axis
    c_nom: jnp.ndarray  # (ns,) nominal (passive) coefficients the discretisation is exact for
    c_min: jnp.ndarray  # (ns,)
    c_max: jnp.ndarray  # (ns,)
    P: jnp.ndarray  # (n_points, 3, n) point displacement in vehicle axes
    Pu: jnp.ndarray  # (n_points, 3, n_road) point acceleration per unit input (a prescribed body's; else 0)
    B: jnp.ndarray  # (n_mounts, 3, n) mount elongation along local axes
    lift: jnp.ndarray  # (n_mounts, 3, n_road) elongation per m of road displacement (negative)
    bs: jnp.ndarray  # (nst, n) bump-stop stroke rows: s = bs @ q - ls @ u
    ls: jnp.ndarray  # (nst, n_road)
    stop: dict  # the stops' params["bump_stop"] (vehjax.bumpstop), each leaf with a leading nst axis


def _stop_params(topology: Topology, params: dict, dtype) -> dict:
    """``params["bump_stop"]``, or empty arrays for a model without stops (hand-made pytrees may
    leave the group out)."""
    if topology.bump_stops:
        return dict(params["bump_stop"])
    empty = jnp.zeros((0,), dtype)
    return {
        "compression": empty,
        "rebound": empty,
        "damping": empty,
        "scale": empty,
        "curve_p": jnp.zeros((0, 2), dtype),
        "curve_f": jnp.zeros((0, 2), dtype),
    }


def prescribed_inputs(topology: Topology, params: dict):
    """``(T, Pu)`` of a model with a prescribed body (:mod:`vehjax.model`): T (n, 6), each free
    body's rigid motion with the prescribed body per unit of its six accelerations (at its CG),
    and Pu (n_points, 3, 6), each point's acceleration per unit of them."""
    ref = params["prescribed"]["cg"]
    G = lever_jacobian(params["body"]["cg"] - ref)  # (nb, 3, 6): a free body's CG moving with it
    rot = jnp.broadcast_to(jnp.eye(6, dtype=G.dtype)[3:], G.shape)
    T = jnp.concatenate([G, rot], axis=1).reshape(6 * topology.n_bodies, 6)
    return T, lever_jacobian(params["point"]["at"] - ref)


def linear_system(topology: Topology, params: dict) -> LinearSystem:
    """Pure: the continuous-time system of one parameter pytree (of a model with a prescribed
    body: in relative coordinates, its six accelerations the inputs; :mod:`vehjax.model`)."""
    J_body, J_to = mount_end_jacobians(topology, params)
    B = J_body - J_to
    mount, sa = params["mount"], params["semi_active"]
    lift = road_lift(topology, params)
    M = mass_matrix(topology, params)
    P = point_jacobians(topology, params)
    if topology.prescribed is not None:  # the inertial force -M T a_p; no mount end moves with the input
        T, Pu = prescribed_inputs(topology, params)
        Kr, Cr = -M @ T, jnp.zeros_like(T)
        lift = jnp.zeros(B.shape[:2] + (6,), B.dtype)
    else:
        Kr, Cr = road_coupling(B, lift, mount["stiffness"]), road_coupling(B, lift, mount["damping"])
        Pu = jnp.zeros(P.shape[:2] + (lift.shape[2],), P.dtype)
    idx = np.array([[s.mount, s.axis] for s in topology.semi_active], dtype=int).reshape(-1, 2)
    damping = mount["damping"]
    c_nom = damping[idx[:, 0], idx[:, 1]]  # the model file's passive setting
    K = _quadratic(B, mount["stiffness"])
    if topology.gravity:
        K = K + gravity_stiffness(topology, params, B, K)
    stops = np.array([[st.mount, st.axis] for st in topology.bump_stops], dtype=int).reshape(-1, 2)
    return LinearSystem(
        M=M,
        Minv=jnp.linalg.inv(M),
        C=_quadratic(B, damping),
        K=K,
        Kr=Kr,
        Cr=Cr,
        b=B[idx[:, 0], idx[:, 1]],
        l=-lift[idx[:, 0], idx[:, 1]],
        b_to=J_to[idx[:, 0], idx[:, 1]],
        c_nom=c_nom,
        c_min=sa["min"],
        c_max=sa["max"],
        P=P,
        Pu=Pu,
        B=B,
        lift=lift,
        bs=B[stops[:, 0], stops[:, 1]],
        ls=-lift[stops[:, 0], stops[:, 1]],
        stop=_stop_params(topology, params, M.dtype),
    )
