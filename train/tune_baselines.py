"""Tune the classic controllers on CabRide training roads by one batched search each.

    python -m train.tune_baselines [--out runs/tuned_baselines.json] [--roads 12] [--grid 16]

Passive damping c, the skyhook gain c_sky, the groundhook gain c_gnd and the hybrid (c_sky,
c_gnd, alpha) are searched on a log grid over each damper's range (the same value on every damper),
every (grid point, road) episode in ONE jitted, vmapped call per controller; the clipped-optimal
LQG's cost weights (stroke_weight, force_weight: :func:`envs.core.design_lqg`) on a log grid, one
design per point (and, as ``teacher_gains``, the weights that maximise the road-scaled reward
``python -m train`` trains on: its imitation teacher). The score is the mean
episode reward (what a learned policy maximises: comfort and the bump-stop penalty). The roads
are the tuning set of :mod:`train.common` (seeds from 10 000, disjoint from the evaluation's). The
file shipped, ``train/tuned_baselines.json`` (``--out`` that file remakes it; the default writes
beside the runs, over no tracked file), is what ``python -m train.evaluate`` reads unless
``--baselines FILE``: the tuned baselines are what a learned policy has to beat.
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

from envs import core, policies
from envs.cabride import make_config
from vehjax import compile_cache

from .common import ENV_OPTIONS, TUNED_BASELINES, TUNING_SEEDS, Roads, atomic_save, episodes, roads_spread, variant


def episode_scores(spec, params, policy, policy_params, policy_state, roads: Roads):
    """Pure: per road, (mean reward per step, seat Wk-weighted r.m.s., minus the training
    objective :func:`envs.core.episode_cost`: the road-scaled reward ``python -m train`` trains on,
    the time in contact summed over the model's bump stops (s)) of one episode under ``policy``."""
    r = episodes(
        spec, params, policy, policy_params, policy_state, roads.keys, roads.gd0, roads.speed, trucks=roads.trucks
    )
    dt = spec.config.dt
    rms = jnp.sqrt(r.state.sum_aw2 / spec.config.n_steps)
    contact = jnp.sum(r.state.contact_steps, axis=-1) * dt
    return r.rewards.mean(axis=-1), rms, -core.episode_cost(r.rewards, r.state.road, dt), contact


def grid_search(spec, params, name, grid: dict, roads: Roads):
    """Scores (n_grid,) of every grid point averaged over the roads (:func:`episode_scores`' four),
    in one vmapped call (for ``lqg``: one design per point, its arrays stacked)."""
    n_points = len(next(iter(grid.values())))
    if name == "lqg":
        designs = [policies.lqg_params(spec, params, {k: v[i] for k, v in grid.items()}) for i in range(n_points)]
        gains = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *designs)
        policy = policies.lqg(spec, params)
        init = lambda g: policies.lqg_init(spec, g)  # noqa: E731
    else:
        gains = {
            k: jnp.broadcast_to(jnp.asarray(v, jnp.float32)[:, None], (n_points, spec.n_dampers))
            for k, v in grid.items()
        }
        policy = policies.reference(spec, params, name)
        init = lambda g: ()  # noqa: E731

    def one(g):
        return tuple(s.mean() for s in episode_scores(spec, params, policy, g, init(g), roads))

    return jax.jit(jax.vmap(one))(gains)


def grids(params, n: int) -> dict:
    lo, hi = float(np.min(params.sys.c_min)), float(np.max(params.sys.c_max))
    c = np.geomspace(lo, hi, n)
    gain = np.geomspace(lo, 8 * hi, n)
    h = max(3, n // 3)
    hyb = list(itertools.product(np.geomspace(lo, 8 * hi, h), np.geomspace(lo, 8 * hi, h), [0.25, 0.5, 0.75]))
    # (stroke_weight, force_weight): with bump stops the best stroke weight is near 3 (the stops'
    # hits cost comfort), so its grid reaches ten times past that
    stroke_w = np.geomspace(0.03, 30.0, max(3, n // 2) + 2)
    force_w = np.geomspace(0.03, 3.0, max(3, n // 2))
    return {
        "passive": {"c": c},
        "skyhook": {"c_sky": gain},
        "groundhook": {"c_gnd": gain},
        "hybrid": {
            "c_sky": np.array([x[0] for x in hyb]),
            "c_gnd": np.array([x[1] for x in hyb]),
            "alpha": np.array([x[2] for x in hyb]),
        },
        "lqg": {
            "stroke_weight": np.repeat(stroke_w, len(force_w)),
            "force_weight": np.tile(force_w, len(stroke_w)),
        },
    }


def tune(config: core.CabRideConfig, n_roads: int = 12, n_grid: int = 16, log=print) -> dict:
    spec, params = core.make(config)
    if not 1 <= n_roads <= len(TUNING_SEEDS):
        raise ValueError(f"--roads must be 1 to {len(TUNING_SEEDS)} (the tuning set's seeds), got {n_roads}")
    roads = roads_spread(config, n_roads)
    result = {
        "config": {
            "model": config.model,
            "road_classes": list(config.road_classes),
            "speed_range": list(config.speed_range),
            "duration": config.duration,
            "damper_lag": config.damper_lag,
            "stroke_limit": config.stroke_limit,
            "stroke_penalty": config.stroke_penalty,
            **{k: getattr(config, k) for k in ENV_OPTIONS if getattr(config, k) != getattr(core.CabRideConfig, k)},
        },
        "training_roads": roads.infos,
        "score": "mean reward per step",
        "controllers": {},
    }
    for name, grid in grids(params, n_grid).items():
        t0 = time.perf_counter()
        reward, rms, scaled, contact = (np.asarray(a) for a in grid_search(spec, params, name, grid, roads))
        best = int(np.argmax(reward))
        gains = {k: float(v[best]) for k, v in grid.items()}
        result["controllers"][name] = {
            "gains": gains,
            "mean_reward": float(reward[best]),
            "weighted_rms": float(rms[best]),
            "stop_contact": float(contact[best]),
            "grid_points": len(reward),
        }
        log(
            f"{name:<11} best {gains} mean reward {reward[best]:.4f}, seat Wk rms {rms[best]:.4f} m/s², "
            f"on stops {contact[best]:.2f} s ({len(reward)} points x {n_roads} roads, {time.perf_counter() - t0:.1f} s)"
        )
        if name == "lqg":  # the imitation teacher of python -m train: tuned for the road-scaled reward it trains on
            t = int(np.argmax(scaled))
            result["controllers"][name]["teacher_gains"] = {k: float(v[t]) for k, v in grid.items()}
            log(
                f"{'':<11} teacher (road-scaled reward) {result['controllers'][name]['teacher_gains']}, "
                f"seat Wk rms {rms[t]:.4f} m/s²"
            )
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.tune_baselines", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/tuned_baselines.json"),
        help=f"JSON file to write (default %(default)s; the shipped one, which the others read: {TUNED_BASELINES})",
    )
    parser.add_argument("--roads", type=int, default=12, help="training roads per grid point (default 12)")
    parser.add_argument("--grid", type=int, default=16, help="grid points per gain (default 16)")
    parser.add_argument("--model", default="truck48", help="preset or TOML model (default truck48)")
    parser.add_argument(
        "--env", default="CabRide-v0", help="the CabRide variant to tune on (on a fleet: the tuning set's trucks)"
    )
    parser.add_argument(
        "--stroke-penalty",
        type=float,
        default=core.CabRideConfig.stroke_penalty,
        help=f"the reward's bump-stop penalty (default the environment's, {core.CabRideConfig.stroke_penalty})",
    )
    args = parser.parse_args(argv)
    compile_cache.enable()
    try:
        config = make_config(**{**variant(args.env), "model": args.model, "stroke_penalty": args.stroke_penalty})
        result = tune(config, args.roads, args.grid)
    except (ValueError, OSError) as err:
        print(f"tune_baselines: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    atomic_save(lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"), args.out)
    print(f"wrote {args.out} (python -m train.evaluate --baselines {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
