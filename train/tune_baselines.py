"""Tune every registered classical law, and the LQG's cost weights, on the benchmark's score.

    python -m train.tune_baselines [--out runs/tuned_baselines.json] [--env CabRide-v0] [--roads 54]

Each law of :func:`train.registry.tuned_laws` (passive, skyhook, skyhook over a passive floor,
groundhook, hybrid, ADD, Mixed skyhook–ADD and the clipped-optimal LQG's two cost weights) is
tuned on the same roads, :func:`train.protocol.tuning_roads` (the tuning set, disjoint from every
other), for the score :func:`envs.core.episode_cost` (:mod:`train.protocol`), one value of each
gain per damper group (:func:`train.registry.damper_groups`: the front and the rear mounts) where
the entry's ``per_group`` says so.

**Search.** Each gain is searched on its :class:`train.registry.Range` (log10 where ``log``),
mapped to [0, 1]: a scrambled Sobol batch of :data:`SOBOL_POINTS` (at least 8 per dimension),
every point on every road in one vmapped call, then Powell's method (:func:`scipy.optimize.minimize`,
bounded) from the batch's best, to ``xtol`` :data:`XTOL` of each range (in its coordinates) and
``ftol`` :data:`FTOL`, then a compass search (:func:`polish`; the laws' scores are piecewise
smooth, two-state laws not even continuous, where Powell's line searches can stop short) that
both refines the optimum and certifies it: at a step under ``xtol`` no coordinate's ±step scores
better by more than ``ftol``.
**Edges.** A coordinate that ends within :data:`EDGE` of its range's edge is extended where its
range allows (``extend``: a decade in log, its width in linear) and the search rerun from there, up
to :data:`MAX_EXTENSIONS` times; one still there, or on an edge that is the hardware's (a
coefficient at the dampers' limit) or the law's (a share at 0 or 1), is reported in the file
(``at_edge``) and in the log, never kept silently.

The file shipped, ``train/tuned_baselines.json`` (``--out`` that file remakes it; the default
writes beside the runs), is what ``python -m train.evaluate`` reads unless ``--baselines FILE``,
and what ``python -m train`` and ``python -m train.fit_gain`` start their LQG from.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize
from scipy.stats import qmc

from envs import core, policies
from envs.cabride import make_config
from vehjax import compile_cache

from . import protocol, registry
from .common import TUNED_BASELINES, Roads, atomic_save, episodes, provenance, variant

SOBOL_POINTS = 64  # the first batch (at least 8 per dimension: more where a law has more)
XTOL = 1e-3  # Powell's step tolerance, of each range's [0, 1] coordinates
FTOL = 1e-6  # relative: Powell's, and the convergence probe's
PROBE = 0.01  # the probe's step, of each range's coordinates
EDGE = 2e-3  # an optimum within this (range coordinates) of an edge is on it
MAX_EXTENSIONS = 3
MAX_EVALS = 300  # Powell's function evaluations per search


def episode_scores(spec, params, policy, policy_params, policy_state, roads: Roads):
    """Pure: per road, (score :func:`envs.core.episode_cost`, seat Wk-weighted r.m.s. (m/s²), mean
    reward per step, the time in contact summed over the model's bump stops (s)) of one episode."""
    r = episodes(
        spec, params, policy, policy_params, policy_state, roads.keys, roads.gd0, roads.speed, trucks=roads.trucks
    )
    dt = spec.config.dt
    rms = jnp.sqrt(r.state.sum_aw2 / spec.config.n_steps)
    contact = jnp.sum(r.state.contact_steps, axis=-1) * dt
    return core.episode_cost(r.rewards, r.state.road, dt), rms, r.rewards.mean(axis=-1), contact


class Space:
    """A law's tuning space: its gains' ranges, one coordinate per (gain, damper group), each
    mapped to [0, 1]."""

    def __init__(self, ranges: dict, groups: list[tuple[str, list[int]]], n_dampers: int):
        self.ranges = dict(ranges)
        self.groups = groups
        self.n_dampers = n_dampers
        self.coords = [(g, name) for g in self.ranges for name, _ in groups]

    def value(self, gain: str, u):
        r = self.ranges[gain]
        return r.lo * (r.hi / r.lo) ** u if r.log else r.lo + (r.hi - r.lo) * u

    def coordinate(self, gain: str, v):
        r = self.ranges[gain]
        return np.log(v / r.lo) / np.log(r.hi / r.lo) if r.log else (v - r.lo) / (r.hi - r.lo)

    def gains(self, u) -> dict:
        """The law's gains at ``u`` (a coordinate vector): one array per gain, one value per damper."""
        out = {g: np.zeros(self.n_dampers) for g in self.ranges}
        for ui, (g, group) in zip(u, self.coords):
            out[g][dict(self.groups)[group]] = self.value(g, ui)
        return out

    def by_group(self, u) -> dict:
        """The gains at ``u`` by damper group: ``{group: {gain: value}}``."""
        out = {group: {} for group, _ in self.groups}
        for ui, (g, group) in zip(u, self.coords):
            out[group][g] = float(self.value(g, ui))
        return out

    def extend(self, u) -> tuple[np.ndarray, list[str]]:
        """Widen the ranges whose coordinate in ``u`` is on an extendable edge (each gain's range
        once a side, whichever of its groups is there): the new ``u`` (the same gains) and the
        widened (gain, group) names; none: nothing to extend."""
        values = {c: self.value(c[0], ui) for ui, c in zip(u, self.coords)}
        up, down, widened = set(), set(), []
        for ui, (g, group) in zip(u, self.coords):
            r = self.ranges[g]
            if r.extend and ui > 1 - EDGE:
                up.add(g)
                widened.append(f"{g} ({group}) above {r.hi:g}")
            elif r.extend and ui < EDGE:
                down.add(g)
                widened.append(f"{g} ({group}) below {r.lo:g}")
        for g in up | down:
            r = self.ranges[g]
            hi = (r.hi * 10 if r.log else r.hi + (r.hi - r.lo)) if g in up else r.hi
            lo = (r.lo / 10 if r.log else r.lo - (r.hi - r.lo)) if g in down else r.lo
            self.ranges[g] = type(r)(lo, hi, r.log, r.extend)
        return np.array([self.coordinate(g, values[(g, group)]) for g, group in self.coords]), widened

    def at_edge(self, u) -> list[str]:
        out = []
        for ui, (g, group) in zip(u, self.coords):
            r = self.ranges[g]
            why = "the range's" if r.extend else "the hardware's or the law's"
            if ui > 1 - EDGE:
                out.append(f"{g} ({group}) at its upper edge {r.hi:g}, {why}")
            elif ui < EDGE:
                out.append(f"{g} ({group}) at its lower edge {r.lo:g}, {why}")
        return out


class Objective:
    """The mean score over the tuning roads of a law at coordinate vectors, every point of a batch
    in one vmapped call (for the LQG: one design per point, stacked)."""

    def __init__(self, ctx: registry.Context, entry: registry.Entry, space: Space, roads: Roads):
        self.ctx, self.entry, self.space, self.roads = ctx, entry, space, roads
        spec, params = ctx.spec, ctx.params
        policy = ctx.policy(entry.law)  # (a law's name, or "lqg")
        if entry.law == "lqg":
            init = lambda g: policies.lqg_init(spec, g)  # noqa: E731
        else:
            init = lambda g: ()  # noqa: E731

        def one(g):
            return tuple(s.mean() for s in episode_scores(spec, params, policy, g, init(g), roads))

        self.batch = jax.jit(jax.vmap(one))
        self.evals = 0

    def params(self, u):
        if self.entry.law == "lqg":
            weights = {g: float(v[0]) for g, v in self.space.gains(u).items()}
            return policies.lqg_params(self.ctx.spec, self.ctx.params, weights)
        return {k: jnp.asarray(v, jnp.float32) for k, v in self.space.gains(u).items()}

    def __call__(self, points) -> tuple[np.ndarray, ...]:
        """(score, Wk r.m.s., mean reward, stop contact) at each point (rows of ``points``)."""
        stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[self.params(u) for u in points])
        self.evals += len(points)
        return tuple(np.asarray(a, np.float64) for a in self.batch(stacked))

    def score(self, u) -> float:
        return float(self(np.clip(np.asarray(u)[None], 0.0, 1.0))[0][0])


def polish(objective: Objective, u, f: float) -> tuple[np.ndarray, float, int]:
    """Compass search from ``u`` (score ``f``): all 2d points ±step along each coordinate in one
    call, moved to the best that lowers the score by more than :data:`FTOL`, else the step halved,
    from :data:`PROBE` to under :data:`XTOL`. Returns the point, its score and the calls made."""
    d, step, calls = len(u), PROBE, 0
    while step >= XTOL:
        probes = np.concatenate([np.clip(u + s * step * np.eye(d), 0.0, 1.0) for s in (1, -1)])
        scores = objective(probes)[0]
        calls += 1
        best = int(np.argmin(scores))
        if scores[best] < f * (1 - FTOL):
            u, f = probes[best], float(scores[best])
        else:
            step /= 2
    return u, f, calls


def search(objective: Objective, start, log) -> tuple[np.ndarray, dict]:
    """Powell from ``start``, then :func:`polish`, which also certifies the optimum: at its last
    step no coordinate's ±step scores better by more than :data:`FTOL`. The optimum and its record."""
    d = len(start)
    res = optimize.minimize(
        objective.score,
        start,
        method="Powell",
        bounds=[(0.0, 1.0)] * d,
        options={"xtol": XTOL, "ftol": FTOL, "maxfev": MAX_EVALS},
    )
    u = np.clip(res.x, 0.0, 1.0)
    f_powell = objective.score(u)
    u, f, calls = polish(objective, u, f_powell)
    record = {
        "message": f"Powell: {res.message}",
        "powell_evaluations": int(res.nfev),
        "converged": True,  # (the compass search's certificate below, whatever stopped Powell)
        "criterion": f"compass search to a step under {XTOL:g} of each range: no coordinate's ±step scores better "
        f"by more than {FTOL:g} (relative)",
        "polish_improvement": float(1 - f / f_powell),
        "polish_calls": calls,
    }
    return u, record


def tune_law(ctx: registry.Context, entry: registry.Entry, roads: Roads, log=print) -> dict:
    """One law's tuned gains and record (the file's ``controllers[law]``)."""
    t0 = time.perf_counter()
    groups = registry.damper_groups(ctx) if entry.per_group else [("all", list(range(ctx.spec.n_dampers)))]
    space = Space(entry.space(ctx), groups, ctx.spec.n_dampers)
    objective = Objective(ctx, entry, space, roads)
    d = len(space.coords)
    n = max(SOBOL_POINTS, 2 ** int(np.ceil(np.log2(8 * d))))
    sobol = qmc.Sobol(d, scramble=True, seed=0).random(n)
    first = objective(sobol)[0]
    u = sobol[int(np.argmin(first))]
    log(f"{entry.name}: {d} coordinates, Sobol best {first.min():.5f} of {n}")
    extensions = []
    for round_ in range(MAX_EXTENSIONS + 1):
        u, record = search(objective, u, log)
        if round_ == MAX_EXTENSIONS:  # (no search would follow a widening: what is on an edge stays reported)
            break
        u_ext, widened = space.extend(u)
        if not widened:
            break
        log(f"  on an edge: widened {', '.join(widened)}")
        extensions.extend(widened)
        u = u_ext
    score, rms, reward, contact = (float(a[0]) for a in objective(u[None]))
    edge = space.at_edge(u)
    gains = space.gains(u)
    out = {
        "gains": {g: (float(v[0]) if not entry.per_group else [float(x) for x in v]) for g, v in gains.items()},
        "by_group": space.by_group(u),
        "score": score,
        "weighted_rms": rms,
        "mean_reward": reward,
        "stop_contact": contact,
        "ranges": {g: {"lo": r.lo, "hi": r.hi, "log": r.log, "extend": r.extend} for g, r in space.ranges.items()},
        "extended": extensions,
        "at_edge": edge,
        "search": {**record, "sobol_points": n, "evaluations": objective.evals},
        "seconds": time.perf_counter() - t0,
    }
    log(
        f"  {entry.name}: score {score:.5f}, Wk rms {rms:.4f} m/s², on stops {contact:.2f} s, {out['by_group']}; "
        f"polished by {100 * record['polish_improvement']:.3f} %, "
        f"{'on an edge: ' + '; '.join(edge) if edge else 'no optimum on a range edge'} "
        f"({objective.evals} evaluations, {out['seconds']:.0f} s)"
    )
    return out


def tune(
    config: core.CabRideConfig, n_roads: int = protocol.TUNING_ROADS, log=print, laws=None, done=None, save=None
) -> dict:
    """Every tuned law of the registry (or those named in ``laws``) on ``config``: the file's JSON.
    ``done``: an earlier, interrupted call's JSON (same config and roads, else a ``ValueError``),
    whose laws are kept; ``save(result)`` after each law (the partial file a resume reads)."""
    _, spec, params = core.make_cached(config)
    roads = protocol.tuning_roads(config, n_roads)
    ctx = registry.Context(config, spec, params)
    entries = [e for e in registry.tuned_laws() if laws is None or e.law in laws]
    result = {
        **provenance(config),
        "config": dataclasses.asdict(config),
        "score": protocol.SCORE,
        "tuning_roads": [i["road_seed"] for i in roads.infos],
        "groups": {name: idx for name, idx in registry.damper_groups(ctx)},
        "controllers": {},
    }
    if done is not None:
        same = ("model_sha256", "variant", "config", "score", "tuning_roads", "groups")
        differ = [k for k in same if json.loads(json.dumps(result[k])) != done.get(k)]
        if differ:
            raise ValueError(f"--resume: the file was tuned on another {', '.join(differ)}: tune afresh")
    for entry in entries:
        if done is not None and entry.law in done["controllers"]:
            result["controllers"][entry.law] = done["controllers"][entry.law]
            log(f"{entry.law}: kept from the interrupted run")
        else:
            result["controllers"][entry.law] = tune_law(ctx, entry, roads, log)
        if save is not None:
            save(result)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.tune_baselines", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/tuned_baselines.json"),
        help=f"JSON file to write (default %(default)s; the shipped one, which the others read: {TUNED_BASELINES})",
    )
    parser.add_argument(
        "--roads", type=int, default=protocol.TUNING_ROADS, help="tuning roads (default %(default)s; at least 48)"
    )
    parser.add_argument("--model", default=None, help="preset or TOML model (default: the variant's)")
    parser.add_argument(
        "--env", default="CabRide-v0", help="the CabRide variant to tune on (on a fleet: the tuning set's trucks)"
    )
    parser.add_argument("--laws", default=None, help="tune only these laws (comma list; default every registered)")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the laws --out already has (it is written after each law) and tune the rest",
    )
    args = parser.parse_args(argv)
    compile_cache.enable()
    try:
        options = variant(args.env)
        if args.model is not None:
            options["model"] = args.model
        config = make_config(**options)
        laws = None if args.laws is None else args.laws.split(",")
        known = {e.law for e in registry.tuned_laws()}
        if laws is not None and not set(laws) <= known:
            raise ValueError(f"--laws: unknown {sorted(set(laws) - known)} (registered: {', '.join(sorted(known))})")
        done = json.loads(args.out.read_text()) if args.resume and args.out.exists() else None

        def save(result):
            atomic_save(lambda tmp: tmp.write_text(json.dumps(result, indent=2) + "\n"), args.out)

        tune(config, args.roads, lambda m: print(m, file=sys.stderr), laws, done, save)
    except (ValueError, OSError) as err:
        print(f"tune_baselines: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} (python -m train.evaluate --baselines {args.out})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
