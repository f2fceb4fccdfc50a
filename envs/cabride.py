"""CabRide-v0: Gymnasium shells over :mod:`envs.core` (a single env and a natively batched vector env).

``gym.make("CabRide-v0", **kwargs)`` and ``gym.make_vec("CabRide-v0", num_envs=N, **kwargs)``
take the fields of :class:`envs.core.CabRideConfig` as keyword arguments (``model=``,
``road_classes=``, ``speed_range=`` in km/h, ``duration=``, ``damper_lag=``, ``observation=``, …).

``reset(seed=…, options=…)``: ``options`` may fix ``"road_class"`` (a letter), ``"speed"`` (km/h,
within ``speed_range``) and ``"road_seed"`` (an int: the road's PRNG key), e.g. for evaluation.
Actions outside [-1, 1] are clipped; NaN or inf raise ``ValueError``.
"""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from vehjax import road as road_mod

from . import core


def make_config(**kwargs) -> core.CabRideConfig:
    """A :class:`CabRideConfig` from keyword arguments (lists and arrays become tuples), naming unknown keys."""
    fields = {f.name for f in dataclasses.fields(core.CabRideConfig)}
    unknown = sorted(set(kwargs) - fields)
    if unknown:
        raise TypeError(f"CabRide: unknown option(s) {', '.join(unknown)} (valid: {', '.join(sorted(fields))})")
    kwargs = {
        k: tuple(v.tolist() if isinstance(v, np.ndarray) else v) if isinstance(v, (list, np.ndarray)) else v
        for k, v in kwargs.items()
    }
    return core.CabRideConfig(**kwargs)


def _spaces(spec: core.EnvSpec):
    obs = spaces.Box(-core.OBS_BOUND, core.OBS_BOUND, (spec.obs_size,), np.float32)
    act = spaces.Box(-1.0, 1.0, (spec.n_dampers,), np.float32)
    return obs, act


def check_action(action, n: int) -> np.ndarray:
    """The action as float32 (…, n); ValueError for NaN/inf or a wrong shape."""
    a = np.asarray(action, dtype=np.float32)
    if a.shape[-1:] != (n,):
        raise ValueError(f"action must have shape (..., {n}) (one value per semi-active damper), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action contains NaN or inf: {np.asarray(action).tolist()}")
    return a


class EpisodeSampler:
    """Draws each episode's road class, speed and road key from a NumPy generator (or options)."""

    def __init__(self, config: core.CabRideConfig):
        self.config = config

    def draw(self, rng: np.random.Generator, options: dict | None = None):
        """``(key, gd0, speed_m_s, info)`` for one episode."""
        options = dict(options or {})
        unknown = set(options) - {"road_class", "speed", "road_seed"}
        if unknown:
            raise ValueError(
                f"unknown reset option(s): {', '.join(sorted(unknown))} (valid: road_class, speed, road_seed)"
            )
        cls = self.config.road_classes[int(rng.integers(len(self.config.road_classes)))]
        speed = float(rng.uniform(*self.config.speed_range))
        seed = int(rng.integers(2**31 - 1))
        cls = options.get("road_class", cls)
        gd0 = road_mod.iso8608_gd0(cls)
        speed = float(options.get("speed", speed))
        lo, hi = self.config.speed_range
        if not lo <= speed <= hi:
            raise ValueError(f"reset option speed = {speed} km/h is outside speed_range [{lo}, {hi}]")
        seed = int(options.get("road_seed", seed))
        info = {"road_class": cls, "speed_kmh": speed, "road_seed": seed}
        return np.asarray(jax.random.PRNGKey(seed)), float(gd0), speed * core.KMH, info


def _select(mask, new, old):
    """Per sub-env choice between two batched pytrees."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


# jitted once per EnvSpec (static, hashable) and shared by every instance with that spec. A step
# donates the state it replaces: the state holds the episode's road, which the step returns
# unchanged, and without donation every step copied it (at N = 4096 that copy was 17 ms of a
# 20 ms vector step, 2-core Xeon). The shells never touch a state after stepping it.
_reset = jax.jit(core.reset, static_argnums=0)
_step = jax.jit(core.step, static_argnums=0, donate_argnums=2)
_vreset = jax.jit(jax.vmap(core.reset, in_axes=(None, None, 0, 0, 0)), static_argnums=0)
_vstep = jax.jit(jax.vmap(core.step, in_axes=(None, None, 0, 0)), static_argnums=0, donate_argnums=2)


class _Compiled:
    """The jitted core functions bound to one spec and its params, shared by the shells."""

    def __init__(self, spec: core.EnvSpec, params: core.EnvParams):
        self.spec, self.params = spec, params
        self.reset = lambda key, gd0, speed: _reset(spec, params, key, gd0, speed)
        self.step = lambda state, action: _step(spec, params, state, action)
        self.vreset = lambda keys, gd0, speed: _vreset(spec, params, keys, gd0, speed)
        self.vstep = lambda state, actions: _vstep(spec, params, state, actions)
        self.select = jax.jit(_select, donate_argnums=2)


def _info_dict(info: core.StepInfo, index=None) -> dict:
    pick = (lambda a: np.asarray(a)) if index is None else (lambda a: np.asarray(a)[index])
    return {
        "weighted_acceleration": float(pick(info.weighted_acceleration)),
        "strokes": pick(info.strokes),
        "damper_forces": pick(info.damper_forces),
        "running_weighted_rms": float(pick(info.running_weighted_rms)),
        "diverged": bool(pick(info.diverged)),
    }


class CabRideEnv(gym.Env):
    """CabRide-v0: semi-active cab-mount damping of a truck over random ISO 8608 roads.

    See :mod:`envs.core` for the episode, action, observation and reward, element by element.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    def __init__(self, render_mode: str | None = None, **kwargs):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        self.config = make_config(**kwargs)
        self.model, self.spec_, params = core.make_cached(self.config)
        self._fn = _Compiled(self.spec_, params)
        self.observation_space, self.action_space = _spaces(self.spec_)
        self.render_mode = render_mode
        self._sampler = EpisodeSampler(self.config)
        self._state = None
        self._renderer = None

    @property
    def params(self) -> core.EnvParams:
        return self._fn.params

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key, gd0, speed, info = self._sampler.draw(self.np_random, options)
        obs, self._state = self._fn.reset(key, gd0, speed)
        if self.render_mode == "human":
            self.render()
        return np.asarray(obs), info

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = check_action(action, self.spec_.n_dampers)
        obs, self._state, reward, truncated, info = self._fn.step(self._state, jnp.asarray(a))
        if self.render_mode == "human":
            self.render()
        return np.asarray(obs), float(reward), False, bool(truncated), _info_dict(info)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode (use render_mode='rgb_array' or 'human')")
            return None
        from .render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.model, self.spec_, self._fn.params)
        frame = self._renderer.draw(self._state)
        if self.render_mode == "human":
            self._renderer.show(frame)
            return None
        return frame

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class CabRideVectorEnv(VectorEnv):
    """N CabRide environments stepped in one jitted, vmapped call (no Python loop, no subprocess).

    Gymnasium 1.x next-step autoreset: after a sub-env's episode ends, its next ``step`` resets it
    (ignoring its action) and returns the first observation with reward 0. ``reset(seed=s)`` seeds
    sub-env i with s + i, so each sub-env reproduces ``CabRideEnv`` reset with that seed."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None, **kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs
        self.config = make_config(**kwargs)
        self.model, self.spec_, params = core.make_cached(self.config)
        self._fn = _Compiled(self.spec_, params)
        self.single_observation_space, self.single_action_space = _spaces(self.spec_)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self._sampler = EpisodeSampler(self.config)
        self._rngs = [seeding.np_random()[0] for _ in range(num_envs)]
        self._state = None
        self._needs_reset = np.zeros(num_envs, bool)

    def _draw(self, which, options=None):
        """Episode draws for the sub-envs in ``which`` (from their own generators only); the other
        rows are placeholders that :meth:`step` discards."""
        keys = np.zeros((self.num_envs, 2), np.uint32)
        gd0 = np.full(self.num_envs, road_mod.iso8608_gd0(self.config.road_classes[0]), np.float32)
        speed = np.full(self.num_envs, self.config.speed_range[0] * core.KMH, np.float32)
        infos = []
        for i in which:
            keys[i], gd0[i], speed[i], info = self._sampler.draw(self._rngs[i], options)
            infos.append(info)
        return jnp.asarray(keys), jnp.asarray(gd0), jnp.asarray(speed), infos

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed)
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        keys, gd0, speed, infos = self._draw(range(self.num_envs), options)
        obs, self._state = self._fn.vreset(keys, gd0, speed)
        self._needs_reset[:] = False
        return np.asarray(obs), {k: np.array([i[k] for i in infos]) for k in infos[0]}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = check_action(actions, self.spec_.n_dampers)
        if a.shape != (self.num_envs, self.spec_.n_dampers):
            raise ValueError(f"actions must have shape {(self.num_envs, self.spec_.n_dampers)}, got {a.shape}")
        obs, state, reward, truncated, info = self._fn.vstep(self._state, jnp.asarray(a))
        obs, reward, truncated = np.asarray(obs), np.asarray(reward), np.asarray(truncated)
        if self._needs_reset.any():
            keys, gd0, speed, _ = self._draw(np.flatnonzero(self._needs_reset))
            obs_r, state_r = self._fn.vreset(keys, gd0, speed)
            mask = jnp.asarray(self._needs_reset)
            state = self._fn.select(mask, state_r, state)
            obs = np.where(self._needs_reset[:, None], np.asarray(obs_r), obs)
            reward = np.where(self._needs_reset, 0.0, reward).astype(np.float32)
            truncated = np.where(self._needs_reset, False, truncated)
        self._state = state
        self._needs_reset = truncated.copy()
        infos = {
            "weighted_acceleration": np.asarray(info.weighted_acceleration),
            "running_weighted_rms": np.asarray(info.running_weighted_rms),
            "diverged": np.asarray(info.diverged),
        }
        return obs, reward, np.zeros(self.num_envs, bool), truncated, infos
