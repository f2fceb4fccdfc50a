"""``python -m train``: Stable-Baselines3 PPO (``--algo sac``: SAC) on CabRide-v0, top to bottom.

    python -m train [--profile quick|full] [--algo ppo|sac] [--out DIR] [--resume] [--seed 0]

:func:`main` reads top to bottom: the options resolved (:func:`train.settings.resolve`: the
profile, the environment, resume) → the batched environment (:func:`make_env`: the SB3 adapter,
VecMonitor, the road-scaled training reward of :func:`envs.core.episode_road_scale`,
VecNormalize) → the algorithm (:func:`start`: new, with the imitation warm start or a run's policy,
or the checkpoint's) → :func:`learn`, with checkpoints and validation → the best policy.
Everything a run writes lies in ``--out`` (default ``runs/<timestamp>``): ``policy.zip`` and
``vecnormalize.pkl`` (the policy best on the validation roads, checked as training goes and at
its end, and its observation statistics: the save rule of both trainers, :class:`Validation`),
the same as data-only ``policy.npz`` and ``vecnormalize.npz`` (:mod:`train.policy_files`: what
``train.evaluate`` and ``--init-from`` read), ``best.*`` and ``best_vecnormalize.*`` (keeping it
as training goes, ``best.json`` its score and step), ``checkpoint.zip`` /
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
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from vehjax import compile_cache
from vehjax.extras import needs_extra

from . import policy_files
from .common import RESIDUAL_ACTIONS, PlainProgress, atomic_save, keep_base_gain
from .networks import OBS_CLIP
from .settings import Algorithm, PpoSettings, Run, resolve, run_record, write_record

_QUICK = PpoSettings(
    # minutes on a 2-core CPU: see the README for the measured time and result
    # both: a residual on the LQG whose gain python -m train.fit_gain fitted (train/lqg_fitted.json)
    timesteps=4_000_000,
    num_envs=64,
    n_steps=128,
    batch_size=1024,
    n_epochs=5,
    learning_rate=1e-4,
    gamma=0.98,
    gae_lambda=0.95,
    net=(64, 64),
    log_std_init=-2.5,
    imitate="lqg",
    imitate_episodes=2,
    reward_scale="road",
    env={"observation": "estimated", "action": "lqg_residual", "lqg_gain": "fitted"},
)
PROFILES = {
    "quick": _QUICK,
    # the quick one at 7.5 times the steps, four times the environments and batch, a wider net
    "full": _QUICK.replace(timesteps=30_000_000, num_envs=256, batch_size=4096, net=(128, 128)),
}
CHECKPOINT_EVERY = 500_000  # environment steps
CHECKPOINT, CHECKPOINT_NORM = "checkpoint.zip", "checkpoint_vecnormalize.pkl"
ALGORITHM = Algorithm(
    "ppo",
    PROFILES,
    CHECKPOINT,
    from_run=("num_envs", "reward_scale", "gamma"),  # (the steps: the profile's or --timesteps, to go on further)
    fixed=("gamma",),
    run_identity=False,
)
ENV_OPTIONS = (
    "duration",
    "history",
    "observation",
    "action",
    "stroke_penalty",
    "lqg_gain",
    "residual_scale",
    "model",
    "road",
)


# --- the pieces: the environment, the algorithm, its warm start ----------------------------------


def _road_scaled_reward_class():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    from envs.core import episode_road_scale

    class RoadScaledReward(VecEnvWrapper):
        """Training reward = CabRide reward / :func:`envs.core.episode_road_scale` of the episode's road (the
        per-step form of :func:`envs.core.episode_cost`, the training objective; VecNormalize
        rescales anyway). Logged episode rewards (VecMonitor, below this wrapper) stay the
        environment's."""

        def __init__(self, venv):
            super().__init__(venv)
            self.base = venv.unwrapped
            self.scale = np.ones(venv.num_envs)

        def _scales(self):
            v = self.base.venv
            # on the device, one number per episode back: a host view of the road would also block
            # the next step's donation of the state
            return np.asarray(episode_road_scale(v.state.road, v.config.n_steps, v.config.dt))

        def reset(self):
            obs = self.venv.reset()
            self.scale = self._scales()
            return obs

        def step_wait(self):
            obs, reward, done, infos = self.venv.step_wait()
            reward = reward / self.scale  # the ended episodes' rewards: their own roads' scale
            if done.any():
                self.scale = np.where(done, self._scales(), self.scale)  # the new episodes' roads
            return obs, reward.astype(np.float32), done, infos

    return RoadScaledReward


def make_env(profile: PpoSettings | Mapping, seed: int, norm_path: Path | None = None):
    """The training environment of the settings ``profile``: ``num_envs`` CabRide environments of
    its ``env`` batched in the SB3 adapter, VecMonitor, the road-scaled reward (``reward_scale="road"``)
    and VecNormalize (``norm_path``'s statistics where that file exists), seeded with ``seed``."""
    with needs_extra("train", "PPO and SAC training needs stable_baselines3"):
        from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from envs.sb3 import CabRideVecEnv

    profile = PpoSettings.of(profile)
    trucks = {} if profile.trucks_per_batch is None else {"trucks_per_batch": profile.trucks_per_batch}
    venv = VecMonitor(CabRideVecEnv(num_envs=profile.num_envs, **profile.env, **trucks))
    if profile.reward_scale == "road":
        venv = _road_scaled_reward_class()(venv)
    venv.seed(seed)
    if norm_path is not None and norm_path.exists():
        return VecNormalize.load(str(norm_path), venv)
    return VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=OBS_CLIP, gamma=profile.gamma)


def make_algo(name: str, env, profile: PpoSettings | Mapping, seed: int, out: Path | None):
    """A new SB3 ``PPO`` (``name="ppo"``) or ``SAC`` of the settings ``profile`` on ``env``."""
    from stable_baselines3 import PPO, SAC

    profile = PpoSettings.of(profile)

    policy_kwargs = dict(net_arch=list(profile.net))
    if name == "ppo":
        policy_kwargs["log_std_init"] = profile.log_std_init
        batch = min(profile.batch_size, profile.n_steps * profile.num_envs)
        return PPO(
            "MlpPolicy",
            env,
            n_steps=profile.n_steps,
            batch_size=batch,
            n_epochs=profile.n_epochs,
            learning_rate=profile.learning_rate,
            gamma=profile.gamma,
            gae_lambda=profile.gae_lambda,
            policy_kwargs=policy_kwargs,
            seed=seed,
            device="cpu",
            verbose=0,
        )
    return SAC(
        "MlpPolicy",
        env,
        learning_rate=profile.learning_rate,
        gamma=profile.gamma,
        batch_size=256,
        train_freq=1,
        gradient_steps=1,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
        verbose=0,
    )


def imitate(algo, env, teacher: str, episodes: int, gamma: float, log=print, baselines=None) -> None:
    """Warm start: behaviour-clone the tuned ``teacher`` controller (the variant's tuned file,
    ``train/tuned_baselines.json`` or the fleet's, or ``baselines``: tuned for this model and variant) into the
    policy's mean action and fit the value function to the teacher's discounted returns, on
    ``episodes`` episodes of every environment. PPO then improves on the teacher."""
    import torch

    from envs.policies import LqgPolicy, ReferencePolicy, lqg_params

    from .common import RESIDUAL_ACTIONS, tuned_controllers, variant_files

    base = env.unwrapped  # the CabRide SB3 adapter under VecMonitor, the reward scaling and VecNormalize
    residual = base.config.action in RESIDUAL_ACTIONS
    if residual and teacher != "lqg":
        raise ValueError(
            f"action={base.config.action!r} imitates the LQG it adds to (imitate='lqg'), got imitate={teacher!r}"
        )
    if not residual:  # the teacher's gains: the variant's tuned file, tuned on the score for this model
        path = baselines or variant_files(bool(base.config.fleet))[0]
        gains = tuned_controllers(path, base.config)[teacher]["gains"]
    if residual:  # the environment adds the LQG command: the teacher's residual is zero (this fits the value function)
        policy = lambda obs: np.zeros((obs.shape[0], base.venv.core_spec.n_dampers), np.float32)  # noqa: E731
    elif teacher == "lqg":  # its Kalman filter has a state: one per environment, reset with the episodes
        spec, params = base.venv.core_spec, base.venv.params
        lqg = LqgPolicy(spec, params, lqg_params(spec, params, gains))
        policy = lambda obs: lqg(obs)  # noqa: E731
    else:
        reference = ReferencePolicy(teacher, base.venv, gains)
        policy = lambda obs: reference.predict(obs)[0]  # noqa: E731
    n_steps = base.config.n_steps
    obs = env.reset()
    observations, actions, rewards = [], [], []
    for t in range(episodes * n_steps):
        if teacher == "lqg" and not residual and t % n_steps == 0:  # the episodes start together
            lqg.reset(env.num_envs)
        a = policy(env.get_original_obs())
        observations.append(obs)
        actions.append(a)
        obs, r, done, _ = env.step(a)
        rewards.append(r)
    rewards = np.array(rewards)  # (T, N), normalised by VecNormalize
    returns = np.zeros_like(rewards)
    acc = np.zeros(rewards.shape[1])
    for t in range(len(rewards) - 1, -1, -1):  # episodes end together: reset the sum at each boundary
        acc = rewards[t] + gamma * acc * (0.0 if (t + 1) % n_steps == 0 else 1.0)
        returns[t] = acc
    X = torch.as_tensor(np.concatenate(observations), dtype=torch.float32)
    A = torch.as_tensor(np.concatenate(actions), dtype=torch.float32)
    R = torch.as_tensor(returns.reshape(-1), dtype=torch.float32)
    loss = _fit(algo.policy, X, A, R)
    what = "warm start: a zero residual on the LQG and its value function" if residual else f"imitated {teacher}"
    log(f"{what}, on {len(X)} samples: final loss {loss.item():.4f}")


def _fit(pol, X, A, R):
    """30 epochs of Adam (minibatches of 2048) on the SB3 policy ``pol``'s mean action to the actions
    ``A`` and its value to the returns ``R`` of the observations ``X``; the last minibatch's loss."""
    with needs_extra("train", "PPO's warm start needs torch"):
        import torch

    optim = torch.optim.Adam([p for n, p in pol.named_parameters() if n != "log_std"], lr=1e-3)
    for _ in range(30):
        perm = torch.randperm(len(X))
        for i in range(0, len(X), 2048):
            idx = perm[i : i + 2048]
            features = pol.extract_features(X[idx], pol.pi_features_extractor)
            latent_pi, latent_vf = pol.mlp_extractor(features)
            loss = ((pol.action_net(latent_pi) - A[idx]) ** 2).mean() + 0.5 * (
                (pol.value_net(latent_vf).squeeze(-1) - R[idx]) ** 2
            ).mean()
            optim.zero_grad()
            loss.backward()
            optim.step()
    return loss


# --- the save rule: validation --------------------------------------------------------------------


class Validation:
    """``validation.csv`` (``env_steps, wall_s, val_cost``): the deterministic policy's mean
    training objective on the validation roads (:func:`train.common.validation_cost`, the first
    :data:`train.common.VALIDATION_ROADS`, as SHAC's quick profile), every ``timesteps /
    VALIDATIONS`` steps and at the end; ``wall_s`` counts from the run's start (a resumed run
    continues the file's clock). The save rule of both trainers: the best policy so far on these
    roads is kept (``best.zip``, ``best_vecnormalize.pkl`` and their data-only ``.npz``,
    atomically) and is the run's ``policy.zip``, as ``train.shac`` saves its best-on-validation actor."""

    VALIDATIONS = 20

    def __init__(self, out: Path, config, settings: PpoSettings, resume_at: int | None = None):
        from envs import core

        from .common import VALIDATION_ROADS, VALIDATION_SEEDS, roads_by_seed

        self.out, self.path = out, out / "validation.csv"
        self.every = max(1, int(settings.timesteps) // self.VALIDATIONS)
        _, self.spec, self.params = core.make_cached(config)
        self.roads = roads_by_seed(config, VALIDATION_SEEDS[:VALIDATION_ROADS])
        self.best, self.best_steps, self.last_steps = None, None, None
        rows = self._rows(resume_at) if resume_at is not None and self.path.exists() else []
        self.path.write_text("env_steps,wall_s,val_cost\n" + "".join(f"{a},{b:.2f},{c:.6g}\n" for a, b, c in rows))
        self.offset = rows[-1][1] if rows else 0.0
        self.last_steps = rows[-1][0] if rows else None
        kept = out / "best.json"
        if rows and kept.exists() and (out / "best.zip").exists():
            best = json.loads(kept.read_text())
            if best["steps"] <= resume_at:  # (else a policy of the stretch after the checkpoint: not this run's now)
                self.best, self.best_steps = best["cost"], best["steps"]
        self.t0 = time.perf_counter()

    def _rows(self, resume_at: int) -> list[tuple[int, float, float]]:
        """The file's rows up to the checkpoint's steps (a resumed run's)."""
        rows = []
        for line in self.path.read_text().splitlines()[1:]:
            try:
                steps, wall, cost = int(line.split(",")[0]), float(line.split(",")[1]), float(line.split(",")[2])
            except (ValueError, IndexError):  # (a line cut short by a crash)
                continue
            if steps <= resume_at:
                rows.append((steps, wall, cost))
        return rows

    def __call__(self, algo, env, steps: int) -> None:
        from .common import validation_cost
        from .networks import from_sb3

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


# --- the command ------------------------------------------------------------------------------------


def parse(argv=None) -> argparse.Namespace:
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
        "--trucks-per-batch",
        type=int,
        default=None,
        help="on a fleet, the distinct trucks among the environments (a divisor of --num-envs; default the largest "
        "up to 256)",
    )
    _environment_options(parser)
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
    return parser.parse_args(argv)


def _environment_options(parser: argparse.ArgumentParser) -> None:
    """The options of the training environment (:data:`ENV_OPTIONS`, ``--baselines`` and ``--env``)."""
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
        "--road",
        default=None,
        help="CabRide road= of the training environment: a road spec (envs.core's road protocol: iso8608, the "
        "default; measured('f.csv'); bump(...), pothole(...), step(...) on either; docs/environments.md)",
    )
    parser.add_argument(
        "--env",
        default=None,
        help="the CabRide variant to train on: CabRide-v0 (default), CabRideFleet-v0 or CabRidePreview-v0 (its "
        "options under the profile's and the ones given)",
    )


def resolved(args: argparse.Namespace) -> Run:
    """The run the options describe (:func:`train.settings.resolve`); ValueError, one line, for a bad one."""
    if args.gamma is not None and not 0 < args.gamma <= 1:
        raise ValueError(f"--gamma must be in (0, 1], got {args.gamma}")
    if args.stroke_penalty is not None and not (np.isfinite(args.stroke_penalty) and args.stroke_penalty >= 0):
        raise ValueError(f"--stroke-penalty must be finite and >= 0, got {args.stroke_penalty}")
    given = lambda names: {k: getattr(args, k) for k in names if getattr(args, k) is not None}  # noqa: E731
    return resolve(
        ALGORITHM,
        profile=args.profile,
        out=args.out,
        resume=args.resume,
        seed=args.seed,
        env_id=args.env,
        env_options=given(ENV_OPTIONS),
        options=given(("timesteps", "num_envs", "gamma", "reward_scale", "trucks_per_batch")),
        baselines=args.baselines,
    )


def start(args: argparse.Namespace, run: Run, env):
    """The algorithm to train: the checkpoint's (``--resume``), else a new one started from
    ``--init-from``'s policy or, for PPO, by the profile's imitation; ValueError where its start does not fit."""
    with needs_extra("train", "training needs stable_baselines3"):
        from stable_baselines3 import PPO, SAC

    settings = run.settings
    if run.resume:
        return (PPO if args.algo == "ppo" else SAC).load(str(run.out / CHECKPOINT), env=env, device="cpu")
    algo = make_algo(args.algo, env, settings, run.seed, run.out)
    if args.init_from is not None:
        try:
            init_from(algo, env, args.init_from, args.trust_pickle)
        except ValueError as err:
            raise ValueError(f"--init-from {args.init_from}: {err}") from None
    elif settings.imitate and args.algo == "ppo":
        log = lambda m: print(m, file=sys.stderr)  # noqa: E731
        imitate(
            algo, env, settings.imitate, settings.imitate_episodes, settings.gamma, log=log, baselines=args.baselines
        )
    return algo


def save_checkpoint(algo, env, out: Path) -> None:
    atomic_save(lambda p: algo.save(str(p)), out / CHECKPOINT)
    atomic_save(lambda p: env.save(str(p)), out / CHECKPOINT_NORM)


def callbacks(algo, env, out: Path, validation: Validation, lines: PlainProgress | None) -> list:
    """SB3 callbacks: checkpoints every :data:`CHECKPOINT_EVERY` steps, ``validation`` at the start
    (a new run) and every ``validation.every`` steps (after a rollout), and ``lines`` of progress
    (None: SB3's progress bar shows it)."""
    with needs_extra("train", "training needs stable_baselines3"):
        from stable_baselines3.common.callbacks import BaseCallback

    class Checkpoints(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = algo.num_timesteps + CHECKPOINT_EVERY

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                save_checkpoint(algo, env, out)
                self.next += CHECKPOINT_EVERY
            return True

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

    return [Checkpoints(), Validate()] + ([] if lines is None else [Lines()])


def learn(algo, env, run: Run, record: dict, bar: bool) -> int:
    """Train ``algo`` to the settings' steps with checkpoints and validation, then keep the best
    policy on the validation roads as ``policy.*`` and its cost in run.json (``record``); 130 on Ctrl-C
    (a checkpoint saved)."""
    out, timesteps = run.out, run.settings.timesteps
    lines = None if bar else PlainProgress(record["algo"], timesteps, "steps")
    validation = Validation(out, env.get_attr("config")[0], run.settings, algo.num_timesteps if run.resume else None)
    t0 = time.perf_counter()
    try:
        algo.learn(
            total_timesteps=max(0, timesteps - algo.num_timesteps),
            callback=callbacks(algo, env, out, validation, lines),
            progress_bar=bar,
            reset_num_timesteps=not run.resume,
        )
    except KeyboardInterrupt:
        save_checkpoint(algo, env, out)
        print(
            f"\ninterrupted at {algo.num_timesteps} steps: checkpoint saved in {out} (continue with --resume)",
            file=sys.stderr,
        )
        return 130
    save_checkpoint(algo, env, out)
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
    record.update(train_minutes=minutes, best_cost=validation.best, best_steps=validation.best_steps)
    write_record(out, record)
    return 0


def _error(err: Exception) -> int:
    print(f"train: error: {err}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    """``python -m train [--algo ppo|sac]`` (the module docstring): 0 when trained, 2 and one line
    on stderr for options that do not resolve, 130 on Ctrl-C."""
    args = parse(argv)
    compile_cache.enable()
    try:
        run = resolved(args)
    except ValueError as err:
        return _error(err)
    with needs_extra("train", "training needs stable_baselines3"):
        import torch
        from stable_baselines3.common.logger import configure

    torch.set_num_threads(1)  # more threads spin against the JAX environment on a small CPU (docs/performance.md)
    try:
        env = make_env(run.settings, run.seed, run.out / CHECKPOINT_NORM if run.resume else None)
    except (ValueError, TypeError) as err:  # the environment's options (CabRide names the bad one)
        return _error(err)
    run.out.mkdir(parents=True, exist_ok=True)
    # the run keeps its own copy of the base gain, run.json naming it relative to the run
    run = dataclasses.replace(run, settings=run.settings.replace(env=keep_base_gain(run.out, run.settings.env)))
    try:
        algo = start(args, run, env)
    except ValueError as err:  # (a start that does not fit; a tuned file of another model or variant)
        return _error(err)
    formats = ["csv"]
    try:
        import tensorboard  # noqa: F401

        formats.append("tensorboard")
    except ImportError:
        pass
    algo.set_logger(configure(str(run.out), formats))
    record = {"profile": run.profile, "algo": args.algo, "seed": run.seed, "settings": run.settings.record()}
    record["env"] = run_record(env.get_attr("config")[0], run.settings.env)
    write_record(run.out, record)
    return learn(algo, env, run, record, bar=not args.no_progress and sys.stderr.isatty())
