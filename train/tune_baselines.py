"""Tune the classic controllers on CabRide training roads by one batched search each.

    python -m train.tune_baselines [--out train/tuned_baselines.json] [--roads 12] [--grid 16]

Passive damping c, the skyhook gain c_sky, the groundhook gain c_gnd and the hybrid (c_sky,
c_gnd, alpha) are searched on a log grid over each damper's range (the same value on every damper),
every (grid point, road) episode in ONE jitted, vmapped call per controller; the clipped-optimal
LQG's cost weights (stroke_weight, force_weight: :func:`envs.core.design_lqg`) on a log grid, one
design per point (and, as ``teacher_gains``, the weights that maximise the road-scaled reward
``python -m train`` trains on: its imitation teacher). The score is the mean
episode reward (what a learned policy maximises: comfort and the bump-stop penalty). Training
roads use seeds ≥ 10_000 (evaluation seeds are 1000–1999). The file written is what
``python -m train.evaluate`` reads: the tuned baselines are what a learned policy has to beat.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import core
from envs.cabride import EpisodeSampler, make_config
from envs.policies import lqg_action, lqg_params, policy_action
from vehjax import control

DEFAULT_OUT = Path(__file__).with_name("tuned_baselines.json")
TRAIN_SEED_BASE = 10_000


def training_roads(config: core.CabRideConfig, n_roads: int, seed_base: int = TRAIN_SEED_BASE):
    """``n_roads`` episodes (key, gd0, speed) cycling through the classes, speeds spread over the range."""
    sampler = EpisodeSampler(config)
    classes = itertools.cycle(config.road_classes)
    speeds = np.linspace(*config.speed_range, n_roads)
    draws = [
        sampler.draw(
            np.random.default_rng(0), {"road_class": next(classes), "speed": float(s), "road_seed": seed_base + i}
        )
        for i, s in enumerate(speeds)
    ]
    keys = jnp.asarray(np.stack([d[0] for d in draws]))
    return (
        keys,
        jnp.asarray([d[1] for d in draws], jnp.float32),
        jnp.asarray([d[2] for d in draws], jnp.float32),
        [d[3] for d in draws],
    )


def episode_score(spec, params, act, cstate, key, gd0, speed):
    """Pure: (mean reward per step, seat Wk-weighted r.m.s., mean reward per step / the root of the
    road's severity: the training reward of ``python -m train``'s ``--reward-scale road``) of one
    episode under a controller ``act(obs, cstate) -> (action, cstate)`` from controller state ``cstate``."""
    obs, state = core.reset(spec, params, key, gd0, speed)

    def body(carry, _):
        obs, state, cstate = carry
        action, cstate = act(obs, cstate)
        obs, state, reward, _, info = core.step(spec, params, state, action)
        return (obs, state, cstate), reward

    (_, state, _), rewards = jax.lax.scan(body, (obs, state, cstate), None, length=spec.config.n_steps)
    scaled = rewards.mean() / jnp.sqrt(jnp.maximum(core.road_severity(state.road, spec.config.dt), 1e-12))
    return rewards.mean(), jnp.sqrt(state.sum_aw2 / spec.config.n_steps), scaled


def _scores(spec, params, name, gains, roads):
    """Scores (n_grid,) of a stack of gains averaged over the roads (:func:`episode_score`'s three), in one vmapped call."""
    keys, gd0, speed, _ = roads
    if name == "lqg":
        act = lambda g: (lambda obs, cs: lqg_action(spec, params, g, obs, cs), control.lqg().init(g, spec.n_dampers))  # noqa: E731
    else:
        act = lambda g: (lambda obs, cs: (policy_action(spec, params, name, g, obs), cs), ())  # noqa: E731

    def one(g):
        r, rms, scaled = jax.vmap(lambda k, d, s: episode_score(spec, params, *act(g), k, d, s))(keys, gd0, speed)
        return r.mean(), rms.mean(), scaled.mean()

    return jax.jit(jax.vmap(one))(gains)


def grid_search(spec, params, name, grid: dict, roads):
    """Scores (n_grid,) of every grid point averaged over the roads, in one vmapped call (for
    ``lqg``: one design per point, its arrays stacked)."""
    n = spec.n_dampers
    if name == "lqg":
        designs = [
            lqg_params(spec, params, {k: v[i] for k, v in grid.items()}) for i in range(len(next(iter(grid.values()))))
        ]
        gains = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *designs)
    else:
        gains = {k: jnp.broadcast_to(jnp.asarray(v, jnp.float32)[:, None], (len(v), n)) for k, v in grid.items()}
    return _scores(spec, params, name, gains, roads)


def grids(params, n: int) -> dict:
    lo, hi = float(np.min(params.sys.c_min)), float(np.max(params.sys.c_max))
    c = np.geomspace(lo, hi, n)
    gain = np.geomspace(lo, 8 * hi, n)
    h = max(3, n // 3)
    hyb = list(itertools.product(np.geomspace(lo, 8 * hi, h), np.geomspace(lo, 8 * hi, h), [0.25, 0.5, 0.75]))
    lqg_w = np.geomspace(0.03, 3.0, max(3, n // 2))  # each of (stroke_weight, force_weight)
    return {
        "passive": {"c": c},
        "skyhook": {"c_sky": gain},
        "groundhook": {"c_gnd": gain},
        "hybrid": {
            "c_sky": np.array([x[0] for x in hyb]),
            "c_gnd": np.array([x[1] for x in hyb]),
            "alpha": np.array([x[2] for x in hyb]),
        },
        "lqg": {"stroke_weight": np.repeat(lqg_w, len(lqg_w)), "force_weight": np.tile(lqg_w, len(lqg_w))},
    }


def tune(config: core.CabRideConfig, n_roads: int = 12, n_grid: int = 16, log=print) -> dict:
    spec, params = core.make(config)
    roads = training_roads(config, n_roads)
    result = {
        "config": {
            "model": config.model,
            "road_classes": list(config.road_classes),
            "speed_range": list(config.speed_range),
            "duration": config.duration,
            "damper_lag": config.damper_lag,
            "stroke_limit": config.stroke_limit,
        },
        "training_roads": roads[3],
        "score": "mean reward per step",
        "controllers": {},
    }
    for name, grid in grids(params, n_grid).items():
        t0 = time.perf_counter()
        reward, rms, scaled = (np.asarray(a) for a in grid_search(spec, params, name, grid, roads))
        best = int(np.argmax(reward))
        gains = {k: float(v[best]) for k, v in grid.items()}
        result["controllers"][name] = {
            "gains": gains,
            "mean_reward": float(reward[best]),
            "weighted_rms": float(rms[best]),
            "grid_points": len(reward),
        }
        log(
            f"{name:<11} best {gains} mean reward {reward[best]:.4f}, seat Wk rms {rms[best]:.4f} m/s² "
            f"({len(reward)} points x {n_roads} roads, {time.perf_counter() - t0:.1f} s)"
        )
        if name == "lqg":  # the imitation teacher of python -m train: tuned for the road-scaled reward it trains on
            t = int(np.argmax(scaled))
            result["controllers"][name]["teacher_gains"] = {k: float(v[t]) for k, v in grid.items()}
            log(
                f"{'':<11} teacher (road-scaled reward) {result['controllers'][name]['teacher_gains']}, seat Wk rms {rms[t]:.4f} m/s²"
            )
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.tune_baselines", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"JSON file to write (default {DEFAULT_OUT})")
    parser.add_argument("--roads", type=int, default=12, help="training roads per grid point (default 12)")
    parser.add_argument("--grid", type=int, default=16, help="grid points per gain (default 16)")
    parser.add_argument("--model", default="truck48", help="preset or TOML model (default truck48)")
    args = parser.parse_args(argv)
    try:
        config = make_config(model=args.model)
        result = tune(config, args.roads, args.grid)
    except (ValueError, OSError) as err:
        print(f"tune_baselines: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    tmp = args.out.with_name(f".{args.out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n")
    tmp.replace(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
