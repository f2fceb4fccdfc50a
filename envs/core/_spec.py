"""An environment's static spec and arrays: :class:`EnvSpec`, :class:`EnvParams`,
:class:`EnvState`, and :func:`make`, which builds them from a config and a model (its discretised
system and step matrices, the comfort filters, the reward's reference and, where the step
estimates, the LQG design and its Kalman filter)."""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import vehjax
from vehjax import comfort, control, frf
from vehjax import fleet as fleet_mod
from vehjax.assembly import as_jax
from vehjax.fleet import Fleet
from vehjax.model import Topology
from vehjax.simulate import (
    Discrete,
    LinearSystem,
    SimConfig,
    SimState,
    StepMatrices,
    discrete_system,
    step_matrices,
)

from ._config import NOISE_FIELDS, CabRideConfig, RewardWeights, validate
from ._kinds import ACTIONS, OBSERVATIONS
from ._provenance import load_lqg_gain
from ._roads import KMH, load_measured, parse_road


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """The static part of one CabRide instance: its config (:meth:`CabRideConfig.static`: the reward
    weights are None here, read them from ``EnvParams.reward``; the full config is the shells'
    ``config``) and the model's geometry and sizes."""

    config: CabRideConfig
    x_tyre: tuple[float, ...]  # road channel positions (m), for the road's wheelbase delays
    y_tyre: tuple[float, ...]
    n_dof: int
    n_dampers: int
    n_road: int = 0
    n_filter_states: int = 0  # of the seat's Wk filter
    fleet: Fleet | None = None  # config.fleet resolved on the model: each episode's truck is drawn from it
    topology: Topology | None = None  # the model's (with a fleet: to build each truck's arrays)
    seat_index: int = 0  # the seat's point index

    @property
    def frame_size(self) -> int:
        """Length of the signal blocks (the part of the observation that ``history`` repeats)."""
        return OBSERVATIONS[self.config.observation].size(self)

    @property
    def front(self) -> tuple[int, ...]:
        """The road channels of the front tyres (the foremost x), whose road the preview shows."""
        return tuple(i for i, x in enumerate(self.x_tyre) if x == max(self.x_tyre))

    @property
    def leads(self) -> tuple[np.ndarray, np.ndarray]:
        """Per road channel: the foremost channel on its wheel track (y > 0 left, y < 0 right,
        y = 0 the mean of the two, as :mod:`vehjax.road` assigns them), whose road it drives over
        later, and how far ahead of it that one is (m, 0 for the foremost itself)."""
        x, track = np.asarray(self.x_tyre, float), np.sign(np.asarray(self.y_tyre, float))
        lead = np.array([max(np.flatnonzero(track == t), key=lambda i: x[i]) for t in track], dtype=int)
        return lead, x[lead] - x

    @property
    def preview_size(self) -> int:
        return len(self.front) * len(self.config.preview)

    @property
    def road_steps(self) -> int:
        """Steps of road an episode holds: its own and, with a preview, enough beyond them for
        the farthest point at the lowest speed."""
        c = self.config
        if not c.preview:
            return c.n_steps
        return c.n_steps + self.steps_to_cover(max(c.preview)) + 1

    @property
    def preview_horizon(self) -> int:
        """Steps ahead the preview tells about the road at the lowest speed: the front tyres'
        look-ahead and the rear tyres' (their road is the front's a wheelbase later)."""
        c = self.config
        if not c.preview:
            return 0
        return self.steps_to_cover(max(c.preview) + self.wheelbase)

    @property
    def preview_memory(self) -> int:
        """Steps of the front tyres' past slopes the rear tyres still have to meet (lowest speed):
        what a preview controller remembers (:func:`road_ahead_slopes`' ``past``)."""
        return self.steps_to_cover(self.wheelbase) + 2

    @property
    def wheelbase(self) -> float:
        """m, from the foremost road channel to the rearmost."""
        return max(self.x_tyre) - min(self.x_tyre)

    def steps_to_cover(self, distance: float) -> int:
        """Steps the truck takes to travel ``distance`` (m) at the lowest speed of ``speed_range``."""
        c = self.config
        return int(np.ceil(distance / (c.speed_range[0] * KMH * c.dt)))

    @property
    def obs_size(self) -> int:
        return (1 + self.config.history) * self.frame_size + self.n_dampers + 1 + self.preview_size

    @property
    def noisy(self) -> bool:
        """Whether the sensors are noisy (any of :data:`NOISE_FIELDS` > 0)."""
        return any(getattr(self.config, f) > 0 for f in NOISE_FIELDS)

    @property
    def estimates(self) -> bool:
        """Whether the step runs the Kalman estimator (the observation or the action reads it)."""
        return _estimates(self.config)


def _estimates(config: CabRideConfig) -> bool:
    return OBSERVATIONS[config.observation].estimated or ACTIONS[config.action].estimated


class EnvParams(NamedTuple):
    """Arrays of one CabRide instance (float32 for speed; the discretisation is computed in float64)."""

    sys: LinearSystem
    disc: Discrete
    mats: StepMatrices  # step_matrices(sys, disc, dt) in float64, cast: recompute it when replacing sys or disc
    seat_rows: jnp.ndarray  # (3, n) seat acceleration from q̈ (vehicle axes)
    rot_rows: jnp.ndarray  # (2, n) roll and pitch acceleration of the seat's body from q̈
    a_ref: jnp.ndarray  # () m/s²
    filters: tuple  # Wk, Wd, We discrete filters
    lqg: dict  # when the step estimates: vehjax.control.lqg_design's arrays (its Kalman filter), else {}
    reward: RewardWeights
    stroke_limits: jnp.ndarray  # (2, n_dampers) m: [compression, rebound] of each damper's stroke (stroke_limits())
    road_data: jnp.ndarray | tuple = ()  # a measured road's samples at dt (N, n_road) m, else ()


class EnvState(NamedTuple):
    sim: SimState
    road: jnp.ndarray  # (spec.road_steps + 1, n_road) the episode's road channels (its own steps, then the look-ahead)
    speed: jnp.ndarray  # () m/s
    k: jnp.ndarray  # () step index
    filt: tuple  # filter states: seat z (Wk), seat y (Wd), roll and pitch (We)
    last_action: jnp.ndarray  # (n_dampers,)
    sum_aw2: jnp.ndarray  # () running Σ a_wz² (for the running weighted r.m.s.)
    diverged: jnp.ndarray  # () bool
    history: jnp.ndarray  # (config.history, frame_size) previous steps' signal blocks, newest first
    estimate: tuple  # when the step estimates: the Kalman filter's (X_k given y_k, expected coefficients), else ()
    contact_steps: jnp.ndarray  # (n_stops,) steps so far that ended with each bump stop in contact
    peak_stop_force: jnp.ndarray  # (n_stops,) N, the largest |stop force| so far
    noise: tuple = ()  # with sensor noise: its SensorNoise, else ()
    delayed: tuple = ()  # with latency: the sensors' Observation read one step before, else ()
    preview_past: tuple = ()  # with a preview action kind: the front slopes passed (preview_memory, n_front)


class SensorNoise(NamedTuple):
    """The sensors' errors at t_k (rows of (2, n_dampers): the dampers' body and ``to`` ends)."""

    key: jnp.ndarray  # PRNG key of the next samples
    bias: jnp.ndarray  # (2, n_dampers) m/s², the accelerometers' biases (this episode's)
    accel: jnp.ndarray  # (2, n_dampers) m/s², bias plus white noise now
    velocity: jnp.ndarray  # (2, n_dampers) m/s, the leaky integral of ``accel`` (the velocity estimates' error)
    stroke: jnp.ndarray  # (n_dampers,) m, the stroke sensors' noise now
    last_stroke: jnp.ndarray  # (n_dampers,) m, and one step before (the stroke rate's error is its difference / dt)
    preview: jnp.ndarray  # (n_front, n_points) m, the previewed heights' noise now


def make(config: CabRideConfig, model: vehjax.Model | None = None) -> tuple[EnvSpec, EnvParams]:
    """Build an environment's static spec and arrays (validating the config against the model).
    With a fleet the arrays are the model's own (the nominal truck; :func:`draw_truck` gives a
    drawn truck's)."""
    model = vehjax.load_model(config.model) if model is None else model
    validate(config, model)
    fleet = fleet_mod.load_fleet(config.fleet, model) if config.fleet else None
    topo = model.topology
    x, y = model.road_channel_positions()
    seat = topo.point_names.index(config.seat)
    body = topo.point_body[seat]
    spec_config = config.static()
    with jax.enable_x64(True):
        truck = model_arrays(topo, seat, config, as_jax(model.params))
        a_ref = frf.road_weighted_rms(
            model, f"{config.seat}.az", 60 * KMH, "C", dt=config.dt, f_hz=np.geomspace(0.1, 80.0, 1500)
        )
    n = topo.n_dof
    rot = np.zeros((2, n))
    rot[0, 6 * body + 3] = rot[1, 6 * body + 4] = 1.0
    filters = tuple(_to32(comfort.design_discrete(w, config.dt)) for w in ("Wk", "Wd", "We"))
    spec = EnvSpec(
        spec_config,
        tuple(map(float, x)),
        tuple(map(float, y)),
        n,
        len(topo.semi_active),
        n_road=len(x),
        n_filter_states=int(np.prod(comfort.filter_init(filters[0]).shape)),
        fleet=fleet,
        topology=topo,
        seat_index=seat,
    )
    lqg = {}
    if _estimates(config):
        preview_gains = ACTIONS[config.action].preview  # the preview LQ controller's Kw too
        with jax.enable_x64(True):
            lqg = design_lqg(config, model, a_ref, preview_steps=spec.preview_horizon if preview_gains else 0)
        if config.lqg_gain:  # a train.fit_gain file's gains in place of the design's
            for name in ("K", "Kw") if preview_gains else ("K",):
                lqg[name] = load_lqg_gain(config.lqg_gain, lqg[name].shape, name, config)
    road = parse_road(config.road)
    extra = spec.road_steps - config.n_steps  # a preview's look-ahead beyond the episode
    road_data = jnp.asarray(load_measured(road, topo.road_channels, config, extra)) if road.base == "measured" else ()
    params = EnvParams(
        **truck,
        rot_rows=jnp.asarray(rot, jnp.float32),
        a_ref=jnp.asarray(a_ref, jnp.float32),
        filters=filters,
        lqg=_to32(lqg),
        reward=RewardWeights.of(config),
        road_data=road_data,
    )
    return spec, params


def _to32(tree):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), tree)


def model_arrays(topology: Topology, seat: int, config: CabRideConfig, model_params: dict) -> dict:
    """The :data:`TRUCK_FIELDS` of :class:`EnvParams` (``sys``, ``disc``, ``mats``, ``seat_rows``,
    ``stroke_limits``) of a model's parameter pytree, computed in its precision (:func:`make`:
    float64; :func:`truck_arrays`: the fleet's float32), cast to float32. Pure."""
    sys, disc = discrete_system(topology, model_params, config.dt)
    mats = step_matrices(sys, disc, config.dt)
    limits = _stroke_limits(topology, sys.stop, config.stroke_limit)
    return {
        "sys": _to32(sys),
        "disc": _to32(disc),
        "mats": _to32(mats),
        "seat_rows": jnp.asarray(sys.P[seat], jnp.float32),
        "stroke_limits": jnp.asarray(limits, jnp.float32),
    }


def stroke_limits(model: vehjax.Model, default: float) -> np.ndarray:
    """(2, n_dampers) m: each semi-active damper's stroke limits [compression, rebound]: the
    clearances of the model's bump stop on the same mount and axis, else ``default`` both ways."""
    return np.asarray(_stroke_limits(model.topology, model.params["bump_stop"], default))


def _stroke_limits(topology: Topology, stop: dict, default: float):
    """:func:`stroke_limits` from the stops' parameter group (NumPy or JAX arrays; traced)."""
    stops = {(st.mount, st.axis): j for j, st in enumerate(topology.bump_stops)}
    cols = []
    for sa in topology.semi_active:
        j = stops.get((sa.mount, sa.axis))
        cols.append(
            jnp.asarray([default, default]) if j is None else jnp.stack([stop["compression"][j], stop["rebound"][j]])
        )
    return jnp.stack(cols, axis=1)


def design_lqg(
    config: CabRideConfig, model: vehjax.Model, a_ref, weights: dict | None = None, preview_steps: int = 0
) -> dict:
    """:func:`vehjax.control.lqg_design` (float64) for this environment's reward: the seat's
    Wk-weighted vertical acceleration against ``a_ref`` (m/s²), the strokes against the tightest
    of the semi-active strokes' limits (:func:`stroke_limits`: the stops' clearances where the
    model has them, else ``stroke_limit``), cost ``weights`` (default the config's
    ``lqg_weights``), the config's step and lag, and its Kalman filter told the sensors' noise
    (:func:`kalman_sensor_noise`); ``preview_steps`` > 0 adds the preview feedforward gains
    (:func:`vehjax.control.preview_gains`, ``Kw``)."""
    weights = {"stroke_weight": config.lqg_weights[0], "force_weight": config.lqg_weights[1], **(weights or {})}
    return control.lqg_default_params(
        model,
        config.dt,
        config.damper_lag,
        seat=config.seat,
        stroke_limit=float(np.min(stroke_limits(model, config.stroke_limit))),
        output_scale=float(a_ref),
        sensor_noise=kalman_sensor_noise(config),
        preview_steps=preview_steps,
        **{k: float(v) for k, v in weights.items()},
    )


def kalman_sensor_noise(config: CabRideConfig) -> tuple[float, float, float]:
    r"""The Kalman filter's sensor noise r.m.s. (accelerations m/s², strokes m, stroke rates m/s):
    :class:`vehjax.control.LqgSettings`'s (its regularisation of noiseless sensors) and the
    config's in quadrature: per sample :math:`\rho^2/(2\,dt) + \sigma_b^2` on the accelerations
    (the bias taken as white: the filter has no bias state), :math:`\sigma_s^2` on the strokes and
    :math:`2\sigma_s^2/dt^2` on their rates (the difference of two samples; the filter takes it
    independent of the stroke's)."""
    a, d, v = control.LqgSettings.__dataclass_fields__["sensor_noise"].default
    dt = config.dt
    return (
        float(np.sqrt(a**2 + config.accel_noise**2 / (2 * dt) + config.accel_bias**2)),
        float(np.hypot(d, config.stroke_noise)),
        float(np.sqrt(v**2 + 2 * config.stroke_noise**2 / dt**2)),
    )


@functools.lru_cache(maxsize=16)
def make_cached(config: CabRideConfig):
    """``(model, spec, params)`` for a config whose ``model`` is a preset or a file path, built
    once per config (environments with equal configs share their arrays and compiled steps)."""
    model = vehjax.load_model(config.model)
    return (model, *make(config, model))


def sim_config(config: CabRideConfig) -> SimConfig:
    return SimConfig(dt=config.dt, damper_lag=config.damper_lag, velocity_tau=config.velocity_tau)
