"""The trainers' settings, typed, and the one resolver of a run: its environment, profile and resume.

Settings. :class:`PpoSettings` (``python -m train``) and :class:`ShacSettings` (``python -m
train --algo shac``) are frozen dataclasses: a profile is one, and a run.json's ``settings``, a
caller's dict or keyword arguments are read into one by :meth:`Settings.of` (or
:meth:`Settings.replace`), where a key that is not a field is a one-line ValueError naming the
valid ones: a typo never falls back to a default. Each holds ``env``, the CabRide kwargs of the
training environment.

The resolver. :func:`resolve` turns a command line's choices into a :class:`Run` for either
trainer (an :class:`Algorithm` says what differs between them):

- the settings: the profile's, under the options given;
- the environment (CabRide kwargs): the variant's (``--env``), under the profile's, under the
  options given; the profile's gain file dropped where the action is no residual (and no gain
  was given); ``lqg_gain="fitted"``: the variant's shipped gain file
  (:func:`train.common.fitted_gain_file`); with a residual action, ``lqg_weights``: the LQG
  design weights the gain's fit started from, else the LQG's tuned ones (``--baselines``, by
  default the variant's shipped file);
- ``--resume`` (the run's checkpoint there, else an error): the environment of the run's
  run.json, its base gain the run's own copy (:func:`train.common.resolve_run_gain`); the
  settings of :attr:`Algorithm.from_run` the run's unless given; an environment option, or a
  setting of :attr:`Algorithm.fixed`, given with another value than the run's is an error naming
  both (the checkpoint was trained on the run's).

:func:`run_record` and :func:`write_record` are the run.json both trainers write.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Mapping
from pathlib import Path

from .common import (
    RESIDUAL_ACTIONS,
    fitted_gain_file,
    fitted_weights,
    resolve_run_gain,
    tuned_lqg_weights,
    variant,
    variant_files,
)


class Settings:
    """A trainer's settings: the base of frozen dataclasses whose fields are the settings, ``env``
    among them. Read by attribute; ``settings["key"]`` and ``dict(settings)`` too, for the scripts
    that index a profile."""

    def __post_init__(self):
        object.__setattr__(self, "env", dict(self.env))
        if "net" in self.names():
            object.__setattr__(self, "net", tuple(int(n) for n in self.net))  # (a run.json's list)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The settings' names, in their order (run.json's)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def of(cls, values, where: str | None = None):
        """Settings of a mapping (or settings): a one-line ValueError naming a key that is not a
        field (``where``: what holds it, for the message) and the valid ones, or a field missing."""
        if isinstance(values, cls):
            return values
        values = {k: values[k] for k in values.keys()}
        where = where or cls.__name__
        unknown = [k for k in values if k not in cls.names()]
        if unknown:
            raise ValueError(
                f"{where}: unknown setting{'s' if len(unknown) > 1 else ''} {', '.join(map(repr, unknown))} "
                f"(valid: {', '.join(cls.names())})"
            )
        required = [f.name for f in dataclasses.fields(cls) if f.default is f.default_factory is dataclasses.MISSING]
        missing = [k for k in required if k not in values]
        if missing:
            raise ValueError(f"{where}: missing setting {missing[0]!r}")
        return cls(**values)

    def replace(self, where: str | None = None, **changes):
        """These settings with ``changes``, checked as :meth:`of` checks them."""
        return self.of({**self.as_dict(), **changes}, where)

    def as_dict(self) -> dict:
        return {name: getattr(self, name) for name in self.names()}

    OPTIONAL: dict = {}  # settings run.json leaves out at these values (a run of before them reads the same)

    def record(self) -> dict:
        """What run.json keeps (``settings``): less the :attr:`OPTIONAL` ones not taken."""
        return {k: v for k, v in self.as_dict().items() if not (k in self.OPTIONAL and v == self.OPTIONAL[k])}

    def keys(self):
        return self.names()

    def __getitem__(self, key: str):
        if key not in self.names():
            raise KeyError(key)
        return getattr(self, key)


@dataclasses.dataclass(frozen=True, kw_only=True)
class PpoSettings(Settings):
    """``python -m train``'s (Stable-Baselines3 PPO or SAC; :mod:`train.ppo`)."""

    timesteps: int  # environment steps in all
    num_envs: int
    n_steps: int  # PPO's rollout steps per environment
    batch_size: int
    n_epochs: int
    learning_rate: float
    gamma: float
    gae_lambda: float
    net: tuple  # hidden layer sizes (the policy's and the value function's)
    log_std_init: float
    imitate: str | None  # the warm start's teacher (train.ppo.imitate), None: none
    imitate_episodes: int
    reward_scale: str  # "road" (train.ppo.make_env) or "none"
    env: dict = dataclasses.field(default_factory=dict)
    trucks_per_batch: int | None = None  # a fleet's distinct trucks (envs.core.trucks_per_batch_of; None: its default)

    OPTIONAL = {"trucks_per_batch": None}  # (not a field: no annotation)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ShacSettings(Settings):
    """``python -m train --algo shac``'s (:mod:`train.shac`, its docstring the symbols)."""

    iterations: int  # windows
    num_envs: int  # N
    horizon: int  # h, the window's steps
    gamma: float
    lam: float  # TD(λ)
    actor_lr: float
    critic_lr: float
    lr_end: float  # the learning rates decay linearly to this fraction
    max_grad_norm: float
    critic_iters: int
    critic_minibatches: int
    target_alpha: float
    critic_obs: str = "observation"  # the critic's input: the policy's observation, or "privileged" (the true state)
    net: tuple  # hidden layer sizes (the actor's and the critic's)
    eval_every: int  # iterations between validations
    eval_roads: int
    env: dict = dataclasses.field(default_factory=dict)
    init_from: str | None = None  # a run folder whose policy starts the actor
    trust_pickle: bool = False  # init_from's pickled files where it has no data-only ones
    critic_warmup: int = 0  # windows at the start in which only the critic learns
    trucks_per_batch: int | None = None  # a fleet's distinct trucks (envs.core.trucks_per_batch_of; None: its default)

    OPTIONAL = {"init_from": None, "trust_pickle": False, "critic_warmup": 0, "trucks_per_batch": None}  # (not fields)

    def record(self) -> dict:
        """run.json's ``settings``: less ``env`` (its ``settings_env``) and the options not taken."""
        return {k: v for k, v in super().record().items() if k != "env"}


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What :func:`resolve` needs to know of a trainer."""

    name: str
    profiles: Mapping[str, Settings]
    checkpoint: str  # the file --resume continues from, in the run folder
    from_run: tuple[str, ...]  # settings a resumed run takes from its run.json unless given
    fixed: tuple[str, ...]  # settings that, given to --resume, must be the run's
    run_identity: bool  # whether a resumed run keeps its run.json's profile and seed


@dataclasses.dataclass(frozen=True)
class Run:
    """A resolved run: its settings (``settings.env`` the CabRide kwargs), folder, profile, seed,
    whether it resumes, and the run.json it resumes (None: a new run, or no run.json there)."""

    settings: Settings
    out: Path
    profile: str
    seed: int
    resume: bool
    saved: dict | None


def resolve(
    algorithm: Algorithm,
    *,
    profile: str,
    out: Path | None,
    resume: bool,
    seed: int,
    env_id: str | None,
    env_options: dict,
    options: dict,
    baselines: Path | None = None,
) -> Run:
    """The :class:`Run` of a command line (module docstring): ``env_options`` the CabRide kwargs
    given, ``options`` the settings given (neither with what was not given). ValueError, one line,
    for what does not resolve."""
    variant_env = variant(env_id) if env_id is not None else {}
    settings = algorithm.profiles[profile].replace(**options)
    env = {**variant_env, **settings.env, **env_options}
    if env.get("action", "damping") not in RESIDUAL_ACTIONS and "lqg_gain" not in env_options:
        env.pop("lqg_gain", None)  # the profile's gain file belongs to its residual action
    out = out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    if resume and not (out / algorithm.checkpoint).exists():
        raise ValueError(f"--resume: no checkpoint in {out}")
    saved = _saved(out) if resume else None
    if saved is None:
        env = base_controller(env, baselines)
    else:  # continue what the checkpoint was trained on
        env = _resumed_env(out, saved, {**variant_env, **env_options})
        settings = _resumed_settings(algorithm, profile, settings, saved, options, out)
        if algorithm.run_identity:
            profile, seed = saved.get("profile", profile), saved.get("seed", seed)
    return Run(settings.replace(env=env), out, profile, seed, resume, saved)


def base_controller(env: dict, baselines: Path | None = None) -> dict:
    """``env`` with its residual's base controller resolved: ``lqg_gain="fitted"`` the variant's
    shipped file; ``lqg_weights`` (unless given) the design weights the gain's fit started from, else
    the LQG's tuned ones (``baselines``, else the variant's tuned file; for this model and variant)."""
    env = dict(env)
    if env.get("lqg_gain") == "fitted":  # the variant's (a fleet's: across its trucks)
        env["lqg_gain"] = str(fitted_gain_file(env))
    if env.get("action") in RESIDUAL_ACTIONS and "lqg_weights" not in env:
        gain = env.get("lqg_gain")
        try:  # the weights the gain file's fit started from (its filter's design), else the LQG's tuned ones
            if gain:
                env["lqg_weights"] = fitted_weights(gain)
            else:
                from envs.cabride import make_config

                tuned = baselines or variant_files(bool(env.get("fleet")))[0]
                env["lqg_weights"] = tuned_lqg_weights(tuned, make_config(**env))
        except (ValueError, KeyError, TypeError) as err:  # (a file without the weights, another model's)
            raise ValueError(f"{'--lqg-gain ' if gain else ''}{err}") from None
    return env


def _saved(out: Path) -> dict | None:
    """The run.json in ``out`` (None where there is none); a one-line ValueError where it is not JSON."""
    path = out / "run.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--resume: {path}: not valid JSON ({err})") from None


def _same(key: str, saved, given) -> bool:
    """Whether an option given to ``--resume`` is the run's: equal, or for ``lqg_gain`` a file of
    the same bytes as the run's copy."""
    if saved == given:
        return True
    try:
        return key == "lqg_gain" and bool(saved and given) and Path(saved).read_bytes() == Path(given).read_bytes()
    except OSError:
        return False


def _resumed_env(out: Path, saved: dict, given: dict) -> dict:
    """The environment a run's run.json records, its gain the run's copy; an error naming each
    option of ``given`` that differs from it."""
    from envs.core import CabRideConfig

    # the whole environment config (a run.json from before an option existed: that option's default)
    defaults = json.loads(json.dumps(dataclasses.asdict(CabRideConfig())))
    if "settings_env" in saved:  # (train.shac's: the kwargs it was made of)
        env = dict(saved["settings_env"])
    else:
        env = {**defaults, **saved.get("env", saved.get("settings", {}).get("env", {}))}
    env = resolve_run_gain(out, env)  # (the run's own copy of its base gain)
    full = {**defaults, **env}
    clash = [
        f"--{k.replace('_', '-')} {v} (the run has {full.get(k)})"
        for k, v in given.items()
        if not _same(k, full.get(k), v)
    ]
    if clash:
        raise ValueError(f"--resume: {', '.join(clash)}: the checkpoint was trained on the run's environment")
    return env


def _resumed_settings(algorithm: Algorithm, profile: str, settings, saved: dict, options: dict, out: Path):
    """``settings`` with those of :attr:`Algorithm.from_run` the run's (unless given); an error
    naming each of :attr:`Algorithm.fixed` given with another value than the run's."""
    recorded = {k: v for k, v in saved.get("settings", {}).items() if k != "env"}
    base = algorithm.profiles.get(saved.get("profile", profile), algorithm.profiles[profile])
    theirs = base.replace(where=f"{out / 'run.json'}", **recorded)  # (the profile's where it has none)
    clash = [
        f"--{k.replace('_', '-')} {options[k]} (the run has {theirs[k]})"
        for k in algorithm.fixed
        if k in options and options[k] != theirs[k]
    ]
    if clash:
        raise ValueError(f"--resume: {', '.join(clash)}: the checkpoint was trained with the run's")
    return settings.replace(**{k: theirs[k] for k in algorithm.from_run if k not in options})


def run_record(config, env: dict) -> dict:
    """run.json's ``env``: the whole CabRide config, with ``env``'s ``lqg_gain`` (the run's copy)."""
    return {**dataclasses.asdict(config), **{k: v for k, v in env.items() if k == "lqg_gain"}}


def write_record(out: Path, run: dict) -> None:
    (out / "run.json").write_text(json.dumps(run, indent=2, default=list) + "\n")
