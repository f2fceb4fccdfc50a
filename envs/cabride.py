"""CabRide-v0: Gymnasium shells over :mod:`envs.core` (a single env and a natively batched vector env).

``gym.make("CabRide-v0", **kwargs)`` and ``gym.make_vec("CabRide-v0", num_envs=N, **kwargs)``
take the fields of :class:`envs.core.CabRideConfig` as keyword arguments (``model=``,
``road_classes=``, ``speed_range=`` in km/h, ``duration=``, ``damper_lag=``, ``observation=``, …).

``reset(seed=…, options=…)``: ``options`` may fix ``"road_class"`` (a letter), ``"speed"`` (km/h,
within ``speed_range``), ``"road_seed"`` (an int: the road's PRNG key) and, with a ``fleet``,
``"truck_seed"`` (an int: the truck's PRNG key), e.g. for evaluation;
the vector env also takes Gymnasium's ``"reset_mask"`` (reset only those sub-envs). Actions outside
[-1, 1] are clipped; NaN or inf raise ``ValueError``.

What callers read, by public name: ``config`` (the :class:`~envs.core.CabRideConfig`), ``model``,
``core_spec`` and ``params`` (the :mod:`envs.core` spec and arrays of the model, for its pure
functions), ``truck_params`` (the arrays of the current episode's truck: ``params`` without a
fleet; in the vector env with a leading truck axis, :class:`CabRideVectorEnv`) and ``state`` (the current
:class:`~envs.core.EnvState`, batched in the vector env).

Fleet (``fleet="default"`` or a fleet file, :mod:`vehjax.fleet`): each episode draws a truck, its
arrays rebuilt from the drawn parameters in one jitted (and in the vector env vmapped) float32
call (:func:`envs.core.draw_truck`); the reset's ``info["vehicle"]`` gives the drawn values by
name (in the vector env an array over the sub-envs per name) and ``info["truck_seed"]`` the seed.
The vector env drives ``trucks_per_batch`` trucks at once, each shared by ``num_envs /
trucks_per_batch`` consecutive sub-envs (a truck's sub-envs step as one matrix product; see
:class:`CabRideVectorEnv`).

Random episodes draw their road and truck seeds at or above :data:`envs.core.RESERVED_ROAD_SEEDS`:
the seeds below it are left to named sets (``train.common``: evaluation, tuning, fitting), which
pass them as ``road_seed`` and ``truck_seed``.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import sys

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import seeding
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from vehjax import compile_cache
from vehjax import fleet as fleet_mod
from vehjax import road as road_mod

from . import core


def make_config(**kwargs) -> core.CabRideConfig:
    """A :class:`CabRideConfig` from keyword arguments (lists and arrays become tuples), naming unknown keys."""
    fields = {f.name for f in dataclasses.fields(core.CabRideConfig)}
    unknown = sorted(set(kwargs) - fields)
    if unknown:
        raise TypeError(f"CabRide: unknown option(s) {', '.join(unknown)} (valid: {', '.join(sorted(fields))})")

    def plain(v):
        if isinstance(v, np.ndarray):
            return tuple(v.tolist())
        return tuple(v) if isinstance(v, list) else v

    return core.CabRideConfig(**{k: plain(v) for k, v in kwargs.items()})


def spaces_of(spec: core.EnvSpec):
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
    """Draws each episode's road class, speed, road seed and (on a fleet) truck seed by the one
    draw rule (:func:`envs.core.draw_episodes`, which SHAC's reset uses too), from a JAX key that
    the environment's NumPy generator draws; ``options`` fix any of them."""

    OPTIONS = ("road_class", "speed", "road_seed", "truck_seed")

    def __init__(self, config: core.CabRideConfig):
        self.config = config

    def _infos(self, d: core.EpisodeDraws) -> list[dict]:
        d = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape(-1), jax.device_get(d))
        infos = [
            {"road_class": self.config.road_classes[int(c)], "speed_kmh": float(v), "road_seed": int(s)}
            for c, v, s in zip(d.road_class, d.speed_kmh, d.road_seed)
        ]
        if self.config.fleet:
            for info, truck in zip(infos, d.truck_seed):
                info["truck_seed"] = int(truck)
        return infos

    def draws(self, key, n: int) -> list[dict]:
        """The infos (class, speed km/h, road seed; on a fleet the truck seed) of ``n`` random
        episodes from PRNG ``key``: the episodes SHAC's reset draws from that key."""
        return self._infos(_draw_episodes(self.config, key, n))

    def draw(self, rng: np.random.Generator, options: dict | None = None):
        """``(key, gd0, speed_m_s, info)`` for one episode."""
        return self.draw_many([rng], [options])[0]

    def draw_many(self, rngs: list, options: list | None = None) -> list[tuple]:
        """:meth:`draw` for each generator of ``rngs`` (``options`` one per generator, or None), in
        one jitted call: each episode the one its generator's key draws, as :meth:`draw` alone."""
        options = [dict(o or {}) for o in (options or [None] * len(rngs))]
        for o in options:
            unknown = set(o) - set(self.OPTIONS)
            if unknown:
                raise ValueError(
                    f"unknown reset option(s): {', '.join(sorted(unknown))} (valid: {', '.join(self.OPTIONS)})"
                )
            if "truck_seed" in o and not self.config.fleet:
                raise ValueError("reset option truck_seed needs a fleet (fleet='default' or a fleet file)")
        seeds = jnp.asarray([int(rng.integers(core.MAX_SEED)) for rng in rngs], jnp.int32)
        infos = self._infos(_draw_from_seeds(self.config, seeds))
        return [self._episode(info, o) for info, o in zip(infos, options)]

    def _episode(self, info: dict, options: dict):
        """``(key, gd0, speed_m_s, info)`` of a drawn episode with ``options`` fixing any of its draws."""
        info = {**info, **{k: options[k] for k in ("road_class", "road_seed", "truck_seed") if k in options}}
        info["speed_kmh"] = speed = float(options.get("speed", info["speed_kmh"]))
        gd0 = road_mod.iso8608_gd0(info["road_class"])
        lo, hi = self.config.speed_range
        if not lo <= speed <= hi:
            raise ValueError(f"reset option speed = {speed} km/h is outside speed_range [{lo}, {hi}]")
        for k in ("road_seed", "truck_seed"):
            if k in info:
                info[k] = int(info[k])
        return np.asarray(jax.random.PRNGKey(info["road_seed"])), float(gd0), speed * core.KMH, info


_draw_episodes = jax.jit(core.draw_episodes, static_argnums=(0, 2))
# one episode per seed, each from its own key PRNGKey(seed): the per-key draws, in one call
_draw_from_seeds = jax.jit(
    lambda config, seeds: jax.vmap(lambda s: core.draw_episodes(config, jax.random.PRNGKey(s), 1))(seeds),
    static_argnums=0,
)


class Trucks:
    """A fleet environment's truck builder: the drawn values and arrays of each truck seed, one
    jitted float32 call (:func:`envs.core.draw_truck`; vmapped over seeds by :meth:`batch`)."""

    def __init__(self, spec: core.EnvSpec, params: core.EnvParams, model):
        self.spec, self.params = spec, params
        self.nominal = fleet_mod.nominal(model, jnp.float32)

    def one(self, seed: int):
        """``(vehicle info, truck's params)`` for one truck seed."""
        values, arrays = _truck(self.spec, self.nominal, core.truck_key(seed))
        return fleet_mod.values_by_name(self.spec.fleet, values), self.params._replace(**arrays)

    def batch(self, seeds):
        """``(values (N, n_names) NumPy, truck params)`` for N truck seeds: the
        :data:`envs.core.TRUCK_FIELDS` with a leading axis (:data:`envs.core.FLEET_AXES`)."""
        values, arrays = _vtruck(self.spec, self.nominal, jax.vmap(core.truck_key)(jnp.asarray(seeds)))
        return np.asarray(values), self.params._replace(**arrays)


def _fields(params: core.EnvParams) -> dict:
    return {f: getattr(params, f) for f in core.TRUCK_FIELDS}


def _select(mask, new, old):
    """Per sub-env choice between two batched pytrees."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), new, old)


# jitted once per EnvSpec (static, hashable) and shared by every instance with that spec. A step
# donates the state it replaces: the state holds the episode's road, which the step returns
# unchanged, and without donation every step copies it (docs/performance.md). The shells never
# touch a state after stepping it.
_reset = jax.jit(core.reset, static_argnums=0)
_step = jax.jit(core.step, static_argnums=0, donate_argnums=2)
_vreset = jax.jit(jax.vmap(core.reset, in_axes=(None, None, 0, 0, 0)), static_argnums=0)
_vstep = jax.jit(jax.vmap(core.step, in_axes=(None, None, 0, 0)), static_argnums=0, donate_argnums=2)
_vselect = jax.jit(_select, donate_argnums=2)
_vselect_trucks = jax.jit(_select)
_vobservation = jax.jit(jax.vmap(core.observation, in_axes=(None, None, 0)), static_argnums=0)
_grouped: dict = {}  # envs per truck -> (reset, step, observation), jitted, shared by every instance


def _by_truck(envs_per_truck: int):
    """The fleet's jitted reset, step and observation for trucks shared by ``envs_per_truck``
    consecutive sub-envs (:func:`envs.core.by_truck`; 1: a truck per sub-env)."""
    if envs_per_truck not in _grouped:
        _grouped[envs_per_truck] = (
            jax.jit(core.by_truck(core.reset, envs_per_truck), static_argnums=0),
            jax.jit(core.by_truck(core.step, envs_per_truck), static_argnums=0, donate_argnums=2),
            jax.jit(core.by_truck(core.observation, envs_per_truck), static_argnums=0),
        )
    return _grouped[envs_per_truck]


_truck = jax.jit(core.draw_truck, static_argnums=0)
_vtruck = jax.jit(jax.vmap(core.draw_truck, in_axes=(None, None, 0)), static_argnums=0)


def _info_dict(info: core.StepInfo, state: core.EnvState, dt: float) -> dict:
    return {
        "weighted_acceleration": float(info.weighted_acceleration),
        "strokes": np.array(info.strokes),
        "damper_forces": np.array(info.damper_forces),
        "running_weighted_rms": float(info.running_weighted_rms),
        "diverged": bool(info.diverged),
        "stop_forces": np.array(info.stop_forces),  # N, each bump stop of the model, now
        "stop_contact_s": np.asarray(state.contact_steps) * dt,  # s in contact so far this episode
        "peak_stop_force": np.array(state.peak_stop_force),  # N, the largest so far this episode
    }


_IMPORTED_IN = os.getpid()  # a process that did not import this module is a fork of one that did
FORKED = (
    "a CabRide environment in a forked process: JAX, running in the parent, cannot run after os.fork() "
    "and the process would hang. Use gym.make_vec(ID, num_envs=N) (CabRide's own vector env: one "
    "jitted, vmapped step for all, the fastest), or async with vector_kwargs={'context': 'spawn'}"
)


def _workers_will_fork() -> bool:
    """Whether this environment is Gymnasium's ``AsyncVectorEnv``'s first, made in the parent
    before its workers start, and they start by forking (its ``context``, default the platform's)."""
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code is AsyncVectorEnv.__init__.__code__:
            return multiprocessing.get_context(frame.f_locals.get("context")).get_start_method() == "fork"
        frame = frame.f_back
    return False


def _build(env, kwargs: dict) -> None:
    """The two shells' common part: ``config``, ``model``, ``core_spec``, ``params``,
    ``truck_params`` and the fleet's trucks, with JAX's compilation cache on. Where the process is
    a fork, or its async vector env's workers would be, a one-line error (:data:`FORKED`), not a hang."""
    if os.getpid() != _IMPORTED_IN or _workers_will_fork():
        raise RuntimeError(FORKED)
    env.config = make_config(**kwargs)
    compile_cache.enable()  # a second process starts in seconds (vehjax.compile_cache)
    env.model, env.core_spec, env.params = core.make_cached(env.config)
    env.truck_params = env.params
    env._trucks = Trucks(env.core_spec, env.params, env.model) if env.config.fleet else None


class CabRideEnv(gym.Env):
    """CabRide-v0: semi-active cab-mount damping of a truck over random ISO 8608 roads.

    See :mod:`envs.core` for the episode, action, observation and reward, element by element.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 25}

    def __init__(self, render_mode: str | None = None, **kwargs):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        _build(self, kwargs)
        self.observation_space, self.action_space = spaces_of(self.core_spec)
        self.render_mode = render_mode
        self._sampler = EpisodeSampler(self.config)
        self._state = None
        self._ended = False
        self._renderer = None
        self._spec = None

    @property
    def spec(self) -> EnvSpec | None:
        """The registration's spec with ``max_episode_steps`` this instance's episode length
        (``config.n_steps``, 1000 for the 10 s default): the environment truncates its own episodes,
        so ``gym.make`` adds no TimeLimit, and the spec says how long they are whatever ``duration``."""
        return self._spec

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        self._spec = None if value is None else dataclasses.replace(value, max_episode_steps=self.config.n_steps)

    @property
    def state(self) -> core.EnvState | None:
        """The current :class:`envs.core.EnvState` (None before the first reset)."""
        return self._state

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key, gd0, speed, info = self._sampler.draw(self.np_random, options)
        if self._trucks is not None:
            info["vehicle"], self.truck_params = self._trucks.one(info["truck_seed"])
        obs, self._state = _reset(self.core_spec, self.truck_params, key, gd0, speed)
        self._ended = False
        if self.render_mode == "human":
            self.render()
        return np.array(obs), info

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:  # (Gymnasium leaves a step past the end undefined; the vector env autoresets)
            raise RuntimeError(f"the episode ended (truncated after {self.config.n_steps} steps): call reset()")
        a = jnp.asarray(check_action(action, self.core_spec.n_dampers))
        obs, self._state, reward, truncated, info = _step(self.core_spec, self.truck_params, self._state, a)
        self._ended = bool(truncated)
        if self.render_mode == "human":
            self.render()
        return np.array(obs), float(reward), False, bool(truncated), _info_dict(info, self._state, self.config.dt)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode (use render_mode='rgb_array' or 'human')")
            return None
        from .render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.model, self.core_spec, self.truck_params)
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

    Autoreset (Gymnasium 1.x), by ``autoreset_mode``: ``NEXT_STEP`` (default) — after a sub-env's
    episode ends, its next ``step`` resets it (ignoring its action) and returns the first
    observation with reward 0; ``SAME_STEP`` — the step that ends an episode resets the sub-env and
    returns the new episode's first observation, the last one in ``info["final_obs"]`` (rows
    flagged by ``info["_final_obs"]``). ``reset(seed=s)`` seeds sub-env i with s + i, so each
    sub-env reproduces ``CabRideEnv`` reset with that seed; a list seeds each (None: keep its
    generator). Observations are writable float32 NumPy arrays.

    On a fleet, ``trucks_per_batch`` (K, a divisor of ``num_envs``; default
    :func:`envs.core.trucks_per_batch_of`) trucks drive the N sub-envs, sub-env i on truck i // (N / K): a
    truck's sub-envs share its arrays and step as one matrix product. A reset of all of a truck's
    sub-envs draws it anew, its seed the first of them's ``truck_seed``; a sub-env reset alone
    keeps its truck, and its ``info["truck_seed"]`` and ``info["vehicle"]`` are that truck's. (The
    autoresets keep a truck's sub-envs in step, as their episodes are of one length; after a
    ``reset_mask`` that splits them, the truck is drawn anew when they next reset together.) With
    K = N every sub-env draws its own, as the single environment with its seed does."""

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        render_mode: str | None = None,
        autoreset_mode=AutoresetMode.NEXT_STEP,
        trucks_per_batch: int | None = None,
        **kwargs,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {autoreset_mode}")
        self.metadata = {**self.metadata, "autoreset_mode": autoreset_mode}
        self.num_envs = num_envs
        _build(self, kwargs)
        if trucks_per_batch is not None and not self.config.fleet:
            raise ValueError("trucks_per_batch needs a fleet (fleet='default' or a fleet file)")
        self.trucks_per_batch = core.trucks_per_batch_of(num_envs, trucks_per_batch) if self.config.fleet else None
        if self.config.fleet:
            self._fleet_fns = _by_truck(num_envs // self.trucks_per_batch)
            self._truck_seeds = np.zeros(self.trucks_per_batch, np.int64)  # each truck's, since its draw
        self.single_observation_space, self.single_action_space = spaces_of(self.core_spec)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = render_mode
        self._sampler = EpisodeSampler(self.config)
        self._rngs = [seeding.np_random()[0] for _ in range(num_envs)]
        self._state = None
        self._needs_reset = np.zeros(num_envs, bool)

    @property
    def state(self) -> core.EnvState | None:
        """The current batched :class:`envs.core.EnvState` (leading axis: the sub-envs)."""
        return self._state

    @property
    def _observe(self):
        return _vobservation if self._trucks is None else self._fleet_fns[2]

    def _draw(self, which, options=None):
        """Episode draws for the sub-envs in ``which`` (from their own generators only); the other
        rows are placeholders that :meth:`_reset_where` discards."""
        keys = np.zeros((self.num_envs, 2), np.uint32)
        gd0 = np.full(self.num_envs, road_mod.iso8608_gd0(self.config.road_classes[0]), np.float32)
        speed = np.full(self.num_envs, self.config.speed_range[0] * core.KMH, np.float32)
        infos = []
        draws = self._sampler.draw_many([self._rngs[i] for i in which], [options] * len(which))
        for i, (key, g, v, info) in zip(which, draws):
            keys[i], gd0[i], speed[i] = key, g, v
            infos.append(info)
        return jnp.asarray(keys), jnp.asarray(gd0), jnp.asarray(speed), infos

    def _reset_where(self, mask: np.ndarray, obs: np.ndarray | None, options=None):
        """Reset the sub-envs of ``mask`` (the others keep their state) and write their first
        observations into the rows of ``obs`` (the batch's current observations; None: every
        sub-env resets); returns the observations and the reset sub-envs' draws (Gymnasium vector
        infos: an array per key over every sub-env, with its ``_key`` mask). The one autoreset of
        both modes, of ``reset_mask`` and of the SB3 adapter."""
        which = np.flatnonzero(mask)
        keys, gd0, speed, draws = self._draw(which, options)
        if self._trucks is None:
            new_obs, state = _vreset(self.core_spec, self.params, keys, gd0, speed)
        else:
            per = self.num_envs // self.trucks_per_batch
            seeds = np.zeros(self.num_envs, np.int64)
            seeds[which] = [d["truck_seed"] for d in draws]
            renewed = mask.reshape(-1, per).all(axis=1)  # trucks whose every sub-env resets: drawn anew
            self._truck_seeds = np.where(renewed, seeds[::per], self._truck_seeds)
            for i, d in zip(which, draws):
                d["truck_seed"] = int(self._truck_seeds[i // per])
            values, trucks = self._trucks.batch(self._truck_seeds)
            new_obs, state = self._fleet_fns[0](self.core_spec, trucks, keys, gd0, speed)
        whole = self._state is None or mask.all()
        if whole:
            self._state, obs = state, np.array(new_obs)
        else:
            self._state = _vselect(jnp.asarray(mask), state, self._state)
            obs[mask] = np.asarray(new_obs)[mask]
        self._needs_reset[mask] = False
        infos = {}
        for k in draws[0]:
            values_k = [d[k] for d in draws]
            column = np.zeros(self.num_envs, np.asarray(values_k).dtype)
            column[which] = values_k
            infos[k], infos[f"_{k}"] = column, mask.copy()
        if self._trucks is not None:
            if not whole:
                trucks = trucks._replace(
                    **_vselect_trucks(jnp.asarray(renewed), _fields(trucks), _fields(self.truck_params))
                )
            self.truck_params = trucks
            columns = np.where(mask[:, None], np.repeat(values, per, axis=0), 0.0)
            infos["vehicle"] = dict(zip(self.core_spec.fleet.names, columns.T))
            infos["_vehicle"] = mask.copy()
        return obs, infos

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(self.num_envs, bool)
        elif self._state is None:
            raise RuntimeError("reset_mask needs a first reset() of every sub-env")
        mask = np.asarray(mask)
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},) with a True")
        if seed is not None:
            seeds = [int(seed) + i for i in range(self.num_envs)] if np.ndim(seed) == 0 else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: expected {self.num_envs} seeds, got {len(seeds)}")
            for i in np.flatnonzero(mask):
                if seeds[i] is not None:
                    self._rngs[i] = seeding.np_random(seeds[i])[0]
        current = None if mask.all() else np.array(self._observe(self.core_spec, self.truck_params, self._state))
        return self._reset_where(mask, current, options)

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = check_action(actions, self.core_spec.n_dampers)
        if a.shape != (self.num_envs, self.core_spec.n_dampers):
            raise ValueError(f"actions must have shape {(self.num_envs, self.core_spec.n_dampers)}, got {a.shape}")
        obs, reward, truncated, info, final = self._step_and_autoreset(a)
        infos = {
            "weighted_acceleration": np.array(info.weighted_acceleration),
            "running_weighted_rms": np.array(info.running_weighted_rms),
            "diverged": np.array(info.diverged),
        }
        if info.stop_forces.shape[-1]:
            infos["stop_contact_s"], infos["peak_stop_force"] = (
                self._stop_stats[0] * self.config.dt,
                self._stop_stats[1],
            )
        if final is not None:
            infos["final_obs"], infos["_final_obs"] = final, truncated.copy()
        return obs, reward, np.zeros(self.num_envs, bool), truncated, infos

    def _step_and_autoreset(self, actions: np.ndarray):
        """Step every sub-env with checked actions, then autoreset by the mode: ``(obs, reward,
        truncated, info, final_obs)`` (NumPy but ``info``, the step's :class:`~envs.core.StepInfo`;
        ``final_obs`` the ended episodes' last observations under SAME_STEP, else None)."""
        step = _vstep if self._trucks is None else self._fleet_fns[1]
        obs, self._state, reward, truncated, info = step(
            self.core_spec, self.truck_params, self._state, jnp.asarray(actions)
        )
        obs, reward, truncated = np.array(obs), np.array(reward), np.array(truncated)
        if info.stop_forces.shape[-1]:  # a model with bump stops: the episodes' statistics, before an autoreset
            self._stop_stats = (np.array(self._state.contact_steps), np.array(self._state.peak_stop_force))
        final = None
        if self.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP:
            if truncated.any():
                final = obs.copy()
                obs, _ = self._reset_where(truncated, obs)
        else:
            ended = self._needs_reset.copy()
            if ended.any():
                obs, _ = self._reset_where(ended, obs)
                reward[ended] = 0.0
                truncated[ended] = False
                if info.stop_forces.shape[-1]:  # a reset step reports its new episode's (none yet)
                    self._stop_stats = (np.array(self._state.contact_steps), np.array(self._state.peak_stop_force))
            self._needs_reset = truncated.copy()
        return obs, reward, truncated, info, final
