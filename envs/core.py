r"""CabRide: the pure-JAX core of the semi-active cab-damping environment (gymnax style).

Everything here is a pure function of ``(spec, params, state, …)``: a static :class:`EnvSpec` (the
:class:`CabRideConfig` less its reward weights, and the model's sizes) and array ``params``, so
one episode step or reset of N environments is one ``jit(vmap(...))`` call. The Gymnasium
classes in :mod:`envs.cabride` and the SB3 adapter in :mod:`envs.sb3` are thin shells over it.

Episode. A new ISO 8608 road (class drawn from ``road_classes``) at a speed drawn from
``speed_range`` (km/h), ``duration`` seconds at ``dt`` (default 10 s at 100 Hz = 1000 steps), from
rest, ended by truncation (never termination).

Action. ``a ∈ [-1, 1]^n`` (clipped; NaN/inf rejected by the shells), one per semi-active damper,
mapped linearly to its range: :math:`c = c_{min} + \tfrac{a+1}{2}(c_{max} - c_{min})`, reaching the
damper through its first-order lag (``damper_lag``, 15 ms). ``action="lqg_residual"`` (with
``observation="estimated"``) makes the agent's action a residual: the applied action is
:math:`\mathrm{clip}(a_{LQG} + a, -1, 1)`, :math:`a_{LQG}` the clipped-optimal LQG command
(:func:`vehjax.control.lqg_command`) from the environment's own Kalman estimate, its regulator
designed with cost weights ``lqg_weights`` (stroke, force; default 0.3/0.3, not tuned:
``python -m train`` passes the LQG's tuned ``gains``), or with the gain fitted to the clipped
closed loop in the ``train.fit_gain`` file ``lqg_gain`` (fitted for this model and variant: the
file records both, :func:`check_provenance`, and another's is an error); a zero action drives
the LQG controller, so a policy starts from it. The sum is clipped, so where the LQG holds a damper at one end of its
range a residual of ±1 reaches only the middle; ``residual_scale`` (default 1) multiplies the
residual, :math:`\mathrm{clip}(a_{LQG} + s\,a, -1, 1)`: with s = 2 a residual reaches every command
from any LQG command, as the ``train.mpc`` plans (unbounded residuals) do.
``action="lqg_preview_residual"`` (with ``preview``) adds the residual to the preview LQ
controller's command instead (:func:`envs.policies.lqg_preview`: the LQG's with the previewed road
fed forward through preview gains ``Kw``, the design's or, with ``lqg_gain``, those ``python -m
train.fit_gain --preview`` fitted), the front slopes it has passed carried in
``EnvState.preview_past``. The observation's previous-action block is the applied action.

Observation (``observation="sensors"``, float32), for each semi-active damper j (file order), in
blocks of n_dampers, each scaled to order one:

====  =====================================================================  ======
block  signal (along the damper axis; sampled before the action, t_k⁻)       scale
====  =====================================================================  ======
0      acceleration of the cab end (accelerometer)                            / 5 m/s²
1      acceleration of the frame end (accelerometer)                          / 5 m/s²
2      relative displacement (stroke from static, extension +)                / stroke_limit
3      relative velocity (stroke rate)                                        / 0.5 m/s
4      cab-end absolute velocity, leaky integral of block 0 (τ = 1 s)         / 0.5 m/s
5      frame-end absolute velocity, leaky integral of block 1                 / 0.5 m/s
6      the previous action (the command now acting through the lag)           1
====  =====================================================================  ======

then one element: speed / 25 m/s (with ``preview``, the previewed heights come last, after any
``history``: see Preview below). Every element is clipped to ±100 (the observation space's
bounds). Blocks 4–5 are what a real controller estimates; skyhook and groundhook
(:mod:`envs.policies`) use exactly these. ``observation="full"`` gives instead the simulator's
state, q / 0.05 and q̇ / 0.5, the previous action and the speed, for research.
``observation="privileged"`` (a diagnostic: what a feedback policy could do if it knew
everything but the road ahead) gives the sensor blocks 0–5, then q / 0.05, q̇ / 0.5, the road
under each tyre / 0.05 m and its slope over the last step / 0.5 m/s, and the state of the
reward's Wk filter (its sections' states, unscaled), then the previous action and the speed (the
reference policies read its first blocks as they read the sensor observation).
``observation="estimated"`` has the privileged layout, but with the estimates of a steady-state
Kalman filter running on the sensor signals (blocks 0–3) in place of the true state, road, last
slope and filter state: what a real controller with a model of the truck can know. It is the
filter of the clipped-optimal LQG controller (:func:`vehjax.control.lqg_design` through
:func:`design_lqg`, arrays in ``EnvParams.lqg``), carried in ``EnvState.estimate`` and predicted
through each step with the damping the action commands.
``history = K`` appends the signal blocks (0–5; q and q̇ for ``"full"``; all but the last two for
``"privileged"`` and ``"estimated"``) of the K previous steps, newest first (zeros before the
episode's first step), so a feed-forward policy can see the signals' recent course (the rates a
filter or observer would use) without a recurrent network.

Reward. :math:`r = -\big(a_{wz}^2 + w_y a_{wy}^2 + (w_\phi \ddot\phi_{we})^2 + (w_\theta
\ddot\theta_{we})^2\big)/a_{ref}^2 - p\sum_j \max(0, |s_j|/s_{lim} - 1)^2` with the seat's
Wk-weighted vertical, Wd-weighted lateral and the cab's We-weighted roll and pitch accelerations
(ISO 2631-1 filters running inside the step, sampled at the end of each step), weights
``w_lateral``, ``w_roll``, ``w_pitch`` (m/rad; 0 by default: the objective is the ISO vertical
comfort figure; ISO 2631-1's seat total value uses 1, 0.63 and 0.4), stroke s_j of each
semi-active damper against its limit with penalty weight p (written above for a symmetric limit
:math:`s_{lim}`; with limits [compression, rebound] the term is
:math:`\max(0, s_j/s_{reb} - 1, -s_j/s_{comp} - 1)^2`). The limits are the clearances of the
model's bump stop on the damper's mount and axis (:func:`stroke_limits`, ``EnvParams.stroke_limits``:
the stop then also pushes back physically), else ``stroke_limit`` both ways. With stops acting
physically the penalty is shaping: on the tuning roads every tuned classic controller picks the
same gains with p = 0 as with the default p = 10, at the same seat r.m.s. and contact time (the
term is 0.1–0.9 % of their reward; docs/results.md). It is kept so that a policy riding on the
stops pays for it beyond the seat's weighted acceleration, for the stops' loads. :math:`a_{ref}`
is the driver seat's Wk-weighted r.m.s. of the passive setting on a class-C road at 60 km/h
(from its PSD), so passive scores about −1 per step there. ``EnvState.contact_steps`` and
``peak_stop_force`` count, per bump stop of the model, the steps ending in contact and the largest
stop force of the episode so far (the shells' ``info``).

The reward's weights (``stroke_penalty``, ``w_lateral``, ``w_roll``, ``w_pitch``) are traced
arrays, ``EnvParams.reward`` (:class:`RewardWeights`), not compiled constants: a sweep over them is a
``vmap`` over ``params``, and configs differing only in them share one compiled step.

Fleet (``fleet="default"`` or a fleet file; :mod:`vehjax.fleet`). Each episode's truck is drawn
from the fleet (truck48's default: payload 0-5.8 t on the frame, its place spread, mount, damper,
spring, shock and tyre tolerances; ``vehjax/presets/fleets/truck48.toml`` gives every range and
its source): :func:`draw_truck` rebuilds the :data:`TRUCK_FIELDS` of ``params`` (system,
discretisation, step matrices, seat rows, stroke limits) from the drawn values, in float32, inside
the jitted (vmapped) reset of the shells. Everything a controller is designed with stays the
model's (the nominal truck): the LQG and its Kalman filter, the reference controllers' damper
ranges and the reward's :math:`a_{ref}`, so that one reward scale holds across the fleet.

Sensors (``accel_noise``, ``accel_bias``, ``stroke_noise``, ``latency``; 0 by default). Each accelerometer
reads its damper end's acceleration plus a per-episode bias (normal, r.m.s. ``accel_bias``
m/s²) and white noise of one-sided density ``accel_noise`` ((m/s²)/√Hz: variance
ρ²/(2 dt) per sample); the velocity estimates (blocks 4-5) integrate those readings, so they
carry the leaky integral of the bias and noise; each stroke reading has white noise of r.m.s.
``stroke_noise`` (m) and the stroke rate the difference of two readings per step. Every
controller reads them (:func:`sensors`); the reward and the stops see the truth. The Kalman
filter of ``"estimated"`` is told the noise (:func:`kalman_sensor_noise`; it has no bias state).
``latency = 1``: every controller reads the sensors of one step before (t_{k-1}⁻), the
observation's sensor blocks and the Kalman filter alike (the filter is not told: it takes the
reading as the current one). CabRideFleet-v0's values (:data:`MEMS_NOISE_DENSITY`,
:data:`MEMS_BIAS`, :data:`STROKE_NOISE`):
300 µg/√Hz, an ADXL345-class MEMS accelerometer (its data sheet: 290 µg/√Hz on x and y, 430
on z); a 10 mg residual bias, a calibrated sensor over about ±15 °C (the ADXL356 data sheet's
0 g offset drift, 0.75 mg/°C at most); 0.2 mm on the strokes, an assumed ride-height sensor's
reading noise and linkage play (no data sheet behind it).

Preview (``preview``: distances d in m, increasing, ≥ 0; ``preview_noise`` m). The observation
ends with the road height d ahead of each front tyre (the channels at the foremost x, file
order; point-major within a tyre: tyre 0's points, then tyre 1's), relative to the height under
that tyre now, / 0.05 m, with white noise of r.m.s. ``preview_noise``: the height the tyre meets
d / v later, linear between the road's samples as the simulator holds it (:func:`preview`).
An episode's road holds the look-ahead beyond its last step (``EnvSpec.road_steps``).

Divergence. A non-finite or absurd state (|x| > 1e3) ends the episode with ``truncated``,
``diverged``, a zero observation and zero reward, never NaN.

Rollout and objective. A policy is a pure function ``policy(policy_params, obs, policy_state, key)
-> (action, policy_state)``; :func:`rollout` scans :func:`step` over an episode under it (jit-,
vmap- and grad-able) and :func:`episode_cost` is the training objective of every trainer and tuner
of ``train/``: minus the mean reward per step divided by the root of the road's severity.

The step is assembled from pieces chosen by the config: an observation encoder per
``observation`` kind (:data:`OBSERVATIONS`), an action map per ``action`` kind (:data:`ACTIONS`),
and the Kalman estimator where the observation or the action needs it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import vehjax
from vehjax import bumpstop, comfort, control, frf
from vehjax import fleet as fleet_mod
from vehjax import road as road_mod
from vehjax.assembly import as_jax
from vehjax.fleet import Fleet
from vehjax.model import Topology
from vehjax.simulate import (
    Discrete,
    LinearSystem,
    Observation,
    SimConfig,
    SimState,
    StepMatrices,
    discrete_system,
    initial_state,
    leaky_integral_step,
    observe,
    step_matrices,
    stop_forces,
)
from vehjax.simulate import step as sim_step

KMH = 1 / 3.6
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
    preview_past: tuple = ()  # with action="lqg_preview_residual": the front slopes passed (preview_memory, n_front)


class SensorNoise(NamedTuple):
    """The sensors' errors at t_k (rows of (2, n_dampers): the dampers' body and ``to`` ends)."""

    key: jnp.ndarray  # PRNG key of the next samples
    bias: jnp.ndarray  # (2, n_dampers) m/s², the accelerometers' biases (this episode's)
    accel: jnp.ndarray  # (2, n_dampers) m/s², bias plus white noise now
    velocity: jnp.ndarray  # (2, n_dampers) m/s, the leaky integral of ``accel`` (the velocity estimates' error)
    stroke: jnp.ndarray  # (n_dampers,) m, the stroke sensors' noise now
    last_stroke: jnp.ndarray  # (n_dampers,) m, and one step before (the stroke rate's error is its difference / dt)
    preview: jnp.ndarray  # (n_front, n_points) m, the previewed heights' noise now


VARIANT_FIELDS = ("fleet", *NOISE_FIELDS[:3], "preview", "preview_noise")  # a variant's options (envs.VARIANTS)
PREVIEW_FIELDS = ("preview", "preview_noise")
_REMAKE = {"fitted": "python -m train.fit_gain", "tuned": "python -m train.tune_baselines"}


def model_sha256(model: str) -> str:
    """The sha256 (hex) of a model file's bytes, ``model`` a path or a preset name (its file in
    ``vehjax/presets``, as :func:`vehjax.load_model` resolves it): which truck a tuned or fitted
    file was made for, whatever it is called."""
    path = Path(model)
    if path.is_file():
        data = path.read_bytes()
    elif str(model) in vehjax.preset_names():
        data = (resources.files("vehjax") / "presets" / f"{model}.toml").read_bytes()
    else:
        raise vehjax.ModelError(f"{model}: no such model file or preset (presets: {', '.join(vehjax.preset_names())})")
    return hashlib.sha256(data).hexdigest()


def _json_value(value):
    return json.loads(json.dumps(value))  # (a tuple as the list a JSON file holds)


def provenance(config: CabRideConfig) -> dict:
    """What a tuned or fitted file records of the environment it was made on: ``model`` (as the
    config names it), ``model_sha256`` (:func:`model_sha256`: the file's content) and ``variant``
    (the config's :data:`VARIANT_FIELDS`: its fleet, sensor noise and preview, JSON values)."""
    return {
        "model": str(config.model),
        "model_sha256": model_sha256(config.model),
        "variant": {f: _json_value(getattr(config, f)) for f in VARIANT_FIELDS},
    }


def check_provenance(path, saved: dict, config: CabRideConfig, what: str) -> None:
    """A one-line ``ValueError`` naming the file ``path`` where its record ``saved`` (the file's
    JSON, with :func:`provenance`'s fields) is of another model (by content) or variant than
    ``config``; ``what``: ``"fitted"`` (a ``train.fit_gain`` file) or ``"tuned"`` (a
    ``train.tune_baselines`` file). The preview's fields count only where the file was made with a
    preview (a controller that reads it): one made without serves an environment with preview
    too, its controller blind to it. A file without the record (made before files kept it) is an
    error as well: what it was made for is unknown, so it is remade."""
    remake = _REMAKE.get(what, "its maker")
    if not isinstance(saved, dict) or not {"model", "model_sha256", "variant"} <= set(saved):
        raise ValueError(
            f"{path}: records no model and variant it was {what} for (a file of before they were recorded): "
            f"remake it, {remake} --model {config.model}"
        )
    here = provenance(config)
    if saved["model_sha256"] != here["model_sha256"]:
        raise ValueError(
            f"{path}: {what} for model {saved['model']} (sha256 {str(saved['model_sha256'])[:12]}), this environment "
            f"has model {config.model} ({here['model_sha256'][:12]}): remake it, {remake} --model {config.model}"
        )
    was = saved["variant"] if isinstance(saved["variant"], dict) else {}
    default = {f: _json_value(getattr(CabRideConfig, f)) for f in VARIANT_FIELDS}  # (a field not recorded)
    fields = [f for f in VARIANT_FIELDS if f not in PREVIEW_FIELDS or was.get("preview")]
    differ = [f for f in fields if was.get(f, default[f]) != here["variant"][f]]
    if differ:
        then = ", ".join(f"{f}={was.get(f, default[f])!r}" for f in differ)
        now = ", ".join(f"{f}={here['variant'][f]!r}" for f in differ)
        raise ValueError(f"{path}: {what} on {then}, this environment has {now}: use a file {what} on its variant")


def load_lqg_gain(path: str, shape: tuple, name: str = "K", config: CabRideConfig | None = None) -> np.ndarray:
    """The gain ``name`` (float64; ``"K"``, or a preview fit's ``"Kw"``) of a ``python -m
    train.fit_gain`` JSON file, checked against ``shape`` and, given the environment's
    ``config``, fitted for its model and variant (:func:`check_provenance`)."""
    try:
        saved = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a train.fit_gain gain file ({type(err).__name__}: {err})") from None
    if config is not None:
        check_provenance(path, saved, config, "fitted")
    try:
        K = np.asarray(saved[name], np.float64)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a train.fit_gain gain file ({type(err).__name__}: {err})") from None
    if K.shape != tuple(shape) or not np.all(np.isfinite(K)):
        raise ValueError(f"{path}: {name} must be finite with shape {tuple(shape)} (this model's LQG), got {K.shape}")
    return K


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
    if config.action == "lqg_preview_residual" and not config.preview:
        raise ValueError("action='lqg_preview_residual' feeds the previewed road forward: it needs preview (distances)")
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
    lo, hi = config.speed_range
    if not 0 < lo <= hi:
        raise ValueError(f"speed_range must satisfy 0 < min <= max (km/h), got {config.speed_range}")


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
        preview_gains = config.action == "lqg_preview_residual"  # the preview LQ controller's Kw too
        with jax.enable_x64(True):
            lqg = design_lqg(config, model, a_ref, preview_steps=spec.preview_horizon if preview_gains else 0)
        if config.lqg_gain:  # a train.fit_gain file's gains in place of the design's
            for name in ("K", "Kw") if preview_gains else ("K",):
                lqg[name] = load_lqg_gain(config.lqg_gain, lqg[name].shape, name, config)
    params = EnvParams(
        **truck,
        rot_rows=jnp.asarray(rot, jnp.float32),
        a_ref=jnp.asarray(a_ref, jnp.float32),
        filters=filters,
        lqg=_to32(lqg),
        reward=RewardWeights.of(config),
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


TRUCK_FIELDS = ("sys", "disc", "mats", "seat_rows", "stroke_limits")  # the EnvParams a fleet's truck sets
FLEET_AXES = EnvParams(**{f: (0 if f in TRUCK_FIELDS else None) for f in EnvParams._fields})  # vmap: a truck each


def truck_arrays(spec: EnvSpec, nominal: fleet_mod.Nominal, values) -> dict:
    """Pure: the :data:`TRUCK_FIELDS` of :class:`EnvParams` for the fleet truck of drawn ``values``
    (:func:`vehjax.fleet.draw`, ``spec.fleet.names`` order) from the model's
    :func:`vehjax.fleet.nominal` arrays: its system, discretisation, step matrices, seat rows and
    stroke limits, computed in the precision of ``nominal`` (the shells use float32: the
    discretisation agrees with :func:`make`'s float64 within 1e-4 relative, tests/test_fleet.py), cast
    to float32. ``params._replace(**arrays)`` is that truck's environment; the other
    fields (the reward's ``a_ref``, the filters, the LQG design) stay the nominal truck's: a
    controller knows the truck type, not the truck."""
    model_params = fleet_mod.truck_params(spec.fleet, spec.topology, nominal, values)
    return model_arrays(spec.topology, spec.seat_index, spec.config, model_params)


def truck_key(seed):
    """The PRNG key of truck seed ``seed`` (a stream apart from the road seeds' keys)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), 0x7275636B)


def draw_truck(spec: EnvSpec, nominal: fleet_mod.Nominal, key) -> tuple[jnp.ndarray, dict]:
    """Pure: ``(values, arrays)`` of the fleet truck of PRNG ``key`` (:func:`truck_arrays`)."""
    values = fleet_mod.draw(spec.fleet, key)
    return values, truck_arrays(spec, nominal, values)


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


def road_severity(road, dt: float):
    """Mean-square road velocity of each episode's road channels, (…, T+1, n_road) -> (…) (m²/s²):
    what drives the ride (ISO 8608 roads: ∝ Gd(n0)·v), so r.m.s. responses scale with its root.
    NumPy or JAX arrays."""
    slope = (road[..., 1:, :] - road[..., :-1, :]) / dt
    return (slope**2).mean(axis=(-2, -1))


def road_scale(road, dt: float):
    """The root of :func:`road_severity` (m/s, floored at 1e-6): the divisor of the training
    objective. The environment's reward weighs a road by its r.m.s.², so class-D roads would
    dominate a plain mean 16:1 over class B at one speed; divided by this root each road counts
    with its r.m.s., as the evaluation's mean r.m.s. weighs them (d rms = d(rms²) / (2 rms))."""
    xp = jnp if isinstance(road, jax.Array) else np
    return xp.sqrt(xp.maximum(road_severity(road, dt), 1e-12))


def episode_road_scale(road, n_steps: int, dt: float):
    """:func:`road_scale` (m/s) of an episode's road (…, ≥ T+1, n_road): of its first T + 1 samples
    (T = ``n_steps``), the episode's own; a preview's look-ahead beyond them is not its road. The
    divisor of :func:`episode_cost` and of every trainer's reward."""
    return road_scale(road[..., : n_steps + 1, :], dt)


def episode_cost(rewards, road, dt: float):
    """The training objective of one episode (or a batch, leading axes): minus the mean reward per
    step (``rewards`` (…, T)) divided by :func:`episode_road_scale` of its road."""
    return -rewards.mean(axis=-1) / episode_road_scale(road, rewards.shape[-1], dt)


def sim_config(config: CabRideConfig) -> SimConfig:
    return SimConfig(dt=config.dt, damper_lag=config.damper_lag, velocity_tau=config.velocity_tau)


def action_to_damping(params: EnvParams, action):
    """``c = c_min + (a + 1)/2 (c_max - c_min)`` (N s/m) for a clipped to [-1, 1]."""
    a = jnp.clip(action, -1.0, 1.0)
    return params.sys.c_min + 0.5 * (a + 1.0) * (params.sys.c_max - params.sys.c_min)


def damping_to_action(params: EnvParams, c):
    """The inverse map, for reference controllers that compute a damping coefficient."""
    return jnp.clip(2.0 * (c - params.sys.c_min) / (params.sys.c_max - params.sys.c_min) - 1.0, -1.0, 1.0)


# --- the step's pieces -------------------------------------------------------------------------


def sensors(spec: EnvSpec, params: EnvParams, state: EnvState) -> Observation:
    """What every controller reads: the dampers' sensor signals at t_k⁻
    (:func:`vehjax.simulate.observe`) with the sensors' errors (:class:`SensorNoise`) where the
    config has any; with ``latency = 1`` those of one step before (t_{k-1}⁻; at the episode's
    start its first reading)."""
    return state.delayed if spec.config.latency else _reading(spec, params, state)


def _reading(spec: EnvSpec, params: EnvParams, state: EnvState) -> Observation:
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


def _noise_init(spec: EnvSpec, key) -> SensorNoise:
    key, kb = jax.random.split(key)
    bias = spec.config.accel_bias * jax.random.normal(kb, (2, spec.n_dampers), jnp.float32)
    key, white, stroke, preview = _noise_samples(spec, key)
    return SensorNoise(key, bias, bias + white, jnp.zeros_like(bias), stroke, stroke, preview)


def _noise_step(spec: EnvSpec, e: SensorNoise) -> SensorNoise:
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


def _sensor_blocks(spec, params, state):
    o = sensors(spec, params, state)
    return [
        o.a_body / ACC_SCALE,
        o.a_to / ACC_SCALE,
        o.d_rel / spec.config.stroke_limit,
        o.v_rel / VEL_SCALE,
        o.v_body / VEL_SCALE,
        o.v_to / VEL_SCALE,
    ]


def _encode_full(spec, params, state):
    n = spec.n_dof
    return [state.sim.x[:n] / 0.05, state.sim.x[n:] / VEL_SCALE]


def _encode_privileged(spec, params, state):
    x, n = state.sim.x, spec.n_dof
    return _sensor_blocks(spec, params, state) + [
        x[:n] / 0.05,
        x[n:] / VEL_SCALE,
        state.road[state.k] / ROAD_SCALE,
        state.sim.udot / VEL_SCALE,
        state.filt[0].reshape(-1),
    ]


def _encode_estimated(spec, params, state):  # the privileged quantities, as the Kalman filter estimates them
    X, n, nr = state.estimate[0], spec.n_dof, spec.n_road
    return _sensor_blocks(spec, params, state) + [
        X[:n] / 0.05,
        X[n : 2 * n] / VEL_SCALE,
        X[2 * n : 2 * n + nr] / ROAD_SCALE,
        X[2 * n + nr : 2 * n + 2 * nr] / VEL_SCALE,
        X[2 * n + 2 * nr :],
    ]


class ObservationKind(NamedTuple):
    """An observation kind: its signal blocks' length, their encoder ``(spec, params, state) -> list
    of arrays`` (scaled, before clipping) and whether it reads the Kalman estimate."""

    size: Callable[[EnvSpec], int]
    encode: Callable
    estimated: bool = False


def _everything(spec):
    return 6 * spec.n_dampers + 2 * spec.n_dof + 2 * spec.n_road + spec.n_filter_states


OBSERVATIONS = {
    "sensors": ObservationKind(lambda spec: 6 * spec.n_dampers, _sensor_blocks),
    "full": ObservationKind(lambda spec: 2 * spec.n_dof, _encode_full),
    "privileged": ObservationKind(_everything, _encode_privileged),
    "estimated": ObservationKind(_everything, _encode_estimated, estimated=True),
}


class ActionKind(NamedTuple):
    """An action kind: ``apply(spec, params, state, action) -> action`` (before clipping to [-1, 1])
    and whether it reads the Kalman estimate."""

    apply: Callable
    estimated: bool = False


def _lqg_residual(spec, params, state, action):
    """The agent's action added to the clipped-optimal LQG command from the current estimate."""
    command = control.lqg_command(params.lqg, sensors(spec, params, state), state.estimate[0])
    return damping_to_action(params, command) + spec.config.residual_scale * action


def _preview_slopes(spec, state):
    """The preview LQ controller's road slopes to come (:func:`road_ahead_slopes`) and this
    step's front slopes, from the preview as observed and the front slopes passed."""
    return road_ahead_slopes(spec, preview(spec, state), state.speed, state.preview_past)


def _lqg_preview_residual(spec, params, state, action):
    """The agent's action added to the preview LQ controller's command from the current estimate
    and the road ahead as previewed (:func:`envs.policies.lqg_preview`'s law, its gains
    ``params.lqg``'s ``K`` and ``Kw``)."""
    slopes, _ = _preview_slopes(spec, state)
    command = control.lqg_command(params.lqg, sensors(spec, params, state), state.estimate[0], slopes)
    return damping_to_action(params, command) + spec.config.residual_scale * action


ACTIONS = {
    "damping": ActionKind(lambda spec, params, state, action: action),
    "lqg_residual": ActionKind(_lqg_residual, estimated=True),
    "lqg_preview_residual": ActionKind(_lqg_preview_residual, estimated=True),
}


def _estimate_correct(spec, params, state, prediction):
    """The Kalman filter's estimate of X_k given the sensors at t_k⁻ (from ``prediction`` = (X, c))."""
    return (control.lqg_correct(params.lqg, sensors(spec, params, state), *prediction), prediction[1])


def _estimate_init(spec, params, state):
    return _estimate_correct(spec, params, state, control.lqg().init(params.lqg, spec.n_dampers))


def _estimate_update(spec, params, old, new, command):
    """Predict through the step with the commanded damping (from the sensors the estimate was
    corrected with, at the old state), then correct with the new sensors."""
    X, c = control.lqg_predict(params.lqg, sensors(spec, params, old), *old.estimate, command)
    return _estimate_correct(spec, params, new, (X, c))


def signals(spec: EnvSpec, params: EnvParams, state: EnvState):
    """The signal blocks of the observation (``frame_size``,), scaled, before clipping."""
    return jnp.concatenate(OBSERVATIONS[spec.config.observation].encode(spec, params, state))


def observation(spec: EnvSpec, params: EnvParams, state: EnvState):
    """The observation vector (float32) of the module docstring."""
    speed = jnp.reshape(state.speed / SPEED_SCALE, (1,))
    blocks = [signals(spec, params, state), state.last_action, speed, state.history.reshape(-1)]
    if spec.config.preview:
        blocks.append(preview(spec, state).reshape(-1) / ROAD_SCALE)
    obs = jnp.concatenate(blocks)
    return jnp.clip(jnp.where(state.diverged, 0.0, obs), -OBS_BOUND, OBS_BOUND).astype(jnp.float32)


# --- reset and step ----------------------------------------------------------------------------


def reset(spec: EnvSpec, params: EnvParams, key, gd0, speed):
    """Pure: a new episode on the ISO 8608 road of ``key`` and Gd(n0) = ``gd0`` (m³) at ``speed``
    (m/s), from rest. Returns ``(obs, state)``."""
    config = spec.config
    road = road_mod.iso8608_channels(
        key,
        gd0,
        speed,
        config.dt,
        spec.road_steps,
        np.asarray(spec.x_tyre),
        np.asarray(spec.y_tyre),
        max_speed=config.speed_range[1] * KMH,
    )
    return reset_with_road(spec, params, road, speed, jax.random.fold_in(key, 1))


def reset_with_road(spec: EnvSpec, params: EnvParams, road, speed, noise_key=None):
    """Pure: a new episode on given road channels (n_steps + 1, n_road) (m, starting at 0) at
    ``speed`` (m/s), e.g. a deterministic bump; ``noise_key`` (default ``PRNGKey(0)``) draws the
    sensors' errors where the config has them. A road shorter than ``spec.road_steps + 1`` (the
    preview's look-ahead) is extended holding its last sample. Returns ``(obs, state)``."""
    road = jnp.asarray(road, jnp.float32)
    if road.shape[0] < spec.road_steps + 1:
        road = jnp.concatenate([road, jnp.repeat(road[-1:], spec.road_steps + 1 - road.shape[0], axis=0)])
    sys = params.sys
    wk, wd, we = params.filters
    state = EnvState(
        sim=initial_state(sys),
        road=road,
        speed=jnp.asarray(speed, jnp.float32),
        k=jnp.zeros((), jnp.int32),
        filt=tuple(comfort.filter_init(f, (), jnp.float32) for f in (wk, wd, we, we)),
        last_action=damping_to_action(params, sys.c_nom),
        sum_aw2=jnp.zeros((), jnp.float32),
        diverged=jnp.zeros((), bool),
        history=jnp.zeros((spec.config.history, spec.frame_size), jnp.float32),
        estimate=(),
        contact_steps=jnp.zeros(sys.bs.shape[0], jnp.int32),
        peak_stop_force=jnp.zeros(sys.bs.shape[0], jnp.float32),
    )
    if spec.noisy:
        key = jax.random.PRNGKey(0) if noise_key is None else noise_key
        state = state._replace(noise=_noise_init(spec, key))
    if spec.config.latency:
        state = state._replace(delayed=_reading(spec, params, state))
    if spec.estimates:
        state = state._replace(estimate=_estimate_init(spec, params, state))
    if spec.config.action == "lqg_preview_residual":
        state = state._replace(preview_past=jnp.zeros((spec.preview_memory, len(spec.front)), jnp.float32))
    return observation(spec, params, state), state


class StepInfo(NamedTuple):
    """Per-step diagnostics (arrays): seat Wk-weighted vertical acceleration (m/s²), semi-active
    strokes (m) and damper forces (N), the running weighted r.m.s. (m/s²), divergence flag, the
    seat's acceleration (vehicle axes, unweighted, m/s²), the action as applied (clipped, the
    LQG's command added for ``lqg_residual``) and the model's bump-stop forces, all at the end of
    the step."""

    weighted_acceleration: jnp.ndarray
    strokes: jnp.ndarray
    damper_forces: jnp.ndarray
    running_weighted_rms: jnp.ndarray
    diverged: jnp.ndarray
    seat_acceleration: jnp.ndarray
    action: jnp.ndarray
    stop_forces: jnp.ndarray  # (n_stops,) N, each bump stop's force (resisting extension; 0 out of contact)


def reward(weights: RewardWeights, a_ref, weighted, strokes, limits):
    """The module docstring's reward from the weighted accelerations ``(a_wz, a_wy, roll, pitch)``
    and the semi-active strokes (m) against their ``limits`` (2, n_dampers) [compression, rebound]."""
    az, ay, ar, ap = weighted
    comfort_cost = (az**2 + weights.w_lateral * ay**2 + (weights.w_roll * ar) ** 2 + (weights.w_pitch * ap) ** 2) / (
        a_ref**2
    )
    over = jnp.maximum(jnp.maximum(strokes / limits[1], -strokes / limits[0]) - 1.0, 0.0)
    return -(comfort_cost + weights.stroke_penalty * jnp.sum(over**2))


def step(spec: EnvSpec, params: EnvParams, state: EnvState, action):
    """Pure: one control step. Returns ``(obs, state, reward, truncated, info)``."""
    config = spec.config
    sys = params.sys
    k = state.k
    u0, u1 = state.road[k], state.road[k + 1]
    action = jnp.clip(ACTIONS[config.action].apply(spec, params, state, action), -1.0, 1.0)
    command = action_to_damping(params, action)
    sim = sim_step(sys, params.disc, sim_config(config), state.sim, u0, u1, command, params.mats)
    diverged = state.diverged | ~jnp.all(jnp.isfinite(sim.x)) | (jnp.max(jnp.abs(sim.x)) > DIVERGED)
    # a diverged episode runs on from a zero state: its overflow never enters the arithmetic below,
    # where the reward's mask would pass 0 x inf = NaN into the gradient (the "double where")
    sim = jax.tree_util.tree_map(lambda x: jnp.where(diverged, jnp.zeros_like(x), x), sim)
    seat_acc = params.seat_rows @ sim.qdd
    rot_acc = params.rot_rows @ sim.qdd
    wk, wd, we = params.filters
    fz, az = comfort.filter_step(wk, state.filt[0], seat_acc[2])
    fy, ay = comfort.filter_step(wd, state.filt[1], seat_acc[1])
    fr, ar = comfort.filter_step(we, state.filt[2], rot_acc[0])
    fp, ap = comfort.filter_step(we, state.filt[3], rot_acc[1])
    n = spec.n_dof
    stroke = sys.b @ sim.x[:n] - sys.l @ u1
    force = sim.c * (sys.b @ sim.x[n:] - sys.l @ sim.udot)
    r = reward(params.reward, params.a_ref, (az, ay, ar, ap), stroke, params.stroke_limits)
    stop_force = stop_forces(sys, sim.x, u1, sim.udot)  # at the step's end (t_{k+1}^-)
    r = jnp.where(diverged, 0.0, r)
    sum_aw2 = state.sum_aw2 + az**2
    history = state.history
    if config.history > 0:
        history = jnp.concatenate([signals(spec, params, state)[None], history[:-1]])
    new = EnvState(
        sim=sim,
        road=state.road,
        speed=state.speed,
        k=k + 1,
        filt=(fz, fy, fr, fp),
        last_action=action.astype(jnp.float32),
        sum_aw2=sum_aw2,
        diverged=diverged,
        history=history,
        estimate=state.estimate,
        # (a diverged episode's zeroed state touches no stop: its metrics stop where it diverged)
        contact_steps=state.contact_steps
        + jnp.where(diverged, 0, bumpstop.in_contact(sys.stop, sys.bs @ sim.x[:n] - sys.ls @ u1)),
        peak_stop_force=jnp.where(
            diverged, state.peak_stop_force, jnp.maximum(state.peak_stop_force, jnp.abs(stop_force))
        ),
        noise=_noise_step(spec, state.noise) if spec.noisy else (),
        delayed=_reading(spec, params, state) if config.latency else (),
    )
    if spec.estimates:
        new = new._replace(estimate=_estimate_update(spec, params, state, new, command))
    if config.action == "lqg_preview_residual":
        now = _preview_slopes(spec, state)[1]
        new = new._replace(preview_past=jnp.concatenate([now[None], state.preview_past[:-1]]))
    truncated = (k + 1 >= config.n_steps) | diverged
    info = StepInfo(az, stroke, force, jnp.sqrt(sum_aw2 / (k + 1)), diverged, seat_acc, new.last_action, stop_force)
    return observation(spec, params, new), new, r.astype(jnp.float32), truncated, info


# --- the episode -------------------------------------------------------------------------------


class Rollout(NamedTuple):
    """An episode under a policy: per-step rewards (T,) and :class:`StepInfo` (each field (T, …)),
    the last observation, environment state and policy state, and (``keep_states``) the
    environment state after every step (an :class:`EnvState` with a leading T axis), else None."""

    rewards: jnp.ndarray
    info: StepInfo
    obs: jnp.ndarray
    state: EnvState
    policy_state: object
    states: EnvState | None


def rollout(
    spec, params, policy, policy_params, policy_state, obs, state, key=None, *, n_steps=None, keep_states=False
):
    """Pure: ``n_steps`` steps (default the episode's, ``config.n_steps``) from ``(obs, state)`` (a
    reset's output) under ``policy(policy_params, obs, policy_state, key) -> (action,
    policy_state)``, one ``lax.scan``; ``key`` (default ``PRNGKey(0)``) is split into one key per
    step for a stochastic policy. ``jit``, ``vmap`` (over roads, params, policy params) and ``grad``
    (through the environment and the policy) apply. A diverged episode runs on with zero reward."""
    n_steps = spec.config.n_steps if n_steps is None else n_steps
    keys = jax.random.split(jax.random.PRNGKey(0) if key is None else key, n_steps)

    def body(carry, key_t):
        obs, state, pstate = carry
        action, pstate = policy(policy_params, obs, pstate, key_t)
        obs, state, r, _, info = step(spec, params, state, action)
        return (obs, state, pstate), (r, info, state if keep_states else None)

    (obs, state, policy_state), (rewards, info, states) = jax.lax.scan(body, (obs, state, policy_state), keys)
    return Rollout(rewards, info, obs, state, policy_state, states)
