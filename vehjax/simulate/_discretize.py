"""The exact discretisation at a step dt (:class:`Discrete`, the Van Loan blocks of the package
docstring) from φ-functions of the state matrix (:func:`phi_functions`, on a :func:`balance`-d
matrix), and :func:`discrete_system` / :func:`system`, a model's system and discretisation at once."""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..assembly import as_jax
from ..model import Model, Topology
from ._system import LinearSystem, linear_system

STOP_SUBSTEPS = 2  # sub-steps per step for a model with bump stops (Discrete.sub): a quarter of the error


class Discrete(NamedTuple):
    """The exact discretisation at step dt (a pytree; see :mod:`vehjax.simulate`)."""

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
