r"""Levenberg–Marquardt for the fit's least-squares problem: one jitted step, for one fit or a batch.

It solves :math:`\min_z \tfrac12\,\lVert r(z)\rVert^2` (:func:`vehjax.sysid.problem.residuals`).
The Jacobian is exact (``jax.jacfwd`` through the simulation or the FRF). The step solves
:math:`(J^TJ + \lambda\,\mathrm{diag}(J^TJ))\,\delta = -J^Tr` through the SVD of J with unit
columns, leaving out directions the data do not see (:data:`~vehjax.sysid.uncertainty.RCOND`,
:data:`~vehjax.sysid.uncertainty.DEAD_SENSITIVITY`; so an unidentifiable parameter stays put); λ
follows Nielsen's gain-ratio rule; it stops when the predicted or achieved relative decrease of the
cost falls below ``ftol``, the step (in z) below ``xtol`` or the gradient below ``gtol`` (cosine
between r and each column of J). One jitted step serves a single fit, multi-start and a batch of
datasets alike (``vmap``, split over the devices by :mod:`vehjax.sharding`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .. import sharding
from .parameters import log_values
from .problem import Spec, residuals
from .uncertainty import DEAD_SENSITIVITY, RCOND


class Tolerances(NamedTuple):
    """When a fit stops (hashable: part of the jit cache key); see the module docstring."""

    xtol: float
    ftol: float
    gtol: float


class LMState(NamedTuple):
    """The state of one fit (or, with a leading batch axis, of many)."""

    z: jnp.ndarray  # (p,) the accepted point
    r: jnp.ndarray  # (m,) residuals there
    J: jnp.ndarray  # (m, p) their Jacobian
    cost: jnp.ndarray  # 0.5 |r|^2 (inf before the first evaluation)
    z_try: jnp.ndarray  # the point to evaluate next
    pred: jnp.ndarray  # predicted decrease of the cost at z_try
    lam: jnp.ndarray
    nu: jnp.ndarray
    done: jnp.ndarray
    converged: jnp.ndarray
    n_iter: jnp.ndarray


def init(z0, m: int, lam0=1e-3) -> LMState:
    """The state before the first evaluation at the starts ``z0`` (..., p), for m residuals."""
    z0 = jnp.asarray(z0)
    p = z0.shape[-1]
    batch = z0.shape[:-1]

    def f(shape, v, dt=z0.dtype):
        return jnp.full(batch + shape, v, dt)

    return LMState(
        z=z0,
        r=f((m,), 0.0),
        J=f((m, p), 0.0),
        cost=f((), jnp.inf),
        z_try=z0,
        pred=f((), jnp.inf),
        lam=f((), lam0),
        nu=f((), 2.0),
        done=f((), False, bool),
        converged=f((), False, bool),
        n_iter=f((), 0, jnp.int32),
    )


def step(spec: Spec, tol: Tolerances, base, data, s: LMState) -> LMState:
    """One iteration: evaluate ``s.z_try``, accept or reject it, propose the next point (a done
    state is returned unchanged)."""
    xtol, ftol, gtol = tol

    def fun(z):
        return residuals(spec, base, data, z)

    J_t, r_t = jax.jacfwd(lambda z: (fun(z), fun(z)), has_aux=True)(s.z_try)
    cost_t = 0.5 * jnp.sum(r_t**2)
    ok = jnp.isfinite(cost_t) & jnp.all(jnp.isfinite(J_t))
    first = ~jnp.isfinite(s.cost)
    accept = ok & (first | (cost_t < s.cost))
    rho = jnp.where(first, 1.0, (s.cost - cost_t) / s.pred)
    lam = jnp.where(first, s.lam, jnp.where(accept, s.lam * jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3), s.lam * s.nu))
    nu = jnp.where(accept, 2.0, s.nu * 2)
    z = jnp.where(accept, s.z_try, s.z)
    r = jnp.where(accept, r_t, s.r)
    J = jnp.where(accept, J_t, s.J)
    cost = jnp.where(accept, cost_t, s.cost)
    # the next proposal: (JᵀJ + λ diag(JᵀJ)) δ = −Jᵀr, solved as (Jₙᵀ Jₙ + λ I) δₙ = −Jₙᵀ r with
    # unit-norm columns Jₙ through the SVD, without the directions the data do not see (columns of
    # no sensitivity, singular values below RCOND): those parameters stay where they are
    g = J.T @ r
    H = J.T @ J
    dg = jnp.diag(H)
    norms = jnp.sqrt(dg)
    # sensitivity per log p (not per z, which a bound's logistic map can flatten)
    _, dlog = jax.jvp(lambda z_: log_values(spec.bound_code, z_, data["lo"], data["hi"]), (z,), (jnp.ones_like(z),))
    sens = norms / jnp.maximum(jnp.abs(dlog), 1e-300)
    alive = sens > DEAD_SENSITIVITY * jnp.max(sens)
    inv = jnp.where(alive, 1.0 / jnp.where(alive, norms, 1.0), 0.0)
    # SVD of the tall Jₙ as QR, then the SVD of the small R (Jₙ = Q U_R S Vᵀ; what LAPACK does for
    # a tall matrix anyway). Written out because a tall gesdd inside this program deadlocked XLA's
    # CPU runtime when two devices ran it at once (2-CPU-device sharded fit_batch, jax 0.10.2)
    Q, R = jnp.linalg.qr(J * inv[None, :])
    UR, S, Vt = jnp.linalg.svd(R, full_matrices=False)
    coef = jnp.where(S > RCOND * S[0], S / (S**2 + lam), 0.0)
    delta = -(Vt.T @ (coef * (UR.T @ (Q.T @ r)))) * inv
    pred = -(g @ delta + 0.5 * delta @ H @ delta)
    cosine = jnp.max(jnp.abs(g) / (jnp.sqrt(dg) * jnp.sqrt(2 * cost) + 1e-300))
    small_step = accept & ~first & (jnp.max(jnp.abs(s.z_try - s.z)) < xtol)
    small_gain = accept & ~first & (s.cost - cost_t <= ftol * cost)
    converged = small_step | small_gain | (pred <= ftol * cost) | (cosine <= gtol) | (cost == 0)
    failed = ~jnp.isfinite(cost) | (lam > 1e16)
    new = LMState(
        z=z,
        r=r,
        J=J,
        cost=cost,
        z_try=z + delta,
        pred=pred,
        lam=lam,
        nu=nu,
        done=converged | failed,
        converged=converged & ~failed,
        n_iter=s.n_iter + 1,
    )
    return jax.tree.map(lambda old, n: jnp.where(s.done, old, n), s, new)


@functools.lru_cache(maxsize=16)
def sharded_step(spec: Spec, tol: Tolerances, mesh):
    """The batched LM step split over the devices of ``mesh`` (None: every device; one device: a
    plain jitted vmap). Takes and returns batches padded to the device count."""
    return sharding.sharded_vmap(functools.partial(step, spec, tol), mesh=mesh, cut=False)


single_step = jax.jit(step, static_argnums=(0, 1))  # a batch of one: no vmap (compiles faster)
