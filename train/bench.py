"""The whole benchmark, every row side by side in one process: ``python -m train.bench [--quick]
[--json] [--out FILE] [--only GROUPS]``: the library's rows (:mod:`bench.library`: assembly,
simulation, gradient, float64), the environments' (:mod:`envs.bench`) and training's (``learn``
below), with the targets of all. Rows and columns are described in :mod:`bench.library`.

- ``learn/ppo``: environment steps per second of ``python -m train``'s quick profile learning
  (Stable-Baselines3 PPO: its rollouts through the SB3 adapter and its five epochs of updates),
  timed over whole rollout-and-update rounds after a first one (compilation);
- ``learn/shac``: the same for ``python -m train --algo shac``'s quick profile (its iterations:
  the window's forward and backward pass, the critic's regression, and its validation episodes at
  the profile's rate), against ``learn/ppo``; at N = 128 (the profile's trucks per window) and
  512 (``--num-envs 512``). Full mode only (the quick mode leaves them out)."""

from __future__ import annotations

import time

from bench import library, runner
from bench.timing import Row, Settings, slowdown, target_rows
from envs import bench as env_bench
from vehjax.extras import needs_extra


def bench_learn(s: Settings) -> list[Row]:
    if s.quick:  # (it trains: minutes of compiling and learning, not for the quick mode's tests)
        return []
    import jax

    with needs_extra("train", "the training benchmark needs torch"):
        import torch

    from . import shac
    from .common import LQG_FITTED, fitted_weights
    from .ppo import PROFILES, make_algo, make_env

    torch.set_num_threads(1)  # as python -m train sets it
    profile = dict(PROFILES["quick"])
    profile["env"] = {**profile["env"], "lqg_gain": str(LQG_FITTED), "lqg_weights": fitted_weights(LQG_FITTED)}
    env = make_env(profile, 0)
    algo = make_algo("ppo", env, profile, 0, None)
    per_round = profile["n_steps"] * profile["num_envs"]
    rounds = 4
    algo.learn(per_round)  # compiles the environment's step and reset
    t0 = time.perf_counter()
    algo.learn(rounds * per_round, reset_num_timesteps=False)
    ppo = Row("learn/ppo", profile["num_envs"], (time.perf_counter() - t0) / rounds, per_round, note="SB3 PPO, quick")
    env.close()
    from envs.cabride import make_config

    rows, quick = [ppo], shac.PROFILES["quick"]["num_envs"]
    for n in (quick, 4 * quick):  # the quick profile's trucks per window, and four times as many
        settings, env_kwargs = shac.settings_from(shac.parse(["--num-envs", str(n)]))
        trainer = shac.Trainer(make_config(**env_kwargs), settings)
        ts, stats = trainer.init(0)
        ts, m = trainer.step(ts, stats)
        trainer.validate(ts.actor, stats)  # compiled
        iterations = settings["eval_every"] * 2
        t0 = time.perf_counter()
        for i in range(iterations):
            ts, m = trainer.step(ts, stats)
            if (i + 1) % settings["eval_every"] == 0:
                trainer.validate(ts.actor, stats)
        jax.block_until_ready(m)
        seconds = (time.perf_counter() - t0) / iterations
        note = "train.shac, quick" + ("" if n == quick else f", --num-envs {n}")
        rows.append(Row("learn/shac", n, seconds, n * trainer.horizon, vs=f"learn/ppo@{ppo.n}", note=note))
    return rows


GROUPS = {**library.GROUPS, **env_bench.GROUPS, "learn": bench_learn}


def targets(result: dict) -> list[dict]:
    slower = slowdown(result)
    learn = [("learning: train.shac >= 5x PPO's environment steps/s", slower("learn/ppo@64", "learn/shac@128"))]
    return (
        library.targets(result)
        + env_bench.targets(result)
        + target_rows([(t, x, lambda x: x >= 5.0, None) for t, x in learn])
    )


def main(argv=None) -> int:
    return runner.main(
        argv, prog="python -m train.bench", groups=GROUPS, checks=targets, description=__doc__.split("\n\n")[0]
    )


if __name__ == "__main__":
    raise SystemExit(main())
