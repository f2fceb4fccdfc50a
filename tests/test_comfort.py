"""Tests for vehjax.comfort (ISO 2631-1 weightings and comfort metrics)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from vehjax import comfort

# ISO 2631-1:1997 Table 3, weighting factors × 1000 at the nominal one-third-octave centres.
# Transcribed from two independent public reproductions (a C# ride-comfort tool and a Python
# aw-value script, both giving the full Wk/Wd columns); they agree with each other entry by entry.
TABLE_F = [
    0.5,
    0.63,
    0.8,
    1.0,
    1.25,
    1.6,
    2.0,
    2.5,
    3.15,
    4.0,
    5.0,
    6.3,
    8.0,
    10.0,
    12.5,
    16.0,
    20.0,
    25.0,
    31.5,
    40.0,
    50.0,
    63.0,
    80.0,
]
TABLE_WK = [
    418,
    459,
    477,
    482,
    484,
    494,
    531,
    631,
    804,
    967,
    1039,
    1054,
    1036,
    988,
    902,
    768,
    636,
    513,
    405,
    314,
    246,
    186,
    132,
]
TABLE_WD = [
    853,
    944,
    992,
    1011,
    1008,
    968,
    890,
    776,
    642,
    512,
    409,
    323,
    253,
    212,
    161,
    125,
    100,
    80.0,
    63.2,
    49.4,
    38.8,
    29.5,
    21.1,
]
# Wd at 10 Hz is printed 212; the formula and the neighbours (253, 161) say 202 (see below).
WD_MISPRINT_F = 10.0


def _print_unit(v):
    # The table prints 3 significant figures (4 at and above 1000): unit of the last digit.
    return 1.0 if v >= 100 else 0.1


@pytest.mark.parametrize("name,table", [("Wk", TABLE_WK), ("Wd", TABLE_WD)])
def test_weighting_matches_iso_table(name, table):
    # Tolerance: one unit of the last printed digit (0.1 % of 1000, 0.5 % of 21.1). Half a unit
    # (exact rounding) is not honest: the printed table is not consistently the rounded formula
    # (Wk 1.25 Hz: formula 484.55, printed 484; 16 Hz: 768.70, printed 768). Worst measured:
    # 0.70 unit (Wk), 0.42 unit (Wd). Evaluated at the nominal centres, as the table is (the
    # exact 10^(n/10) Hz centres miss by up to 6 units).
    got = 1000 * np.abs(np.asarray(comfort.weighting(name, np.array(TABLE_F, np.float32))))
    for f, t, g in zip(TABLE_F, table, got):
        if name == "Wd" and f == WD_MISPRINT_F:
            continue
        assert abs(g - t) <= _print_unit(t), (name, f, t, g)


def test_wd_10hz_table_entry_is_the_odd_one_out():
    # The documented misprint: formula gives 202, the smooth curve through the neighbours too.
    g = 1000 * float(jnp.abs(comfort.weighting("Wd", WD_MISPRINT_F)))
    assert round(g) == 202
    assert g == pytest.approx(math.sqrt(253 * 161), rel=5e-3)
    assert abs(g - 212) > 5


def test_weighting_low_frequency_plateau_and_step_gain():
    # Wk's upward step has DC gain (f5/f6)^2 ≈ 0.50: Wk ≈ 0.5 between the band edge and the step,
    # Wd ≈ 1 there. Both → 0 at DC (high-pass) and far above 100 Hz.
    assert float(jnp.abs(comfort.weighting("Wk", 1.0))) == pytest.approx(0.482, abs=5e-4)
    assert float(jnp.abs(comfort.weighting("Wd", 1.0))) == pytest.approx(1.011, abs=5e-4)
    assert float(jnp.abs(comfort.weighting("Wk", 1e-3))) < 1e-4
    assert float(jnp.abs(comfort.weighting("Wd", 1e4))) < 1e-4


@pytest.mark.parametrize("name", ["Wk", "Wd"])
def test_weighting_equals_scipy_freqs_of_analog_tf(name):
    b, a = comfort.analog_tf(name)
    assert a[0] == 1.0
    assert (len(b) - 1, len(a) - 1) == {"Wk": (5, 8), "Wd": (3, 6)}[name]
    f = np.array([0.1, 0.5, 1.0, 3.0, 4.0, 8.0, 16.0, 50.0, 100.0, 300.0])
    _, h_ref = scipy.signal.freqs(b, a, worN=2 * np.pi * f)
    with jax.enable_x64(True):
        h = np.asarray(comfort.weighting(name, f))
    assert h.dtype == np.complex128
    np.testing.assert_allclose(h, h_ref, rtol=1e-10)
    # default precision: complex64, same values to float32 accuracy
    h32 = np.asarray(comfort.weighting(name, f.astype(np.float32)))
    assert h32.dtype == np.complex64
    np.testing.assert_allclose(h32, h_ref, rtol=2e-5)


def test_weighting_shape_jit_vmap_grad():
    f = jnp.linspace(0.5, 80.0, 12).reshape(3, 4)
    h = comfort.weighting("Wk", f)
    assert h.shape == (3, 4) and jnp.iscomplexobj(h)
    np.testing.assert_allclose(jax.jit(comfort.weighting, static_argnums=0)("Wk", f), h, rtol=1e-6)
    np.testing.assert_allclose(jax.vmap(lambda x: comfort.weighting("Wk", x))(f), h, rtol=1e-6)
    with jax.enable_x64(True):
        mag = jax.jit(lambda x: jnp.abs(comfort.weighting("Wk", x)))
        g = float(jax.jit(jax.grad(mag))(4.0))
        fd = (float(mag(4.0 + 1e-5)) - float(mag(4.0 - 1e-5))) / 2e-5
        assert g == pytest.approx(fd, rel=1e-6)
        assert g > 0.1  # rising flank of Wk


@pytest.mark.parametrize(
    "call",
    [
        lambda: comfort.weighting("Wz", 1.0),
        lambda: comfort.analog_tf("wk"),
        lambda: comfort.design_discrete("Wb", 0.01),
        lambda: comfort.weighted_rms_from_psd(np.array([1.0, 2.0]), np.ones(2), "W"),
    ],
)
def test_bad_name_raises(call):
    with pytest.raises(ValueError, match="valid names are 'Wk', 'Wd'"):
        call()


def test_design_rejects_coarse_dt():
    with pytest.raises(ValueError, match="too coarse"):
        comfort.design_discrete("Wk", 0.05)  # 12.5 Hz corner above 0.8 x 10 Hz Nyquist
    with pytest.raises(ValueError, match="positive"):
        comfort.design_discrete("Wd", 0.0)


def _discrete_error(name, dt, f):
    with jax.enable_x64(True):
        filt = comfort.design_discrete(name, dt)
        w = np.abs(np.asarray(comfort.weighting(name, f)))
    _, hd = scipy.signal.sosfreqz(np.array(filt.sos), worN=f, fs=1.0 / dt)
    return filt, np.abs(hd) / w - 1.0


def test_discrete_response_dt_0p01_lowpass_dropped():
    # Measured (module docstring): Wk ±0.43 % to 12.5 Hz, ±0.98 % to 14 Hz, −8.2 % at 20 Hz;
    # Wd ±0.39 % to 4 Hz, ±0.9 % to 5.5 Hz, −13.3 % at 20 Hz. Asserted with ~20 % margin.
    f = np.geomspace(0.5, 20.0, 400)
    filt, e = _discrete_error("Wk", 0.01, f)
    assert not filt.lowpass and filt.n_sections == 3
    assert np.abs(e[f <= 12.5]).max() < 0.006
    assert np.abs(e[f <= 14.0]).max() < 0.012
    assert -0.09 < e[-1] < -0.075
    filt, e = _discrete_error("Wd", 0.01, f)
    assert not filt.lowpass and filt.n_sections == 2
    assert np.abs(e[f <= 4.0]).max() < 0.005
    assert np.abs(e[f <= 5.5]).max() < 0.011
    assert -0.145 < e[-1] < -0.12
    # Near Nyquist the bilinear map is far off (documented): 40 Hz is < half the analog value.
    _, e40 = _discrete_error("Wk", 0.01, np.array([40.0]))
    assert e40[0] < -0.5


def test_lowpass_dropped_from_0p8_nyquist():
    # f2 = 100 Hz is 0.8 x Nyquist at dt = 4 ms: dropped just above, kept just below.
    assert not comfort.design_discrete("Wk", 0.00401).lowpass
    assert comfort.design_discrete("Wk", 0.00399).lowpass
    assert comfort.design_discrete("Wk", 0.00399).n_sections == 4


@pytest.mark.parametrize("name", ["Wk", "Wd"])
def test_discrete_response_dt_0p001(name):
    # Measured: ±0.07 % (Wk) / ±0.13 % (Wd) to 20 Hz; ±1.42 % to 80 Hz (at 80 Hz).
    f = np.geomspace(0.5, 80.0, 400)
    filt, e = _discrete_error(name, 0.001, f)
    assert filt.lowpass and filt.n_sections == {"Wk": 4, "Wd": 3}[name]
    assert np.abs(e[f <= 20.0]).max() < 0.0016
    assert np.abs(e).max() < 0.016


@pytest.mark.parametrize("name", ["Wk", "Wd"])
def test_filter_signal_float64_equals_scipy_sosfilt(name):
    # The state-space realisation that filter_step runs is the sos cascade, to float64 round-off.
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 3000))
    with jax.enable_x64(True):
        filt = comfort.design_discrete(name, 0.001)
        assert filt.A.dtype == jnp.float64 and filt.sos.dtype == jnp.float64
        y = np.asarray(comfort.filter_signal(filt, x))
    assert y.dtype == np.float64
    y_ref = scipy.signal.sosfilt(np.array(filt.sos), x, axis=-1)
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-11 * np.abs(y_ref).max())


def test_filter_signal_float32_roundoff_small():
    # Poles near z = 1 (0.4 Hz at 1 kHz): normal-form state space keeps float32 error ~1e-6.
    rng = np.random.default_rng(1)
    x = rng.standard_normal(20000)
    filt32 = comfort.design_discrete("Wd", 0.001)
    y32 = np.asarray(comfort.filter_signal(filt32, x.astype(np.float32)))
    assert y32.dtype == np.float32
    with jax.enable_x64(True):
        y64 = np.asarray(comfort.filter_signal(comfort.design_discrete("Wd", 0.001), x))
    rel = np.sqrt(np.mean((y32 - y64) ** 2) / np.mean(y64**2))
    assert rel < 2e-5


def _fit_sine(t, y, f0):
    m = np.column_stack([np.sin(2 * np.pi * f0 * t), np.cos(2 * np.pi * f0 * t)])
    (s, c), *_ = np.linalg.lstsq(m, y, rcond=None)
    return complex(s, c)  # y ≈ Im(z e^{jωt}) with z = s + jc, i.e. y = |z| sin(ωt + arg z)


@pytest.mark.parametrize("name,dt", [("Wk", 0.001), ("Wk", 0.01), ("Wd", 0.01)])
def test_sine_4hz_steady_state_amplitude_and_phase(name, dt):
    f0, amp = 4.0, 1.7
    t = np.arange(int(round(10.0 / dt))) * dt
    with jax.enable_x64(True):
        filt = comfort.design_discrete(name, dt)
        y = np.asarray(comfort.filter_signal(filt, amp * np.sin(2 * np.pi * f0 * t)))
        w = complex(comfort.weighting(name, f0))
    last = t >= 8.0  # 8 whole periods after the 0.4 Hz high-pass transient (e^-14) has died
    z = _fit_sine(t[last], y[last], f0) / amp
    assert abs(z) == pytest.approx(abs(w), rel=5e-3 if name == "Wd" else 1e-3)
    # Phase: at dt = 0.01 the 100 Hz low-pass is dropped, and with it its phase lag
    # (−3.2° at 4 Hz); against W without that section the bilinear phase error is < 1°.
    s = 2j * np.pi * f0
    w2 = 2 * np.pi * 100.0
    h_lp = w2**2 / (s**2 + math.sqrt(2) * w2 * s + w2**2)
    w_ref = w / h_lp if dt == 0.01 else w
    assert abs(np.angle(z / w_ref)) < math.radians(1.0)
    if dt == 0.01:
        assert np.angle(z / w) == pytest.approx(-np.angle(h_lp), abs=math.radians(1.0))


def test_filter_step_in_control_loop_scan_equals_filter_signal():
    with jax.enable_x64(True):
        _control_loop_scan_equals_filter_signal()


def _control_loop_scan_equals_filter_signal():
    dt = 0.01
    filt = comfort.design_discrete("Wk", dt)
    n = 800

    def accel(k):
        t = k * dt
        return jnp.sin(2 * jnp.pi * 3.0 * t) + 0.3 * jnp.sign(jnp.sin(2 * jnp.pi * 0.7 * t))

    def step(carry, k):
        fstate, acc_sq = carry
        fstate, aw = comfort.filter_step(filt, fstate, accel(k))
        return (fstate, acc_sq + aw * aw), aw

    (_, acc_sq), aw_loop = jax.jit(
        lambda: jax.lax.scan(step, (comfort.filter_init(filt), jnp.float64(0.0)), jnp.arange(n))
    )()
    x = jax.vmap(accel)(jnp.arange(n))
    aw_sig = comfort.filter_signal(filt, x)
    assert aw_loop.dtype == jnp.float64
    np.testing.assert_allclose(aw_loop, aw_sig, rtol=1e-10, atol=1e-12)
    assert float(jnp.sqrt(acc_sq / n)) == pytest.approx(float(comfort.weighted_rms(aw_sig)), rel=1e-10)
    assert float(jnp.abs(aw_sig).max()) > 0.1  # the filter did something

    # chunked processing carries the state across the cut
    y1, s1 = comfort.filter_signal(filt, x[:333], return_state=True)
    y2 = comfort.filter_signal(filt, x[333:], state=s1)
    np.testing.assert_allclose(jnp.concatenate([y1, y2]), aw_sig, rtol=1e-10, atol=1e-12)


def test_batch_vmap_and_axis_equal_loop():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.standard_normal((4, 500)), jnp.float32)
    filt = comfort.design_discrete("Wd", 0.01)
    loop = jnp.stack([comfort.filter_signal(filt, xi) for xi in x])
    vm = jax.vmap(lambda xi: comfort.filter_signal(filt, xi))(x)
    batched = comfort.filter_signal(filt, x, axis=-1)
    time_first = comfort.filter_signal(filt, x.T, axis=0).T
    for y in (vm, batched, time_first):
        np.testing.assert_allclose(y, loop, rtol=1e-5, atol=1e-6)
    # different inputs give different outputs (the batch is not collapsed)
    assert float(jnp.abs(loop[0] - loop[1]).max()) > 0.1
    # step-level batching: state (*batch, n_sections, 2)
    s0 = comfort.filter_init(filt, (4,))
    assert s0.shape == (4, filt.n_sections, 2)
    s1, y0 = comfort.filter_step(filt, s0, x[:, 0])
    np.testing.assert_allclose(y0, loop[:, 0], rtol=1e-6)


def test_grad_through_filter_and_rms():
    # rms(W * (c x)) = c rms(W * x) for c > 0 (linear filter): d/dc = rms(W * x).
    filt = comfort.design_discrete("Wk", 0.01)
    x = jnp.sin(2 * jnp.pi * 5.0 * jnp.arange(300) * 0.01)
    loss = lambda c: comfort.weighted_rms(comfort.filter_signal(filt, c * x))  # noqa: E731
    g = float(jax.grad(loss)(2.0))
    assert g == pytest.approx(float(loss(1.0)), rel=1e-4)
    assert g > 0.5  # |Wk(5 Hz)| / sqrt(2) ≈ 0.73, less the start-up transient


def test_weighted_rms_of_sine():
    dt, f0, amp = 0.001, 5.0, 2.3
    t = np.arange(2000) * dt  # 10 whole periods
    x = amp * np.sin(2 * np.pi * f0 * t + 0.4)
    batch = np.stack([x, 0.5 * x])
    np.testing.assert_allclose(comfort.weighted_rms(batch), [amp / math.sqrt(2), amp / math.sqrt(8)], rtol=1e-5)
    assert float(comfort.weighted_rms(batch.T, axis=0)[1]) == pytest.approx(amp / math.sqrt(8), rel=1e-5)


def test_vdv_of_sine():
    # ∫ sin⁴ over whole periods = 3T/8  ⇒  VDV = A (3T/8)^{1/4}
    dt, f0, amp = 0.002, 2.0, 1.5
    n = 3000
    t = np.arange(n) * dt  # T = 6 s = 12 periods
    x = amp * np.sin(2 * np.pi * f0 * t)
    T = n * dt
    assert float(comfort.vdv(x, dt)) == pytest.approx(amp * (3 * T / 8) ** 0.25, rel=1e-5)
    v = comfort.vdv(np.stack([x, 2 * x]), dt)
    np.testing.assert_allclose(v, [amp * (3 * T / 8) ** 0.25, 2 * amp * (3 * T / 8) ** 0.25], rtol=1e-5)


def test_running_rms_and_mtvv():
    dt, amp = 0.01, 1.2
    t = np.arange(600) * dt
    x = amp * np.sin(2 * np.pi * 2.0 * t)
    r = np.asarray(comfort.running_rms(x, dt, tau=1.0))
    assert r.shape == x.shape
    # once a whole 1 s window (2 periods) is inside the signal: A/√2
    np.testing.assert_allclose(r[99:], amp / math.sqrt(2), rtol=1e-4)
    assert r[49] < 0.75 * amp / math.sqrt(2)  # rises from rest (zero before start)
    # a 0.5 s burst (whole periods) in silence: MTVV = sqrt(0.5 * A²/2 / 1 s) = A/2
    burst = np.where((t >= 2.0) & (t < 2.5), x, 0.0)
    assert float(comfort.mtvv(burst, dt)) == pytest.approx(amp / 2, rel=1e-4)
    assert float(comfort.weighted_rms(burst)) < float(comfort.mtvv(burst, dt))


def _h2_half(name):
    # ∫₀^∞ |W(j2πf)|² df = ½ ‖W‖²₂ (‖·‖₂ over ω ∈ ℝ, per 2π) = ½ C P Cᵀ, A P + P Aᵀ + B Bᵀ = 0.
    b, a = comfort.analog_tf(name)
    A, B, C, D = scipy.signal.tf2ss(b, a)
    assert np.all(D == 0)
    P = scipy.linalg.solve_continuous_lyapunov(A, -B @ B.T)
    return 0.5 * (C @ P @ C.T).item()


@pytest.mark.parametrize("name", ["Wk", "Wd"])
def test_weighted_rms_from_psd_white_noise(name):
    s0 = 0.04  # (m/s²)²/Hz
    f = np.geomspace(1e-3, 1e4, 20001)
    with jax.enable_x64(True):
        rms = float(comfort.weighted_rms_from_psd(f, np.full_like(f, s0), name))
        batch = comfort.weighted_rms_from_psd(f, np.stack([np.full_like(f, s0), np.full_like(f, 4 * s0)]), name)
    expect = math.sqrt(s0 * _h2_half(name))
    assert rms == pytest.approx(expect, rel=1e-5)
    np.testing.assert_allclose(batch, [expect, 2 * expect], rtol=1e-5)


def test_weighted_rms_from_psd_narrow_band_is_sine():
    # PSD carrying A²/2 in a narrow band round f0: rms = |W(f0)| A/√2.
    f0, amp, bw = 6.3, 0.9, 0.01
    f = np.linspace(f0 - bw / 2, f0 + bw / 2, 101)
    psd = np.full_like(f, amp**2 / 2 / bw)
    with jax.enable_x64(True):
        rms = float(comfort.weighted_rms_from_psd(f, psd[None, :].T, "Wk", axis=0)[0])
        w = float(jnp.abs(comfort.weighting("Wk", f0)))
    assert rms == pytest.approx(w * amp / math.sqrt(2), rel=1e-4)
    assert w == pytest.approx(1.054, abs=5e-4)


@pytest.mark.parametrize(
    "value,label",
    [
        (0.0, "not uncomfortable"),
        (0.3149, "not uncomfortable"),
        (0.315, "a little uncomfortable"),
        (0.4999, "a little uncomfortable"),
        (0.5, "fairly uncomfortable"),  # in 0.315–0.63 and 0.5–1: the more severe
        (0.63, "fairly uncomfortable"),
        (0.7999, "fairly uncomfortable"),
        (0.8, "uncomfortable"),  # in 0.5–1 and 0.8–1.6
        (1.0, "uncomfortable"),
        (1.2499, "uncomfortable"),
        (1.25, "very uncomfortable"),  # in 0.8–1.6 and 1.25–2.5
        (1.6, "very uncomfortable"),
        (1.9999, "very uncomfortable"),
        (2.0, "extremely uncomfortable"),  # in 1.25–2.5 and > 2
        (2.5, "extremely uncomfortable"),
        (30.0, "extremely uncomfortable"),
    ],
)
def test_comfort_reaction_edges(value, label):
    assert comfort.comfort_reaction(value) == label
    assert comfort.COMFORT_LABELS[int(comfort.comfort_index(value))] == label


def test_comfort_reaction_inputs():
    assert comfort.comfort_reaction(np.float32(0.6)) == "fairly uncomfortable"
    assert comfort.comfort_reaction(jnp.asarray(1.3)) == "very uncomfortable"
    for bad in (-0.01, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            comfort.comfort_reaction(bad)
    v = jnp.array([[0.1, 0.4], [0.9, 3.0]])
    np.testing.assert_array_equal(jax.jit(comfort.comfort_index)(v), [[0, 1], [3, 5]])


def test_we_rotational_weighting_formula():
    """We (ISO 2631-1 Table A.2): band limits 0.4/100 Hz and the transition at f3 = f4 = 1 Hz."""
    from vehjax.comfort import weighting

    f = np.array([0.5, 1.0, 4.0, 16.0])
    s = 2j * np.pi * f
    w1, w2, w4 = 2 * np.pi * 0.4, 2 * np.pi * 100.0, 2 * np.pi * 1.0
    q = 1 / np.sqrt(2)
    expected = (
        (s**2 / (s**2 + s * w1 / q + w1**2))
        * (w2**2 / (s**2 + s * w2 / q + w2**2))
        * (1 + s / w4)
        / (1 + s / (0.63 * w4) + s**2 / w4**2)
    )
    np.testing.assert_allclose(np.asarray(weighting("We", f)), expected, rtol=1e-6)
