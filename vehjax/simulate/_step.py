"""One step of dt (:func:`step`): the step's maps stacked into one product (:class:`StepMatrices`)
and the dampers' ns × ns solve; a model with bump stops steps through :mod:`._contact`."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ._config import SimConfig, SimState, _velocity_estimates, damper_coefficients
from ._contact import StopMatrices, _advance_with_stops, stop_matrices
from ._discretize import Discrete
from ._dynamics import _acceleration_rows, damper_end_rows
from ._linalg import _small_solve, _thin_product
from ._system import LinearSystem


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
