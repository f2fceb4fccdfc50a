r"""Frequency domain: FRFs, transmissibility, response PSDs to random roads, weighted RMS.

Steady-state response to :math:`e^{i\omega t}` excitation (semi-active dampers at their passive
setting; the linear, free-stroke system: bump stops act only in time-domain simulation):

.. math::  H_q(\omega) = (K - \omega^2 M + i\omega C)^{-1} F(\omega),

with input forcing F per unit input:

- ``road.<channel>``: a vertical road displacement of 1 m, :math:`F = K_r e_j + i\omega C_r e_j`;
- ``<body>.a<x|y|z|roll|pitch|yaw>`` of a prescribed body (:mod:`vehjax.model`): a unit
  acceleration (m/s², rad/s²) at its CG, :math:`F = -M T e_j`, outputs relative but for point
  accelerations, which are absolute (so ``<point>.az/<body>.az`` is a transmissibility);
- ``<point>.f<x|y|z>``: a unit force (N) at a point along a vehicle axis;
- ``<body>.m<x|y|z>``: a unit moment (N m) on a body about a vehicle axis.

Any output channel of :func:`vehjax.simulate.output_names` follows from the same linear maps as in
the time domain, :math:`H_y = (C_d + i\omega C_v - \omega^2 C_a) H_q + D_u` (so ``.a…`` outputs are
in (m/s²) per unit input; a damper force is :math:`\bar c\,(b^T i\omega H_q - l)`).

Random road at speed v. Each track is an ISO 8608 profile of one-sided PSD :math:`G_d(n)`; a channel
at time delay :math:`\tau_i = (x_{max} - x_i)/v` on its track gives the cross-spectral matrix
(one-sided, m²/Hz)

.. math::  S_{u,ij}(f) = \frac{G_d(f/v)}{v}\,\gamma_{ij}(f/v)\,e^{-i 2\pi f(\tau_i - \tau_j)},

with :math:`\gamma_{ij}` = 1 on the same track and the isotropic coherence ρ(n) of
:mod:`vehjax.road` across tracks; outputs have :math:`S_y = H S_u H^H`. Use the same band as the
time-domain road (including its anti-aliasing limit) when comparing the two.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from . import comfort
from . import road as road_mod
from .assembly import as_jax
from .model import AXES, Model, Topology
from .simulate import linear_system, output_map, output_names


def input_names(topology: Topology) -> tuple[str, ...]:
    """Every FRF input: road channels (or a prescribed body's accelerations), forces at points
    (of the bodies that move by their equations), moments on bodies."""
    names = list(topology.input_channels)
    names += [f"{p}.f{ax}" for p, b in zip(topology.point_names, topology.point_body) if b >= 0 for ax in AXES]
    names += [f"{b}.m{ax}" for b in topology.body_names for ax in AXES]
    return tuple(names)


def _index(name: str, valid: tuple[str, ...], kind: str) -> int:
    if name not in valid:
        raise ValueError(f"unknown {kind} '{name}' (valid: {', '.join(valid[:12])}{', …' if len(valid) > 12 else ''})")
    return valid.index(name)


def frf_matrix(topology: Topology, params: dict, f_hz, inputs: tuple[str, ...], outputs: tuple[str, ...]):
    """Pure: complex H of shape (n_f, n_outputs, n_inputs) for the named channels. ``inputs`` and
    ``outputs`` are static (tuples of names); jit/vmap over ``params`` and ``f_hz``."""
    in_idx = [_index(i, input_names(topology), "FRF input") for i in inputs]
    linear = output_names(topology)[: len(output_names(topology)) - len(topology.bump_stops)]
    for o in outputs:
        if o not in linear and o.endswith(".stop_force"):
            raise ValueError(f"output '{o}': a bump stop's force is not in the linear, free-stroke system (FRFs, PSDs)")
    out_idx = [_index(o, linear, "output") for o in outputs]
    sys = linear_system(topology, params)
    om = output_map(sys)
    n, n_road = sys.M.shape[0], sys.Kr.shape[1]
    dtype = sys.M.dtype
    # static forcing columns: F(w) = F0 + i w F1, and D(w) = direct road feed-through of the outputs
    moment = jnp.zeros((3 * topology.n_bodies, n), dtype)
    moment = moment.at[
        np.arange(3 * topology.n_bodies), (np.arange(topology.n_bodies)[:, None] * 6 + 3 + np.arange(3)).ravel()
    ].set(1.0)
    on_body = np.flatnonzero(np.asarray(topology.point_body, dtype=int).reshape(-1) >= 0)
    forces = sys.P[on_body].reshape(3 * len(on_body), n)
    F0_all = jnp.concatenate([sys.Kr.T, forces, moment]).T  # (n, n_inputs_all)
    F1_all = jnp.concatenate([sys.Cr.T, jnp.zeros((forces.shape[0] + 3 * topology.n_bodies, n), dtype)]).T
    F0, F1 = F0_all[:, in_idx], F1_all[:, in_idx]
    # direct road feed-through (strokes of road mounts; road velocity in a road-mount damper)
    road_cols = np.zeros((n_road, len(in_idx)))
    for col, i in enumerate(in_idx):
        if i < n_road:
            road_cols[i, col] = 1.0
    road_cols = jnp.asarray(road_cols, dtype)
    Du, Dv = om.Du @ road_cols, -(sys.c_nom[:, None] * sys.l) @ road_cols
    C_force = sys.c_nom[:, None] * sys.b  # damper forces at the passive setting: c (b q̇ − l u̇)
    pick = np.asarray(out_idx, dtype=int)

    def at(f):
        w = 2 * jnp.pi * f
        Hq = jnp.linalg.solve(sys.K - w**2 * sys.M + 1j * w * sys.C, F0 + 1j * w * F1)  # (n, n_in)
        lin = (om.Cd + 1j * w * om.Cv - w**2 * om.Ca) @ Hq + Du
        force = 1j * w * (C_force @ Hq + Dv)
        return jnp.concatenate([lin, force])[pick]

    return jax.vmap(at)(jnp.asarray(f_hz, dtype))


def frf(model: Model, inputs, outputs, f_hz) -> np.ndarray:
    """Complex FRF (n_f, n_outputs, n_inputs) of a loaded model, float64/complex128 NumPy."""
    inputs, outputs = tuple(inputs), tuple(outputs)
    with jax.enable_x64(True):
        return np.asarray(
            _frf_jit(model.topology, as_jax(model.params), jnp.asarray(f_hz, jnp.float64), inputs, outputs)
        )


_frf_jit = jax.jit(frf_matrix, static_argnums=(0, 3, 4))


def transmissibility(H_out, H_ref):
    """|H_out / H_ref|: e.g. cab over frame acceleration at a mount, for the same input."""
    return jnp.abs(H_out / H_ref)


def road_psd_matrix(
    f_hz, speed, gd0, x_tyre, y_tyre, *, track_width=road_mod.DEFAULT_TRACK_WIDTH, band=road_mod.DEFAULT_BAND, dt=None
):
    """Cross-spectral matrix of the road channels (n_f, n_road, n_road), one-sided m²/Hz, at
    ``speed`` (m/s) on an ISO 8608 road of Gd(n0) = ``gd0`` (m³). Channels follow
    :func:`vehjax.road.channels_from_tracks` (y > 0 left track, y < 0 right, 0 the mean). ``band``
    (cycles/m) as for the generated road; with ``dt`` the band also stops at the time-sampling
    Nyquist 1/(2·speed·dt), as :func:`vehjax.road.iso8608_channels` does."""
    f = jnp.asarray(f_hz)
    n = f / speed
    n_hi = band[1] if dt is None else jnp.minimum(band[1], 0.5 / (speed * dt))
    inside = (n >= band[0]) & (n <= n_hi)
    g = jnp.where(inside, road_mod.iso8608_psd(jnp.where(inside, n, 1.0), gd0) / speed, 0.0)
    rho = road_mod.isotropic_coherence(n, track_width)
    y = np.asarray(y_tyre, dtype=float)
    w = np.where(y > 0, 1.0, np.where(y < 0, 0.0, 0.5))  # weight of the left track
    same = w[:, None] * w[None, :] + (1 - w[:, None]) * (1 - w[None, :])
    gamma = same[None] + (1 - same[None]) * rho[:, None, None]
    tau = (np.max(x_tyre) - np.asarray(x_tyre, dtype=float)) / speed
    phase = jnp.exp(-2j * jnp.pi * f[:, None, None] * (tau[:, None] - tau[None, :]))
    return g[:, None, None] * gamma * phase


def response_psd(H, S_u):
    """Output auto-PSDs (n_f, n_outputs), real: diag(H S_u Hᴴ) for H (n_f, n_out, n_road)."""
    return jnp.real(jnp.einsum("foi,fij,foj->fo", H, S_u, jnp.conj(H)))


def road_response_psd(
    topology: Topology,
    params: dict,
    f_hz,
    speed,
    gd0,
    x_tyre,
    y_tyre,
    outputs: tuple[str, ...],
    track_width=road_mod.DEFAULT_TRACK_WIDTH,
    band=road_mod.DEFAULT_BAND,
    dt=None,
):
    """Pure: auto-PSDs (n_f, n_outputs) of the named outputs on an ISO 8608 road (see
    :func:`road_psd_matrix`); ``outputs``, ``x_tyre``, ``y_tyre``, ``band`` and ``dt`` static."""
    inputs = tuple(f"road.{c}" for c in topology.road_channels)
    H = frf_matrix(topology, params, f_hz, inputs, outputs)
    S = road_psd_matrix(f_hz, speed, gd0, x_tyre, y_tyre, track_width=track_width, band=band, dt=dt)
    return response_psd(H, S)


def road_response(
    model: Model,
    outputs,
    speed,
    road_class,
    f_hz,
    *,
    dt=None,
    band=road_mod.DEFAULT_BAND,
    track_width=road_mod.DEFAULT_TRACK_WIDTH,
):
    """Auto-PSDs (n_f, n_outputs) of the named outputs on an ISO 8608 road at ``speed`` (m/s)."""
    x, y = model.road_channel_positions()
    gd0 = float(road_mod.iso8608_gd0(road_class))
    with jax.enable_x64(True):
        f = jnp.asarray(f_hz, jnp.float64)
        return np.asarray(
            _road_response_jit(
                model.topology,
                as_jax(model.params),
                f,
                float(speed),
                gd0,
                tuple(map(float, x)),
                tuple(map(float, y)),
                tuple(outputs),
                float(track_width),
                tuple(band),
                dt,
            )
        )


@partial(jax.jit, static_argnums=(0, 5, 6, 7, 9, 10))
def _road_response_jit(topology, params, f, speed, gd0, x, y, outputs, track_width, band, dt):
    """One compiled call; the tyre positions are static geometry (they set delays and tracks)."""
    return road_response_psd(
        topology, params, f, speed, gd0, np.asarray(x), np.asarray(y), outputs, track_width, band, dt
    )


def road_weighted_rms(
    model: Model, output: str, speed, road_class, *, weighting="Wk", f_hz=None, dt=None, band=road_mod.DEFAULT_BAND
):
    """ISO 2631 weighted r.m.s. (m/s²) of an acceleration output on an ISO 8608 road, from its PSD."""
    f = np.linspace(0.05, 80.0, 8000) if f_hz is None else np.asarray(f_hz)
    psd = road_response(model, (output,), speed, road_class, f, dt=dt, band=band)[:, 0]
    with jax.enable_x64(True):
        return float(_weighted_rms_from_psd_jit(jnp.asarray(f), jnp.asarray(psd), weighting))


_weighted_rms_from_psd_jit = jax.jit(comfort.weighted_rms_from_psd, static_argnums=2)
