r"""Bump stops: the elastic end stops of mounts, as the non-linear forces they are.

A stop sits on one local axis of a mount (``bump_stop = { axis, clearance, stiffness | curve,
damping }`` in the model file). Its stroke :math:`s` is the relative displacement along that axis,
the ``body`` end minus the ``to`` end (m; for a cab mount on the frame with axis z up, :math:`s > 0`
is rebound, the cab rising from the frame), the ground end of a road mount moving with the road.
The stop is free for :math:`-c_c < s < c_r` (compression and rebound clearances) and beyond them
penetrated by

.. math:: p_r = \max(s - c_r, 0), \qquad p_c = \max(-c_c - s, 0).

Its elastic force :math:`F(p)` is the force–deflection curve (points :math:`(p_i, F_i)` from
(0, 0), interpolated linearly, extended past the last point with its last slope; a ``stiffness``
k is the curve :math:`F = k p`). While in contact a damping :math:`c` acts on the stroke rate
:math:`\dot s`. The force *resisting extension* (N, the sign of a damper's force :math:`c\,v`; on
the DOFs it is :math:`-b^T h`, b the stroke's row) is

.. math:: h = \begin{cases} \max\big(F(p_r) + c\,\dot s,\ 0\big) & p_r > 0 \\
                            \min\big(-F(p_c) + c\,\dot s,\ 0\big) & p_c > 0 \\
                            0 & \text{otherwise,} \end{cases}

so a stop pushes the pair back towards its free range and never pulls (its damping cannot hold a
separating pair together). The energy it stores is :math:`U = \int_0^{p} F\,dp` of the
penetrated side, piecewise quadratic in p.

Everything here is pure JAX over the ``params["bump_stop"]`` group (``compression``, ``rebound``,
``damping``, ``scale`` (nst,), ``curve_p``, ``curve_f`` (nst, m)), batched over the stops; a stop's
force law is its curve's forces times its ``scale`` (1 unless the file or a fit sets it; a
hand-made group may leave it out).
"""

from __future__ import annotations

import jax.numpy as jnp


def hinges(curve_p, curve_f):
    r"""``(knots, dslope)`` (nst, m - 1): the curve as a sum of hinges,
    :math:`F(p) = \sum_i \Delta k_i \max(p - p_i, 0)` over its points :math:`p_i` but the last,
    :math:`\Delta k_i` the change of slope at :math:`p_i` (the first slope at :math:`p_0 = 0`): the
    linear interpolation extended with its last slope, exactly, in a form that is elementwise (no
    segment search) and so fuses into one loop under ``vmap``."""
    slopes = jnp.diff(curve_f, axis=-1) / jnp.diff(curve_p, axis=-1)
    dslope = slopes - jnp.concatenate([jnp.zeros_like(slopes[..., :1]), slopes[..., :-1]], axis=-1)
    return curve_p[..., :-1], dslope


def curve_force(curve_p, curve_f, p):
    """F(p) (N) for penetrations p (m, one per stop): the curve interpolated linearly, extended with
    its last slope, 0 for p <= 0."""
    return curve_force_and_slope(curve_p, curve_f, p)[0]


def curve_force_and_slope(curve_p, curve_f, p):
    """``(F(p), F'(p))`` (N, N/m) for penetrations p (m), from :func:`hinges`."""
    knots, dslope = hinges(curve_p, curve_f)
    f = k = jnp.zeros_like(p)
    for i in range(knots.shape[-1]):  # a few points: unrolled, elementwise (a reduction is a kernel of its own)
        past = p - knots[..., i]
        f = f + dslope[..., i] * jnp.maximum(past, 0.0)
        k = k + jnp.where(past > 0, dslope[..., i], 0.0)
    return f, k


def curve_energy(curve_p, curve_f, p):
    """U(p) = ∫_0^p F dp (J), the energy a stop stores at penetration p (0 for p <= 0)."""
    knots, dslope = hinges(curve_p, curve_f)
    return sum(0.5 * dslope[..., i] * jnp.maximum(p - knots[..., i], 0.0) ** 2 for i in range(knots.shape[-1]))


def scaled_forces(stop):
    """The curves' forces (nst, m) times each stop's ``scale``."""
    return stop["curve_f"] * stop["scale"][..., None] if "scale" in stop else stop["curve_f"]


def penetrations(stop, s):
    """``(p_r, p_c)``: the rebound and compression penetrations (m) of strokes s (m)."""
    return jnp.maximum(s - stop["rebound"], 0.0), jnp.maximum(-stop["compression"] - s, 0.0)


def force(stop, s, sdot):
    """The stops' forces resisting extension h (N) at strokes s (m) and stroke rates sdot (m/s)
    (the module docstring's h)."""
    return force_and_slopes(stop, s, sdot)[0]


def force_and_slopes(stop, s, sdot):
    """``(h, ∂h/∂s, ∂h/∂ṡ)`` (N, N/m, N s/m) at strokes s and stroke rates sdot: :func:`force` and
    its slopes where it is (0 out of contact and where the clamp to a pushing force holds)."""
    pr, pc = penetrations(stop, s)
    fr, kr = curve_force_and_slope(stop["curve_p"], scaled_forces(stop), pr)
    fc, kc = curve_force_and_slope(stop["curve_p"], scaled_forces(stop), pc)
    damping = stop["damping"] * sdot
    hr, hc = fr + damping, -fc + damping
    rebound, compression = (pr > 0) & (hr > 0), (pc > 0) & (hc < 0)
    h = jnp.where(rebound, hr, jnp.where(compression, hc, 0.0))
    dh_ds = jnp.where(rebound, kr, jnp.where(compression, kc, 0.0))
    dh_dsdot = jnp.where(rebound | compression, stop["damping"], 0.0)
    return h, dh_ds, dh_dsdot


def energy(stop, s):
    """The elastic energy the stops store at strokes s (J, one per stop)."""
    pr, pc = penetrations(stop, s)
    forces = scaled_forces(stop)
    return curve_energy(stop["curve_p"], forces, pr) + curve_energy(stop["curve_p"], forces, pc)


def in_contact(stop, s):
    """Whether each stop is penetrated at strokes s."""
    pr, pc = penetrations(stop, s)
    return (pr > 0) | (pc > 0)
