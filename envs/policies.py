"""Reference policies for CabRide: the classic semi-active laws of :mod:`vehjax.control` acting on
the same (estimated) sensor signals as a learned policy, with the SB3 ``predict`` shape, so one
evaluation loop runs them all.

``policy_action(spec, params, name, gains, obs)`` is the pure-JAX form (for batched tuning inside
a scan); :class:`ReferencePolicy` wraps it as ``predict(obs) -> (actions, None)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vehjax import control
from vehjax.simulate import Observation

from . import core

NAMES = ("passive", "skyhook", "groundhook", "hybrid")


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
    """Untuned gains: passive at the model's setting, skyhook/groundhook gains at c_max, hybrid ½/½."""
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
    }[name]


def lqg_params(spec: core.EnvSpec, params: core.EnvParams, weights: dict | None = None, model=None) -> dict:
    """The clipped-optimal LQG controller of this environment (:func:`envs.core.design_lqg` with
    cost ``weights``), float32 arrays. ``model``: the environment's, if already loaded."""
    import vehjax

    model = vehjax.load_model(spec.config.model) if model is None else model  # a preset or a file path
    return {
        k: jnp.asarray(v, jnp.float32) for k, v in core.design_lqg(spec.config, model, params.a_ref, weights).items()
    }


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
        self._init = jax.jit(jax.vmap(lambda _, p: control.lqg().init(p, spec.n_dampers), in_axes=(0, None)))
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
        self.spec, self.params = base.spec_, base._fn.params
        g = default_gains(self.spec, self.params, name) if gains is None else gains
        self.gains = {k: jnp.broadcast_to(jnp.asarray(v, jnp.float32), (self.spec.n_dampers,)) for k, v in g.items()}
        self._act = jax.jit(lambda obs, gains: policy_action(self.spec, self.params, name, gains, obs))

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        return np.asarray(self._act(jnp.asarray(observation, jnp.float32), self.gains)), None
