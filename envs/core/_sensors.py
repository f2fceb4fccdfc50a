"""What the controllers read: the dampers' sensor signals with their errors
(:class:`SensorNoise`), one step late with ``latency``, and the previewed road (:func:`preview`,
:func:`road_ahead_slopes`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vehjax.simulate import Observation, leaky_integral_step, observe

from ._spec import EnvParams, EnvSpec, EnvState, SensorNoise, sim_config


def sensors(spec: EnvSpec, params: EnvParams, state: EnvState) -> Observation:
    """What every controller reads: the dampers' sensor signals at t_k⁻
    (:func:`vehjax.simulate.observe`) with the sensors' errors (:class:`SensorNoise`) where the
    config has any; with ``latency = 1`` those of one step before (t_{k-1}⁻; at the episode's
    start its first reading)."""
    return state.delayed if spec.config.latency else reading(spec, params, state)


def reading(spec: EnvSpec, params: EnvParams, state: EnvState) -> Observation:
    """The sensors' reading at t_k⁻, errors included."""
    o = observe(params.sys, sim_config(spec.config), state.sim, state.road[state.k])
    if not spec.noisy:
        return o
    e = state.noise
    o = o._replace(
        a_body=o.a_body + e.accel[0],
        a_to=o.a_to + e.accel[1],
        d_rel=o.d_rel + e.stroke,
        v_rel=o.v_rel + (e.stroke - e.last_stroke) / spec.config.dt,
    )
    if spec.config.velocity_tau > 0:  # the velocity estimates integrate the measured accelerations
        o = o._replace(v_body=o.v_body + e.velocity[0], v_to=o.v_to + e.velocity[1])
    return o


def _noise_samples(spec: EnvSpec, key):
    """``(key, white acceleration noise (2, n), stroke noise (n,), preview noise)`` of one sample:
    the density ρ sampled at 1/dt has variance ρ² / (2 dt) (its one-sided PSD ρ² up to the
    Nyquist frequency)."""
    config, n = spec.config, spec.n_dampers
    key, ka, kd, kp = jax.random.split(key, 4)
    accel = config.accel_noise * np.sqrt(0.5 / config.dt) * jax.random.normal(ka, (2, n), jnp.float32)
    stroke = config.stroke_noise * jax.random.normal(kd, (n,), jnp.float32)
    preview = config.preview_noise * jax.random.normal(kp, (len(spec.front), len(config.preview)), jnp.float32)
    return key, accel, stroke, preview


def noise_init(spec: EnvSpec, key) -> SensorNoise:
    key, kb = jax.random.split(key)
    bias = spec.config.accel_bias * jax.random.normal(kb, (2, spec.n_dampers), jnp.float32)
    key, white, stroke, preview = _noise_samples(spec, key)
    return SensorNoise(key, bias, bias + white, jnp.zeros_like(bias), stroke, stroke, preview)


def noise_step(spec: EnvSpec, e: SensorNoise) -> SensorNoise:
    """The errors one step on: new white samples; the velocity error integrated as the velocity
    estimates are (:func:`vehjax.simulate.leaky_integral_step`)."""
    key, white, stroke, preview = _noise_samples(spec, e.key)
    accel = e.bias + white
    velocity = leaky_integral_step(sim_config(spec.config), e.velocity, e.accel, accel)
    return SensorNoise(key, e.bias, accel, velocity, stroke, e.stroke, preview)


def preview(spec: EnvSpec, state: EnvState):
    """(n_front, n_points) m: the road height ``config.preview`` metres ahead of each front tyre
    (the height it meets d / speed later, linear between the road's samples, as the simulator
    holds it) less the height under it now, with the preview's noise."""
    config, road = spec.config, state.road
    ahead = state.k + jnp.asarray(config.preview, jnp.float32) / (state.speed * config.dt)  # (n_points,) steps
    i = jnp.clip(jnp.floor(ahead).astype(jnp.int32), 0, road.shape[0] - 2)
    frac = (ahead - i)[None]
    front = np.asarray(spec.front)
    now = road[state.k, front][:, None]
    h = road[i][:, front].T * (1 - frac) + road[i + 1][:, front].T * frac - now
    return h + state.noise.preview if spec.noisy else h


def road_ahead_slopes(spec: EnvSpec, heights, speed, past):
    r"""The road slopes (horizon, n_road) m/s of the coming ``spec.preview_horizon`` steps as a
    preview controller knows them from the previewed ``heights`` (n_front, n_points) m (as
    :func:`preview` gives them) at ``speed`` m/s: the front tyres' from the previewed heights
    (linear between the points, the tyre's own now at 0; 0 beyond the farthest point: unknown,
    its mean), every other tyre's the front tyre's on its wheel track (:attr:`EnvSpec.leads`) its
    distance behind / v later (from the preview ahead, from ``past``, the front slopes already
    passed (``spec.preview_memory``, n_front) newest first, behind; a track without a front tyre:
    0). Returns ``(slopes, front slopes of this step)``: ``past`` one step on is the second
    prepended to ``past[:-1]``."""
    c = spec.config
    n_front, H, dt = len(spec.front), spec.preview_horizon, c.dt
    points = np.concatenate([[0.0], np.asarray(c.preview, np.float64)])
    heights = jnp.concatenate([jnp.zeros((n_front, 1), heights.dtype), heights], axis=1)
    s = jnp.arange(H + 1) * speed * dt
    h = jax.vmap(lambda hp: jnp.interp(s, jnp.asarray(points, heights.dtype), hp))(heights)
    ahead = jnp.where(s[1:] <= points[-1] * (1 + 1e-6), (h[:, 1:] - h[:, :-1]) / dt, 0.0)  # (n_front, H)
    memory = past.shape[0]
    series = jnp.concatenate([past[::-1].T, ahead], axis=1)  # (n_front, memory + H): steps -memory … H - 1
    known = points[-1] / (speed * dt)  # steps the preview reaches
    cols = []
    for lead, gap in zip(*spec.leads):
        if lead not in spec.front:  # a wheel track the preview does not show: its road to come unknown
            cols.append(jnp.zeros(H, heights.dtype))
            continue
        f = spec.front.index(lead)
        t = jnp.arange(H) - float(gap) / (speed * dt)
        w = jnp.interp(t + memory, jnp.arange(memory + H, dtype=heights.dtype), series[f])
        cols.append(jnp.where(t < known - 1, w, 0.0))
    return jnp.stack(cols, axis=1), ahead[:, 0]
