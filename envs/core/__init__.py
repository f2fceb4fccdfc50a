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
and the Kalman estimator where the observation or the action needs it. A new kind is registered
from outside (:func:`register_observation`, :func:`register_action`), with no edit here.

The package's modules, one idea each: ``_config`` (the settings and their validation), ``_spec``
(the static spec, the arrays and :func:`make`), ``_provenance`` (which truck and variant a saved
file fits), ``_fleet`` (a fleet truck's arrays), ``_kinds`` (the registries), ``_roads`` (the road
protocol and the random episodes' draw rule), ``_sensors`` (the sensors, their noise and the
preview), ``_estimator`` (the Kalman filter), ``_observations`` and ``_actions`` (the built-in
kinds), ``_objective`` (reward and training objective) and ``_dynamics`` (reset, step, rollout).
Import from ``envs.core`` itself.
"""

from __future__ import annotations

from ._actions import (
    action_to_damping,
    damping_to_action,
)
from ._config import (
    ACC_SCALE,
    DIVERGED,
    MEMS_BIAS,
    MEMS_NOISE_DENSITY,
    NOISE_FIELDS,
    OBS_BOUND,
    REWARD_FIELDS,
    ROAD_SCALE,
    SPEED_SCALE,
    STROKE_NOISE,
    VEL_SCALE,
    CabRideConfig,
    G,
    RewardWeights,
    validate,
)
from ._dynamics import (
    Rollout,
    StepInfo,
    reset,
    reset_with_road,
    rollout,
    step,
)
from ._fleet import (
    FLEET_AXES,
    MAX_DEFAULT_TRUCKS,
    TRUCK_FIELDS,
    by_truck,
    draw_truck,
    truck_arrays,
    truck_key,
    trucks_per_batch_of,
)
from ._kinds import (
    ACTIONS,
    OBSERVATIONS,
    ActionKind,
    ObservationKind,
    register_action,
    register_observation,
)
from ._objective import (
    episode_cost,
    episode_road_scale,
    reward,
    road_scale,
    road_severity,
)
from ._observations import (
    observation,
    signals,
)
from ._provenance import (
    PREVIEW_FIELDS,
    VARIANT_FIELDS,
    check_provenance,
    load_lqg_gain,
    model_sha256,
    provenance,
)
from ._roads import (
    DEFAULT_ROAD,
    KMH,
    MAX_SEED,
    RESERVED_ROAD_SEEDS,
    EpisodeDraws,
    Event,
    Road,
    draw_episodes,
    parse_road,
    road_channels,
)
from ._sensors import (
    preview,
    road_ahead_slopes,
    sensors,
)
from ._spec import (
    EnvParams,
    EnvSpec,
    EnvState,
    SensorNoise,
    design_lqg,
    kalman_sensor_noise,
    make,
    make_cached,
    model_arrays,
    sim_config,
    stroke_limits,
)

__all__ = [
    "DEFAULT_ROAD",
    "MAX_DEFAULT_TRUCKS",
    "MAX_SEED",
    "RESERVED_ROAD_SEEDS",
    "EpisodeDraws",
    "Event",
    "Road",
    "draw_episodes",
    "parse_road",
    "road_channels",
    "ACC_SCALE",
    "ACTIONS",
    "ActionKind",
    "CabRideConfig",
    "DIVERGED",
    "EnvParams",
    "EnvSpec",
    "EnvState",
    "FLEET_AXES",
    "G",
    "KMH",
    "MEMS_BIAS",
    "MEMS_NOISE_DENSITY",
    "NOISE_FIELDS",
    "OBSERVATIONS",
    "OBS_BOUND",
    "ObservationKind",
    "PREVIEW_FIELDS",
    "REWARD_FIELDS",
    "ROAD_SCALE",
    "RewardWeights",
    "Rollout",
    "SPEED_SCALE",
    "STROKE_NOISE",
    "SensorNoise",
    "StepInfo",
    "TRUCK_FIELDS",
    "by_truck",
    "trucks_per_batch_of",
    "VARIANT_FIELDS",
    "VEL_SCALE",
    "action_to_damping",
    "check_provenance",
    "damping_to_action",
    "design_lqg",
    "draw_truck",
    "episode_cost",
    "episode_road_scale",
    "kalman_sensor_noise",
    "load_lqg_gain",
    "make",
    "make_cached",
    "model_arrays",
    "model_sha256",
    "observation",
    "preview",
    "provenance",
    "register_action",
    "register_observation",
    "reset",
    "reset_with_road",
    "reward",
    "road_ahead_slopes",
    "road_scale",
    "road_severity",
    "rollout",
    "sensors",
    "signals",
    "sim_config",
    "step",
    "stroke_limits",
    "truck_arrays",
    "truck_key",
    "validate",
]
