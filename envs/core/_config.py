"""CabRide's settings: :class:`CabRideConfig`, the reward's traced weights
(:class:`RewardWeights`), the observation's scales, the sensor constants of CabRideFleet-v0 (the
package docstring gives their sources), and :func:`validate`."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

import vehjax
from vehjax import road as road_mod

from ._kinds import ACTIONS, OBSERVATIONS
from ._roads import DEFAULT_ROAD, parse_road

SPEED_SCALE = 25.0  # m/s


ACC_SCALE = 5.0  # m/s^2


VEL_SCALE = 0.5  # m/s


DIVERGED = 1e3  # |x| (m, rad, m/s, rad/s) beyond which a run is called diverged


OBS_BOUND = 100.0  # observations are clipped to ±OBS_BOUND (normal values are of order one)


ROAD_SCALE = 0.05  # m


REWARD_FIELDS = ("stroke_penalty", "w_lateral", "w_roll", "w_pitch")  # traced: EnvParams.reward


NOISE_FIELDS = ("accel_noise", "accel_bias", "stroke_noise", "preview_noise")


G = 9.80665  # m/s², for the sensor datasheets' µg


# Sensor noise of CabRideFleet-v0 (the module docstring gives the sources)
MEMS_NOISE_DENSITY = 300e-6 * G  # (m/s²)/√Hz: ADXL345, 290 µg/√Hz (x, y axes; its z axis 430)


MEMS_BIAS = 10e-3 * G  # m/s²: the residual bias of a calibrated accelerometer over ±15 °C (ADXL356: 0.75 mg/°C max)


STROKE_NOISE = 0.2e-3  # m: a ride-height sensor's reading noise and linkage play


@dataclasses.dataclass(frozen=True)
class CabRideConfig:
    """Settings of CabRide (hashable; see the module docstring). All but the reward's weights
    (:data:`REWARD_FIELDS`, carried as arrays in ``EnvParams.reward``) are static."""

    model: str = "truck48"
    road_classes: tuple[str, ...] = ("B", "C", "D")
    speed_range: tuple[float, float] = (30.0, 90.0)  # km/h
    road: str = DEFAULT_ROAD  # a road spec (envs.core's road protocol): "iso8608", "measured('f.csv')", events
    duration: float = 10.0  # s
    dt: float = 0.01  # s, control step
    damper_lag: float = 0.015  # s
    velocity_tau: float = 1.0  # s, leak of the velocity estimators
    seat: str = "driver_seat"
    stroke_limit: float = 0.05  # m, bump stop of the semi-active mounts
    stroke_penalty: float = 10.0
    w_lateral: float = 0.0
    w_roll: float = 0.0  # m/rad
    w_pitch: float = 0.0  # m/rad
    observation: str = "sensors"
    history: int = 0  # previous steps' signal blocks appended to the observation
    action: str = "damping"  # "lqg_residual" / "lqg_preview_residual": added to the (preview) LQG's command
    lqg_weights: tuple[float, float] = (0.3, 0.3)  # (stroke, force) cost weights of design_lqg's regulator
    lqg_gain: str = ""  # a train.fit_gain JSON file: its K (and Kw, lqg_preview_residual) replace the design's
    residual_scale: float = 1.0  # a residual action's gain: clip(a_base + residual_scale a, -1, 1)
    fleet: str = ""  # "" (the model itself), "default" (the preset's fleet) or a fleet file: a truck per episode
    accel_noise: float = 0.0  # (m/s²)/√Hz, one-sided density of each accelerometer's white noise
    accel_bias: float = 0.0  # m/s², r.m.s. of each accelerometer's bias (drawn per episode)
    stroke_noise: float = 0.0  # m, r.m.s. of each stroke sensor's white noise (per sample)
    latency: int = 0  # steps (0 or 1): the controllers read the sensors of one step before
    preview: tuple[float, ...] = ()  # m ahead of each front tyre: the road heights previewed there
    preview_noise: float = 0.0  # m, r.m.s. of each previewed height's white noise

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.dt))

    def static(self) -> CabRideConfig:
        """This config with the reward's weights set to None: what the compiled step may depend on
        (the weights are read from ``EnvParams.reward``)."""
        return dataclasses.replace(self, **dict.fromkeys(REWARD_FIELDS))


class RewardWeights(NamedTuple):
    """The reward's weights (float32 scalars, traced): bump-stop penalty, lateral, roll and pitch
    weights of the module docstring's reward."""

    stroke_penalty: jnp.ndarray
    w_lateral: jnp.ndarray
    w_roll: jnp.ndarray  # m/rad
    w_pitch: jnp.ndarray  # m/rad

    @classmethod
    def of(cls, config: CabRideConfig) -> RewardWeights:
        return cls(*(jnp.asarray(getattr(config, f), jnp.float32) for f in REWARD_FIELDS))


def _finite_nonneg(v) -> bool:
    return (
        isinstance(v, (int, float, np.integer, np.floating))
        and not isinstance(v, bool)
        and bool(np.isfinite(v) and v >= 0)
    )


def validate(config: CabRideConfig, model: vehjax.Model) -> None:
    """A clear ``ValueError`` for a config that does not fit together or does not fit the model (it
    needs semi-active dampers, road channels and the seat point)."""
    topo = model.topology
    if not topo.semi_active:
        raise ValueError(f"{model.source}: CabRide needs a model with semi-active dampers (a mount with semi_active)")
    if not topo.road_channels:
        raise ValueError(f"{model.source}: CabRide needs road channels (a ground mount with road = ...)")
    if config.seat not in topo.point_names:
        points = ", ".join(topo.point_names) or "none"
        raise ValueError(f"{model.source}: no point named '{config.seat}' (points: {points})")
    if config.observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {', '.join(map(repr, OBSERVATIONS))}, got {config.observation!r}")
    if config.action not in ACTIONS:
        raise ValueError(f"action must be one of {', '.join(map(repr, ACTIONS))}, got {config.action!r}")
    if ACTIONS[config.action].estimated and not OBSERVATIONS[config.observation].estimated:
        raise ValueError(
            f"action={config.action!r} adds to the LQG command, which needs observation='estimated' (its Kalman "
            f"filter), got observation={config.observation!r}"
        )
    if ACTIONS[config.action].preview and not config.preview:
        raise ValueError(f"action={config.action!r} feeds the previewed road forward: it needs preview (distances)")
    if not (_finite_nonneg(config.residual_scale) and config.residual_scale > 0):
        raise ValueError(
            f"residual_scale must be finite and > 0 (a residual action's gain), got {config.residual_scale!r}"
        )
    if config.residual_scale != 1.0 and config.action == "damping":
        raise ValueError("residual_scale is a residual action's gain: action='damping' has none")
    weights = config.lqg_weights
    if not (isinstance(weights, tuple) and len(weights) == 2 and all(_finite_nonneg(w) for w in weights)):
        raise ValueError(f"lqg_weights must be two finite weights >= 0 (stroke, force), got {weights!r}")
    for name in REWARD_FIELDS:
        if not _finite_nonneg(getattr(config, name)):
            raise ValueError(f"{name} must be finite and >= 0, got {getattr(config, name)!r}")
    if config.lqg_gain and config.observation != "estimated":
        raise ValueError(
            f"lqg_gain replaces the gain of the LQG, which needs observation='estimated', "
            f"got observation={config.observation!r}"
        )
    for name in NOISE_FIELDS:
        if not _finite_nonneg(getattr(config, name)):
            raise ValueError(f"{name} must be finite and >= 0, got {getattr(config, name)!r}")
    pts = config.preview
    if not (
        isinstance(pts, tuple) and all(_finite_nonneg(d) for d in pts) and all(a < b for a, b in zip(pts, pts[1:]))
    ):
        raise ValueError(f"preview must be increasing distances >= 0 (m ahead of the front tyres), got {pts!r}")
    if config.latency not in (0, 1) or isinstance(config.latency, bool):
        raise ValueError(f"latency must be 0 or 1 (steps), got {config.latency!r}")
    if not isinstance(config.fleet, str):
        raise ValueError(f"fleet must be '' (none), 'default' or a fleet file's path, got {config.fleet!r}")
    history = config.history
    if isinstance(history, bool) or not isinstance(history, (int, np.integer)) or history < 0:
        raise ValueError(f"history must be an integer >= 0 (previous steps in the observation), got {history!r}")
    for c in config.road_classes:
        road_mod.iso8608_gd0(c)  # raises a clear error for a bad class
    parse_road(config.road)  # a one-line error naming a bad term
    lo, hi = config.speed_range
    if not 0 < lo <= hi:
        raise ValueError(f"speed_range must satisfy 0 < min <= max (km/h), got {config.speed_range}")
