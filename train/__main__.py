"""Train a semi-active cab-damping policy on CabRide-v0 with Stable-Baselines3 (``--algo shac``:
through the simulator's gradients instead, :mod:`train.shac`, its own options).

    python -m train [--profile quick|full] [--algo ppo|sac|shac] [--out DIR] [--resume] [--seed 0]

Reads top to bottom: profile → batched environment (the SB3 adapter, VecMonitor, the road-scaled
training reward of :func:`envs.core.episode_road_scale`, VecNormalize) → algorithm → imitation
warm start → learn with checkpoints and validation → the best policy. Everything a run writes
lies in ``--out`` (default ``runs/<timestamp>``): ``policy.zip`` and ``vecnormalize.pkl`` (the
policy best on the validation roads, checked as training goes and at its end, and its observation
statistics: the save rule of both trainers, :class:`Validation`), the same as data-only
``policy.npz`` and ``vecnormalize.npz`` (:mod:`train.policy_files`: what ``train.evaluate`` and
``--init-from`` read), ``best.*`` and ``best_vecnormalize.*`` (keeping it as training goes,
``best.json`` its score and step), ``checkpoint.zip`` /
``checkpoint_vecnormalize.pkl`` (periodic and on Ctrl-C, written atomically: nothing is lost),
``progress.csv`` (SB3's log; TensorBoard too when installed), ``validation.csv``, ``run.json``
(the settings, the best validation cost and its step) and, with a residual action,
``base_gain.json``: a copy of the gain file the residual's controller has, which ``run.json``
names (relative to the run), so a run folder is self-contained and a refit of the shipped gain
never changes its policy's base controller (:func:`train.common.keep_base_gain`). ``--resume``
continues from the checkpoint in ``--out``, on the environment, number of environments and reward
scaling recorded in its ``run.json``. Evaluate with ``python -m train.evaluate DIR/policy.zip``.

Options of the training environment: ``--observation``, ``--history``, ``--action`` (the profiles'
``lqg_residual``: the policy's action is added to the LQG controller's command, that LQG with the
gain of ``--lqg-gain``, by default the one ``python -m train.fit_gain`` fitted (the shipped
truck48's: for another ``--model`` fit one and give it), else its design at the LQG's tuned
``gains``; the imitation then fits the value function and a zero residual; ``damping``: the
policy commands the dampers, warm started by imitating the LQG; ``lqg_preview_residual``, with a
preview: the residual is on the preview LQ controller, its gains those ``python -m train.fit_gain
--preview`` fitted) and
``--stroke-penalty`` (the bump-stop penalty of the training reward; train.evaluate scores every
controller on the environment's own), ``--model`` (the truck: a preset or a model file; the
evaluation runs the policy and every reference controller on it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from vehjax import compile_cache
from vehjax.extras import needs_extra

from . import policy_files
from .common import RESIDUAL_ACTIONS, PlainProgress, atomic_save
from .ppo import CHECKPOINT_EVERY, PROFILES, imitate, make_algo, make_env


class Validation:
    """``validation.csv`` (``env_steps, wall_s, val_cost``): the deterministic policy's mean
    training objective on the validation roads (:func:`train.common.validation_cost`, the first
    :data:`train.common.VALIDATION_ROADS`, as SHAC's quick profile), every ``timesteps /
    VALIDATIONS`` steps and at the end; ``wall_s`` counts from the run's start (a resumed run
    continues the file's clock). The save rule of both trainers: the best policy so far on these
    roads is kept (``best.zip``, ``best_vecnormalize.pkl`` and their data-only ``.npz``,
    atomically) and is the run's ``policy.zip``, as ``train.shac`` saves its best-on-validation actor."""

    VALIDATIONS = 20

    def __init__(self, out: Path, config, profile: dict, resume_at: int | None = None):
        from envs import core

        from .common import VALIDATION_ROADS, VALIDATION_SEEDS, roads_by_seed

        self.out, self.path = out, out / "validation.csv"
        self.every = max(1, int(profile["timesteps"]) // self.VALIDATIONS)
        _, self.spec, self.params = core.make_cached(config)
        self.roads = roads_by_seed(config, VALIDATION_SEEDS[:VALIDATION_ROADS])
        self.best, self.best_steps, self.last_steps = None, None, None
        rows = []
        if resume_at is not None and self.path.exists():  # (resumed: the rows up to the checkpoint's steps)
            for line in self.path.read_text().splitlines()[1:]:
                try:
                    steps, wall, cost = int(line.split(",")[0]), float(line.split(",")[1]), float(line.split(",")[2])
                except (ValueError, IndexError):  # (a line cut short by a crash)
                    continue
                if steps <= resume_at:
                    rows.append((steps, wall, cost))
        self.path.write_text("env_steps,wall_s,val_cost\n" + "".join(f"{a},{b:.2f},{c:.6g}\n" for a, b, c in rows))
        self.offset = rows[-1][1] if rows else 0.0
        self.last_steps = rows[-1][0] if rows else None
        kept = out / "best.json"
        if rows and kept.exists() and (out / "best.zip").exists():
            best = json.loads(kept.read_text())
            if best["steps"] <= resume_at:  # (else a policy of the stretch after the checkpoint: not this run's now)
                self.best, self.best_steps = best["cost"], best["steps"]
        self.t0 = time.perf_counter()

    def __call__(self, algo, env, steps: int) -> None:
        from .common import validation_cost
        from .sb3_policy import from_sb3

        if steps == self.last_steps:
            return
        policy, params = from_sb3(algo, env)
        cost = validation_cost(self.spec, self.params, policy, params, self.roads)
        with open(self.path, "a") as f:
            f.write(f"{steps},{self.offset + time.perf_counter() - self.t0:.2f},{cost:.6g}\n")
        self.last_steps = steps
        if self.best is None or cost < self.best:
            self.best, self.best_steps = cost, steps
            policy_files.save(algo, env, self.out / "best.zip")
            record = json.dumps({"cost": cost, "steps": steps})
            atomic_save(lambda p: p.write_text(record + "\n"), self.out / "best.json")


def init_from(algo, env, run: Path, trust_pickle: bool = False) -> None:
    """Copy a run's policy (networks, log std) and observation statistics into ``algo`` and
    ``env``, read as :func:`train.policy_files.trained_ppo` reads them (SB3's pickled files only with
    ``trust_pickle``); ValueError where they do not fit."""
    here = getattr(env.unwrapped, "config", None)  # (the CabRide adapter's config: what its actions mean)
    policy, norm = policy_files.trained_ppo(run, here, env.observation_space.shape, trust_pickle)
    try:
        algo.policy.load_state_dict(policy.state_dict())
    except RuntimeError as err:
        raise ValueError(f"its networks differ from the profile's ({str(err).splitlines()[0]})") from None
    if norm is not None:
        env.obs_rms = norm.obs_rms


def _same(key: str, saved, given) -> bool:
    """Whether an option given to ``--resume`` is the run's: equal, or for ``lqg_gain`` a file of
    the same bytes as the run's copy."""
    if saved == given:
        return True
    try:
        return key == "lqg_gain" and bool(saved and given) and Path(saved).read_bytes() == Path(given).read_bytes()
    except OSError:
        return False


def main(argv=None) -> int:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", default="ppo")
    if pre.parse_known_args(argv)[0].algo == "shac":  # the gradient trainer has its own options
        from .shac import main as shac_main

        return shac_main(argv)
    parser = argparse.ArgumentParser(
        prog="python -m train", description="Train a semi-active damping policy on CabRide-v0."
    )
    parser.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    parser.add_argument(
        "--algo",
        choices=("ppo", "sac", "shac"),
        default="ppo",
        help="ppo, sac (Stable-Baselines3) or shac (through the simulator's gradients: python -m train --algo shac "
        "--help)",
    )
    parser.add_argument("--out", type=Path, default=None, help="run directory (default runs/<timestamp>)")
    parser.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timesteps", type=int, default=None, help="override the profile's total environment steps")
    parser.add_argument("--num-envs", type=int, default=None, help="override the profile's number of environments")
    parser.add_argument(
        "--duration", type=float, default=None, help="episode length in s (default: the environment's 10 s)"
    )
    parser.add_argument(
        "--history",
        type=int,
        default=None,
        help="previous steps' sensor signals in the observation (CabRide history=; default 0, or the run's with "
        "--resume)",
    )
    parser.add_argument(
        "--observation",
        choices=("sensors", "estimated", "privileged"),
        default=None,
        help="CabRide observation= (default: the profile's; estimated: the sensors and a Kalman filter's state "
        "estimate; privileged: a diagnostic that also sees the simulator's state)",
    )
    parser.add_argument(
        "--action",
        choices=("damping", *RESIDUAL_ACTIONS),
        default=None,
        help="CabRide action= (default: the profile's, lqg_residual: the policy's action is added to the "
        "LQG controller's command; lqg_preview_residual, with preview: to the preview LQ controller's; damping: the "
        "policy commands the dampers)",
    )
    parser.add_argument(
        "--lqg-gain",
        default=None,
        help="with a residual --action: a python -m train.fit_gain file whose fitted gains its controller uses "
        "(default: the profile's)",
    )
    parser.add_argument(
        "--baselines",
        type=Path,
        default=None,
        help="the python -m train.tune_baselines file the imitated teacher's gains and the LQG's design weights "
        "come from, tuned for this model and variant (default the variant's shipped one)",
    )
    parser.add_argument(
        "--residual-scale",
        type=float,
        default=None,
        help="with a residual --action: CabRide residual_scale= (default 1), the residual's gain; 2 lets it reach "
        "every damper command from any base command",
    )
    parser.add_argument(
        "--stroke-penalty",
        type=float,
        default=None,
        help="CabRide stroke_penalty= of the training environment (default: the profile's, else the environment's; "
        "train.evaluate always scores on the environment's default)",
    )
    parser.add_argument(
        "--model",
        default=None,
        help="CabRide model= of the training environment: a preset or a model file (default truck48; train.evaluate "
        "evaluates the policy on it)",
    )
    parser.add_argument(
        "--env",
        default=None,
        help="the CabRide variant to train on: CabRide-v0 (default), CabRideFleet-v0 or CabRidePreview-v0 (its "
        "options under the profile's and the ones given)",
    )
    parser.add_argument("--gamma", type=float, default=None, help="override the profile's discount factor")
    parser.add_argument(
        "--reward-scale",
        choices=("none", "road"),
        default=None,
        help="training reward per episode: as the environment's, or divided by the root of its road's severity "
        "(default: the profile's)",
    )
    parser.add_argument(
        "--init-from",
        type=Path,
        default=None,
        help="start PPO from a run's policy and observation statistics (policy.npz, vecnormalize.npz; e.g. python -m "
        "train --algo shac's) instead of the imitation; the networks and the observation must match",
    )
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="--init-from a run's pickled policy.zip and vecnormalize.pkl where it has no data-only files (a run "
        "of before them): unpickling runs any code a file holds (docs/training.md)",
    )
    parser.add_argument(
        "--no-progress", action="store_true", help="no progress bar (plain lines, as when stderr is not a terminal)"
    )
    args = parser.parse_args(argv)
    compile_cache.enable()
    from .common import (
        fitted_gain_file,
        fitted_weights,
        keep_base_gain,
        resolve_run_gain,
        tuned_lqg_weights,
        variant_files,
    )

    profile = dict(PROFILES[args.profile])
    if args.timesteps is not None:
        profile["timesteps"] = args.timesteps
    if args.num_envs is not None:
        profile["num_envs"] = args.num_envs
    if args.gamma is not None:
        if not 0 < args.gamma <= 1:
            print(f"train: error: --gamma must be in (0, 1], got {args.gamma}", file=sys.stderr)
            return 2
        profile["gamma"] = args.gamma
    if args.reward_scale is not None:
        profile["reward_scale"] = args.reward_scale
    if args.stroke_penalty is not None and not (np.isfinite(args.stroke_penalty) and args.stroke_penalty >= 0):
        print(f"train: error: --stroke-penalty must be finite and >= 0, got {args.stroke_penalty}", file=sys.stderr)
        return 2
    env_given = {
        k: v
        for k, v in (
            ("duration", args.duration),
            ("history", args.history),
            ("observation", args.observation),
            ("action", args.action),
            ("stroke_penalty", args.stroke_penalty),
            ("lqg_gain", args.lqg_gain),
            ("residual_scale", args.residual_scale),
            ("model", args.model),
        )
        if v is not None
    }
    from .common import variant

    try:
        variant_env = variant(args.env) if args.env is not None else {}
    except ValueError as err:
        print(f"train: error: {err}", file=sys.stderr)
        return 2
    if args.env is not None:
        env_given = {**variant_env, **env_given}  # (--resume checks these against the run's, as the others)
    profile["env"] = {**profile.get("env", {}), **env_given}
    if profile["env"].get("action", "damping") not in RESIDUAL_ACTIONS and "lqg_gain" not in env_given:
        profile["env"].pop("lqg_gain", None)  # the profile's gain file belongs to its residual action
    out = args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    if args.resume and not (out / "checkpoint.zip").exists():
        print(f"train: error: --resume: no checkpoint in {out}", file=sys.stderr)
        return 2
    resumed = args.resume and (out / "run.json").exists()  # (its environment is the run's, gain included)
    if profile["env"].get("lqg_gain") == "fitted" and not resumed:  # the variant's (a fleet's: across its trucks)
        try:
            profile["env"]["lqg_gain"] = str(fitted_gain_file(profile["env"]))
        except ValueError as err:  # (another model: no shipped gain for it)
            print(f"train: error: {err}", file=sys.stderr)
            return 2
    if resumed:  # continue what the checkpoint was trained on
        try:
            saved = json.loads((out / "run.json").read_text())
        except json.JSONDecodeError as err:
            print(f"train: error: --resume: {out / 'run.json'}: not valid JSON ({err})", file=sys.stderr)
            return 2
        from envs.core import CabRideConfig

        # the whole environment config (a run.json from before an option existed: that option's default)
        env = {
            **json.loads(json.dumps(dataclasses.asdict(CabRideConfig()))),
            **saved.get("env", saved.get("settings", {}).get("env", {})),
        }
        env = resolve_run_gain(out, env)  # (the run's own copy of its base gain)
        clash = [
            f"--{k.replace('_', '-')} {v} (the run has {env[k]})"
            for k, v in env_given.items()
            if not _same(k, env[k], v)
        ]
        if clash:
            print(
                f"train: error: --resume: {', '.join(clash)}: the checkpoint was trained on the run's environment",
                file=sys.stderr,
            )
            return 2
        profile["env"] = env
        saved_gamma = saved.get("settings", {}).get("gamma")
        if args.gamma is not None and saved_gamma is not None and args.gamma != saved_gamma:
            print(
                f"train: error: --resume: --gamma {args.gamma} (the run has {saved_gamma}): the checkpoint was trained "
                "with the run's",
                file=sys.stderr,
            )
            return 2
        for key, given in (("num_envs", args.num_envs), ("reward_scale", args.reward_scale), ("gamma", args.gamma)):
            if given is None and key in saved.get("settings", {}):
                profile[key] = saved["settings"][key]
    elif profile["env"].get("action") in RESIDUAL_ACTIONS and "lqg_weights" not in profile["env"]:
        gain = profile["env"].get("lqg_gain")
        try:  # the weights the gain file's fit started from (its filter's design), else the LQG's tuned ones
            if gain:
                profile["env"]["lqg_weights"] = fitted_weights(gain)
            else:  # (the variant's tuned file, tuned for this model and variant)
                from envs.cabride import make_config

                tuned = args.baselines or variant_files(bool(profile["env"].get("fleet")))[0]
                profile["env"]["lqg_weights"] = tuned_lqg_weights(tuned, make_config(**profile["env"]))
        except (ValueError, KeyError, TypeError) as err:  # (a file without the weights, another model's)
            print(f"train: error: {'--lqg-gain ' if gain else ''}{err}", file=sys.stderr)
            return 2

    with needs_extra("train", "training needs stable_baselines3"):
        import torch
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.callbacks import BaseCallback
        from stable_baselines3.common.logger import configure

    # more threads spin against the JAX environment on a small CPU (docs/performance.md)
    torch.set_num_threads(1)
    ckpt, ckpt_norm = out / "checkpoint.zip", out / "checkpoint_vecnormalize.pkl"
    try:
        env = make_env(profile, args.seed, ckpt_norm if args.resume else None)
    except (ValueError, TypeError) as err:  # the environment's options (CabRide names the bad one)
        print(f"train: error: {err}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    # the run keeps its own copy of the base gain, run.json naming it relative to the run
    profile["env"] = keep_base_gain(out, profile["env"])
    if args.resume:
        algo = (PPO if args.algo == "ppo" else SAC).load(str(ckpt), env=env, device="cpu")
    else:
        algo = make_algo(args.algo, env, profile, args.seed, out)
        if args.init_from is not None:
            try:
                init_from(algo, env, args.init_from, args.trust_pickle)
            except ValueError as err:
                print(f"train: error: --init-from {args.init_from}: {err}", file=sys.stderr)
                return 2
        elif profile.get("imitate") and args.algo == "ppo":
            try:
                imitate(
                    algo,
                    env,
                    profile["imitate"],
                    profile["imitate_episodes"],
                    profile["gamma"],
                    log=lambda m: print(m, file=sys.stderr),
                    baselines=args.baselines,
                )
            except ValueError as err:  # (a tuned file of another model or variant)
                print(f"train: error: {err}", file=sys.stderr)
                return 2
    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    algo.set_logger(configure(str(out), formats))
    run = {
        "profile": args.profile,
        "algo": args.algo,
        "seed": args.seed,
        "settings": profile,
        "env": {
            **dataclasses.asdict(env.get_attr("config")[0]),
            **{k: v for k, v in profile["env"].items() if k == "lqg_gain"},  # (the run's copy)
        },
    }
    (out / "run.json").write_text(json.dumps(run, indent=2, default=list) + "\n")

    def save_checkpoint():
        atomic_save(lambda p: algo.save(str(p)), ckpt)
        atomic_save(lambda p: env.save(str(p)), ckpt_norm)

    class Checkpoints(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = algo.num_timesteps + CHECKPOINT_EVERY

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                save_checkpoint()
                self.next += CHECKPOINT_EVERY
            return True

    bar = not args.no_progress and sys.stderr.isatty()
    lines = PlainProgress(args.algo, profile["timesteps"], "steps")
    validation = Validation(out, env.get_attr("config")[0], profile, algo.num_timesteps if args.resume else None)

    class Validate(BaseCallback):  # the validation roads' cost, as train.shac logs it, for the curves
        def __init__(self):
            super().__init__()
            self.next = (algo.num_timesteps // validation.every + 1) * validation.every

        def _on_training_start(self) -> None:
            if algo.num_timesteps == 0:
                validation(algo, env, 0)

        def _on_rollout_end(self) -> None:
            if self.num_timesteps >= self.next:
                validation(algo, env, self.num_timesteps)
                self.next += validation.every

        def _on_step(self) -> bool:
            return True

    class Lines(BaseCallback):  # progress for a log file, where SB3's bar shows nothing until the end
        def _on_step(self) -> bool:
            lines(self.num_timesteps)
            return True

    remaining = max(0, profile["timesteps"] - algo.num_timesteps)
    t0 = time.perf_counter()
    try:
        algo.learn(
            total_timesteps=remaining,
            callback=[Checkpoints(), Validate()] + ([] if bar else [Lines()]),
            progress_bar=bar,
            reset_num_timesteps=not args.resume,
        )
    except KeyboardInterrupt:
        save_checkpoint()
        print(
            f"\ninterrupted at {algo.num_timesteps} steps: checkpoint saved in {out} (continue with --resume)",
            file=sys.stderr,
        )
        return 130
    save_checkpoint()
    validation(algo, env, algo.num_timesteps)  # (the last policy competes too)
    # the saved policy is the best on the validation roads (one save rule with train.shac)
    for kept, name in zip(policy_files.files(out / "best.zip"), policy_files.files(out / "policy.zip")):
        if kept.exists():  # (a run resumed from before the data-only files may have only the pickled best)
            data = kept.read_bytes()
            atomic_save(lambda p, data=data: p.write_bytes(data), name)
    minutes = (time.perf_counter() - t0) / 60
    print(
        f"trained {algo.num_timesteps} steps in {minutes:.1f} min; best validation cost {validation.best:.4f} "
        f"(step {validation.best_steps}); policy: {out / 'policy.zip'}"
    )
    run.update(train_minutes=minutes, best_cost=validation.best, best_steps=validation.best_steps)
    (out / "run.json").write_text(json.dumps(run, indent=2, default=list) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
