"""Reference policies for CabRide: the classic semi-active laws of :mod:`vehjax.control` acting on
the same (estimated) sensor signals as a learned policy.

Each law is a pure policy of :func:`envs.core.rollout`'s protocol, ``policy(policy_params, obs,
policy_state, key) -> (action, policy_state)``: :func:`reference` (the gains as its parameters),
:func:`lqg` (the design's arrays as its parameters, its Kalman filter's state as its state,
:func:`lqg_init`), :func:`open_loop` (a fixed action sequence) and :func:`zero`; evaluation,
tuning and fitting run them all in one rollout. For stepping a Gymnasium env by hand,
:class:`ReferencePolicy` (SB3's ``predict(obs)``) and :class:`LqgPolicy` (``policy(obs)`` on a
batch, its filter's state inside) wrap the same laws (:func:`policy_action`, :func:`lqg_action`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vehjax import control
from vehjax.simulate import Observation

from . import core

NAMES = ("passive", "skyhook", "groundhook", "hybrid", "skyhook_floor", "add", "sh_add")  # vehjax.control laws


def decode(spec: core.EnvSpec, params: core.EnvParams, obs) -> Observation:
    """The controller observation encoded in a CabRide ``"sensors"``, ``"privileged"`` or
    ``"estimated"`` observation (…, obs_size): its first six blocks."""
    if spec.config.observation == "full":
        raise ValueError(
            "reference policies need observation='sensors', 'privileged' or 'estimated' (they use the sensor signals)"
        )
    n = spec.n_dampers
    block = lambda j: obs[..., j * n : (j + 1) * n]  # noqa: E731
    return Observation(
        a_body=block(0) * core.ACC_SCALE,
        a_to=block(1) * core.ACC_SCALE,
        d_rel=block(2) * spec.config.stroke_limit,
        v_rel=block(3) * core.VEL_SCALE,
        v_body=block(4) * core.VEL_SCALE,
        v_to=block(5) * core.VEL_SCALE,
        c_min=params.sys.c_min,
        c_max=params.sys.c_max,
    )


def policy_action(spec, params, name: str, gains: dict, obs):
    """Pure: the action of reference policy ``name`` with ``gains`` for observation(s) ``obs``."""
    law = control.BY_NAME[name]
    o = decode(spec, params, obs)
    c, _ = law.apply(gains, o, ())
    return core.damping_to_action(params, jnp.clip(c, params.sys.c_min, params.sys.c_max))


def default_gains(spec, params, name: str) -> dict:
    """Untuned gains: passive at the model's setting, skyhook/groundhook gains at c_max, hybrid ½/½,
    the floors at the model's setting, ADD's gain c_max / (2π · 1.5 Hz), Mixed SH-ADD's crossover
    2π · 3 Hz between c_min and c_max."""
    sys = params.sys
    return {
        "passive": {"c": np.asarray(sys.c_nom)},
        "skyhook": {"c_sky": np.asarray(sys.c_max)},
        "groundhook": {"c_gnd": np.asarray(sys.c_max)},
        "hybrid": {
            "c_sky": np.asarray(sys.c_max),
            "c_gnd": np.asarray(sys.c_max),
            "alpha": np.full(spec.n_dampers, 0.5),
        },
        "skyhook_floor": {"c_sky": np.asarray(sys.c_max), "c_floor": np.asarray(sys.c_nom)},
        "add": {"k_add": np.asarray(sys.c_max) / (2 * np.pi * 1.5), "c_floor": np.asarray(sys.c_nom)},
        "sh_add": {
            "alpha": np.full(spec.n_dampers, 2 * np.pi * 3.0),
            "c_low": np.asarray(sys.c_min),
            "c_high": np.asarray(sys.c_max),
        },
    }[name]


def lqg_params(
    spec: core.EnvSpec, params: core.EnvParams, weights: dict | None = None, model=None, preview: bool = False
) -> dict:
    """The clipped-optimal LQG controller of this environment (:func:`envs.core.design_lqg` with
    cost ``weights``), float32 arrays; ``preview``: with the preview gains of
    :func:`lqg_preview` (``spec.preview_horizon`` steps). ``model``: the environment's, if already loaded."""
    import vehjax

    model = vehjax.load_model(spec.config.model) if model is None else model  # a preset or a file path
    steps = spec.preview_horizon if preview else 0
    design = core.design_lqg(spec.config, model, params.a_ref, weights, preview_steps=steps)
    return {k: jnp.asarray(v, jnp.float32) for k, v in design.items()}


def reference(spec, params, name: str):
    """The pure policy of reference law ``name`` (stateless; ``policy_params``: its gains, one
    per damper)."""
    if name not in NAMES:
        raise ValueError(f"unknown reference policy '{name}' (valid: {', '.join(NAMES)})")

    def policy(gains, obs, state, key):
        return policy_action(spec, params, name, gains, obs), state

    return policy


def gains_array(spec, gains: dict) -> dict:
    """Gains as float32 arrays of one value per damper (a scalar is given to every damper)."""
    return {k: jnp.broadcast_to(jnp.asarray(v, jnp.float32), (spec.n_dampers,)) for k, v in gains.items()}


def lqg(spec, params):
    """The pure policy of the LQG controller (``policy_params``: :func:`lqg_params`' arrays;
    ``policy_state``: :func:`lqg_init`)."""

    def policy(lqg_arrays, obs, state, key):
        return lqg_action(spec, params, lqg_arrays, obs, state)

    return policy


def lqg_init(spec, lqg_arrays: dict):
    """The LQG controller's state at an episode's start (its Kalman filter's)."""
    return control.lqg().init(lqg_arrays, spec.n_dampers)


def preview_slopes(spec: core.EnvSpec, obs, past):
    """:func:`envs.core.road_ahead_slopes` from observation ``obs`` (with ``preview``): the
    previewed heights and the speed it shows. Returns ``(slopes, front slopes of this step)``."""
    heights = obs[-spec.preview_size :].reshape(len(spec.front), len(spec.config.preview)) * core.ROAD_SCALE
    return core.road_ahead_slopes(spec, heights, obs[spec.frame_size + spec.n_dampers] * core.SPEED_SCALE, past)


def lqg_preview(spec, params):
    """The pure policy of the preview LQ controller: the clipped-optimal LQG with the road slopes
    of :func:`preview_slopes` fed forward through its design's preview gains (:func:`lqg_params`
    with ``preview=True``; preview control in the sense of Tomizuka,
    :func:`vehjax.control.preview_gains`), clipped to the dampers as the LQG is. ``policy_state``:
    :func:`lqg_preview_init`."""
    if not spec.config.preview:
        raise ValueError("the preview LQ controller needs an environment with preview (e.g. CabRidePreview-v0)")

    def policy(arrays, obs, state, key):
        (X, c), past = state
        o = decode(spec, params, obs)
        X = control.lqg_correct(arrays, o, X, c)
        slopes, now = preview_slopes(spec, obs, past)
        command = control.lqg_command(arrays, o, X, slopes)
        X, c = control.lqg_predict(arrays, o, X, c, command)
        past = jnp.concatenate([now[None], past[:-1]])
        return core.damping_to_action(params, command), ((X, c), past)

    return policy


def lqg_preview_init(spec, arrays: dict):
    """The preview LQ controller's state at an episode's start: its Kalman filter's, and no past slopes."""
    return lqg_init(spec, arrays), jnp.zeros((spec.preview_memory, len(spec.front)), jnp.float32)


def open_loop(actions, obs, k, key):
    """Pure policy: the actions (steps, dampers) of a fixed sequence, ``k`` (start at 0) the step."""
    return actions[k], k + 1


def zero(spec):
    """Pure policy: a zero action (the LQG itself under ``action="lqg_residual"``)."""

    def policy(_, obs, state, key):
        return jnp.zeros(spec.n_dampers, jnp.float32), state

    return policy


def lqg_action(spec, params, lqg: dict, obs, state):
    """Pure: ``(action, state)`` of the LQG controller for one observation (``state``:
    ``control.lqg().init(lqg, n)`` at an episode's start)."""
    c, state = control.lqg().apply(lqg, decode(spec, params, obs), state)
    return core.damping_to_action(params, c), state


class LqgPolicy:
    """The LQG controller on a batch of environments, ``act(obs) -> actions`` with its Kalman
    filter's state inside; ``reset(n)`` before each batch of episodes."""

    def __init__(self, spec, params, lqg: dict):
        self.lqg = lqg
        self._init = jax.jit(jax.vmap(lambda _, p: lqg_init(spec, p), in_axes=(0, None)))
        # the design's arrays as arguments, not constants compiled into the program (see vehjax.simulate.rollout)
        self._act = jax.jit(jax.vmap(lambda obs, st, p: lqg_action(spec, params, p, obs, st), in_axes=(0, 0, None)))
        self.state = None

    def reset(self, n: int) -> None:
        self.state = self._init(jnp.arange(n), self.lqg)

    def __call__(self, obs):
        obs = jnp.asarray(obs, jnp.float32)
        if self.state is None:
            self.reset(obs.shape[0])
        action, self.state = self._act(obs, self.state, self.lqg)
        return np.asarray(action)


class ReferencePolicy:
    """A classic controller with the SB3 policy interface, for an environment's spec and params
    (``ReferencePolicy("skyhook", env, {"c_sky": 4000.0})``; ``env`` is a CabRide env or vector env)."""

    def __init__(self, name: str, env, gains: dict | None = None):
        if name not in NAMES:
            raise ValueError(f"unknown reference policy '{name}' (valid: {', '.join(NAMES)})")
        base = getattr(env, "unwrapped", env)
        self.name = name
        self.spec, self.params = base.core_spec, base.params
        g = default_gains(self.spec, self.params, name) if gains is None else gains
        self.gains = gains_array(self.spec, g)
        self._act = jax.jit(lambda obs, gains: policy_action(self.spec, self.params, name, gains, obs))

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        return np.asarray(self._act(jnp.asarray(observation, jnp.float32), self.gains)), None
