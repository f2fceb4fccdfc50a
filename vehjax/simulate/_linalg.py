"""Small dense products and solves written so that a batch under ``vmap`` fuses into a few
elementwise loops (a GEMM or LAPACK call per environment and step costs far more than its flops)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
    consumer, a cost exponential in n: docs/performance.md, "Design measurements".)"""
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
