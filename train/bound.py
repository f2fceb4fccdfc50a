r"""The bound: on each road, the damping commands that minimise its score, the road known in advance.

.. math:: B_{road} = \min_{a_0, \dots, a_{T-1} \in [-1, 1]^{n}} S_{road}(a)

(:math:`S` the benchmark's score, :func:`envs.core.episode_cost`; :math:`a_k` the step's damping
commands, ``action="damping"``: −1 each damper at its minimum, +1 at its maximum). No causal
semi-active controller can do better on that road; a controller's distance to it is what it leaves
on the table.

**Optimiser.** L-BFGS-B (:func:`scipy.optimize.minimize`) on the sum of the scores of
:data:`PART_ROADS` roads at a time (the roads are independent: the sum is separable, so a part's
optimum is the whole set's on those roads, and each part is kept as it is done, so a long
computation resumes), the gradient through the differentiable simulator, the box :math:`[-1, 1]`
as bounds, so on/off commands are reachable. A part stops when an iteration lowers its sum by less
than :data:`FTOL` of it (float32's resolution of the sum: the simulator's arithmetic), when the
largest projected gradient falls under :data:`GTOL`, or after :data:`MAX_ITER` iterations; the
kept file records which for each part, its iterations, and the relative improvement over its last
:data:`LAST` iterations (the set's figure: the largest of its parts').

**Warm start.** Each road starts from the commands of the lowest-score controller of a fixed roster
on that road: the registry's entries marked ``roster`` (:mod:`train.registry`: tuned passive, the
tuned classical laws, the LQGs) and, on the first :data:`train.protocol.MPC_ROADS` roads (the
``mpc`` row's), ``mpc`` where its fitted gain exists, each run here in the plain environment
(observation read by no one). Never from the evaluated policy: the bound does
not move with what is evaluated. Each road keeps the better of its optimum and its warm start, so
it lies at or under every roster controller on every road.

**Kept per road set.** Computed once for an environment's dynamics and reward (the config with its
observation, history and action options at their plain values), its model file's content and its
road seeds, and kept in ``train/bounds/`` (:data:`KEPT`) as ``NAME.npz`` (the commands) and
``NAME.json`` (the key, the per-road scores, the convergence record); an evaluation of those roads
reads it back in seconds (one open-loop episode per road) and checks that it reproduces the kept
scores.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import optimize

from envs import core, policies

from . import common, protocol, registry
from .common import Roads, atomic_save, model_sha256, run_episodes
from .protocol import MPC_ROADS, first_roads, roads_between

KEPT = Path(__file__).parent / "bounds"
FTOL = 1e-7  # relative decrease of the sum of scores per iteration (float32's resolution of it)
GTOL = 1e-9  # largest projected gradient component
MAX_ITER = 600  # per part of PART_ROADS roads
PART_ROADS = 10  # roads optimised together (the sum is separable: a part's optimum is the whole's there)
LAST = 10  # the convergence record's window (iterations)
REPRODUCE_RTOL = 1e-5  # a kept bound's rerun scores against its recorded ones


def plain_config(config: core.CabRideConfig) -> core.CabRideConfig:
    """``config`` with what only a controller reads at its plain values: the bound's environment
    (the same dynamics, roads and reward)."""
    defaults = core.CabRideConfig()
    return dataclasses.replace(
        config,
        observation="sensors",
        history=0,
        action="damping",
        lqg_weights=defaults.lqg_weights,
        lqg_gain="",
        residual_scale=1.0,
    )


def roster_files(ctx) -> dict:
    """The sha256 of what the roster's gains come from (``ctx``'s tuned baselines, its fitted-gain
    files): a bound warm started from other gains is another bound. The preview controller's file
    counts only where its row runs (an environment with preview)."""

    def sha(data: bytes) -> str:
        return hashlib.sha256(data).hexdigest()

    def file_sha(path):
        return sha(Path(path).read_bytes()) if path is not None and Path(path).is_file() else None

    tuned = None if ctx.tuned is None else sha(json.dumps(ctx.tuned, sort_keys=True).encode())
    files = {"tuned": tuned, "fitted": file_sha(ctx.fitted)}
    if ctx.config.preview:
        files["preview_fitted"] = file_sha(ctx.preview_fitted)
    return files


def key(config: core.CabRideConfig, seeds, roster: dict | None = None) -> dict:
    """What a kept bound is for: the plain config, the model file's content hash, the seeds and the
    roster's sources (:func:`roster_files`)."""
    plain = dataclasses.asdict(plain_config(config))
    if plain["road"] == core.DEFAULT_ROAD:  # (the road protocol's field, at its default: the keys kept before it)
        del plain["road"]
    return {
        "config": plain,
        "model_sha256": model_sha256(config.model),
        "seeds": [int(s) for s in seeds],
        "roster": roster or {},
    }


def name(config: core.CabRideConfig, seeds, roster: dict | None = None) -> str:
    """The kept files' stem: the seed range and the key's hash."""
    k = key(config, seeds, roster)
    digest = hashlib.sha256(json.dumps(k, sort_keys=True).encode()).hexdigest()[:12]
    s = k["seeds"]
    span = f"{s[0]}-{s[-1]}" if s == list(range(s[0], s[-1] + 1)) else f"{len(s)}roads"
    return f"{config.model.replace('/', '_').removesuffix('.toml')}-{span}-{digest}"


def _rollout(spec, params, actions, roads: Roads):
    return run_episodes(
        spec,
        params,
        policies.open_loop,
        actions,
        jnp.zeros((), jnp.int32),
        roads.keys,
        roads.gd0,
        roads.speed,
        per_road=True,
        trucks=roads.trucks,
    )


def _total(spec, params, actions, arrays):
    """The sum of the roads' scores under open-loop ``actions``; ``arrays``: the roads' keys, Gd(n0),
    speeds and trucks."""
    keys, gd0, speed, trucks = arrays
    zero = jnp.zeros((), jnp.int32)
    r = common.episodes(spec, params, policies.open_loop, actions, zero, keys, gd0, speed, per_road=True, trucks=trucks)
    return jnp.sum(core.episode_cost(r.rewards, r.state.road, spec.config.dt))


# one compiled program for every part of a set (the roads are arguments, not constants)
_value_grad = jax.jit(jax.value_and_grad(_total, argnums=2), static_argnums=0)


def scores(spec, params, actions, roads: Roads) -> np.ndarray:
    """Per-road scores (float64 NumPy) of the open-loop ``actions`` (roads, steps, dampers)."""
    r = _rollout(spec, params, jnp.asarray(actions, jnp.float32), roads)
    return np.asarray(core.episode_cost(r.rewards, r.state.road, spec.config.dt), np.float64)


def optimise(spec, params, roads: Roads, start, log=print, max_iter: int = MAX_ITER) -> tuple[np.ndarray, dict]:
    """L-BFGS-B from ``start`` (roads, steps, dampers) in [-1, 1]: the optimised commands and the
    convergence record (scipy's message, iterations, evaluations, the sum's relative improvement over
    the last :data:`LAST` iterations)."""
    shape = start.shape
    arrays = (roads.keys, roads.gd0, roads.speed, roads.trucks)

    def fun(x):
        v, g = _value_grad(spec, params, jnp.asarray(x.reshape(shape), jnp.float32), arrays)
        return float(v), np.asarray(g, np.float64).ravel()

    history: list[float] = []
    t0 = time.perf_counter()

    def callback(intermediate_result):
        history.append(float(intermediate_result.fun))
        n = len(history)
        if log is not None and (n == 1 or n % 50 == 0):
            log(f"bound: iteration {n}, mean score {history[-1] / shape[0]:.5f} ({time.perf_counter() - t0:.0f} s)")

    res = optimize.minimize(
        fun,
        np.clip(np.asarray(start, np.float64), -1.0, 1.0).ravel(),
        jac=True,
        method="L-BFGS-B",
        bounds=[(-1.0, 1.0)] * int(np.prod(shape)),
        callback=callback,
        options={"maxiter": max_iter, "ftol": FTOL, "gtol": GTOL, "maxcor": 20},
    )
    ref = history[-LAST - 1] if len(history) > LAST else (history[0] if history else float(res.fun))
    record = {
        "optimiser": "scipy L-BFGS-B",
        "criterion": f"relative decrease of the sum of scores per iteration < {FTOL:g}, projected gradient < "
        f"{GTOL:g}, or {max_iter} iterations",
        "message": str(res.message),
        "converged": bool(res.success),
        "iterations": int(res.nit),
        "evaluations": int(res.nfev),
        "window": LAST,
        "last_improvement": float((ref - res.fun) / abs(ref)) if ref else 0.0,  # relative, over the window
        "seconds": time.perf_counter() - t0,
    }
    return np.asarray(res.x.reshape(shape), np.float32), record


def roster_actions(ctx, roads: Roads, log=print) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """The warm start: per road, the applied commands of the lowest-score roster controller
    (``ctx`` a :class:`train.registry.Context` on the plain config). Returns the commands (roads,
    steps, dampers), each road's warm-start score and controller, and the roster's names."""
    names, actions, costs = [], [], []
    for entry in registry.REGISTRY.values():
        if not entry.roster or entry.build is None:
            continue
        controller = entry.build(ctx)
        if controller is None:
            continue
        out = registry.run(controller, roads)
        names.append(entry.name)
        actions.append(out["action"])
        costs.append(out["score"])
    n_mpc = min(MPC_ROADS, len(roads.infos))  # (the mpc row's roads: it takes ~20 s a road)
    if ctx.fitted is not None and Path(ctx.fitted).exists() and n_mpc:
        t0 = time.perf_counter()
        out = registry.mpc_episodes(ctx.config, first_roads(roads, n_mpc), ctx.fitted)
        log(f"bound: mpc's warm start on the first {n_mpc} roads in {time.perf_counter() - t0:.0f} s")
        names.append("mpc")
        pad = len(roads.infos) - n_mpc  # (the other roads: never its warm start)
        actions.append(np.concatenate([out["action"], np.zeros((pad, *out["action"].shape[1:]), out["action"].dtype)]))
        costs.append(np.concatenate([out["score"], np.full(pad, np.inf)]))
    if not names:
        raise ValueError("the bound's roster is empty: no tuned baselines file (run python -m train.tune_baselines)")
    costs = np.stack(costs)  # (controllers, roads)
    best = costs.argmin(axis=0)
    start = np.stack([actions[b][i] for i, b in enumerate(best)])
    return start, costs.min(axis=0), [names[b] for b in best], names


def compute(
    ctx, roads: Roads, seeds, log=print, max_iter: int = MAX_ITER, parts: Path | None = None
) -> tuple[np.ndarray, dict]:
    """The bound's commands and its record (the kept JSON) on ``roads`` (their ``seeds``), ``ctx``
    a :class:`train.registry.Context` (its config, tuned and fitted files). The roads are optimised
    :data:`PART_ROADS` at a time (the score's sum is separable by road: the same optimum, and each
    part checks its own convergence); with ``parts`` (a folder) the warm start and each part are
    kept there as they are done, so an interrupted computation resumes where it stopped."""
    config = plain_config(ctx.config)
    _, spec, params = core.make_cached(config)
    plain = dataclasses.replace(ctx, config=config, spec=spec, params=params)
    t0 = time.perf_counter()
    warm = None if parts is None else parts / "warm_start.npz"
    if warm is not None and warm.exists():
        saved = np.load(warm)
        start, start_scores = saved["actions"], saved["scores"]
        start_from, roster = [str(x) for x in saved["start_from"]], [str(x) for x in saved["roster"]]
    else:
        start, start_scores, start_from, roster = roster_actions(plain, roads, log)
        if warm is not None:
            parts.mkdir(parents=True, exist_ok=True)
            atomic_save(
                lambda tmp: np.savez(
                    tmp, actions=start, scores=start_scores, start_from=np.array(start_from), roster=np.array(roster)
                ),
                warm,
            )
    log(f"bound: warm start (roster {', '.join(roster)}) mean score {start_scores.mean():.5f}")
    chunks, records = [], []
    for i, lo in enumerate(range(0, len(roads.infos), PART_ROADS)):
        hi = min(lo + PART_ROADS, len(roads.infos))
        done = None if parts is None else (parts / f"part{i}.npz", parts / f"part{i}.json")
        if done is not None and done[0].exists() and done[1].exists():
            opt, record = np.load(done[0])["actions"], json.loads(done[1].read_text())
            if (record.get("roads"), opt.shape) != ([lo, hi], start[lo:hi].shape):
                raise ValueError(
                    f"{done[1]}: a part of roads {record.get('roads')}, shape {opt.shape}; this computation's part "
                    f"{i} is roads [{lo}, {hi}], shape {start[lo:hi].shape}: delete {parts} to start afresh"
                )
        else:
            log(f"bound: roads {lo}-{hi - 1} of {len(roads.infos)}")
            opt, record = optimise(spec, params, roads_between(roads, lo, hi), start[lo:hi], log, max_iter)
            record = {"roads": [lo, hi], **record}
            if done is not None:
                atomic_save(lambda tmp, opt=opt: np.savez_compressed(tmp, actions=opt), done[0])
                atomic_save(lambda tmp, record=record: tmp.write_text(json.dumps(record) + "\n"), done[1])
        chunks.append(opt)
        records.append(record)
    opt = np.concatenate(chunks)
    opt_scores = scores(spec, params, opt, roads)
    keep = opt_scores <= start_scores
    actions = np.where(keep[:, None, None], opt, start)
    final = scores(spec, params, actions, roads)
    converged = sum(r["converged"] for r in records)
    messages = [r["message"] for r in records]
    convergence = {
        "optimiser": records[0]["optimiser"],
        "criterion": records[0]["criterion"] + f", for each part of {PART_ROADS} roads",
        "message": "; ".join(f"{n} of {len(records)} parts: {m}" for m, n in Counter(messages).items()),
        "converged": converged == len(records),
        "iterations": int(sum(r["iterations"] for r in records)),
        "evaluations": int(sum(r["evaluations"] for r in records)),
        "window": records[0]["window"],
        "last_improvement": float(max(r["last_improvement"] for r in records)),  # (the part that moved most)
        "parts": records,
        "roads_kept_at_warm_start": int((~keep).sum()),
    }
    record = {
        "key": key(ctx.config, seeds, roster_files(ctx)),
        "score": protocol.SCORE,
        "roster": roster,
        "scores": final.tolist(),
        "mean_score": float(final.mean()),
        "warm_start": {"scores": start_scores.tolist(), "from": start_from, "mean_score": float(start_scores.mean())},
        "convergence": convergence,
        "minutes": (time.perf_counter() - t0) / 60,
        "registry": sorted(e.name for e in registry.REGISTRY.values() if e.roster),
    }
    return actions, record


def paths(ctx, seeds) -> tuple[Path, Path]:
    """The kept bound's files for ``ctx``'s environment and roster (:func:`name`) on ``seeds``."""
    stem = name(ctx.config, seeds, roster_files(ctx))
    folder = KEPT if ctx.bound_dir is None else Path(ctx.bound_dir)
    return folder / f"{stem}.npz", folder / f"{stem}.json"


def kept(ctx, roads: Roads, seeds, compute_missing: bool = True, log=print) -> tuple[np.ndarray, dict]:
    """The kept bound of ``roads`` (their ``seeds``) for ``ctx``'s environment: read back and
    checked (its rerun scores against the recorded ones), or computed and kept where missing
    (``compute_missing``; else a ``ValueError`` naming the file)."""
    npz, meta = paths(ctx, seeds)
    if npz.exists() and meta.exists():
        record = json.loads(meta.read_text())
        actions = np.load(npz)["actions"]
        if actions.shape[0] != len(seeds):
            raise ValueError(f"{npz}: {actions.shape[0]} roads' commands, the set has {len(seeds)}")
        return actions, record
    if not compute_missing:
        raise ValueError(f"{npz}: no kept bound for these roads (train.evaluate computes it, without --no-bound)")
    log(f"bound: none kept for {npz.name}; computing it (resumable: its parts in {npz.stem}.parts/)")
    parts = npz.with_suffix(".parts")
    actions, record = compute(ctx, roads, seeds, log, parts=parts)
    atomic_save(lambda tmp: np.savez_compressed(tmp, actions=actions), npz)
    atomic_save(lambda tmp: tmp.write_text(json.dumps(record, indent=1) + "\n"), meta)
    shutil.rmtree(parts, ignore_errors=True)
    log(f"bound: kept {npz} ({record['minutes']:.1f} min, {record['convergence']['message']})")
    return actions, record


def episodes(ctx, roads: Roads, runs=None, seeds=None, log=None) -> dict:
    """The ``bound`` row's episodes (:func:`train.evaluate.run`'s arrays and the kept record under
    ``"record"``): the kept bound's commands rerun on ``roads``, their scores checked against the
    kept ones."""
    log = ctx.log if log is None else log
    seeds = [int(i["road_seed"]) for i in roads.infos] if seeds is None else seeds
    actions, record = kept(ctx, roads, seeds, log=log)
    config = plain_config(ctx.config)
    _, spec, params = core.make_cached(config)
    controller = registry.Controller(spec, params, policies.open_loop, jnp.asarray(actions), jnp.zeros((), jnp.int32))
    out = registry.run(controller, roads, True)
    if not np.allclose(out["score"], record["scores"], rtol=REPRODUCE_RTOL, atol=0):
        worst = float(np.max(np.abs(out["score"] / np.asarray(record["scores"]) - 1)))
        raise ValueError(
            f"{paths(ctx, seeds)[1]}: the kept bound no longer reproduces its scores "
            f"(worst road off by {worst:.2e}): the simulator changed; delete it to recompute"
        )
    out["record"] = record
    return out


def _row(ctx, roads: Roads, runs) -> dict | None:
    """The registry's ``bound`` row: the kept bound's episodes, where the evaluation asks for it."""
    return episodes(ctx, roads, runs) if ctx.with_bound else None


registry.register(
    registry.Entry(
        "bound",
        "oracle",
        "each road's commands optimised knowing the road, kept per road set (train.bound)",
        episodes=_row,
    )
)
