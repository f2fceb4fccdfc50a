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
``damping`` (nst,), ``curve_p``, ``curve_f`` (nst, m)), batched over the stops.
"""

from __future__ import annotations

import jax.numpy as jnp


def _segment(curve_p, curve_f, p):
    """Per stop, the index i of the curve segment [p_i, p_{i+1}] holding p (the last one beyond),
    its start and its slope."""
    m = curve_p.shape[-1]
    i = jnp.clip(jnp.sum(p[..., None] >= curve_p[..., 1:], axis=-1), 0, m - 2)
    take = lambda a, j: jnp.take_along_axis(a, j[..., None], axis=-1)[..., 0]  # noqa: E731
    p0, f0 = take(curve_p, i), take(curve_f, i)
    slope = (take(curve_f, i + 1) - f0) / (take(curve_p, i + 1) - p0)
    return p0, f0, slope


def curve_force(curve_p, curve_f, p):
    """F(p) (N) for penetrations p (m, one per stop): the curve interpolated linearly, extended with
    its last slope, 0 for p <= 0."""
    p0, f0, slope = _segment(curve_p, curve_f, p)
    return jnp.where(p > 0, f0 + slope * (p - p0), 0.0)


def curve_energy(curve_p, curve_f, p):
    """U(p) = ∫_0^p F dp (J), the energy a stop stores at penetration p (0 for p <= 0)."""
    p0, f0, slope = _segment(curve_p, curve_f, p)
    # the areas of the whole segments before segment i, then the part of segment i up to p
    widths = jnp.diff(curve_p, axis=-1)
    areas = 0.5 * (curve_f[..., 1:] + curve_f[..., :-1]) * widths
    before = jnp.sum(jnp.where(curve_p[..., 1:] <= p0[..., None], areas, 0.0), axis=-1)
    d = p - p0
    inside = f0 * d + 0.5 * slope * d * d
    return jnp.where(p > 0, before + inside, 0.0)


def penetrations(stop, s):
    """``(p_r, p_c)``: the rebound and compression penetrations (m) of strokes s (m)."""
    return jnp.maximum(s - stop["rebound"], 0.0), jnp.maximum(-stop["compression"] - s, 0.0)


def force(stop, s, sdot):
    """The stops' forces resisting extension h (N) at strokes s (m) and stroke rates sdot (m/s)
    (the module docstring's h)."""
    pr, pc = penetrations(stop, s)
    fr = curve_force(stop["curve_p"], stop["curve_f"], pr)
    fc = curve_force(stop["curve_p"], stop["curve_f"], pc)
    damping = stop["damping"] * sdot
    return jnp.where(pr > 0, jnp.maximum(fr + damping, 0.0), jnp.where(pc > 0, jnp.minimum(-fc + damping, 0.0), 0.0))


def energy(stop, s):
    """The elastic energy the stops store at strokes s (J, one per stop)."""
    pr, pc = penetrations(stop, s)
    return curve_energy(stop["curve_p"], stop["curve_f"], pr) + curve_energy(stop["curve_p"], stop["curve_f"], pc)


def in_contact(stop, s):
    """Whether each stop is penetrated at strokes s."""
    pr, pc = penetrations(stop, s)
    return (pr > 0) | (pc > 0)
