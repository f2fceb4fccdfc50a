"""Ride comfort after ISO 2631-1:1997: frequency weightings Wk, Wd and the comfort metrics.

**Weightings.** With ``s = jω = 2πjf`` (the ``e^{+jωt}`` convention of ``scipy.signal.freqs``)
and ``ω_i = 2π f_i``, each weighting is the cascade (ISO 2631-1 Annex A; ISO 8041 Table 3.1)

    W(s) = H_h(s) · H_l(s) · H_t(s) · H_s(s)

    H_h = s² / (s² + s ω1/Q1 + ω1²)                        high-pass,  f1 = 0.4 Hz, Q1 = 1/√2
    H_l = ω2² / (s² + s ω2/Q2 + ω2²)                       low-pass,   f2 = 100 Hz, Q2 = 1/√2
    H_t = (1 + s/ω3) / (1 + s/(Q4 ω4) + s²/ω4²)            acceleration–velocity transition
    H_s = (ω5/ω6)² (1 + s/(Q5 ω5) + s²/ω5²) / (1 + s/(Q6 ω6) + s²/ω6²)
        = (s² + s ω5/Q5 + ω5²) / (s² + s ω6/Q6 + ω6²)      upward step, DC gain (ω5/ω6)² ≈ 0.50

======  =====  =====  =====  =====  =====  =====  =====  ====
name    f3/Hz  f4/Hz  Q4     f5/Hz  Q5     f6/Hz  Q6     gain
======  =====  =====  =====  =====  =====  =====  =====  ====
``Wk``  12.5   12.5   0.63   2.37   0.91   3.35   0.91   1
``Wd``  2.0    2.0    0.63   —      —      —      —      1
======  =====  =====  =====  =====  =====  =====  =====  ====

``Wk`` weights vertical (z) seat acceleration, ``Wd`` horizontal (x, y). ``|W|`` is
dimensionless: a weighted acceleration ``a_w`` is in m/s² like its input. These formulas reproduce
the standard's Table 3 (factors at the nominal one-third-octave centres 0.5–80 Hz) to its printed
3 significant figures, except Wd at 10 Hz: printed 0.212, where the formula (and the smooth
curve through its neighbours 0.253 and 0.161) gives 0.202; treated here as a misprint.

**Discrete filter.** :func:`design_discrete` maps each analog section (all of degree ≤ 2) by the
bilinear transform pre-warped at the section's own corner ``ω_p``,

    s ← K (1 − z⁻¹) / (1 + z⁻¹),    K = ω_p / tan(ω_p Δt / 2),

(``ω_p`` = ω1, ω2, ω4 and √(ω5 ω6) for the four sections), giving second-order sections
(``scipy.signal`` sos layout) that :func:`filter_step` runs as 2-state state-space blocks in
normal coordinates (float32 round-off ~1e-6 of the signal). The response is exact at each
``ω_p`` and at DC; elsewhere the frequency axis is compressed as ``tan(ωΔt/2)``, which bends the
1/f tails of the weightings down towards Nyquist. If ``f2 ≥ 0.8 f_Nyquist`` (e.g. ``Δt = 0.01 s``:
f2 = 100 Hz is above the 50 Hz Nyquist frequency) the 100 Hz low-pass is dropped: the sampling
itself is then the band limit, and the section would only add warping error. (It also drops the
section's phase lag, a group delay of √2/ω2 = 2.25 ms: at ``Δt = 0.01 s`` the output leads the
analog ``W`` by 3.2° at 4 Hz.) Measured ``|H_d(e^{jωΔt})| / |W(f)| − 1`` (max over the range, or
the value at one frequency):

==========  =========================================  ==========================================
Δt          ``Wk``                                     ``Wd``
==========  =========================================  ==========================================
0.01 s      ±0.5 % on 0.5–12.5 Hz, ±1 % to 14 Hz;      ±0.4 % on 0.5–4 Hz, ±1 % to 5.5 Hz;
            −2.8 % at 16 Hz, −8.2 % at 20 Hz,          −2.0 % at 8 Hz, −3.2 % at 10 Hz,
            −57 % at 40 Hz                             −13 % at 20 Hz, −58 % at 40 Hz
0.001 s     ±0.07 % on 0.5–20 Hz; −0.35 % at 40 Hz,    ±0.13 % on 0.5–20 Hz; −0.4 % at 40 Hz,
            −1.4 % at 80 Hz                            −1.4 % at 80 Hz
==========  =========================================  ==========================================

so at a 100 Hz loop rate the filter is good where seat vibration of a road vehicle has most of its
weighted energy (below ~12 Hz) and undervalues content above ~15 Hz; sample faster (or use
:func:`weighted_rms_from_psd` on an analog PSD) where that content matters.

**Metrics.** For a weighted acceleration ``a_w(t)`` (m/s²), time along the last axis:

    a_w,rms = ( (1/T) ∫₀ᵀ a_w² dt )^{1/2}               m/s²      r.m.s. (ISO 2631-1 §6.1)
    a_w(t0) = ( (1/τ) ∫_{t0−τ}^{t0} a_w² dt )^{1/2}      m/s²      running r.m.s., τ = 1 s (§6.3.1)
    MTVV    = max_{t0} a_w(t0)                           m/s²      (§6.3.1)
    VDV     = ( ∫₀ᵀ a_w⁴ dt )^{1/4}                      m/s^1.75  vibration dose value (§6.3.2)
    a_w,rms = ( ∫₀^∞ |W(f)|² S_a(f) df )^{1/2}           from a one-sided PSD S_a in (m/s²)²/Hz

Integrals over sampled signals are rectangle sums (``Σ · Δt``); PSD integrals are trapezoidal.
:func:`comfort_reaction` labels an r.m.s. value with the likely reactions of ISO 2631-1 C.2.3.
"""

from __future__ import annotations

import bisect
import dataclasses
import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "WEIGHTINGS",
    "COMFORT_LABELS",
    "COMFORT_BOUNDS",
    "DiscreteFilter",
    "analog_tf",
    "weighting",
    "design_discrete",
    "filter_init",
    "filter_step",
    "filter_signal",
    "weighted_rms",
    "vdv",
    "running_rms",
    "mtvv",
    "weighted_rms_from_psd",
    "comfort_index",
    "comfort_reaction",
]

_TWO_PI = 2.0 * math.pi
_Q_BUTTER = 1.0 / math.sqrt(2.0)

# ISO 2631-1 Annex A / ISO 8041 Table 3.1. Frequencies in Hz; f5 = f6 = None: no upward step.
_PARAMS: dict[str, dict[str, float | None]] = {
    "Wk": dict(
        f1=0.4,
        Q1=_Q_BUTTER,
        f2=100.0,
        Q2=_Q_BUTTER,
        f3=12.5,
        f4=12.5,
        Q4=0.63,
        f5=2.37,
        Q5=0.91,
        f6=3.35,
        Q6=0.91,
        K=1.0,
    ),
    "Wd": dict(
        f1=0.4, Q1=_Q_BUTTER, f2=100.0, Q2=_Q_BUTTER, f3=2.0, f4=2.0, Q4=0.63, f5=None, Q5=None, f6=None, Q6=None, K=1.0
    ),
    # rotational (roll, pitch, yaw) vibration on a seat, ISO 2631-1 Table A.2
    "We": dict(
        f1=0.4, Q1=_Q_BUTTER, f2=100.0, Q2=_Q_BUTTER, f3=1.0, f4=1.0, Q4=0.63, f5=None, Q5=None, f6=None, Q6=None, K=1.0
    ),
}
WEIGHTINGS: tuple[str, ...] = tuple(_PARAMS)
"""Valid weighting names: ``"Wk"`` (vertical, z), ``"Wd"`` (horizontal, x and y) and ``"We"``
(rotational: roll, pitch, yaw; as Wd with f3 = f4 = 1 Hz)."""

# The low-pass band edge is dropped from the discrete filter when f2 >= this fraction of Nyquist.
_LOWPASS_DROP_FRACTION = 0.8

COMFORT_LABELS: tuple[str, ...] = (
    "not uncomfortable",
    "a little uncomfortable",
    "fairly uncomfortable",
    "uncomfortable",
    "very uncomfortable",
    "extremely uncomfortable",
)
"""ISO 2631-1 C.2.3 reactions, mildest first."""

COMFORT_BOUNDS: tuple[float, ...] = (0.315, 0.5, 0.8, 1.25, 2.0)
"""Lower bounds (m/s²) of ``COMFORT_LABELS[1:]``; see :func:`comfort_reaction`."""


def _params(name: str) -> dict[str, float | None]:
    try:
        return _PARAMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown weighting {name!r}; valid names are {', '.join(map(repr, WEIGHTINGS))}") from None


def _sections(
    name: str, *, lowpass: bool = True
) -> list[tuple[tuple[float, float, float], tuple[float, float, float], float]]:
    """Analog sections ``(b, a, ω_p)``: degree-2 polynomials in s (highest power first) and the
    pre-warp frequency (rad/s). The gain K multiplies the first numerator."""
    p = _params(name)
    w1, w2 = _TWO_PI * p["f1"], _TWO_PI * p["f2"]
    w3, w4 = _TWO_PI * p["f3"], _TWO_PI * p["f4"]
    secs = [((1.0, 0.0, 0.0), (1.0, w1 / p["Q1"], w1 * w1), w1)]
    if lowpass:
        secs.append(((0.0, 0.0, w2 * w2), (1.0, w2 / p["Q2"], w2 * w2), w2))
    # (1 + s/ω3)/(1 + s/(Q4 ω4) + s²/ω4²), numerator and denominator times ω4².
    secs.append(((0.0, w4 * w4 / w3, w4 * w4), (1.0, w4 / p["Q4"], w4 * w4), w4))
    if p["f5"] is not None:
        w5, w6 = _TWO_PI * p["f5"], _TWO_PI * p["f6"]
        # (ω5/ω6)² (1 + s/(Q5 ω5) + s²/ω5²)/(1 + s/(Q6 ω6) + s²/ω6²), both sides times ω6².
        secs.append(((1.0, w5 / p["Q5"], w5 * w5), (1.0, w6 / p["Q6"], w6 * w6), math.sqrt(w5 * w6)))
    k = p["K"]
    b0, a0, wp0 = secs[0]
    secs[0] = (tuple(k * c for c in b0), a0, wp0)
    return secs


def analog_tf(name: str) -> tuple[np.ndarray, np.ndarray]:
    """Analog transfer function ``W(s) = b(s)/a(s)`` of weighting ``name``.

    **Returns:** ``(b, a)``, float64 numpy arrays of polynomial coefficients in ``s`` (rad/s),
    highest power first, ``a`` monic (``a[0] = 1``); evaluate with ``scipy.signal.freqs(b, a,
    2πf)``. ``Wk``: degrees 5/8; ``Wd``: 3/6.
    """
    b = np.array([1.0])
    a = np.array([1.0])
    for bs, as_, _ in _sections(name):
        b = np.polymul(b, np.trim_zeros(np.asarray(bs), "f"))
        a = np.polymul(a, np.asarray(as_))
    return b / a[0], a / a[0]


def weighting(name: str, f_hz) -> jax.Array:
    """Complex frequency weighting ``W(j 2π f)`` (dimensionless) of ``name`` (``"Wk"``, ``"Wd"``).

    **Arguments:**

    - ``f_hz``: frequencies in Hz, any shape (may be traced: jit/vmap/grad-able).

    **Returns:** a complex array of the shape of ``f_hz``; ``|W|`` is the weighting factor of
    ISO 2631-1 Table 3.
    """
    secs = _sections(name)
    f = jnp.asarray(f_hz) * 1.0  # ints -> default float; float32/float64 kept
    s = (_TWO_PI * 1j) * f
    h = jnp.ones_like(s)
    for (b0, b1, b2), (a0, a1, a2), _ in secs:
        h = h * ((b0 * s + b1) * s + b2) / ((a0 * s + a1) * s + a2)
    return h


# --------------------------------------------------------------------------------------------
# Discrete-time filter
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)  # array fields: no value equality/hash
class DiscreteFilter:
    """A discrete weighting filter: a cascade of second-order sections.

    Array fields (pytree leaves), ``n = n_sections``:

    - ``sos``: ``(n, 6)``, rows ``[b0, b1, b2, 1, a1, a2]`` (``scipy.signal`` layout) of
      ``H_i(z) = (b0 + b1 z⁻¹ + b2 z⁻²)/(1 + a1 z⁻¹ + a2 z⁻²)``; the transfer function, for
      inspection and interop.
    - ``A (n, 2, 2)``, ``B (n, 2)``, ``C (n, 2)``, ``D (n,)``: the same sections as state space,
      ``x' = A x + B u``, ``y = C·x + D u``, in normal (rotation-scaling) coordinates, which is what
      :func:`filter_step` runs. With poles close to ``z = 1`` (0.4 Hz at ``dt = 0.001 s``) this
      keeps float32 round-off near 1e-6 of the signal, where direct form II would give ~1e-3.

    Static fields: ``name``, ``dt`` (s), ``lowpass`` (whether the f2 low-pass is included).
    """

    sos: jax.Array
    A: jax.Array
    B: jax.Array
    C: jax.Array
    D: jax.Array
    name: str
    dt: float
    lowpass: bool

    @property
    def n_sections(self) -> int:
        return self.sos.shape[0]


jax.tree_util.register_dataclass(
    DiscreteFilter, data_fields=["sos", "A", "B", "C", "D"], meta_fields=["name", "dt", "lowpass"]
)


def _bilinear_biquad(b, a, k: float) -> np.ndarray:
    """``s ← k (1 − z⁻¹)/(1 + z⁻¹)`` on a degree-2 section; returns the normalised sos row."""
    (b0, b1, b2), (a0, a1, a2) = b, a
    k2 = k * k
    num = np.array([b0 * k2 + b1 * k + b2, 2.0 * (b2 - b0 * k2), b0 * k2 - b1 * k + b2])
    den = np.array([a0 * k2 + a1 * k + a2, 2.0 * (a2 - a0 * k2), a0 * k2 - a1 * k + a2])
    return np.concatenate([num / den[0], den / den[0]])


def _sos_row_to_ss(row: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One sos row as a 2-state ``(A, B, C, D)`` in normal coordinates, ``|B| = |C|``."""
    b0, b1, b2, _, a1, a2 = row
    # Controller form, then a similarity transform onto the (real) eigenvectors.
    A = np.array([[-a1, -a2], [1.0, 0.0]])
    B = np.array([1.0, 0.0])
    C = np.array([b1 - b0 * a1, b2 - b0 * a2])
    lam, V = np.linalg.eig(A)
    if abs(lam[0].imag) > 0.0:  # complex pair σ ± jω: A [vr vi] = [vr vi] [[σ, ω], [−ω, σ]]
        T = np.column_stack([V[:, 0].real, V[:, 0].imag])
    else:  # distinct real poles: diagonal
        T = V.real
    if np.linalg.cond(T) > 1e8:  # (near-)repeated real pole: keep the controller form
        T = np.eye(2)
    Ti = np.linalg.inv(T)
    An, Bn, Cn = Ti @ A @ T, Ti @ B, C @ T
    nb, nc = np.linalg.norm(Bn), np.linalg.norm(Cn)
    alpha = math.sqrt(nb / nc) if nb > 0.0 and nc > 0.0 else 1.0
    return An, Bn / alpha, Cn * alpha, float(b0)


def design_discrete(name: str, dt: float) -> DiscreteFilter:
    """Discrete weighting filter for sample period ``dt`` (s): pre-warped bilinear transform.

    Each analog section is mapped with ``s ← K (1 − z⁻¹)/(1 + z⁻¹)``, ``K = ω_p/tan(ω_p dt/2)``
    at its own corner ``ω_p``. The 100 Hz low-pass is left out when ``f2 ≥ 0.8 / (2 dt)`` (so at
    ``dt = 0.01 s``), the sampling being the band limit then. Accuracy against the analog ``|W|``
    (table in the module docstring): at ``dt = 0.01 s`` within 1 % up to 14 Hz (``Wk``) and
    5.5 Hz (``Wd``), −8 % (``Wk``) and −13 % (``Wd``) at 20 Hz; at ``dt = 0.001 s`` within
    0.13 % up to 20 Hz and 1.5 % up to 80 Hz.

    Coefficients are computed in float64 and stored at JAX's default float precision (float64
    under ``jax.enable_x64``). The filter starts from rest (:func:`filter_init`).
    """
    _params(name)
    dt = float(dt)
    if not (dt > 0.0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    nyquist = 0.5 / dt
    lowpass = _params(name)["f2"] < _LOWPASS_DROP_FRACTION * nyquist
    rows = []
    for b, a, wp in _sections(name, lowpass=lowpass):
        if wp * dt / 2.0 >= 0.5 * _LOWPASS_DROP_FRACTION * math.pi:
            raise ValueError(
                f"dt = {dt} s is too coarse for {name}: a section corner at "
                f"{wp / _TWO_PI:.3g} Hz is above {_LOWPASS_DROP_FRACTION} x the Nyquist "
                f"frequency {nyquist:.3g} Hz"
            )
        rows.append(_bilinear_biquad(b, a, wp / math.tan(wp * dt / 2.0)))
    sos = np.stack(rows)
    A, B, C, D = (np.stack(v) for v in zip(*(_sos_row_to_ss(r) for r in sos)))
    return DiscreteFilter(
        sos=jnp.asarray(sos),
        A=jnp.asarray(A),
        B=jnp.asarray(B),
        C=jnp.asarray(C),
        D=jnp.asarray(D),
        name=name,
        dt=dt,
        lowpass=lowpass,
    )


def filter_init(filt: DiscreteFilter, batch_shape: Sequence[int] = (), dtype=None) -> jax.Array:
    """Rest state of ``filt``: zeros of shape ``(*batch_shape, n_sections, 2)``.

    ``dtype`` defaults to that of the filter's coefficients.
    """
    dtype = filt.A.dtype if dtype is None else dtype
    return jnp.zeros((*tuple(batch_shape), filt.n_sections, 2), dtype=dtype)


def filter_step(filt: DiscreteFilter, state: jax.Array, x) -> tuple[jax.Array, jax.Array]:
    """Advance ``filt`` by one sample (pure; for use inside ``lax.scan`` or a control step).

    **Arguments:**

    - ``state``: ``(*batch, n_sections, 2)`` from :func:`filter_init` or a previous step.
    - ``x``: input sample(s), shape ``batch`` (m/s² for an acceleration).

    **Returns:** ``(new_state, y)`` with ``y`` the weighted sample, shape ``batch``. Section ``i``
    maps ``u → y_i = C_i·x_i + D_i u`` and updates ``x_i ← A_i x_i + B_i u``; its output feeds the
    next section.
    """
    A, B, C, D = filt.A, filt.B, filt.C, filt.D
    y = jnp.asarray(x)
    new = []
    for i in range(A.shape[0]):
        x0, x1 = state[..., i, 0], state[..., i, 1]
        u = y
        y = C[i, 0] * x0 + C[i, 1] * x1 + D[i] * u
        new.append(
            jnp.stack(
                [A[i, 0, 0] * x0 + A[i, 0, 1] * x1 + B[i, 0] * u, A[i, 1, 0] * x0 + A[i, 1, 1] * x1 + B[i, 1] * u],
                axis=-1,
            )
        )
    return jnp.stack(new, axis=-2), y


@functools.partial(jax.jit, static_argnames=("axis", "return_state"))
def filter_signal(filt: DiscreteFilter, x, axis: int = -1, state=None, return_state: bool = False):
    """Filter a whole signal sampled at ``filt.dt`` (``lax.scan`` of :func:`filter_step`).

    **Arguments:**

    - ``x``: signal with time along ``axis``; the other axes are a batch.
    - ``state``: initial state of shape ``(*batch, n_sections, 2)`` (batch = ``x`` without
      ``axis``); ``None``: at rest.
    - ``return_state``: also return the final state (to continue a signal in chunks).

    **Returns:** ``y``, the weighted signal, shape and dtype of ``x`` (promoted with the filter
    coefficients); or ``(y, final_state)``.
    """
    x = jnp.asarray(x)
    xt = jnp.moveaxis(x, axis, 0)
    dtype = jnp.result_type(xt.dtype, filt.A.dtype)
    xt = xt.astype(dtype)
    if state is None:
        state = filter_init(filt, xt.shape[1:], dtype=dtype)

    def body(carry, xk):
        return filter_step(filt, carry, xk)

    final, yt = jax.lax.scan(body, jnp.asarray(state, dtype), xt)
    y = jnp.moveaxis(yt, 0, axis)
    return (y, final) if return_state else y


# --------------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------------


def weighted_rms(a_w, axis: int = -1) -> jax.Array:
    """r.m.s. ``((1/N) Σ a_w²)^{1/2}`` (m/s²) of an already weighted acceleration along ``axis``."""
    a_w = jnp.asarray(a_w)
    return jnp.sqrt(jnp.mean(a_w * a_w, axis=axis))


def vdv(a_w, dt: float, axis: int = -1) -> jax.Array:
    """Vibration dose value ``(Σ a_w⁴ Δt)^{1/4}`` (m/s^1.75) of a weighted acceleration (m/s²)
    sampled every ``dt`` (s), along ``axis``. (Its gradient is infinite at ``a_w ≡ 0``.)"""
    a_w = jnp.asarray(a_w)
    a2 = a_w * a_w
    return jnp.sqrt(jnp.sqrt(jnp.sum(a2 * a2, axis=axis) * dt))


def running_rms(a_w, dt: float, tau: float = 1.0, axis: int = -1) -> jax.Array:
    """Running r.m.s. with linear integration, ``((1/τ) ∫_{t−τ}^{t} a_w² dt)^{1/2}`` (m/s²).

    ``τ`` (s; ISO 2631-1 recommends 1 s) is rounded to ``n = round(τ/dt)`` samples; the signal
    is taken as zero before its start, so the first ``n − 1`` values rise from zero. Same shape as
    ``a_w``. Computed from a cumulative sum: in float32, long records lose relative precision
    (about ``N · 1e-7`` for ``N`` samples); use x64 for long signals.
    """
    a_w = jnp.asarray(a_w)
    n = max(1, int(round(tau / dt)))
    x2 = jnp.moveaxis(a_w * a_w, axis, -1)
    c = jnp.cumsum(x2, axis=-1)
    lagged = jnp.concatenate([jnp.zeros_like(c[..., :n]), c[..., :-n]], axis=-1)[..., : c.shape[-1]]
    ms = jnp.maximum(c - lagged, 0.0) / n
    return jnp.moveaxis(jnp.sqrt(ms), -1, axis)


def mtvv(a_w, dt: float, tau: float = 1.0, axis: int = -1) -> jax.Array:
    """Maximum transient vibration value ``max_t`` of :func:`running_rms` (m/s²) along ``axis``."""
    return jnp.max(running_rms(a_w, dt, tau, axis), axis=axis)


def weighted_rms_from_psd(f_hz, psd, name: str, axis: int = -1) -> jax.Array:
    """Weighted r.m.s. ``(∫ |W(f)|² S_a(f) df)^{1/2}`` (m/s²) from a one-sided PSD.

    **Arguments:**

    - ``f_hz``: 1-D increasing frequency grid (Hz), length ``n``.
    - ``psd``: one-sided acceleration PSD ``S_a`` in (m/s²)²/Hz, with ``n`` entries along
      ``axis``; other axes are a batch.
    - ``name``: ``"Wk"`` or ``"Wd"``.

    The integral (trapezoidal) covers only the grid ``[f_hz[0], f_hz[-1]]``.
    """
    f = jnp.asarray(f_hz)
    w = jnp.abs(weighting(name, f))
    s = jnp.moveaxis(jnp.asarray(psd), axis, -1)
    return jnp.sqrt(jnp.trapezoid(w * w * s, f, axis=-1))


def comfort_index(rms) -> jax.Array:
    """Index into :data:`COMFORT_LABELS` for weighted r.m.s. values (m/s²); jit-able, any shape.

    Same rule as :func:`comfort_reaction`: the number of bounds in :data:`COMFORT_BOUNDS`
    that are ``≤ rms``.
    """
    bounds = jnp.asarray(COMFORT_BOUNDS, dtype=jnp.result_type(jnp.asarray(rms), float))
    return jnp.searchsorted(bounds, jnp.asarray(rms), side="right")


def comfort_reaction(rms: float) -> str:
    """Likely reaction to an overall weighted r.m.s. acceleration ``rms`` (m/s²), ISO 2631-1 C.2.3.

    The standard's ranges overlap (< 0.315; 0.315–0.63; 0.5–1; 0.8–1.6; 1.25–2.5; > 2 m/s²).
    Overlaps are resolved by taking the most severe label whose range contains ``rms``, i.e. each
    label holds from its own lower bound (inclusive) up to the next label's lower bound:

    ==============  ==========================
    rms (m/s²)      label
    ==============  ==========================
    [0, 0.315)      not uncomfortable
    [0.315, 0.5)    a little uncomfortable
    [0.5, 0.8)      fairly uncomfortable
    [0.8, 1.25)     uncomfortable
    [1.25, 2)       very uncomfortable
    [2, ∞)          extremely uncomfortable
    ==============  ==========================

    Raises ``ValueError`` for a negative or non-finite value.
    """
    v = float(rms)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"rms must be a finite, non-negative acceleration in m/s², got {rms!r}")
    return COMFORT_LABELS[bisect.bisect_right(COMFORT_BOUNDS, v)]
