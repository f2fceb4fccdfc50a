r"""Time-domain simulation: exact discretisation, ``lax.scan``, semi-active dampers, batched.

State :math:`x = [q, \dot q]` (2n). Road channels :math:`u(t)` (vertical displacement of each
tyre's ground end, m) are sampled at :math:`t_k = k\,dt` and linearly interpolated between samples
(first-order hold): over step k the road velocity is :math:`\dot u_k = (u_{k+1} - u_k)/dt`.

Semi-active damper *j* acts along one local axis of its mount with relative velocity
:math:`v_j = b_j^T\dot q - l_j^T\dot u` (``body`` end minus ``to`` end; :math:`l_j` is non-zero only
on a road mount) and force :math:`f_j = c_j v_j` (resisting: :math:`-b_j f_j` on the DOFs). Its
coefficient :math:`c_j` is the command of the controller, clipped to ``[min, max]`` and held over
one step, optionally through a first-order lag :math:`\tau\dot c = c_{cmd} - c`.

Discretisation. With every damper at its nominal coefficient :math:`\bar c_j` (the model file's
passive setting) the model is linear time-invariant,

.. math::  \dot x = A x + B_u u + B_v \dot u + E\,g, \qquad g_j = (c_j - \bar c_j)\,v_j,

and the Van Loan blocks (computed as φ-functions of A dt, :func:`phi_functions`) give :math:`\Phi = e^{A\,dt}`,
:math:`\Gamma_0 = \int_0^{dt} e^{A s}ds`, :math:`\Gamma_1 = \tfrac{1}{dt}\int_0^{dt} e^{A(dt-s)}s\,ds`.
The road enters exactly (it *is* piecewise linear). The damper deviation g is taken as linear
over the step between its values at both ends, the end value implicit:

.. math::  x_{k+1} = \Phi x_k + (\Gamma_0-\Gamma_1)(B_u u_k + E g_k^+)
           + \Gamma_1 (B_u u_{k+1} + E g_{k+1}^-) + \Gamma_0 B_v \dot u_k,

solved through an ns × ns system per step. This is exact for the passive setting (g = 0) and
second-order accurate and unconditionally stable for any coefficients in the ranges; the damper
lag :math:`c_{k+1} = c_{cmd} + (c_k - c_{cmd})e^{-dt/\tau}` is exact.

Outputs at :math:`t_k` are evaluated just after the sample (:math:`t_k^+`: the road slope and damper
coefficient of step k; the last sample uses the last step's). Sensors seen by the controller at
step k are those before its command (:math:`t_k^-`), as a real controller samples them.

Everything is pure JAX: ``jit``, ``vmap`` over (parameters, roads, controller parameters), and
``grad`` through the scan with respect to every model parameter.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import bumpstop
from .assembly import (
    _quadratic,
    as_jax,
    gravity_stiffness,
    mass_matrix,
    mount_end_jacobians,
    point_jacobians,
    road_coupling,
    road_lift,
)
from .controller import Observation, passive, passive_params
from .model import AXES, Model, Topology

DEFAULT_DAMPER_LAG = 0.015  # s: response time of an MR damper
DEFAULT_VELOCITY_TAU = 1.0  # s: leak of the integrator that estimates absolute velocity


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
        "curve_p": jnp.zeros((0, 2), dtype),
        "curve_f": jnp.zeros((0, 2), dtype),
    }


def linear_system(topology: Topology, params: dict) -> LinearSystem:
    """Pure: the continuous-time system of one parameter pytree."""
    J_body, J_to = mount_end_jacobians(topology, params)
    B = J_body - J_to
    mount, sa = params["mount"], params["semi_active"]
    lift = road_lift(topology, params)
    idx = np.array([[s.mount, s.axis] for s in topology.semi_active], dtype=int).reshape(-1, 2)
    damping = mount["damping"]
    c_nom = damping[idx[:, 0], idx[:, 1]]  # the model file's passive setting
    K = _quadratic(B, mount["stiffness"])
    if topology.gravity:
        K = K + gravity_stiffness(topology, params, B, K)
    M = mass_matrix(topology, params)
    stops = np.array([[st.mount, st.axis] for st in topology.bump_stops], dtype=int).reshape(-1, 2)
    return LinearSystem(
        M=M,
        Minv=jnp.linalg.inv(M),
        C=_quadratic(B, damping),
        K=K,
        Kr=road_coupling(B, lift, mount["stiffness"]),
        Cr=road_coupling(B, lift, damping),
        b=B[idx[:, 0], idx[:, 1]],
        l=-lift[idx[:, 0], idx[:, 1]],
        b_to=J_to[idx[:, 0], idx[:, 1]],
        c_nom=c_nom,
        c_min=sa["min"],
        c_max=sa["max"],
        P=point_jacobians(topology, params),
        B=B,
        lift=lift,
        bs=B[stops[:, 0], stops[:, 1]],
        ls=-lift[stops[:, 0], stops[:, 1]],
        stop=_stop_params(topology, params, M.dtype),
    )


class Discrete(NamedTuple):
    """The exact discretisation at step dt (a pytree; see the module docstring)."""

    Phi: jnp.ndarray  # (2n, 2n)
    Gu0: jnp.ndarray  # (2n, n_road) coefficient of u_k
    Gu1: jnp.ndarray  # (2n, n_road) coefficient of u_{k+1}
    Gv: jnp.ndarray  # (2n, n_road) coefficient of udot_k
    E0: jnp.ndarray  # (2n, ns) coefficient of g_k^+
    E1: jnp.ndarray  # (2n, ns) coefficient of g_{k+1}^-
    V: jnp.ndarray  # (ns, 2n) damper relative velocity from the state
    S: jnp.ndarray  # (ns, ns) V @ E1
    Es0: jnp.ndarray  # (2n, nst) coefficient of the bump stops' forces h_k^+
    Es1: jnp.ndarray  # (2n, nst) coefficient of h_{k+1}^-
    sub: Discrete | None = None  # a model with bump stops: the discretisation of a sub-step (STOP_SUBSTEPS)


_TAYLOR_THETA = 1.0  # scale A dt down to this 1-norm, then square back
_TAYLOR_DEGREE = 18  # truncation error < theta^19 / 19! ~ 1e-17
_MAX_SQUARINGS = 40  # a static trip count keeps the loop reverse-differentiable (unused ones are skipped)
_BALANCE_SWEEPS = 2
_BALANCE_MAX_EXPONENT = 40  # d within 2^±40 (truck48 needs 2^-12 .. 2^1)


def balance(X, sweeps: int = _BALANCE_SWEEPS):
    r"""Powers of two d (m,) such that :math:`D^{-1} X D` (D = diag d) has off-diagonal row and
    column 1-norms of about the same size (Osborne's iteration as in LAPACK's ``gebal``: index by
    index, ``sweeps`` passes). A function of a matrix series commutes with the similarity,
    :math:`f(X) = D f(D^{-1} X D) D^{-1}`, exactly and in floating point (d are powers of two);
    d is held constant under differentiation, so derivatives stay exact. For truck48's A dt
    (state [q, q̇]: stiff, light rotations) it brings the 1-norm from 3e5 to about 1e2."""
    m = X.shape[0]
    B = jax.lax.stop_gradient(jnp.abs(X)) * (1.0 - jnp.eye(m, dtype=X.dtype))

    def update(k, e):  # e: the exponents of d
        i = k % m
        d = jnp.ldexp(jnp.ones((), X.dtype), e)
        col = d[i] * jnp.sum(B[:, i] / d)  # off-diagonal column i of D^-1 X D
        row = jnp.sum(B[i, :] * d) / d[i]
        ok = (col > 0) & (row > 0)
        f = jnp.round(0.5 * jnp.log2(jnp.where(ok, row, 1.0) / jnp.where(ok, col, 1.0)))
        # column i scales by 2^f, row i by 2^-f: 2^f = sqrt(row / col) equalises them
        return e.at[i].set(jnp.clip(e[i] + f.astype(jnp.int32), -_BALANCE_MAX_EXPONENT, _BALANCE_MAX_EXPONENT))

    e = jax.lax.fori_loop(0, sweeps * m, update, jnp.zeros(m, jnp.int32))
    return jnp.ldexp(jnp.ones((), X.dtype), e)


def phi_functions(X):
    r""":math:`\varphi_0(X) = e^X`, :math:`\varphi_1(X) = \sum X^j/(j+1)!`, :math:`\varphi_2(X) =
    \sum X^j/(j+2)!` by Taylor on :math:`X/2^s` and the doubling rules
    :math:`\varphi_1(2Y) = (\varphi_0\varphi_1 + \varphi_1)/2`,
    :math:`\varphi_2(2Y) = (\varphi_0\varphi_2 + \varphi_1 + \varphi_2)/4`, on X balanced by
    :func:`balance`, with s chosen from the balanced 1-norm. Differentiable in forward and reverse
    mode."""
    d = balance(X)
    scale = d[:, None] / d[None, :]
    X = X / scale  # D^-1 X D
    norm = jnp.max(jnp.sum(jnp.abs(X), axis=0))
    s = jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / _TAYLOR_THETA))
    s = jnp.clip(s, 0, _MAX_SQUARINGS).astype(jnp.int32)
    Y = X / 2.0 ** s.astype(X.dtype)
    eye = jnp.eye(X.shape[0], dtype=X.dtype)
    inv_fact = jnp.asarray([1.0 / math.factorial(j + 2) for j in range(_TAYLOR_DEGREE + 1)], X.dtype)
    # Horner: φ2(Y) = Σ_j Y^j / (j+2)!, from the highest term down
    p2 = jax.lax.fori_loop(
        0, _TAYLOR_DEGREE, lambda i, p: inv_fact[_TAYLOR_DEGREE - 1 - i] * eye + Y @ p, inv_fact[_TAYLOR_DEGREE] * eye
    )
    p1 = eye + Y @ p2
    p0 = eye + Y @ p1

    def doubled(c):
        p0, p1, p2 = c
        return p0 @ p0, 0.5 * (p0 @ p1 + p1), 0.25 * (p0 @ p2 + p1 + p2)

    # the doublings past s are skipped (under vmap, with s batched, cond computes both branches)
    p = jax.lax.fori_loop(0, _MAX_SQUARINGS, lambda i, c: jax.lax.cond(i < s, doubled, lambda c: c, c), (p0, p1, p2))
    return tuple(pk * scale for pk in p)


def discretize(sys: LinearSystem, dt: float) -> Discrete:
    """:func:`discretize_step` at ``dt``, and for a model with bump stops also at the sub-step
    ``dt / STOP_SUBSTEPS`` its step integrates them on (``Discrete.sub``)."""
    disc = discretize_step(sys, dt)
    if sys.bs.shape[0]:
        disc = disc._replace(sub=discretize_step(sys, dt / STOP_SUBSTEPS))
    return disc


def discretize_step(sys: LinearSystem, dt: float) -> Discrete:
    """Pure: Φ = e^{A dt}, Γ0 = dt φ1(A dt), Γ1 = dt φ2(A dt) (the Van Loan blocks of the module
    docstring) from φ-functions of the 2n × 2n state matrix: agrees with ``scipy.linalg.expm`` of the
    6n × 6n Van Loan matrix on truck48 to 2e-14 (Φ) and 5e-13 (Γ0, Γ1) relative, and its
    derivatives cost far less than differentiating that exponential (a 2n × 2n series instead of a
    6n × 6n one; docs/performance.md, "Design measurements")."""
    n = sys.M.shape[0]
    dtype = sys.M.dtype
    Minv = sys.Minv
    Z, I = jnp.zeros((n, n), dtype), jnp.eye(n, dtype=dtype)
    A = jnp.block([[Z, I], [-Minv @ sys.K, -Minv @ sys.C]])
    p0, p1, p2 = phi_functions(A * dt)
    Phi, G0, G1 = p0, dt * p1, dt * p2
    zr = jnp.zeros_like(sys.Kr)
    Bu = jnp.concatenate([zr, Minv @ sys.Kr])
    Bv = jnp.concatenate([zr, Minv @ sys.Cr])
    E = jnp.concatenate([jnp.zeros((n, sys.b.shape[0]), dtype), -Minv @ sys.b.T])
    V = jnp.concatenate([jnp.zeros_like(sys.b), sys.b], axis=1)
    E1 = G1 @ E
    Es = jnp.concatenate([jnp.zeros((n, sys.bs.shape[0]), dtype), -Minv @ sys.bs.T])
    return Discrete(
        Phi=Phi,
        Gu0=(G0 - G1) @ Bu,
        Gu1=G1 @ Bu,
        Gv=G0 @ Bv,
        E0=(G0 - G1) @ E,
        E1=E1,
        V=V,
        S=V @ E1,
        Es0=(G0 - G1) @ Es,
        Es1=G1 @ Es,
    )


@functools.partial(jax.jit, static_argnames=("topology", "dt"))
def discrete_system(topology: Topology, params: dict, dt: float) -> tuple[LinearSystem, Discrete]:
    """``(linear_system(topology, params), its discretize at dt)``, jitted: ``topology`` and ``dt``
    (s) static, pure over ``params`` (a parameter pytree of arrays; jit, vmap and grad over it).
    Computed in the precision of ``params`` (float32 unless JAX runs in float64)."""
    sys = linear_system(topology, params)
    return sys, discretize(sys, dt)


def system(model: Model, dt: float) -> tuple[LinearSystem, Discrete]:
    """:func:`discrete_system` of a model file at step ``dt`` (s), its parameters converted with
    :func:`vehjax.assembly.as_jax`: computed in the current precision, float32 by default. Call it
    under ``jax.enable_x64(True)`` for float64 (what :func:`simulate` and the LQG design do)."""
    return discrete_system(model.topology, as_jax(model.params), dt)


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


class StepMatrices(NamedTuple):
    r"""The maps of one step, stacked so that a step is one product with
    ``v = [x, u0, u̇, g0, dc1 l u̇]`` and a rank-ns correction (row-vector form, ``v @ M``:
    under ``vmap`` a batch of states is one GEMM, no transposes). ``u1`` enters as
    :math:`u_0 + dt\,\dot u` (its coefficient folded into theirs: no cancellation, as it adds
    coefficients of one variable). With ``w = dc1 z`` (``z = V x1`` from the small solve) and D
    the damper-end rows of :func:`damper_end_accelerations`:

    .. math:: [x_1, D\ddot q_1] = v\,\mathrm{big}_{[:, :-n_s]} + w\,\mathrm{corr},
              \qquad V y = v\,\mathrm{big}_{[:, -n_s:]},

    since :math:`x_1 = y + E_1 w` and :math:`\ddot q_1 = A_x x_1 + A_u u_1 + A_{\dot u}\dot u + A_g g_1`
    with :math:`g_1 = w - dc_1 l\dot u` (A: the rows of :func:`accelerations`, ``accT``). Built
    with ``sensors=False`` they leave out the :math:`D\ddot q_1` columns (2 ns of the product's
    2n + 3 ns): a step with them does not track the damper-end accelerations and velocity
    estimates (NaN in its state), for a controller that does not read them."""

    big: jnp.ndarray  # (2n + 2 n_road + 2 ns, 2n + 3 ns) -> [y, D q̈ part, V y] (2n + ns without D q̈)
    corr: jnp.ndarray  # (ns, 2n + 2 ns): w -> the rest of [x1, D q̈1] (2n without D q̈)
    accT: jnp.ndarray  # (2n + 2 n_road + ns, n): [x1, u1, u̇, g1] -> q̈1
    lT: jnp.ndarray  # (n_road, ns)
    stops: StopMatrices | None = None  # a model with bump stops: its step's maps (:func:`stop_matrices`)


def _acceleration_rows(sys: LinearSystem):
    """``(A_x, A_u, A_u̇, A_g)``: q̈ = A_x x + A_u u + A_u̇ u̇ + A_g g, the rows of
    :func:`accelerations` (g the dampers' deviations; without the stops' forces)."""
    Minv = sys.Minv
    return jnp.concatenate([-Minv @ sys.K, -Minv @ sys.C], axis=1), Minv @ sys.Kr, Minv @ sys.Cr, -Minv @ sys.b.T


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


def step_matrices(sys: LinearSystem, disc: Discrete, dt: float, sensors: bool = True) -> StepMatrices:
    """Pure: the stacked maps of :func:`step` at step ``dt`` (s; the discretisation's), computed
    once per rollout, outside its scan. ``sensors=False``: without the damper-end accelerations
    (see :class:`StepMatrices`)."""
    R = jnp.concatenate(
        [disc.Gu0 + disc.Gu1, disc.Gv + dt * disc.Gu1, disc.E0, -disc.E1], axis=1
    )  # [u0, u̇, g0, dc1 l u̇] -> y
    to_y = jnp.concatenate([disc.Phi, R], axis=1)
    Ax, Au, Aud, Ag = _acceleration_rows(sys)
    acc = jnp.concatenate([Ax, Au, Aud, Ag], axis=1)
    blocks, corr = [to_y], [disc.E1]
    if sensors:
        # u1 = u0 + dt u̇, g1 = w - dc1 l u̇
        direct = jnp.concatenate([jnp.zeros_like(Ax), Au, Aud + dt * Au, jnp.zeros_like(Ag), -Ag], axis=1)
        D = damper_end_rows(sys).reshape(-1, sys.M.shape[0])  # (2 ns, n)
        blocks.append(D @ (Ax @ to_y + direct))
        corr.append(D @ (Ax @ disc.E1 + Ag))
    W = jnp.concatenate(blocks + [disc.V @ to_y])
    stops = stop_matrices(sys, disc, dt) if sys.bs.shape[0] else None
    return StepMatrices(big=W.T, corr=jnp.concatenate(corr).T, accT=acc.T, lT=sys.l.T, stops=stops)


def _thin_product(a, M):
    """``a @ M`` for a short contraction (M with at most 8 rows): unrolled as broadcasts, which
    fuse with their consumers into one loop under ``vmap``. A GEMM call with K = ns costs far more
    than its flops on CPU, and the step has two such products, ``w @ corr`` and ``u̇ @ lᵀ``
    (docs/performance.md, "Design measurements")."""
    if M.shape[0] == 0:
        return jnp.zeros(a.shape[:-1] + M.shape[1:], jnp.result_type(a, M))
    if M.shape[0] > 8:
        return a @ M
    out = a[..., 0, None] * M[0]
    for j in range(1, M.shape[0]):
        out = out + a[..., j, None] * M[j]
    return out


def _small_solve(A, b):
    """``solve(A, b)`` for a small (ns, ns) A: Gauss-Jordan elimination with partial pivoting,
    unrolled over the entries, so every operation is elementwise and a batch under ``vmap`` is a
    few fused loops (LAPACK's per-matrix calls dominate a batched step otherwise). Derivatives
    by implicit differentiation (``lax.custom_linear_solve``: one more solve, with Aᵀ, instead of
    differentiating through the elimination), forward and reverse mode alike."""
    if A.shape[0] == 0:  # no semi-active damper
        return b
    if A.shape[0] > 8:
        return jnp.linalg.solve(A, b)
    return jax.lax.custom_linear_solve(
        lambda x: A @ x, b, solve=lambda _, r: _gauss_jordan(A, r), transpose_solve=lambda _, r: _gauss_jordan(A.T, r)
    )


def _gauss_jordan(A, b):
    """Gauss-Jordan on the entries of [A | b], the pivot of each column the largest |entry| at or
    below the diagonal, found once and moved up with one select per row. (A chain of pairwise
    swaps nests selects whose conditions read the previous ones; fused, XLA recomputes them per
    consumer, a cost exponential in n: an 8 x 8 solve took 1.3 ms in a loop instead of 5 us.)"""
    n = A.shape[0]
    M = [[A[i, j] for j in range(n)] + [b[i]] for i in range(n)]
    for k in range(n):
        if k < n - 1:
            column = jnp.stack([jnp.abs(M[i][k]) for i in range(k, n)])
            p = k + jnp.argmax(column, axis=0)
            pivot_row = [M[k][j] for j in range(n + 1)]
            for j in range(k, n + 1):
                M[k][j] = sum(jnp.where(p == i, M[i][j], 0.0) for i in range(k, n))
            for i in range(k + 1, n):
                for j in range(k, n + 1):
                    M[i][j] = jnp.where(p == i, pivot_row[j], M[i][j])
        inv = 1.0 / M[k][k]
        for i in range(n):
            if i != k:
                f = M[i][k] * inv
                for j in range(k + 1, n + 1):
                    M[i][j] = M[i][j] - f * M[k][j]
    return jnp.stack([M[i][n] / M[i][i] for i in range(n)])


def damper_coefficients(sys: LinearSystem, config: SimConfig, c, command):
    """``(c0, c1)``: the damper coefficients (N s/m) at the start and end of a step from actual
    coefficients ``c`` under ``command`` (clipped to [min, max]): through the exact first-order lag,
    or both the command without one."""
    command = jnp.clip(command, sys.c_min, sys.c_max)
    if config.damper_lag > 0:
        return c, command + (c - command) * jnp.exp(-config.dt / config.damper_lag)
    return command, command


def step(
    sys: LinearSystem,
    disc: Discrete,
    config: SimConfig,
    state: SimState,
    u0,
    u1,
    command,
    mats: StepMatrices | None = None,
) -> SimState:
    """One step of dt from t_k to t_{k+1}: road samples u0 = u_k, u1 = u_{k+1}, damper ``command``
    (N s/m, clipped to each damper's [min, max]). Pure; returns the state at t_{k+1}. ``mats``:
    :func:`step_matrices` of (sys, disc), if already at hand (built with ``sensors=False``, the
    step leaves the sensor signals ``a_end`` and ``v_est`` NaN)."""
    c0, c1 = damper_coefficients(sys, config, state.c, command)
    return _advance(sys, disc, config, state, u0, u1, c0, c1, mats)


def _input_row(lT, x, vx, u0, udot, dc0, dc1):
    """The row ``v = [x, u0, u̇, g0, dc1 l u̇]`` that multiplies ``StepMatrices.big`` (``lT``: its ``lT``)."""
    road_v = _thin_product(udot, lT)
    return jnp.concatenate([x, u0, udot, dc0 * (vx - road_v), dc1 * road_v])


def _advance(sys, disc, config, state, u0, u1, c0, c1, mats=None):
    """:func:`step` with the coefficients (c0, c1) of the step given."""
    if sys.bs.shape[0]:
        sm = stop_matrices(sys, disc, config.dt) if mats is None or mats.stops is None else mats.stops
        return _advance_with_stops(sys, config, state, u0, u1, c0, c1, sm)
    dt = config.dt
    m = disc.Phi.shape[0]
    ns = sys.b.shape[0]
    mats = step_matrices(sys, disc, dt) if mats is None else mats
    n_end = mats.corr.shape[1] - m  # 2 ns, or 0 for matrices without the sensors
    udot = (u1 - u0) / dt
    dc0, dc1 = c0 - sys.c_nom, c1 - sys.c_nom
    road_v = _thin_product(udot, mats.lT)
    yy = _input_row(mats.lT, state.x, state.vx, u0, udot, dc0, dc1) @ mats.big
    vy = yy[m + n_end :]
    z = _small_solve(jnp.eye(ns, dtype=yy.dtype) - disc.S * dc1[None, :], vy)  # = V x1
    w = dc1 * z
    rest = yy[: m + n_end] + _thin_product(w, mats.corr)  # [x1, D q̈1]
    x1 = rest[:m]
    # q̈1 = accelerations(sys, x1, u1, u̇, c1), with g1 = w - dc1 l u̇; a separate product, so a
    # rollout that never reads q̈ (a passive one) has it compiled away
    qdd = jnp.concatenate([x1, u1, udot, w - dc1 * road_v]) @ mats.accT
    if n_end:
        a_end = rest[m:].reshape(2, ns)
        v_est = _velocity_estimates(config, state, a_end)
    else:  # not tracked
        a_end = v_est = jnp.full_like(state.a_end, jnp.nan)
    return SimState(x=x1, c=c1, qdd=qdd, v_est=v_est, udot=udot, vx=z, a_end=a_end)


STOP_NEWTON_ITERATIONS = 2  # per sub-step, from h0: the residual is piecewise linear, exact once the contact set holds
STOP_SUBSTEPS = 2  # sub-steps per step for a model with bump stops (Discrete.sub): a quarter of the error


class StopMatrices(NamedTuple):
    r"""The maps of a step of a model with bump stops (:func:`_advance_with_stops`), stacked as
    :class:`StepMatrices` are (row-vector form: under ``vmap`` each product is one GEMM), on the
    sub-step's discretisation. R: the rows of the stops' strokes and stroke rates
    :math:`\sigma = [s, \dot s]` (2 nst) in the state.

    Sub-step j maps ``[x, u0, u̇, g0, dc1 l u̇, h0]`` (u0 and u̇ the step's: the sub-step's road
    samples folded in) to ``[y, V y, R y - L]`` (L the road's part of σ at the sub-step's end), y
    the state at the sub-step's end with the dampers' and the stops' end values left out:
    :math:`x_1 = y + E_1 w + E_{s1} h_1`."""

    start: jnp.ndarray  # (2n + 2 n_road, 2 nst): [x, u0, u̇] -> σ at the step's start
    big: jnp.ndarray  # (STOP_SUBSTEPS, 2n + 2 n_road + 2 ns + nst, 2n + ns + 2 nst)
    S: jnp.ndarray  # (ns, ns) V E1 of the sub-step
    VEs1: jnp.ndarray  # (ns, nst)
    RE1: jnp.ndarray  # (2 nst, ns)
    REs1: jnp.ndarray  # (2 nst, nst)
    ends: jnp.ndarray  # (ns + nst, 2n): [w, h1] -> x1 - y
    acc: jnp.ndarray  # (2n + 2 n_road + ns + nst, n + 2 ns): [x1, u0, u̇, g1, h1] -> [q̈1, D q̈1]


def stop_matrices(sys: LinearSystem, disc: Discrete, dt: float) -> StopMatrices:
    """Pure: the :class:`StopMatrices` of (sys, disc) at step ``dt`` (s), computed once per rollout."""
    d = disc.sub
    n, nst = sys.M.shape[0], sys.bs.shape[0]
    dtype = sys.M.dtype
    zero = jnp.zeros_like(sys.bs)
    R = jnp.concatenate([jnp.concatenate([sys.bs, zero], 1), jnp.concatenate([zero, sys.bs], 1)])
    zl = jnp.zeros_like(sys.ls)

    def road(a):  # [u0, u̇] -> the road's part of σ at u0 + a dt u̇, (2 n_road, 2 nst)
        return jnp.concatenate([jnp.concatenate([sys.ls, zl]), jnp.concatenate([a * dt * sys.ls, sys.ls])], axis=1).T

    start = jnp.concatenate([R.T, -road(0.0)])
    big = []
    for j in range(STOP_SUBSTEPS):
        a, b = j / STOP_SUBSTEPS, (j + 1) / STOP_SUBSTEPS
        # y = Φ x + Gu0 u_a + Gu1 u_b + Gv u̇ + E0 g0 - E1 (dc1 l u̇) + Es0 h0, u_a,b = u0 + (a, b) dt u̇
        to_y = jnp.concatenate(
            [d.Phi, d.Gu0 + d.Gu1, d.Gv + dt * (a * d.Gu0 + b * d.Gu1), d.E0, -d.E1, d.Es0], axis=1
        ).T
        nx = to_y.shape[0]
        sig_road = jnp.zeros((nx, 2 * nst), dtype).at[2 * n : 2 * n + 2 * sys.ls.shape[1]].set(road(b))
        big.append(jnp.concatenate([to_y, to_y @ d.V.T, to_y @ R.T - sig_road], axis=1))
    Ax, Au, Aud, Ag = _acceleration_rows(sys)
    # [x1, u0, u̇, g1, h1] -> q̈1, u1 = u0 + dt u̇
    acc = jnp.concatenate([Ax, Au, Aud + dt * Au, Ag, -sys.Minv @ sys.bs.T], axis=1)
    D = damper_end_rows(sys).reshape(-1, n)
    return StopMatrices(
        start=start,
        big=jnp.stack(big),
        S=d.S,
        VEs1=d.V @ d.Es1,
        RE1=R @ d.E1,
        REs1=R @ d.Es1,
        ends=jnp.concatenate([d.E1, d.Es1], axis=1).T,
        acc=jnp.concatenate([acc, D @ acc]).T,
    )


def _stop_substep(sys, sm: StopMatrices, j, x, vx, u0, udot, road_v, c0, c1, sig):
    r"""Sub-step j of a model with bump stops, from state x (``vx`` = V x, ``sig`` = σ its stops'
    strokes and rates). Their forces h enter as the dampers' deviations do, linear over the
    sub-step between their values at both ends, the end one implicit:

    .. math:: x_1 = y + E_1 w + E_{s1} h_1, \qquad h_1 = H(s_1, \dot s_1),

    y holding everything known at the start (:math:`E_{s0} h_0` included), w = dc1 ⊙ V x1 the
    dampers' part (linear in x1) and H the stop law of :mod:`vehjax.bumpstop`, piecewise linear in
    the end strokes and stroke rates, which are affine in h1 once the dampers' ns × ns system is
    solved for them: :math:`\sigma_1 = \sigma_0 + \Sigma_h h_1`, and h1 the root of
    :math:`h_1 - H(\sigma_1(h_1)) = 0` (:func:`_contact_forces`). Returns ``(x1, V x1, σ1)``."""
    ns, nst = sys.b.shape[0], sys.bs.shape[0]
    m = x.shape[0]
    dtype = x.dtype
    dc0, dc1 = c0 - sys.c_nom, c1 - sys.c_nom
    h0 = bumpstop.force(sys.stop, sig[:nst], sig[nst:])
    # (behind a barrier, the input row stays one GEMM: XLA would split the product of a
    # concatenation into one per piece, and sum them)
    v = jax.lax.optimization_barrier(jnp.concatenate([x, u0, udot, dc0 * (vx - road_v), dc1 * road_v, h0]))
    out = v @ sm.big[j]
    y, vy, sig_y = out[:m], out[m : m + ns], out[m + ns :]
    # the dampers' part for any h1: V x1 = z0 + Z_h h1, from (I - S diag(dc1)) V x1 = V y + V Es1 h1
    Z = _small_solve(jnp.eye(ns, dtype=dtype) - sm.S * dc1[None, :], jnp.concatenate([vy[:, None], sm.VEs1], 1))
    z0, Z_h = Z[:, 0], Z[:, 1:]
    sig_0 = sig_y + _thin_product(dc1 * z0, sm.RE1.T)
    sig_h = sm.REs1 + sum(sm.RE1[:, k, None] * (dc1[k] * Z_h[k]) for k in range(ns))  # (2 nst, nst)
    h1 = _contact_forces(sys.stop, sig_0, sig_h, h0)
    z1 = z0 + _thin_product(h1, Z_h.T)
    x1 = y + jnp.concatenate([dc1 * z1, h1]) @ sm.ends
    return x1, z1, sig_0 + _thin_product(h1, sig_h.T)


def _contact_residual(stop, sig_0, sig_h, h):
    r"""``(r, J)``: the residual :math:`r = h - H(\sigma_0 + \Sigma_h h)` of the stops' forces h
    (N) and its Jacobian :math:`J = I - \partial H/\partial\sigma\,\Sigma_h` there."""
    nst = h.shape[0]
    sig = sig_0 + _thin_product(h, sig_h.T)
    H, ds, dsd = bumpstop.force_and_slopes(stop, sig[:nst], sig[nst:])
    J = jnp.eye(nst, dtype=h.dtype) - ds[:, None] * sig_h[:nst] - dsd[:, None] * sig_h[nst:]
    return h - H, J


@jax.custom_jvp
def _contact_forces(stop, sig_0, sig_h, h0):
    r"""The stops' end forces :math:`h_1` (N, (nst,)), the root of :math:`h - H(\sigma_0 +
    \Sigma_h h) = 0` (H the stop law, σ their strokes and rates): Newton's method from the start's
    forces h0 with H's slopes where it is, :data:`STOP_NEWTON_ITERATIONS` times (a fixed count,
    unrolled: jit-able; the residual is piecewise linear, so Newton is exact once the contact set
    holds). A contact damping's jump at first contact can leave no exact root, and Newton then
    alternates between in and out of contact: the iterate of the smallest residual is kept.

    Derivatives by implicit differentiation at the root, :math:`J\,\dot h_1 = -\dot r` (J, r
    of :func:`_contact_residual`, r's tangent with h held at h1): one solve with J (J^T in
    reverse mode) instead of differentiating through the iterations and their selects: the same
    derivative where Newton has converged, for less (docs/performance.md, "Learning")."""
    h, best, best_r = h0, h0, jnp.asarray(jnp.inf, h0.dtype)
    for _ in range(STOP_NEWTON_ITERATIONS):
        r, J = _contact_residual(stop, sig_0, sig_h, h)
        size = jnp.sum(r * r)
        better = size < best_r
        best, best_r = jnp.where(better, h, best), jnp.where(better, size, best_r)
        h = h - _stop_solve(J, r)
    return jnp.where(jnp.sum(_contact_residual(stop, sig_0, sig_h, h)[0] ** 2) <= best_r, h, best)


@_contact_forces.defjvp
def _contact_forces_jvp(primals, tangents):
    stop, sig_0, sig_h, h0 = primals
    h1 = _contact_forces(stop, sig_0, sig_h, h0)
    # r's tangent with h held at h1, and J there, from one evaluation (J's own tangent is unused)
    (_, J), (dr, _) = jax.jvp(lambda *a: _contact_residual(*a, h1), (stop, sig_0, sig_h), tangents[:3])
    dh = jax.lax.custom_linear_solve(
        lambda v: _thin_product(v, J.T),
        dr,
        solve=lambda _, b: _stop_solve(J, b),
        transpose_solve=lambda _, b: _stop_solve(J.T, b),
    )
    return h1, -dh


def _stop_solve(J, r):
    r"""Solve J δ = r for the stops' Newton step, :math:`J = I + \mathrm{diag}(k) C_s +
    \mathrm{diag}(c) C_v`: k, c ≥ 0 the stop law's slopes in the stroke and its rate, :math:`C_s,
    C_v` the sub-step's compliances (-Σ_h), positive semi-definite and nearly proportional. With
    one diagonal D the leading minors are :math:`\det(I + D^{1/2} C D^{1/2}) \ge 1`, and
    :math:`J^T`'s are the same, so Gauss-Jordan needs no pivoting (on truck48 with stops every
    pivot is its row's largest entry: tests/test_bumpstop_sim.py). In array form, one row
    operation per column (a few fused loops under ``vmap``; the entry-by-entry form of
    :func:`_gauss_jordan` compiles to far more), on [J | r] materialised once (fused into each
    elimination, J's construction is recomputed per entry)."""
    n = J.shape[0]
    M = jax.lax.optimization_barrier(jnp.concatenate([J, r[:, None]], axis=1))
    for k in range(n):
        row = M[k] / M[k, k]
        M = (M - M[:, k : k + 1] * row[None, :]).at[k].set(row)
    return M[:, n]


def _advance_with_stops(sys, config, state, u0, u1, c0, c1, sm: StopMatrices):
    """:func:`_advance` for a model with bump stops: :data:`STOP_SUBSTEPS` sub-steps
    (:func:`_stop_substep`, on ``disc.sub``), the road's first-order hold and the damper coefficient
    (its exact lag) sampled at their ends."""
    dt = config.dt
    m = STOP_SUBSTEPS
    nst = sys.bs.shape[0]
    udot = (u1 - u0) / dt
    road_v = sys.l @ udot
    if config.damper_lag > 0:  # the exact lag at the sub-steps' ends: c = cmd + (c0 - cmd) exp(-t / lag)
        decay = math.exp(-dt / config.damper_lag)
        command = (c1 - c0 * decay) / (1 - decay)
        coefficient = [command + (c0 - command) * decay ** (j / m) for j in range(m + 1)]
    else:
        coefficient = [c0 + (j / m) * (c1 - c0) for j in range(m + 1)]
    x, vx = state.x, state.vx
    sig = jnp.concatenate([x, u0, udot]) @ sm.start
    for j in range(m):
        x, vx, sig = _stop_substep(sys, sm, j, x, vx, u0, udot, road_v, coefficient[j], coefficient[j + 1], sig)
    h1 = bumpstop.force(sys.stop, sig[:nst], sig[nst:])
    n = sys.M.shape[0]
    out = jnp.concatenate([x, u0, udot, (c1 - sys.c_nom) * (vx - road_v), h1]) @ sm.acc
    qdd, a_end = out[:n], out[n:].reshape(2, -1)
    return SimState(x=x, c=c1, qdd=qdd, v_est=_velocity_estimates(config, state, a_end), udot=udot, vx=vx, a_end=a_end)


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


def trajectory_accelerations(sys: LinearSystem, traj: Trajectory):
    """q̈ at every sample (N+1, n), at t_k⁺."""
    return jax.vmap(lambda x, u, ud, c: accelerations(sys, x, u, ud, c))(traj.x, traj.u, traj.udot, traj.c)


def output_names(topology: Topology) -> tuple[str, ...]:
    """Every output channel, in the order :func:`outputs` returns them: for each point
    ``<point>.a<x|y|z>``, ``.v…``, ``.d…`` (vehicle axes), every DOF ``<body>.<dof>``, for each
    mount ``<mount>.stroke<x|y|z>`` (local axes), for each semi-active damper ``<mount>.force<axis>``,
    for each bump stop ``<mount>.stop_force``."""
    names = [f"{p}.{kind}{ax}" for p in topology.point_names for kind in ("a", "v", "d") for ax in AXES]
    names += list(topology.dofs)
    names += [f"{m}.stroke{ax}" for m in topology.mount_names for ax in AXES]
    names += [f"{topology.mount_names[s.mount]}.force{AXES[s.axis]}" for s in topology.semi_active]
    names += [f"{topology.mount_names[s.mount]}.stop_force" for s in topology.bump_stops]
    return tuple(names)


class OutputMap(NamedTuple):
    """The linear output channels (all but damper forces, in :func:`output_names` order):
    ``y = Cd q + Cv q̇ + Ca q̈ + Du u``. Shared by the time and frequency domains."""

    Cd: jnp.ndarray  # (n_lin, n)
    Cv: jnp.ndarray  # (n_lin, n)
    Ca: jnp.ndarray  # (n_lin, n)
    Du: jnp.ndarray  # (n_lin, n_road)


def output_map(sys: LinearSystem) -> OutputMap:
    """Pure: point accelerations/velocities/displacements, DOFs, mount strokes as linear maps."""
    n, n_road = sys.M.shape[0], sys.Kr.shape[1]
    n_pt, n_m = sys.P.shape[0], sys.B.shape[0]
    dtype = sys.M.dtype
    P = sys.P.reshape(n_pt, 1, 3, n)
    zero_p = jnp.zeros_like(P)

    def rows(point_a, point_v, point_d, dof, stroke):
        pts = jnp.concatenate([point_a, point_v, point_d], axis=1).reshape(n_pt * 9, n)
        return jnp.concatenate([pts, dof, stroke.reshape(n_m * 3, n)])

    zero_m, zero_n = jnp.zeros((n_m, 3, n), dtype), jnp.zeros((n, n), dtype)
    eye = jnp.eye(n, dtype=dtype)
    return OutputMap(
        Cd=rows(zero_p, zero_p, P, eye, sys.B),
        Cv=rows(zero_p, P, zero_p, zero_n, zero_m),
        Ca=rows(P, zero_p, zero_p, zero_n, zero_m),
        Du=jnp.concatenate([jnp.zeros((n_pt * 9 + n, n_road), dtype), sys.lift.reshape(n_m * 3, n_road)]),
    )


def outputs(sys: LinearSystem, traj: Trajectory):
    """All output channels (N+1, n_outputs) in :func:`output_names` order: point accelerations,
    velocities, displacements (vehicle axes; m/s², m/s, m), DOFs (m, rad), mount strokes (elongation
    along local axes from the static length, m), semi-active damper forces and bump-stop forces (N,
    resisting extension positive), at t_k⁺."""
    n = sys.M.shape[0]
    q, qd = traj.x[:, :n], traj.x[:, n:]
    qdd = trajectory_accelerations(sys, traj)
    m = output_map(sys)
    linear = q @ m.Cd.T + qd @ m.Cv.T + qdd @ m.Ca.T + traj.u @ m.Du.T
    force = traj.c * (qd @ sys.b.T - traj.udot @ sys.l.T)
    if sys.bs.shape[0]:
        stops = jax.vmap(lambda x, u, ud: stop_forces(sys, x, u, ud))(traj.x, traj.u, traj.udot)
        return jnp.concatenate([linear, force, stops], axis=1)
    return jnp.concatenate([linear, force], axis=1)


def simulate(
    model: Model,
    road,
    controller=None,
    ctrl_params=None,
    config: SimConfig = SimConfig(),
    *,
    progress=None,
    chunk: int = 5000,
):
    """Convenience, in float64: simulate ``model`` from rest over ``road`` (N+1, n_road) samples at
    ``config.dt`` and return ``(names, values)``, values (N+1, n_outputs) NumPy in
    :func:`output_names` order. Default controller: passive at the model file's setting. Long runs
    go in chunks of ``chunk`` steps (one compilation), calling ``progress(steps_done, n_steps)``."""
    if controller is None:
        controller, ctrl_params = passive(), passive_params(model)
    road = np.asarray(road, dtype=float)
    n_steps = road.shape[0] - 1
    with jax.enable_x64(True):
        cp = as_jax(ctrl_params)
        sys, disc = system(model, config.dt)
        state, cstate = initial_state(sys), controller.init(cp, sys.b.shape[0])
        pieces = []
        for start in range(0, n_steps, chunk):
            seg = road[start : start + chunk + 1]
            n_seg = seg.shape[0] - 1
            if n_seg < chunk and start > 0:  # pad the last chunk (constant road) to reuse the compiled scan
                seg = np.concatenate([seg, np.repeat(seg[-1:], chunk - n_seg, axis=0)])
            traj, new_state, new_cstate = _chunk_jit(sys, disc, config, jnp.asarray(seg), controller, cp, state, cstate)
            values = np.asarray(_outputs_jit(sys, traj))
            if n_seg < chunk and start > 0:
                values = values[: n_seg + 1]
                # the padded steps ran on past the data: no state to carry on (this was the last chunk)
            pieces.append(values if start + chunk >= n_steps else values[:-1])
            state, cstate = new_state, new_cstate
            if progress is not None:
                progress(min(start + chunk, n_steps), n_steps)
        return output_names(model.topology), np.concatenate(pieces)


_chunk_jit = jax.jit(rollout_from, static_argnums=(2, 4))
_outputs_jit = jax.jit(outputs)
