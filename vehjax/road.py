r"""Road inputs: ISO 8608 random roads and deterministic events, as tyre-ground displacement channels.

Conventions. Vehicle axes x forward, y left, z up; SI units (m, s). A *road channel* is the vertical
displacement u (m, positive up) of one tyre's ground end, sampled at times :math:`t_k`. Between
samples the simulator uses linear interpolation (first-order hold), so the channel velocity
:math:`\dot u` it sees is the derivative of that interpolant: piecewise constant,
:math:`(u_{k+1} - u_k)/(t_{k+1} - t_k)` on each interval.

Road position. The vehicle drives in +s along the road at constant ``speed`` v. Tyre *i* (at
vehicle x-coordinate :math:`x_i`) is at

.. math::  s_i(t) = s_0 + v\,t - (x_{max} - x_i),

so the front-most tyre starts at :math:`s_0` and a tyre a distance L behind it sees the same road
exactly L/v later: :math:`u_i(t) = u_{front}(t - L/v)` (:func:`road_positions`). Tyres with
:math:`y_i > 0` run on the left wheel track, :math:`y_i < 0` on the right, :math:`y_i = 0` on the mean
of the two (:func:`channels_from_tracks`). Every channel function below goes through these two.

ISO 8608 random road. Displacement PSD (one-sided, in spatial frequency n, cycles/m)

.. math::  G_d(n) = G_d(n_0)\,(n/n_0)^{-2}, \qquad n_0 = 0.1\ \mathrm{cycles/m},

with :math:`G_d(n_0)` = 16, 64, 256, 1024, 4096, 16384, 65536, 262144 × 1e-6 m³ for classes A…H
(the geometric mean of each class range). It is synthesised on the grid :math:`s_j = j\,\Delta s`,
j = 0…N−1, of length :math:`L_r = N\Delta s` on the lines :math:`n_k = k/L_r` that lie in the band
:math:`[n_{lo}, n_{hi}]` (default 0.01–10 cycles/m, i.e. wavelengths 100 m to 0.1 m) and strictly
between 0 and the grid's Nyquist frequency :math:`1/(2\Delta s)`. Outside the band the PSD is zero.
Each line gets a complex Gaussian coefficient (random amplitude and phase, so the profile is a
Gaussian process) whose real and imaginary parts have variance :math:`G_d(n_k)\,\Delta n`,
:math:`\Delta n = 1/L_r`; the expected one-sided PSD is then :math:`G_d(n_k)` on every line. The
profile is the inverse real FFT, hence periodic with period :math:`L_r`.

Left/right coherence: the isotropic road model of Dodds & Robson (1973) and Kamash & Robson (1978)
(a surface whose statistics do not depend on direction). For an isotropic surface with the profile
PSD above (waviness 2) the cross-PSD of two tracks a distance B apart is real and evaluates in
closed form to :math:`\rho(n)\,G_d(n)` with

.. math::  \rho(n) = x\,K_1(x), \qquad x = 2\pi n B,

(:math:`K_1` the modified Bessel function of the second kind; ρ → 1 as nB → 0), so the
magnitude-squared coherence is :math:`\rho(n)^2`. Per line, the right track's coefficient is
:math:`\rho\,c_L + \sqrt{1-\rho^2}\,c'` with :math:`c'` independent of the left track's :math:`c_L`.

- C. J. Dodds, J. D. Robson, "The description of road surface roughness", J. Sound Vib. 31(2),
  175–183, 1973.
- K. M. A. Kamash, J. D. Robson, "The application of isotropy in road surface modelling",
  J. Sound Vib. 57(1), 89–100, 1978.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i1

N0 = 0.1  # cycles/m, ISO 8608 reference spatial frequency
ISO8608_GD0 = {c: 16e-6 * 4**i for i, c in enumerate("ABCDEFGH")}  # Gd(n0), m^3
DEFAULT_BAND = (0.01, 10.0)  # cycles/m
DEFAULT_TRACK_WIDTH = 1.8  # m, a truck


# ----------------------------------------------------------------------------- ISO 8608 spectrum


def iso8608_gd0(road_class):
    """Gd(n0) (m³) of an ISO 8608 class letter ``"A"``…``"H"``; a sequence of letters gives an array.

    Anything else (a number or array of Gd(n0) values in m³) is returned unchanged.
    """
    if isinstance(road_class, str):
        if road_class not in ISO8608_GD0:
            raise ValueError(
                f"unknown ISO 8608 road class {road_class!r}: valid classes are "
                f"{', '.join(ISO8608_GD0)} (or give Gd(n0) in m^3 as a number)"
            )
        return ISO8608_GD0[road_class]
    if isinstance(road_class, (list, tuple)):
        return jnp.asarray([iso8608_gd0(c) for c in road_class])
    return road_class


def iso8608_psd(n, gd0):
    """One-sided displacement PSD ``Gd(n) = gd0 (n/n0)^-2`` (m³) at spatial frequency n (cycles/m).

    This is the model spectrum, without the band limits of the synthesised road.
    """
    return gd0 * (jnp.asarray(n) / N0) ** -2


# Abramowitz & Stegun 9.8.7 (x ≤ 2, in (x/2)²) and 9.8.8 (x > 2, in 2/x), highest power first.
_K1_SMALL = (-0.00004686, -0.00110404, -0.01919402, -0.18156897, -0.67278579, 0.15443144, 1.0)
_K1_LARGE = (-0.00068245, 0.00325614, -0.00780353, 0.01504268, -0.03655620, 0.23498619, 1.25331414)


def _x_k1(x):
    """x·K₁(x) for x ≥ 0 (→ 1 at x = 0), |relative error| < 3e-7."""
    xs = jnp.clip(x, 1e-12, 2.0)  # below the floor x K1(x) = 1 to within 1e-23
    small = xs * jnp.log(xs / 2.0) * i1(xs) + jnp.polyval(jnp.asarray(_K1_SMALL), xs * xs / 4.0)
    xl = jnp.maximum(x, 2.0)
    large = jnp.sqrt(xl) * jnp.exp(-xl) * jnp.polyval(jnp.asarray(_K1_LARGE), 2.0 / xl)
    return jnp.where(x <= 2.0, small, large)


def isotropic_coherence(n, track_width=DEFAULT_TRACK_WIDTH):
    """Isotropic-road left/right correlation ρ(n) = x K₁(x), x = 2π n B (module docstring).

    ``n`` in cycles/m, ``track_width`` B in m. Real, in (0, 1]; the magnitude-squared coherence
    between the two wheel tracks is ``ρ(n)**2``.
    """
    return _x_k1(2.0 * jnp.pi * jnp.asarray(n) * track_width)


def _n_samples(length, ds):
    """Smallest even N with N·ds ≥ length."""
    return 2 * max(1, math.ceil(length / (2.0 * ds) - 1e-9))


def iso8608_profiles(key, gd0, length, ds, *, track_width=DEFAULT_TRACK_WIDTH, band=DEFAULT_BAND):
    """Left and right wheel-track profiles of an ISO 8608 road, shape (2, N), z (m) at s = j·ds.

    Args:
        key: JAX PRNG key.
        gd0: Gd(n0) in m³ (a float or traced scalar; :func:`iso8608_gd0` turns a letter into it).
        length: minimum road length (m, static); N is the smallest even number with N·ds ≥ length.
        ds: sample spacing (m, static).
        track_width: distance B between the wheel tracks (m), for :func:`isotropic_coherence`.
        band: ``(n_lo, n_hi)`` cycles/m (static); lines outside it, at 0 and at Nyquist are zero.

    Spectral synthesis as in the module docstring. Row 0 is the left track, row 1 the right.
    """
    n_samples = _n_samples(length, ds)
    return _profiles(key, gd0, track_width, n_samples=n_samples, ds=float(ds), band=tuple(map(float, band)))


@partial(jax.jit, static_argnames=("n_samples", "ds", "band"))
def _profiles(key, gd0, track_width, n_max=jnp.inf, *, n_samples, ds, band):
    """Spectral synthesis on the static band; lines above the (traced) ``n_max`` are also zero."""
    n = np.fft.rfftfreq(n_samples, ds)
    k = np.arange(n.size)
    inside = (n >= band[0]) & (n <= band[1]) & (k > 0) & (k < n_samples // 2)
    n_in = np.where(inside, n, band[1])  # a positive stand-in for the lines that get zero amplitude
    # irfft(X)[j] = (2/N) Σ_k Re(X_k e^{2πi kj/N}): |X_k| = (N/2)·σ_k gives each quadrature variance σ_k².
    scale = np.where(inside, 0.5 * n_samples * np.sqrt((n_in / N0) ** -2 / (n_samples * ds)), 0.0)
    g = jax.random.normal(key, (2, 2, n.size))
    c_left, c_other = jax.lax.complex(g[0, 0], g[0, 1]), jax.lax.complex(g[1, 0], g[1, 1])
    rho = isotropic_coherence(n_in, track_width)
    c_right = rho * c_left + jnp.sqrt(jnp.maximum(1.0 - rho**2, 0.0)) * c_other
    coefficients = jnp.stack([c_left, c_right]) * (jnp.sqrt(gd0) * jnp.where(n <= n_max, scale, 0.0))
    return jnp.fft.irfft(coefficients, n=n_samples, axis=-1)


def iso8608_profiles_batch(keys, gd0, length, ds, *, track_width=DEFAULT_TRACK_WIDTH, band=DEFAULT_BAND):
    """:func:`iso8608_profiles` for a batch of keys (B,) and Gd(n0) values (B,) or scalar: (B, 2, N)."""
    gd0 = jnp.broadcast_to(jnp.asarray(iso8608_gd0(gd0)), (keys.shape[0],))
    one = partial(iso8608_profiles, length=length, ds=ds, track_width=track_width, band=band)
    return jax.vmap(one)(keys, gd0)


# ----------------------------------------------------------------------------- channels


def road_positions(t, speed, x_tyre, s0=0.0):
    """Road position (m) of each tyre, ``s_i(t) = s0 + speed·t − (max(x_tyre) − x_i)``: shape t.shape + (n,).

    ``speed`` in m/s, ``x_tyre`` (n,) tyre x-coordinates (m, vehicle axes); the front tyre is at s0 at t = 0.
    """
    x = jnp.asarray(x_tyre)
    return s0 + speed * jnp.asarray(t)[..., None] - (jnp.max(x) - x)


def channels_from_tracks(left: Callable, right: Callable, speed, x_tyre, y_tyre, t, s0=0.0):
    """Channels (t.shape + (n,)) from the two wheel tracks given as functions of road position.

    ``left(s)``, ``right(s)``: vectorised maps from road position (m) to height (m). Tyre i reads
    ``left`` if ``y_tyre[i] > 0``, ``right`` if < 0 and their mean if == 0, at
    :func:`road_positions`. For one profile on both tracks pass the same function twice; a
    time-domain event such as :func:`bump` becomes a function of position with ``speed=1``
    (then its "t" reads as metres), e.g. ``lambda s: bump(s, 0.05, 0.5, 1.0, t0=10.0)``.
    """
    s = road_positions(t, speed, x_tyre, s0)
    y = jnp.asarray(y_tyre)
    w_left = jnp.where(y > 0, 1.0, jnp.where(y < 0, 0.0, 0.5))
    return w_left * left(s) + (1.0 - w_left) * right(s)


def _sampled(profile, ds):
    """Linear interpolation of samples ``profile[j]`` at s = j·ds; holds the end values outside."""

    def at(s):
        u = s / ds
        j = jnp.clip(jnp.floor(u), 0, profile.shape[-1] - 2)
        f = jnp.clip(u - j, 0.0, 1.0)
        j = j.astype(jnp.int32)
        return profile[j] * (1.0 - f) + profile[j + 1] * f

    return at


@jax.jit
def channels(profile_left, profile_right, ds, speed, x_tyre, y_tyre, t, s0=0.0):
    """Channels (t.shape + (n,)) from sampled track profiles (N,) at s = j·ds, linearly interpolated.

    See :func:`channels_from_tracks` for the track choice and :func:`road_positions` for the
    delays; beyond either end of the profile the end sample is held.
    """
    return channels_from_tracks(_sampled(profile_left, ds), _sampled(profile_right, ds), speed, x_tyre, y_tyre, t, s0)


@dataclass(frozen=True)
class Iso8608Options:
    """How :func:`iso8608_channels` generates its road (the defaults are the project's roads).

    ``ds``, ``band`` and ``fade_length`` are static (Python numbers); ``track_width`` may be traced.
    """

    ds: float = 0.05  # m: the profile's sample spacing (as in iso8608_profiles)
    track_width: float = DEFAULT_TRACK_WIDTH  # m: between the wheel tracks, for isotropic_coherence
    band: tuple[float, float] = DEFAULT_BAND  # cycles/m: (n_lo, n_hi), the synthesised band
    fade_length: float = 5.0  # m: the travel over which the road fades in (> 0)

    def __post_init__(self):
        if not self.fade_length > 0:
            raise ValueError(f"fade_length must be > 0 m, got {self.fade_length}")


@dataclass(frozen=True)
class _ChannelPlan:
    """The static part of one :func:`iso8608_channels` call (hashable: one jit static argument)."""

    dt: float  # s: the sample step
    n_steps: int  # samples at t = k·dt, k = 0…n_steps
    span: float  # m: max − min of x_tyre, the front tyre's start s0
    fade_length: float  # m
    n_samples: int  # the generated profile's length (even), samples at s = j·ds
    ds: float  # m
    band: tuple[float, float]  # cycles/m


def iso8608_channels(
    key, road_class, speed, dt, n_steps, x_tyre, y_tyre, *, max_speed=None, options: Iso8608Options = Iso8608Options()
):
    """ISO 8608 road channels at t = k·dt, k = 0…n_steps: shape (n_steps + 1, n_tyres).

    Args:
        key: JAX PRNG key.
        road_class: ``"A"``…``"H"`` or Gd(n0) in m³ (may be traced, e.g. under ``vmap``).
        speed: m/s (may be traced if ``max_speed`` is given).
        dt, n_steps: time step (s) and number of steps (static).
        x_tyre, y_tyre: (n_tyres,) tyre positions (m, vehicle axes; static).
        max_speed: the largest speed the call must cover (static; default ``speed``). It sets the
            generated length, so calls agree for a key only if they use the same ``max_speed``; a
            faster tyre runs off the end of the road, where the last sample is held.
        options: :class:`Iso8608Options`: the sample spacing ``ds``, ``track_width`` and ``band``
            (as in :func:`iso8608_profiles`) and ``fade_length``, the travel (m) over which the
            road fades in.

    The road is generated from s = 0 over ``span + max_speed·n_steps·dt`` (span = max − min of
    ``x_tyre``) and the front tyre starts at ``s0 = span``, so the rear-most starts at s = 0. The
    profile is multiplied by the half-cosine ramp ``(1 − cos(π (s − s_f)/fade_length))/2`` on
    ``[s_f, s_f + fade_length]`` (0 before, 1 after), ``s_f`` the first grid point beyond ``s0``:
    at t = 0 every tyre stands on level road, each channel with value 0 and slope 0, and the
    rear-wheel delay relation of :func:`road_positions` holds exactly throughout.

    Anti-aliasing: the channels are samples at dt of a road driven at ``speed``, so spatial
    frequencies above the sampling Nyquist ``1/(2·speed·dt)`` would fold into the ride band; they
    are left out (the band's upper limit is ``min(band[1], 1/(2·speed·dt))``). At 100 Hz sampling
    that is 3 cycles/m at 60 km/h, wavelengths a tyre's contact patch filters out anyway.
    """
    if np.size(x_tyre) == 0:
        raise ValueError("no road channels: the model has no mount with `road = ...` (nothing for a road to drive)")
    ds = options.ds
    span = float(np.ptp(np.asarray(x_tyre, dtype=float)))
    v_max = float(np.max(np.asarray(speed))) if max_speed is None else float(max_speed)
    plan = _ChannelPlan(
        dt=float(dt),
        n_steps=n_steps,
        span=span,
        fade_length=float(options.fade_length),
        n_samples=_n_samples(span + v_max * n_steps * dt + 2 * ds, ds),
        ds=float(ds),
        band=tuple(map(float, options.band)),
    )
    return _iso8608_channels(
        key,
        iso8608_gd0(road_class),
        speed,
        options.track_width,
        jnp.asarray(x_tyre),
        jnp.asarray(y_tyre),
        plan=plan,
    )


@partial(jax.jit, static_argnames=("plan",))
def _iso8608_channels(key, gd0, speed, track_width, x_tyre, y_tyre, *, plan: _ChannelPlan):
    ds, dt, span = plan.ds, plan.dt, plan.span
    profiles = _profiles(key, gd0, track_width, 0.5 / (speed * dt), n_samples=plan.n_samples, ds=ds, band=plan.band)
    s = ds * jnp.arange(plan.n_samples)
    s_fade = ds * (math.floor(span / ds) + 1)
    profiles = profiles * step(s, 1.0, s_fade, plan.fade_length)
    t = dt * jnp.arange(plan.n_steps + 1)
    return channels(profiles[0], profiles[1], ds, speed, x_tyre, y_tyre, t, s0=span)


def iso8608_channels_batch(
    keys, road_class, speed, dt, n_steps, x_tyre, y_tyre, *, max_speed=None, options: Iso8608Options = Iso8608Options()
):
    """:func:`iso8608_channels` for a batch: (B, n_steps + 1, n_tyres), one road per key.

    ``road_class`` and ``speed`` are scalars or (B,) (letters as a list), so sub-environments can
    differ in class and speed in one jitted call; ``max_speed`` (static) defaults to max(speed) and
    must be given when ``speed`` is traced. ``options`` as for :func:`iso8608_channels`.
    """
    batch = keys.shape[0]
    gd0 = jnp.broadcast_to(jnp.asarray(iso8608_gd0(road_class)), (batch,))
    v = jnp.broadcast_to(jnp.asarray(speed), (batch,))
    v_max = float(np.max(np.asarray(speed))) if max_speed is None else float(max_speed)

    def one(key, g, s):
        return iso8608_channels(key, g, s, dt, n_steps, x_tyre, y_tyre, max_speed=v_max, options=options)

    return jax.vmap(one)(keys, gd0, v)


# ----------------------------------------------------------------------------- deterministic inputs


@jax.jit
def bump(t, height, length, speed, t0=0.0):
    """A (1 − cos) bump: ``height/2 (1 − cos(2π (t − t0)/T))`` for t0 ≤ t ≤ t0 + T, else 0.

    ``T = length/speed`` (length in m, speed in m/s); peak ``height`` (m) at t0 + T/2, zero value
    and slope at both ends. Negative height gives a dip.
    """
    tau = (jnp.asarray(t) - t0) * speed / length
    inside = (tau >= 0.0) & (tau <= 1.0)
    return jnp.where(inside, 0.5 * height * (1.0 - jnp.cos(2.0 * jnp.pi * tau)), 0.0)


@jax.jit
def step(t, height, t0=0.0, rise=0.0):
    """A step of ``height`` (m) at t0. ``rise`` > 0 (s): half-cosine ramp
    ``height/2 (1 − cos(π (t − t0)/rise))`` over [t0, t0 + rise]; ``rise`` = 0: ideal step,
    ``height`` from t = t0 on.
    """
    t = jnp.asarray(t)
    u = jnp.clip((t - t0) / jnp.where(rise > 0, rise, 1.0), 0.0, 1.0)
    smooth = 0.5 * (1.0 - jnp.cos(jnp.pi * u))
    return height * jnp.where(rise > 0, smooth, jnp.where(t >= t0, 1.0, 0.0))


@partial(jax.jit, static_argnames="kind")
def sine_sweep(t, amplitude, f0, f1, duration, kind="log"):
    r"""A sine sweep ``amplitude·sin φ(t)`` from f0 to f1 (Hz) over [0, duration] (s); 0 outside.

    ``kind="log"`` (exponential): :math:`f(t) = f_0 (f_1/f_0)^{t/T}`,
    :math:`\varphi = 2\pi f_0 T ((f_1/f_0)^{t/T} - 1)/\ln(f_1/f_0)` (needs f0, f1 > 0).
    ``kind="linear"``: :math:`f(t) = f_0 + (f_1 - f_0) t/T`,
    :math:`\varphi = 2\pi (f_0 t + (f_1 - f_0) t^2/(2T))`. φ(0) = 0, so the sweep starts at 0; it
    generally ends off a zero crossing.
    """
    t = jnp.asarray(t)
    tc = jnp.clip(t, 0.0, duration)
    if kind == "log":
        r = jnp.log(f1 / f0)
        phase = 2.0 * jnp.pi * f0 * duration * jnp.expm1(r * tc / duration) / r
    elif kind == "linear":
        phase = 2.0 * jnp.pi * (f0 * tc + 0.5 * (f1 - f0) * tc**2 / duration)
    else:
        raise ValueError(f"unknown sweep kind {kind!r}: valid kinds are 'log', 'linear'")
    return jnp.where((t >= 0.0) & (t <= duration), amplitude * jnp.sin(phase), 0.0)
