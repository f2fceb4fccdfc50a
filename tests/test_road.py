"""Tests for vehjax.road: ISO 8608 statistics, left/right coherence, delays, batching, events."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
import scipy.special
import scipy.stats

from vehjax import road

GD0_C = road.ISO8608_GD0["C"]
DS = 0.025  # m: Nyquist 20 cycles/m, well above the 10 cycles/m band edge
LENGTH = 2000.0  # m: 20 periods of the lowest band wavelength (100 m)
N_SEEDS = 50
X_TYRE = np.array([4.0, 4.0, 0.0, 0.0])  # front, front, rear, rear (m)
Y_TYRE = np.array([0.9, -0.9, 0.9, -0.9])  # left, right, left, right (m)


@pytest.fixture(scope="module")
def profiles():
    """(N_SEEDS, 2, N) class-C profiles, float64, default band and track width."""
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.key(0), N_SEEDS)
        return np.asarray(road.iso8608_profiles_batch(keys, GD0_C, LENGTH, DS))


def octave_bands(lo, hi):
    """Octaves [lo·2^j, lo·2^(j+1)) inside [lo, hi], the last one clipped to hi."""
    edges = [lo]
    while edges[-1] * 2 < hi:
        edges.append(edges[-1] * 2)
    return list(zip(edges, edges[1:] + [hi]))


def test_gd0_table_and_bad_class():
    assert road.iso8608_gd0("A") == pytest.approx(16e-6)
    assert road.iso8608_gd0("H") == pytest.approx(262144e-6)
    assert road.iso8608_gd0(3e-5) == 3e-5
    np.testing.assert_allclose(road.iso8608_gd0(["B", "D"]), [64e-6, 1024e-6], rtol=1e-6)
    for bad in ("I", "c", ""):
        with pytest.raises(ValueError, match="A, B, C, D, E, F, G, H"):
            road.iso8608_gd0(bad)
    with pytest.raises(ValueError, match="valid classes"):
        road.iso8608_channels(jax.random.key(0), "Z", 10.0, 0.01, 10, X_TYRE, Y_TYRE)
    with pytest.raises(ValueError, match="no road channels"):
        road.iso8608_channels(jax.random.key(0), "C", 10.0, 0.01, 10, [], [])


def test_psd_matches_iso8608_in_every_octave_band(profiles):
    """Welch estimate averaged over seeds and both tracks: within ±10 % of Gd(n) per octave band."""
    n_samples = profiles.shape[-1]
    f, p = scipy.signal.welch(profiles, fs=1 / DS, nperseg=n_samples, axis=-1)
    p = p.mean(axis=(0, 1))
    target = np.asarray(road.iso8608_psd(np.where(f > 0, f, 1.0), GD0_C))
    lo, hi = road.DEFAULT_BAND
    for a, b in octave_bands(lo, hi):
        band = (f >= a) & (f < b)
        ratio = p[band].mean() / target[band].mean()
        assert abs(ratio - 1) < 0.10, f"octave [{a:.3g}, {b:.3g}) cycles/m: estimate/target = {ratio:.3f}"
    below = (f > 0) & (f < lo / 2)
    above = f > 1.4 * hi
    assert np.all(p[below] < 1e-6 * target[below])
    assert np.all(p[above] < 1e-6 * target[above])


def test_track_coherence_matches_isotropic_model(profiles):
    """Pooled (over seeds) Welch coherence vs ρ(n)², octave-band means, absolute tolerance 0.02."""
    n_seg = profiles.shape[-1] // 8
    left, right = profiles[:, 0], profiles[:, 1]
    f, pxy = scipy.signal.csd(left, right, fs=1 / DS, nperseg=n_seg, axis=-1)
    _, pxx = scipy.signal.welch(left, fs=1 / DS, nperseg=n_seg, axis=-1)
    _, pyy = scipy.signal.welch(right, fs=1 / DS, nperseg=n_seg, axis=-1)
    pxy, pxx, pyy = pxy.mean(0), pxx.mean(0), pyy.mean(0)
    coherence = np.abs(pxy) ** 2 / (pxx * pyy)
    model = np.asarray(road.isotropic_coherence(f, road.DEFAULT_TRACK_WIDTH)) ** 2
    for a, b in octave_bands(*road.DEFAULT_BAND):
        band = (f >= a) & (f < b)
        assert abs(coherence[band].mean() - model[band].mean()) < 0.02, (a, b)
    strong = (f >= 0.01) & (f < 0.05)  # where the tracks are strongly coherent the cross-PSD is real, positive
    assert np.all(np.abs(np.angle(pxy[strong])) < 0.1)
    assert model[(f >= 0.01) & (f < 0.02)].min() > 0.9 and model[f > 0.5].max() < 1e-3  # the test covers both ends


def test_isotropic_coherence_is_x_k1():
    x = np.concatenate([np.geomspace(1e-6, 2.0, 40), np.linspace(2.0, 60.0, 60)])
    with jax.enable_x64(True):
        got = np.asarray(road.isotropic_coherence(x / (2 * np.pi * 1.8), 1.8))
    np.testing.assert_allclose(got, x * scipy.special.k1(x), rtol=5e-7)
    assert float(road.isotropic_coherence(0.0, 1.8)) == pytest.approx(1.0)
    assert float(road.isotropic_coherence(0.3, 0.0)) == pytest.approx(1.0)


def test_profiles_are_gaussian_with_random_amplitudes(profiles):
    """Random amplitudes (not only phases): per-line |X_k|² is exponential, variance of |X_k|² ≈ mean²."""
    spectrum = np.abs(np.fft.rfft(profiles[:, 0], axis=-1)) ** 2
    n = np.fft.rfftfreq(profiles.shape[-1], DS)
    lines = spectrum[:, (n >= 0.5) & (n <= 1.0)] / spectrum[:, (n >= 0.5) & (n <= 1.0)].mean(0)
    assert np.var(lines) == pytest.approx(1.0, abs=0.1)  # random-phase-only synthesis gives 0
    z = profiles[:, 0].ravel() / profiles[:, 0].std()
    assert abs(scipy.stats.kurtosis(z)) < 0.1


def test_rear_channel_is_front_channel_delayed():
    """u_rear(t) == u_front(t − L/v) as functions of t, at arbitrary (off-grid) times."""
    speed = 13.7
    wheelbase = X_TYRE.max() - X_TYRE.min()
    with jax.enable_x64(True):
        left, right = road.iso8608_profiles(jax.random.key(1), GD0_C, 300.0, 0.05)
        t = np.sort(np.random.default_rng(0).uniform(wheelbase / speed, 15.0, 500))
        now = road.channels(left, right, 0.05, speed, X_TYRE, Y_TYRE, t, s0=wheelbase)
        earlier = road.channels(left, right, 0.05, speed, X_TYRE, Y_TYRE, t - wheelbase / speed, s0=wheelbase)
        scale = float(jnp.std(left))
        np.testing.assert_allclose(now[:, 2:], earlier[:, :2], rtol=0, atol=1e-9 * scale)
        assert float(jnp.max(jnp.abs(now[:, 2:] - now[:, :2]))) > 0.1 * scale  # front and rear differ
        assert float(jnp.max(jnp.abs(now[:, 0] - now[:, 1]))) > 0.1 * scale  # left and right differ
        centre = road.channels(left, right, 0.05, speed, [0.0], [0.0], t)
        np.testing.assert_allclose(centre[:, 0], 0.5 * (now[:, 2] + now[:, 3]), atol=1e-12)


def test_iso8608_channels_delay_and_fade_in():
    speed, dt, n_steps = 10.0, 0.001, 4000
    delay = int(round((X_TYRE.max() - X_TYRE.min()) / speed / dt))  # 400 steps
    with jax.enable_x64(True):
        u = np.asarray(road.iso8608_channels(jax.random.key(2), "D", speed, dt, n_steps, X_TYRE, Y_TYRE))
    assert u.shape == (n_steps + 1, 4)
    np.testing.assert_allclose(u[delay:, 2:], u[:-delay, :2], rtol=0, atol=1e-12)
    # At rest on level road: value and FOH slope are zero at t = 0 (v·dt = 1 cm < ds).
    np.testing.assert_array_equal(u[:2], 0.0)
    # The fade acts over the first 5 m of travel (0.5 s): tiny at first, full roughness later.
    rms = lambda a: np.sqrt(np.mean(a**2))  # noqa: E731
    assert rms(u[:50, :2]) < 0.02 * rms(u[1000:, :2])
    assert rms(u[1000:, :2]) > 1e-3


def test_iso8608_options():
    """Iso8608Options: the defaults are the plain call's road, each field changes the road, a fade
    length <= 0 is refused, and a traced track width (vmap) works."""
    key, args = jax.random.key(4), ("C", 15.0, 0.01, 300, X_TYRE, Y_TYRE)
    plain = np.asarray(road.iso8608_channels(key, *args))
    np.testing.assert_array_equal(road.iso8608_channels(key, *args, options=road.Iso8608Options()), plain)
    for change in (dict(ds=0.04), dict(track_width=1.2), dict(band=(0.05, 3.0)), dict(fade_length=2.0)):
        other = np.asarray(road.iso8608_channels(key, *args, options=road.Iso8608Options(**change)))
        assert other.shape == plain.shape and np.abs(other - plain).max() > 0, change
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="fade_length must be > 0 m"):
            road.Iso8608Options(fade_length=bad)
    widths = jnp.asarray([1.2, road.DEFAULT_TRACK_WIDTH])
    tracked = jax.vmap(lambda w: road.iso8608_channels(key, *args, options=road.Iso8608Options(track_width=w)))(widths)
    np.testing.assert_allclose(tracked[1], plain, rtol=0, atol=1e-7 * np.abs(plain).max())


def test_batch_equals_single_calls_and_jit():
    """Different classes and speeds in one (jitted) batched call == one call per key (same max_speed)."""
    classes, speeds = ["A", "D", "F"], [10.0, 20.0, 30.0]
    dt, n_steps = 0.005, 200
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.key(3), 3)
        batched = jax.jit(
            lambda k, g, v: road.iso8608_channels_batch(k, g, v, dt, n_steps, X_TYRE, Y_TYRE, max_speed=30.0)
        )
        out = batched(keys, road.iso8608_gd0(classes), jnp.asarray(speeds))
        assert out.shape == (3, n_steps + 1, 4)
        for i in range(3):
            single = road.iso8608_channels(keys[i], classes[i], speeds[i], dt, n_steps, X_TYRE, Y_TYRE, max_speed=30.0)
            np.testing.assert_allclose(out[i], single, rtol=0, atol=1e-12)
        rms = jnp.sqrt(jnp.mean(out[:, 100:] ** 2, axis=(1, 2)))
        assert bool(jnp.all(jnp.diff(rms) > 0))  # A < D < F: the sub-environments really differ

        def energy(v):
            return jnp.sum(road.iso8608_channels(keys[0], "C", v, dt, n_steps, X_TYRE, Y_TYRE, max_speed=30.0) ** 2)

        grad = jax.grad(energy)(20.0)
        assert np.isfinite(grad) and grad != 0


def test_bump_peak_duration_and_rear_delay():
    height, length, speed, t0 = 0.08, 0.5, 5.0, 0.3
    with jax.enable_x64(True):
        t = np.linspace(0.0, 1.0, 100001)
        z = np.asarray(road.bump(t, height, length, speed, t0))
        assert z.max() == pytest.approx(height, rel=1e-9)
        assert t[z.argmax()] == pytest.approx(t0 + 0.5 * length / speed, abs=1e-5)
        support = t[z > 0]
        assert support[0] == pytest.approx(t0, abs=2e-5) and support[-1] == pytest.approx(t0 + length / speed, abs=2e-5)
        assert z[t < t0].max() == 0.0 and z[t > t0 + length / speed].max() == 0.0
        # A bump on the road 10 m ahead of the front axle: it reaches the rear axle wheelbase/speed later.
        at_s = lambda s: road.bump(s, height, length, 1.0, t0=10.0)  # noqa: E731
        u = np.asarray(road.channels_from_tracks(at_s, at_s, speed, X_TYRE, Y_TYRE, t * 5.0))
        peak_front, peak_rear = t[u[:, 0].argmax()] * 5.0, t[u[:, 2].argmax()] * 5.0
        assert peak_front == pytest.approx((10.0 + 0.5 * length) / speed, abs=1e-4)
        assert peak_rear - peak_front == pytest.approx(4.0 / speed, abs=1e-4)
        np.testing.assert_allclose(u[:, 1], u[:, 0])  # same bump on both tracks


def test_step_ideal_and_ramped():
    with jax.enable_x64(True):
        t = np.linspace(0.0, 2.0, 2001)
        ideal = np.asarray(road.step(t, 0.05, t0=1.0))
        np.testing.assert_array_equal(ideal, np.where(t >= 1.0, 0.05, 0.0))
        ramp = np.asarray(road.step(t, 0.05, t0=0.5, rise=0.4))
        assert ramp[t <= 0.5].max() == 0.0 and np.all(ramp[t >= 0.9] == pytest.approx(0.05))
        assert float(road.step(0.7, 0.05, t0=0.5, rise=0.4)) == pytest.approx(0.025)
        assert np.all(np.diff(ramp) >= 0)
        slope = jax.vmap(jax.grad(lambda s: road.step(s, 0.05, t0=0.5, rise=0.4)))(jnp.array([0.5, 0.7, 0.9]))
        np.testing.assert_allclose(slope, [0.0, 0.05 * np.pi / 0.8, 0.0], atol=1e-12)


@pytest.mark.parametrize("kind", ["log", "linear"])
def test_sine_sweep_instantaneous_frequency(kind):
    """Zero crossings sit at φ = mπ: half-periods between crossings give f at their midpoints."""
    f0, f1, duration, fs = 1.0, 20.0, 10.0, 20000.0
    with jax.enable_x64(True):
        t = np.arange(0.0, duration, 1 / fs)
        z = np.asarray(road.sine_sweep(t, 0.01, f0, f1, duration, kind=kind))
    i = np.nonzero(np.sign(z[1:-1]) != np.sign(z[2:]))[0] + 1  # crossings in (t_i, t_i+1], not the one at t = 0
    crossings = t[i] - z[i] * (t[i + 1] - t[i]) / (z[i + 1] - z[i])
    f_measured = 0.5 / np.diff(crossings)
    mid = 0.5 * (crossings[1:] + crossings[:-1])
    expected = f0 * (f1 / f0) ** (mid / duration) if kind == "log" else f0 + (f1 - f0) * mid / duration
    np.testing.assert_allclose(f_measured, expected, rtol=1e-3)
    n_half_periods = {"log": 2 * f0 * duration * (f1 / f0 - 1) / np.log(f1 / f0), "linear": (f0 + f1) * duration}[kind]
    assert len(crossings) == int(np.ceil(n_half_periods - 1e-9)) - 1  # φ = mπ for 0 < t < duration
    assert z[0] == 0.0 and np.abs(z).max() == pytest.approx(0.01, rel=1e-3)
    assert float(road.sine_sweep(duration + 0.1, 0.01, f0, f1, duration, kind=kind)) == 0.0
    with pytest.raises(ValueError, match="'log', 'linear'"):
        road.sine_sweep(t, 0.01, f0, f1, duration, kind="cubic")
