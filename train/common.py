"""What training, tuning, fitting and evaluation share: the saved files, the road sets and the batched episodes.

Road seeds. Every named road set has its own range, all below
:data:`envs.core.RESERVED_ROAD_SEEDS`, which the environment's random episodes never draw:

==============  ===============  =======================================================
set             seeds            used by
==============  ===============  =======================================================
evaluation      1000 – 9999      ``python -m train.evaluate`` (the reported roads 1000–1099,
                                 :data:`train.protocol.REPORTED_SEEDS`): held out
tuning          10 000 – 19 999  ``python -m train.tune_baselines`` and ``train.fit_gain``
                                 (:func:`train.protocol.tuning_roads`)
fitting         20 000 – 29 999  kept apart (the fits of before the protocol's tuning roads)
validation      30 000 – 39 999  every development comparison; both trainers' save rule
(random)        ≥ 100 000        every episode ``python -m train`` draws
==============  ===============  =======================================================
"""

from __future__ import annotations

import itertools
import json
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import core
from envs.cabride import EpisodeSampler, Trucks
from envs.core import check_provenance, model_sha256, provenance  # noqa: F401 - train's too (one definition)

HERE = Path(__file__).parent
TUNED_BASELINES = HERE / "tuned_baselines.json"  # python -m train.tune_baselines
LQG_FITTED = HERE / "lqg_fitted.json"  # python -m train.fit_gain
FLEET_BASELINES = HERE / "tuned_baselines_fleet.json"  # python -m train.tune_baselines --env CabRideFleet-v0
LQG_FITTED_FLEET = HERE / "lqg_fitted_fleet.json"  # python -m train.fit_gain --env CabRideFleet-v0
LQG_PREVIEW_FITTED = HERE / "lqg_preview_fitted.json"  # python -m train.fit_gain --env CabRidePreview-v0 --preview

EVALUATION_SEEDS = range(1000, 10_000)
TUNING_SEEDS = range(10_000, 20_000)
FITTING_SEEDS = range(20_000, 30_000)
VALIDATION_SEEDS = range(30_000, 40_000)
VALIDATION_ROADS = 32  # the first of VALIDATION_SEEDS that a quick run validates on (SHAC's full profile: twice)
if max(EVALUATION_SEEDS.stop, TUNING_SEEDS.stop, FITTING_SEEDS.stop, VALIDATION_SEEDS.stop) > core.RESERVED_ROAD_SEEDS:
    raise RuntimeError("train.common: a named road set reaches the seeds the environment draws at random")

EVALUATION_CLASSES, EVALUATION_SPEEDS = ("B", "C", "D"), (40.0, 60.0, 80.0)  # km/h


class PlainProgress:
    """Progress as plain lines on stderr, for output that is not a terminal (a log file, where a
    progress bar shows nothing until the end): ``progress(done, note="")`` prints a line each time
    ``done`` passes another ``every`` of ``total`` (and at the end), with the rate and the time left."""

    def __init__(self, name: str, total: int, unit: str, every: float = 0.05, stream=None):
        self.name, self.total, self.unit = name, int(total), unit
        self.step = max(1, round(every * self.total))
        self.next, self.stream = self.step, stream
        self.t0 = time.perf_counter()
        self.start = None  # the count when the clock started (a resumed run starts part-way)

    def __call__(self, done: int, note: str = "") -> None:
        if self.start is None:
            self.start, self.t0 = done, time.perf_counter()
            while self.next <= done:
                self.next += self.step
            return
        if done < self.next and done < self.total:
            return
        while self.next <= done:
            self.next += self.step
        elapsed = time.perf_counter() - self.t0
        rate = (done - self.start) / elapsed if elapsed > 0 else float("nan")
        left = (self.total - done) / rate / 60 if rate > 0 else float("nan")
        speed = f"{rate:,.0f}" if rate >= 100 else f"{rate:.3g}"  # (slow work: 0.4, not 0)
        line = f"{self.name}: {done}/{self.total} {self.unit} ({100 * done / self.total:.0f} %), {speed} {self.unit}/s"
        line += f", {left:.1f} min left" if done < self.total else f", {elapsed / 60:.1f} min"
        print(line + (f"; {note}" if note else ""), file=self.stream or sys.stderr, flush=True)


def atomic_save(save, path: Path) -> None:
    """``save(tmp)`` then rename over ``path`` (its folder made): a crash never leaves a
    half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{path.suffix}")
    save(tmp)
    os.replace(tmp, path)


def seeds_in(seeds, named: range, what: str) -> list[int]:
    """``seeds`` as a list, a clear ``ValueError`` if any lies outside the named set ``named``
    (``what``: its name), so the sets stay disjoint."""
    seeds = [int(s) for s in seeds]
    outside = [s for s in seeds if s not in named]
    if outside:
        raise ValueError(
            f"{what} road seeds must lie in {named.start}-{named.stop - 1} (the {what} set; the other ranges belong "
            f"to the other sets, train.common), got {outside[:5]}"
        )
    return seeds


ENV_OPTIONS = ("model", *core.VARIANT_FIELDS)  # what --env sets

# Provenance. Every tuned or fitted file records the model it was made for (its name and the sha256
# of its file's bytes, :func:`model_sha256`) and the variant (:data:`envs.core.VARIANT_FIELDS`:
# ENV_OPTIONS but the model): ``**provenance(config)`` in the file, :func:`check_provenance` where it
# is loaded for an environment (a one-line ValueError naming the file and what differs).


def variant(env_id: str) -> dict:
    """The CabRide kwargs of a registered variant (:data:`envs.VARIANTS`), a clear error otherwise."""
    from envs import VARIANTS

    if env_id not in VARIANTS:
        raise ValueError(f"--env must be one of {', '.join(VARIANTS)}, got {env_id!r}")
    return dict(VARIANTS[env_id])


def variant_files(fleet: bool) -> tuple[Path, Path]:
    """``(tuned baselines, fitted LQG gain)`` files for an environment with or without a fleet:
    the default fleet's (tuned and fitted over its trucks) on any fleet, else CabRide-v0's."""
    return (FLEET_BASELINES, LQG_FITTED_FLEET) if fleet else (TUNED_BASELINES, LQG_FITTED)


RESIDUAL_ACTIONS = ("lqg_residual", "lqg_preview_residual")  # CabRide actions added to a controller's command


def fitted_gain_file(env: dict) -> Path:
    """The shipped ``python -m train.fit_gain`` file a residual on the environment ``env`` (CabRide
    kwargs) adds to: with ``action="lqg_preview_residual"`` the preview LQ controller's gains,
    else the LQG's fitted on the variant (across the fleet's trucks on a fleet). The shipped files
    are the preset truck48's: for another ``model`` (by content) a ``ValueError`` saying to fit one."""
    preview = env.get("action") == "lqg_preview_residual"
    path = LQG_PREVIEW_FITTED if preview else variant_files(bool(env.get("fleet")))[1]
    model = env.get("model", core.CabRideConfig.model)
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return path  # (the environment names what is wrong with it)
    if isinstance(saved, dict) and saved.get("model_sha256") not in (None, model_sha256(model)):
        raise ValueError(
            f"no shipped fitted gain for model {model} ({path.name} is {saved.get('model')}'s): fit one, python -m "
            f"train.fit_gain --model {model}{' --preview' if preview else ''} --out FILE, and give --lqg-gain FILE"
        )
    return path


BASE_GAIN = "base_gain.json"  # a run folder's copy of the gain file its policy's base controller has


def keep_base_gain(run: Path, env: dict) -> dict:
    """``env`` (CabRide kwargs) for a run's ``run.json``: the gain file its ``lqg_gain`` names copied
    into the run folder ``run`` (:data:`BASE_GAIN`, atomically) and named by that path, relative to
    the folder. A run folder is then self-contained: refitting the file it was trained on (the
    shipped ``train/lqg_fitted.json``) never changes its policy's base controller. Without a gain
    file ``env`` as it is; where ``lqg_gain`` is the run's copy already (a resumed run) nothing is
    copied. Read back with :func:`resolve_run_gain`."""
    gain = env.get("lqg_gain")
    if not gain:
        return env
    source, target = Path(gain), Path(run) / BASE_GAIN
    if not (target.exists() and source.resolve() == target.resolve()):
        data = source.read_bytes()
        atomic_save(lambda tmp: tmp.write_bytes(data), target)
    return {**env, "lqg_gain": BASE_GAIN}


def resolve_run_gain(run: Path, env: dict) -> dict:
    """``env`` (a ``run.json``'s CabRide kwargs, of the run folder ``run``) with its ``lqg_gain`` as
    a path from here: the run's copy (:func:`keep_base_gain`; a relative path) in the run folder;
    an absolute path, or a relative one not in the folder (a ``run.json`` of before runs kept
    their gain: relative to the working directory), as it is. A ValueError saying the file is
    missing where it is not there (a folder moved without it, or an old run's path elsewhere)."""
    gain = env.get("lqg_gain")
    if not gain:
        return env
    own = not Path(gain).is_absolute() and (gain == BASE_GAIN or (Path(run) / gain).exists())
    path = Path(run) / gain if own else Path(gain)
    if not path.exists():
        raise ValueError(f"{path}: missing (the base gain file that {Path(run) / 'run.json'} names)")
    return {**env, "lqg_gain": str(path)} if own else env


def check_trained_like(run: Path, config) -> None:
    """ValueError where the run in directory ``run`` (its ``run.json``) was trained with another
    ``action``, ``observation`` or ``residual_scale`` than ``config`` (a
    :class:`envs.core.CabRideConfig`) has: a policy's actions must mean, and its observation hold,
    the same things here."""
    path = Path(run) / "run.json"
    if not path.exists():
        return
    saved = json.loads(path.read_text())
    trained = saved.get("env", saved.get("settings", {}).get("env", {}))
    trained = {"residual_scale": 1.0, **trained}  # (a run of before the option: every residual at its default)
    for key in ("action", "observation", "residual_scale"):
        if key in trained and trained[key] != getattr(config, key):
            here = getattr(config, key)
            raise ValueError(f"it was trained with {key}={trained[key]!r}, this environment has {here!r}")


def fitted_weights(path) -> tuple[float, float]:
    """The LQG design weights (stroke, force) whose filter and starting gain a ``python -m
    train.fit_gain`` file's gain was fitted from; a ``ValueError`` naming the file otherwise."""
    try:
        return tuple(json.loads(Path(path).read_text())["lqg_weights"])
    except (OSError, ValueError, KeyError) as err:
        raise ValueError(f"{path}: not a train.fit_gain file ({type(err).__name__}: {err})") from None


def tuned_controllers(path: Path = TUNED_BASELINES, config=None) -> dict:
    """The ``controllers`` of a ``python -m train.tune_baselines`` file (a clear error if absent);
    given ``config`` (a :class:`envs.core.CabRideConfig`), a one-line ``ValueError`` where the
    file was tuned for another model or variant (:func:`check_provenance`)."""
    path = Path(path)
    try:
        saved = json.loads(path.read_text())
        controllers = saved["controllers"]
    except FileNotFoundError:
        raise ValueError(f"{path}: no tuned baselines (run python -m train.tune_baselines)") from None
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a train.tune_baselines file ({type(err).__name__}: {err})") from None
    if config is not None:
        check_provenance(path, saved, config, "tuned")
    return controllers


def tuned_lqg_weights(path: Path = TUNED_BASELINES, config=None) -> list[float]:
    """The LQG's (stroke, force) cost weights tuned on the score (the ``lqg`` entry's ``gains``:
    one objective for every controller), checked against ``config`` as :func:`tuned_controllers`."""
    try:
        gains = tuned_controllers(path, config)["lqg"]["gains"]
        return [float(gains["stroke_weight"]), float(gains["force_weight"])]
    except (KeyError, TypeError) as err:
        raise ValueError(f"{path}: no tuned LQG weights ({type(err).__name__}: {err})") from None


class Roads(NamedTuple):
    """A set of episodes' roads: PRNG keys (R, 2), Gd(n0) (R,) m³, speeds (R,) m/s, and each one's
    draw info (class, speed in km/h, seed; on a fleet the truck seed, equal to the road seed, and
    the truck's drawn values under ``"vehicle"``). On a fleet, ``trucks`` holds each episode's
    truck arrays (:data:`envs.core.TRUCK_FIELDS`, leading axis R), else None."""

    keys: jnp.ndarray
    gd0: jnp.ndarray
    speed: jnp.ndarray
    infos: list
    trucks: dict | None = None


def _roads(config: core.CabRideConfig, options: list[dict]) -> Roads:
    sampler = EpisodeSampler(config)
    if config.fleet:  # each named road's truck has the road's seed (the sets' ranges keep trucks disjoint too)
        options = [{**o, "truck_seed": o["road_seed"]} for o in options]
    draws = sampler.draw_many([np.random.default_rng(0) for _ in options], options)
    infos = [d[3] for d in draws]
    trucks = None
    if config.fleet:
        model, spec, params = core.make_cached(config)
        values, batch = Trucks(spec, params, model).batch(np.array([i["truck_seed"] for i in infos]))
        trucks = {f: getattr(batch, f) for f in core.TRUCK_FIELDS}
        for info, v in zip(infos, values):
            info["vehicle"] = dict(zip(spec.fleet.names, map(float, v)))
    return Roads(
        jnp.asarray(np.stack([d[0] for d in draws])),
        jnp.asarray([d[1] for d in draws], jnp.float32),
        jnp.asarray([d[2] for d in draws], jnp.float32),
        infos,
        trucks,
    )


def roads_by_seed(config: core.CabRideConfig, seeds) -> Roads:
    """Seed s: road class B, C, D for s mod 3 and speed 40, 60, 80 km/h for (s div 3) mod 3 (the
    evaluation's roads, and the fitting's; callers check their seeds with :func:`seeds_in`)."""
    return _roads(
        config,
        [
            {"road_class": EVALUATION_CLASSES[s % 3], "speed": EVALUATION_SPEEDS[(s // 3) % 3], "road_seed": int(s)}
            for s in seeds
        ],
    )


def roads_spread(config: core.CabRideConfig, n_roads: int, first_seed: int = TUNING_SEEDS.start) -> Roads:
    """``n_roads`` roads cycling through the config's classes, speeds spread evenly over its range
    (the tuning's roads), seeds from ``first_seed``."""
    classes = itertools.cycle(config.road_classes)
    speeds = np.linspace(*config.speed_range, n_roads)
    return _roads(
        config,
        [{"road_class": next(classes), "speed": float(s), "road_seed": first_seed + i} for i, s in enumerate(speeds)],
    )


def episodes(
    spec,
    params,
    policy,
    policy_params,
    policy_state,
    keys,
    gd0,
    speed,
    *,
    per_road=False,
    keep_states=False,
    policy_key=None,
    trucks=None,
):
    """Pure: one :func:`envs.core.rollout` per road from its reset (a batched :class:`envs.core.Rollout`).
    ``per_road``: ``policy_params`` has a leading road axis (else every road shares them);
    ``policy_key``: split into one key per road for a stochastic policy (default ``PRNGKey(0)``);
    ``trucks``: each road's truck arrays (:attr:`Roads.trucks`), else every road runs ``params``."""
    policy_keys = jax.random.split(jax.random.PRNGKey(0) if policy_key is None else policy_key, keys.shape[0])

    def one(pp, key, g, s, pkey, truck):
        p = params if truck is None else params._replace(**truck)
        obs, state = core.reset(spec, p, key, g, s)
        return core.rollout(spec, p, policy, pp, policy_state, obs, state, pkey, keep_states=keep_states)

    axes = (0 if per_road else None, 0, 0, 0, 0, None if trucks is None else 0)
    return jax.vmap(one, in_axes=axes)(policy_params, keys, gd0, speed, policy_keys, trucks)


# spec and policy static, everything else traced: params passed, not compiled in as constants
run_episodes = jax.jit(episodes, static_argnums=(0, 2), static_argnames=("per_road", "keep_states"))


def validation_cost(spec, params, policy, policy_params, roads: Roads) -> float:
    """The mean training objective (:func:`envs.core.episode_cost`) of a deterministic policy on
    ``roads`` (the validation set's, :data:`VALIDATION_SEEDS`): what both trainers choose their best
    policy by and log as ``val_cost``."""
    out = run_episodes(spec, params, policy, policy_params, (), roads.keys, roads.gd0, roads.speed, trucks=roads.trucks)
    return float(jnp.mean(core.episode_cost(out.rewards, out.state.road, spec.config.dt)))
