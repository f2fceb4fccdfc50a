"""The step of a model with bump stops: :data:`STOP_SUBSTEPS` sub-steps, in each the stops' end
forces the root of the piecewise-linear stop law (Newton, :func:`_contact_forces`, differentiated
implicitly at the root by its own JVP rule)."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import bumpstop
from ._config import SimState, _velocity_estimates
from ._discretize import STOP_SUBSTEPS, Discrete
from ._dynamics import _acceleration_rows, damper_end_rows
from ._linalg import _small_solve, _thin_product
from ._system import LinearSystem

STOP_NEWTON_ITERATIONS = 2  # per sub-step, from h0: the residual is piecewise linear, exact once the contact set holds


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
