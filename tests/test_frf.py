"""Frequency domain against analytic cases, energy balance, the time domain and reciprocity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import body, model_from, mount, seat_weighted_rms
from scipy import signal

import vehjax
from vehjax import frf, road
from vehjax.assembly import as_jax
from vehjax.simulate import SimConfig, simulate


def quarter_body(m=400.0, k=4e4, c=1.5e3):
    """A body on one vertical spring-damper to a road channel (rotations held by stiff x/y arms)."""
    mounts = [mount("tyre", "b", "ground", (0, 0, 0), (0, 0, k), (0, 0, c), road="R")]
    mounts += [
        mount(f"guide{i}", "b", "ground", p, (1e6, 1e6, 0), (0, 0, 0))
        for i, p in enumerate([(1, 0, 1), (-1, 0, 1), (0, 1, 1)])
    ]
    return {
        "body": [body("b", m, (0, 0, 0), np.diag([50, 50, 50]))],
        "mount": mounts,
        "point": [{"name": "p", "body": "b", "at": [0, 0, 0]}],
    }


def test_base_excitation_transmissibility_is_analytic():
    m, k, c = 400.0, 4e4, 1.5e3
    model = model_from(quarter_body(m, k, c))
    f = np.linspace(0.2, 20, 50)
    w = 2 * np.pi * f
    H = frf.frf(model, ["road.R"], ["p.dz", "p.az", "tyre.strokez"], f)[:, :, 0]
    T = (k + 1j * w * c) / (k - w**2 * m + 1j * w * c)
    np.testing.assert_allclose(H[:, 0], T, rtol=1e-10)
    np.testing.assert_allclose(H[:, 1], -(w**2) * T, rtol=1e-10)
    np.testing.assert_allclose(H[:, 2], T - 1, rtol=1e-9, atol=1e-12)  # stroke = body minus road


def test_input_power_equals_dissipated_power_point_by_point(presets):
    """For a unit harmonic force at the seat, ½ Re(F̄ v) = ½ ω² Hᴴ C H at every frequency."""
    model = presets["truck48"]
    M, C, K = vehjax.assemble(model)
    f = np.geomspace(0.3, 40, 60)
    dofs = list(model.dofs)
    H = frf.frf(model, ["driver_seat.fz"], ["driver_seat.vz"] + dofs, f)[:, :, 0]
    w = 2 * np.pi * f
    power_in = 0.5 * np.real(H[:, 0])  # F = 1 N along z at the seat
    power_out = 0.5 * w**2 * np.real(np.einsum("fi,ij,fj->f", H[:, 1:].conj(), C, H[:, 1:]))
    np.testing.assert_allclose(power_in, power_out, rtol=1e-8)
    assert np.all(power_in > 0)


def test_reciprocity(presets):
    model = presets["truck48"]
    f = np.array([0.9, 2.5, 11.0])
    H = frf.frf(model, ["driver_seat.fz", "frame_at_RL.fx"], ["driver_seat.dz", "frame_at_RL.dx"], f)
    np.testing.assert_allclose(H[:, 0, 1], H[:, 1, 0], rtol=1e-9)


def test_frf_matches_time_domain_steady_state(presets):
    """A 2 Hz sine on road.FL in the time domain settles to |H| and arg H of the FRF."""
    model = presets["truck48"]
    dt, f0 = 0.005, 2.0
    t = np.arange(0, 40, dt)
    ramp = np.clip(t / 2.0, 0, 1)
    u = np.zeros((len(t), 4))
    u[:, 0] = 0.01 * ramp * np.sin(2 * np.pi * f0 * t)
    names, y = simulate(model, u, config=SimConfig(dt=dt, damper_lag=0.0))
    az = y[:, names.index("driver_seat.az")]
    tail = t > 30  # the slowest mode (0.9 Hz, 5 % damping) has decayed by e^-5
    basis = np.stack([np.sin(2 * np.pi * f0 * t[tail]), np.cos(2 * np.pi * f0 * t[tail])], 1)
    a, b = np.linalg.lstsq(basis, az[tail], rcond=None)[0]
    H = frf.frf(model, ["road.FL"], ["driver_seat.az"], [f0])[0, 0, 0] * 0.01
    # a sin + b cos = Re(H e^{iwt}) for the input sin: H = a + i b
    assert abs((a + 1j * b) - H) < 2e-3 * abs(H)


def test_road_cross_spectra_match_generated_roads(presets):
    """Time-domain channels' cross-spectrum FL→RL has the wheelbase delay, FL→FR the coherence."""
    model = presets["truck48"]
    x, y = model.road_channel_positions()
    v, dt, n = 15.0, 0.01, 12000
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.PRNGKey(3), 12)
        u = np.asarray(road.iso8608_channels_batch(keys, "D", v, dt, n, x, y))
    fs = 1 / dt
    f, S_fl = signal.welch(u[:, 2000:, 0], fs, nperseg=1024)
    _, S_rl_fl = signal.csd(u[:, 2000:, 0], u[:, 2000:, 2], fs, nperseg=1024)
    _, S_fr_fl = signal.csd(u[:, 2000:, 0], u[:, 2000:, 1], fs, nperseg=1024)
    S_fl, S_rl_fl, S_fr_fl = S_fl.mean(0), S_rl_fl.mean(0), S_fr_fl.mean(0)
    with jax.enable_x64(True):
        S = np.asarray(frf.road_psd_matrix(jnp.asarray(f), v, road.iso8608_gd0("D"), x, y, dt=dt))
    band = (f > 0.3) & (f < 10)
    # ~230 averages per bin (6.6 % scatter): compare the PSD level in blocks of 8 bins
    ratio = (S_fl[band] / S[band, 0, 0].real)[: band.sum() // 8 * 8].reshape(-1, 8).mean(1)
    np.testing.assert_allclose(ratio, 1.0, atol=0.1)
    # scipy's csd(x, y) = E[conj(X) Y]; ours S_ij = E[X_i conj(X_j)]: csd(FL, RL) = conj(S[FL, RL])
    phase_err = np.angle(S_rl_fl[band] * S[band, 0, 2])
    assert np.abs(phase_err).max() < 0.15
    coh_est = np.abs(S_fr_fl[band]) ** 2 / S_fl[band] ** 2
    coh = np.abs(S[band, 0, 1]) ** 2 / np.abs(S[band, 0, 0]) ** 2
    assert np.abs(coh_est - coh).max() < 0.1


@pytest.mark.slow
def test_psd_weighted_rms_matches_long_time_domain_run(presets):
    model = presets["truck48"]
    x, y = model.road_channel_positions()
    v, dt, n = 60 / 3.6, 0.01, 40000
    with jax.enable_x64(True):
        keys = jax.random.split(jax.random.PRNGKey(11), 3)
        roads = np.asarray(road.iso8608_channels_batch(keys, "C", v, dt, n, x, y))
    rms_time = seat_weighted_rms(model, roads, dt)  # after the fade-in
    rms_psd = frf.road_weighted_rms(model, "driver_seat.az", v, "C", dt=dt)
    print(f"weighted rms: time {rms_time:.4f}, psd {rms_psd:.4f}")
    assert abs(rms_time / rms_psd - 1) < 0.05, (rms_time, rms_psd)


def test_batched_and_differentiable(presets, x64):
    model = presets["cab6"]
    topo = model.topology
    f = jnp.array([1.0, 1.7, 3.0])

    def gain(kz):
        p = as_jax(model.params)
        p["mount"] = dict(p["mount"], stiffness=p["mount"]["stiffness"].at[:, 2].set(kz))
        H = frf.frf_matrix(topo, p, f, ("driver_seat.fz",), ("driver_seat.az",))
        return jnp.abs(H[:, 0, 0])

    ks = jnp.array([2e4, 3.3e4, 5e4])
    batch = jax.jit(jax.vmap(gain))(ks)
    gain = jax.jit(gain)
    for i, k in enumerate(ks):
        np.testing.assert_allclose(np.asarray(batch[i]), np.asarray(gain(k)), rtol=1e-12)
    g = jax.jit(jax.jacfwd(gain))(3.3e4)
    h = 1.0
    np.testing.assert_allclose(
        np.asarray(g), (np.asarray(gain(3.3e4 + h)) - np.asarray(gain(3.3e4 - h))) / (2 * h), rtol=1e-5
    )


def test_unknown_channel_names_raise(presets):
    with pytest.raises(ValueError, match="unknown FRF input 'road.XX'"):
        frf.frf(presets["truck48"], ["road.XX"], ["driver_seat.az"], [1.0])
    with pytest.raises(ValueError, match="unknown output 'driver_seat.qz'"):
        frf.frf(presets["truck48"], ["road.FL"], ["driver_seat.qz"], [1.0])
