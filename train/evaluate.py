"""Evaluate a trained policy against every reference controller and the best possible on held-out roads.

    python -m train.evaluate POLICY [--seeds 1000-1049] [--json] [--baselines FILE] [--plots DIR]

Held-out roads: seed s (of the evaluation's range, :mod:`train.common`, never used in training,
tuning or fitting) gives road class B, C, D for s mod 3 and speed 40, 60, 80 km/h for (s div 3)
mod 3. On every road each controller drives the same episode, all of them pure JAX policies in
:func:`envs.core.rollout` (one compiled scan per controller): ``policy`` (the SB3 policy with
its VecNormalize statistics, run in JAX by :func:`train.sb3_policy.from_sb3`, in an environment
with the model and the observation and action options (``model``, ``history``, ``observation``,
``action``, ``lqg_weights``, ``lqg_gain``, ``residual_scale``) of the ``run.json`` beside it), ``passive_nominal``
(the model file's setting), the tuned ``passive_tuned``, ``skyhook_tuned``, ``groundhook_tuned``,
``hybrid_tuned``, ``lqg_tuned`` (the clipped-optimal LQG on the same sensors, its own Kalman filter; all
``train/tuned_baselines.json``), ``lqg_teacher`` (that LQG with the weights tuned for the training
reward: what ``python -m train`` imitates, or adds its residual to), ``lqg_fitted`` (that LQG with
its gain fitted to the clipped closed loop through the differentiable simulator,
``python -m train.fit_gain``, when ``train/lqg_fitted.json`` exists), on an environment with
``preview`` ``lqg_preview`` (the preview LQ controller: ``lqg_tuned``'s design with the previewed
road, and the rear tyres' road a wheelbase later, fed forward, :func:`envs.policies.lqg_preview`),
``lqg_preview_fitted`` (that controller from ``lqg_fitted``'s design, its feedback and preview gains
fitted to the clipped closed loop, ``python -m train.fit_gain --preview``, when
``train/lqg_preview_fitted.json`` exists),
``mpc`` (on the first ``--mpc-roads`` roads, default 9: every class and speed of the default seeds;
:mod:`train.mpc`: receding-horizon optimisation of a residual on ``lqg_fitted`` through the
simulator from the true state and the road as far as the truck's wheels and the variant's preview
have seen it, a causal reference; ``mpc_roads`` in the
JSON gives every row's mean over those same roads) and ``bound``: the per-step
damping commands optimised for that road, known in advance, by gradient descent through the
differentiable simulator (warm-started from the best controller on the road, so it is at least as
good as each), the best any semi-active controller could do (to the optimiser's accuracy).

``--env`` evaluates on a CabRide variant (default the policy's own, from its ``run.json``, else
CabRide-v0); on a fleet each held-out road's truck has the road's seed, every controller knows
only the nominal truck, and the figures are also given by the trucks' payload (``by_payload``:
empty, part and fully laden thirds of the fleet's maximum).

Figures per controller, averaged over the roads: driver-seat Wk-weighted r.m.s. (m/s²), its
change against tuned passive (%, the mean of each road's; ``change_vs_tuned``, and
``change_vs_nominal`` against the model file's passive setting), VDV (m/s^1.75), ISO 2631-1
comfort reaction, r.m.s. and max semi-active stroke (m: the largest |stroke| of any semi-active
mount on each road, averaged like the rest; also the largest over the roads, ``max_stroke_worst``, and per road class,
``max_stroke_by_class``), time over the stroke limit (s: with a model whose semi-active mounts
have bump stops, the limits are their clearances, and this is the time any of those stops is in
contact), the time in contact summed over every bump stop of the model (s, ``stop_contact``), the
largest bump-stop force on the road (N, ``peak_stop_force``), mean reward per step.
``max_stroke_at_max_damping``: the largest stroke per road
class with every damper held at its maximum, about the least a fixed setting gives (is the stroke
limit reachable at all on those roads?). Plots (``--plots``):
seat acceleration PSD per controller with |Wk|², a time trace over a bump, the training curve.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs import core, policies
from envs.cabride import make_config
from vehjax import comfort, compile_cache

from . import mpc
from .common import (
    ENV_OPTIONS,
    EVALUATION_SEEDS,
    LQG_PREVIEW_FITTED,
    Roads,
    fitted_weights,
    roads_by_seed,
    run_episodes,
    seeds_in,
    tuned_controllers,
    variant,
    variant_files,
)
from .optim import adam_keep_best
from .sb3_policy import from_sb3

CONTROLLERS = (
    "policy",
    "passive_nominal",
    "passive_tuned",
    "skyhook_tuned",
    "groundhook_tuned",
    "hybrid_tuned",
    "lqg_tuned",
    "lqg_teacher",
    "lqg_fitted",
    "lqg_preview",
    "lqg_preview_fitted",
    "mpc",
    "bound",
)


def parse_seeds(text: str) -> list[int]:
    """``"1000-1049"`` or ``"1000,1003,1010"``."""
    try:
        if "-" in text:
            lo, hi = (int(v) for v in text.split("-"))
            seeds = list(range(lo, hi + 1))
        else:
            seeds = [int(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"--seeds: expected FIRST-LAST or a comma list of ints, got '{text}'") from None
    if not seeds or min(seeds) < 0:
        raise ValueError(f"--seeds: need at least one non-negative seed, got '{text}'")
    return seeds


class Controller(NamedTuple):
    """A controller to evaluate: the environment it acts in (spec, params: the policy's own, for
    its action's meaning) and a pure policy with its parameters and initial state."""

    spec: core.EnvSpec
    params: core.EnvParams
    policy: object
    policy_params: object
    policy_state: object = ()


def run(controller: Controller, roads: Roads, per_road: bool = False) -> dict:
    """One episode per road under ``controller``: per-step weighted seat accelerations, strokes,
    rewards, raw vertical seat accelerations and the actions as applied, (roads, steps, ...) NumPy.
    ``per_road``: the policy's parameters have a leading road axis."""
    c = controller
    r = run_episodes(
        c.spec,
        c.params,
        c.policy,
        c.policy_params,
        c.policy_state,
        roads.keys,
        roads.gd0,
        roads.speed,
        per_road=per_road,
        trucks=roads.trucks,
    )
    return _arrays(r)


def _arrays(r: core.Rollout) -> dict:
    info = r.info
    out = {
        "aw": info.weighted_acceleration,
        "stroke": info.strokes,
        "reward": r.rewards,
        "az": info.seat_acceleration[..., 2],
        "action": info.action,
        "contact_steps": r.state.contact_steps,  # (roads, n_stops)
        "peak_stop_force": r.state.peak_stop_force,
    }
    return {k: np.asarray(v) for k, v in out.items()}


def optimise_bound(spec, params, roads: Roads, init_actions, iters=200, lr=0.05, log=None):
    """Per-road open-loop actions minimising each road's episode cost (:func:`envs.core.episode_cost`;
    Adam on z, a = tanh z), from ``init_actions`` (roads, steps, dampers). Keeps each road's best
    iterate, so the result is never worse than the start."""
    zero = jnp.zeros((), jnp.int32)

    def cost(z):
        r = run_episodes(
            spec,
            params,
            _tanh_schedule,
            z,
            zero,
            roads.keys,
            roads.gd0,
            roads.speed,
            per_road=True,
            trucks=roads.trucks,
        )
        return core.episode_cost(r.rewards, r.state.road, spec.config.dt)

    def value_and_grad(z):
        c, vjp = jax.vjp(cost, z)
        return c, vjp(jnp.ones_like(c))[0]  # the roads are independent: one pass gives each road's gradient

    z = jnp.arctanh(jnp.clip(jnp.asarray(init_actions, jnp.float32), -0.995, 0.995))

    def progress(i, cost, best):
        if log is not None and (i % 25 == 0 or i == 1):
            log(f"bound: iteration {i}/{iters}, mean cost {float(jnp.mean(best)):.4f}")

    best_z, _ = adam_keep_best(jax.jit(value_and_grad), z, iters, lr, 1e-8, progress)
    return np.asarray(jnp.tanh(best_z))


def _tanh_schedule(z, obs, k, key):
    """The bound's open-loop policy: actions tanh(z) (steps, dampers)."""
    return jnp.tanh(z[k]), k + 1


def weighted_rms(aw):
    """Per-road r.m.s. (m/s²) of the seat's weighted accelerations ``aw`` (roads, steps)."""
    return np.sqrt(np.mean(aw**2, axis=1))


def summarise(run, limits, dt):
    """Per-road metrics of one controller's episodes; ``limits`` (2, n_dampers) the strokes'
    [compression, rebound] limits (m, ``EnvParams.stroke_limits``)."""
    aw, stroke, reward = run["aw"], run["stroke"], run["reward"]
    rms = weighted_rms(aw)
    s = np.abs(stroke)
    return {
        "weighted_rms": rms,
        "vdv": np.asarray(comfort.vdv(jnp.asarray(aw), dt)),
        "rms_stroke": np.sqrt(np.mean(stroke**2, axis=(1, 2))),
        "max_stroke": s.max(axis=(1, 2)),
        "time_over_limit": ((stroke > limits[1]) | (stroke < -limits[0])).any(axis=2).sum(axis=1) * dt,
        "stop_contact": run["contact_steps"].sum(axis=1) * dt,
        "peak_stop_force": run["peak_stop_force"].max(axis=1, initial=0.0),
        "mean_reward": reward.mean(axis=1),
    }


class LearnedPolicy:
    """An SB3 policy file with the observation normalisation it was trained with and the
    environment options it was trained on (``run.json`` beside it), as a pure JAX policy."""

    def __init__(self, path: Path):
        from stable_baselines3 import PPO, SAC

        path = Path(path)
        if not path.exists():
            raise ValueError(f"{path}: no such policy file")
        algo = None
        for cls in (PPO, SAC):
            try:
                algo = cls.load(str(path), device="cpu")
                break
            except Exception:  # noqa: BLE001 - try the other algorithm's format
                continue
        if algo is None:
            raise ValueError(f"{path}: not a PPO or SAC policy file")
        self.algo = algo
        name = "vecnormalize.pkl" if path.name == "policy.zip" else path.stem + "_vecnormalize.pkl"
        norm = path.with_name(name)
        self.norm = pickle.loads(norm.read_bytes()) if norm.exists() else None
        self.policy, self.policy_params = from_sb3(algo, self.norm)
        # the observation options it was trained with (run.json of python -m train), for the evaluation env
        run = path.with_name("run.json")
        try:
            env = json.loads(run.read_text()).get("env", {}) if run.exists() else {}
        except json.JSONDecodeError as err:
            raise ValueError(f"{run}: not valid JSON ({err})") from None
        observation = env.get("observation", "sensors")
        if observation == "full":  # the reference policies read the sensor blocks
            raise ValueError(
                f"{path}: trained on observation={observation!r}; evaluation runs 'sensors', 'estimated' or "
                "'privileged'"
            )
        self.env_options = {"history": int(env.get("history", 0)), "observation": observation}
        for k in ENV_OPTIONS:  # the truck (or fleet), its sensors and preview it was trained on
            if k in env:
                self.env_options[k] = env[k]
        # what its action means: a damping command, or a residual on the LQG of these weights
        self.action_options = {k: env[k] for k in ("action", "lqg_weights", "lqg_gain", "residual_scale") if k in env}

    def controller(self, config) -> Controller:
        """The policy in its own environment: ``config``'s dynamics, roads and reward, its
        action's meaning (``lqg_residual``: a residual on the LQG it was trained with)."""
        _, spec, params = core.make_cached(make_config(**{**dataclasses.asdict(config), **self.action_options}))
        return Controller(spec, params, self.policy, self.policy_params)

    def check(self, spec) -> None:
        """A clear error when the policy's observation does not match the environment's."""
        shape = tuple(self.algo.observation_space.shape)
        if shape != (spec.obs_size,):
            raise ValueError(
                f"policy observes {shape}, the evaluation environment gives ({spec.obs_size},) "
                f"(history={spec.config.history})"
            )


def controllers(spec, params, tuned: dict, fitted_path=None, preview_fitted_path=None) -> dict[str, Controller]:
    """The reference controllers of the module docstring (all but ``policy``, ``mpc`` and ``bound``)."""
    reference = {name: policies.reference(spec, params, name) for name in policies.NAMES}

    def gains(g):
        return policies.gains_array(spec, g)

    out = {
        "passive_nominal": Controller(
            spec, params, reference["passive"], gains(policies.default_gains(spec, params, "passive"))
        )
    }
    for name in ("passive", "skyhook", "groundhook", "hybrid"):
        out[f"{name}_tuned"] = Controller(spec, params, reference[name], gains(tuned[name]["gains"]))
    lqg = policies.lqg(spec, params)  # one policy: the three LQGs share one compiled episode
    preview_lq = policies.lqg_preview(spec, params) if spec.config.preview else None

    def lqg_controller(arrays):
        return Controller(spec, params, lqg, arrays, policies.lqg_init(spec, arrays))

    def preview_controller(arrays):  # (the two preview LQ controllers share one compiled episode too)
        return Controller(spec, params, preview_lq, arrays, policies.lqg_preview_init(spec, arrays))

    if "lqg" in tuned:  # (absent from a baselines file written before it existed)
        out["lqg_tuned"] = lqg_controller(policies.lqg_params(spec, params, tuned["lqg"]["gains"]))
        if spec.config.preview:  # the preview LQ controller: the tuned LQG's design, the road ahead fed forward
            design = policies.lqg_params(spec, params, tuned["lqg"]["gains"], preview=True)
            out["lqg_preview"] = preview_controller(design)
        if "teacher_gains" in tuned["lqg"]:  # what python -m train imitates (or adds its residual to)
            out["lqg_teacher"] = lqg_controller(policies.lqg_params(spec, params, tuned["lqg"]["teacher_gains"]))
    if fitted_path is not None and Path(fitted_path).exists():  # python -m train.fit_gain: K fitted to the clipped loop
        out["lqg_fitted"] = lqg_controller(fitted_arrays(spec, params, fitted_path))
    if spec.config.preview and preview_fitted_path is not None and Path(preview_fitted_path).exists():
        arrays = fitted_arrays(spec, params, preview_fitted_path, preview=True)  # fit_gain --preview: K and Kw
        out["lqg_preview_fitted"] = preview_controller(arrays)
    return out


def fitted_arrays(spec, params, path, preview: bool = False) -> dict:
    """The LQG's arrays (with ``preview`` the preview LQ controller's) of the design a ``python -m
    train.fit_gain`` file was fitted from, its fitted gains (``K``; with ``preview`` and ``Kw``) in
    place of the design's; a ``ValueError`` naming the file if they do not fit this environment."""
    lqg_weights = fitted_weights(path)
    weights = {"stroke_weight": lqg_weights[0], "force_weight": lqg_weights[1]}
    design = policies.lqg_params(spec, params, weights, preview=preview)
    names = ("K", "Kw") if preview else ("K",)
    return {**design, **{k: jnp.asarray(core.load_lqg_gain(path, design[k].shape, k), jnp.float32) for k in names}}


def evaluate(
    policy_path,
    seeds,
    baselines_path=None,
    bound_iters=200,
    log=print,
    duration=None,
    fitted_path=None,
    model=None,
    env_id=None,
    mpc_roads=0,
    preview_fitted_path=None,
):
    learned = LearnedPolicy(policy_path) if policy_path is not None else None
    options = {} if learned is None else dict(learned.env_options)  # observation history: same dynamics and reward
    if env_id is not None:  # a variant's truck, sensors and preview instead of the policy's own
        options = {**{k: v for k, v in options.items() if k not in ENV_OPTIONS}, **variant(env_id)}
    if model is not None:  # a preset name or model file instead of the environment's own
        options["model"] = model
    config = make_config(**options) if duration is None else make_config(duration=duration, **options)
    _, spec, params = core.make_cached(config)
    defaults = variant_files(bool(config.fleet))  # (unless given: the variant's tuned and fitted files)
    baselines_path = defaults[0] if baselines_path is None else baselines_path
    fitted_path = defaults[1] if fitted_path is None else fitted_path
    preview_fitted_path = LQG_PREVIEW_FITTED if preview_fitted_path is None else preview_fitted_path
    if learned is not None:
        learned.check(spec)  # (the action options do not change the observation)
    roads = roads_by_seed(config, seeds_in(seeds, EVALUATION_SEEDS, "evaluation"))
    acts = controllers(spec, params, tuned_controllers(baselines_path), fitted_path, preview_fitted_path)
    if learned is not None:
        # the policy's own environment: the same dynamics, roads and reward, its action's meaning (``lqg_residual``)
        acts = {"policy": learned.controller(config), **acts}
    runs = {}
    for name, controller in acts.items():
        t0 = time.perf_counter()
        runs[name] = run(controller, roads)
        log(f"{name}: {len(seeds)} roads in {time.perf_counter() - t0:.1f} s")
    mpc_roads = min(int(mpc_roads), len(seeds))
    if mpc_roads > 0:
        if "lqg_fitted" not in acts:
            raise ValueError("the mpc row plans a residual on lqg_fitted: it needs the fitted gain's file (--fitted)")
        t0 = time.perf_counter()
        runs["mpc"] = mpc_episodes(config, _first(roads, mpc_roads), fitted_path)
        log(f"mpc: {mpc_roads} roads in {time.perf_counter() - t0:.1f} s")
    if bound_iters > 0:  # from the best controller on each road (mpc's on its roads, where it is the best)
        names = [n for n in runs if n != "mpc"]
        rewards = np.stack([runs[n]["reward"].mean(axis=1) for n in names])  # (controllers, roads)
        best = rewards.argmax(axis=0)
        init = np.stack([runs[names[b]]["action"][i] for i, b in enumerate(best)])
        if mpc_roads > 0:
            better = runs["mpc"]["reward"].mean(axis=1) > rewards.max(axis=0)[:mpc_roads]
            init[:mpc_roads][better] = runs["mpc"]["action"][better]
        # open loop, the observation unread: the plain sensor environment (the same dynamics and reward)
        _, plain_spec, plain_params = core.make_cached(dataclasses.replace(config, observation="sensors", history=0))
        actions = optimise_bound(plain_spec, plain_params, roads, init, iters=bound_iters, log=log)
        schedule = Controller(
            plain_spec, plain_params, policies.open_loop, jnp.asarray(actions), jnp.zeros((), jnp.int32)
        )
        runs["bound"] = run(schedule, roads, per_road=True)
    limits = np.asarray(params.stroke_limits)
    per = {name: summarise(r, limits, config.dt) for name, r in runs.items()}
    result = {"roads": roads.infos, "controllers": {}}
    if mpc_roads > 0:  # on its roads, each row's mean over the same roads
        result["mpc_roads"] = {
            "roads": mpc_roads,
            "weighted_rms": {name: float(np.mean(m["weighted_rms"][:mpc_roads])) for name, m in per.items()},
        }
    references = {"nominal": "passive_nominal", "tuned": "passive_tuned"}  # change_vs_*, per road (%)
    for name, m in per.items():
        infos = roads.infos[:mpc_roads] if name == "mpc" else roads.infos
        entry = {k: float(np.mean(v)) for k, v in m.items()}
        changes = {}
        for what, ref in references.items():
            if ref in per:
                base = per[ref]["weighted_rms"][: len(m["weighted_rms"])]  # (mpc: its roads only)
                changes[f"change_vs_{what}"] = 100 * (m["weighted_rms"] / base - 1)
                entry[f"change_vs_{what}"] = float(np.mean(changes[f"change_vs_{what}"]))
        entry["max_stroke_worst"] = float(np.max(m["max_stroke"]))
        entry["comfort"] = comfort.comfort_reaction(entry["weighted_rms"])
        entry["max_stroke_by_class"] = _by_class(infos, m["max_stroke"])
        entry["per_road"] = {k: [float(x) for x in v] for k, v in {**m, **changes}.items()}
        if spec.fleet is not None:
            entry["by_payload"] = _by_payload(infos, spec.fleet.max_payload, m["weighted_rms"])
        result["controllers"][name] = entry
    # the least stroke any damper setting gives, for scale: every damper held at its maximum
    ones = jnp.ones((config.n_steps, spec.n_dampers), jnp.float32)
    stiff = run(Controller(spec, params, policies.open_loop, ones, jnp.zeros((), jnp.int32)), roads)
    result["max_stroke_at_max_damping"] = _by_class(roads.infos, summarise(stiff, limits, config.dt)["max_stroke"])
    c = result["controllers"]
    if "policy" in c and "bound" in c:
        gap = c["passive_tuned"]["weighted_rms"] - c["bound"]["weighted_rms"]
        closed = c["passive_tuned"]["weighted_rms"] - c["policy"]["weighted_rms"]
        c["policy"]["gap_closed"] = float(closed / gap) if gap > 0 else None
    return result, runs, (spec, params, acts)


def _first(roads: Roads, n: int) -> Roads:
    """The first ``n`` roads of a set."""
    cut = lambda x: x[:n]  # noqa: E731
    trucks = None if roads.trucks is None else jax.tree_util.tree_map(cut, roads.trucks)
    return Roads(roads.keys[:n], roads.gd0[:n], roads.speed[:n], roads.infos[:n], trucks)


def mpc_episodes(config, roads: Roads, fitted_path, settings: mpc.MpcSettings = mpc.DEFAULT) -> dict:
    """The ``mpc`` row's episodes (:mod:`train.mpc`): a residual on the fitted LQG (``lqg_fitted``:
    the gain of ``fitted_path``, its design's filter) in the environment ``config`` describes, under
    ``settings`` (:class:`train.mpc.MpcSettings`)."""
    weights = fitted_weights(fitted_path)
    options = dict(observation="estimated", action="lqg_residual", lqg_gain=str(fitted_path), lqg_weights=weights)
    _, spec, params = core.make_cached(dataclasses.replace(config, history=0, **options))
    r = mpc.run_episodes(spec, params, roads.keys, roads.gd0, roads.speed, settings, roads.trucks)
    return _arrays(r)


PAYLOAD_BANDS = {"empty": (0.0, 1 / 3), "part": (1 / 3, 2 / 3), "laden": (2 / 3, 1.0)}  # of the fleet's maximum


def _by_payload(roads, max_payload, values) -> dict:
    """The mean of ``values`` (one per road) over the roads whose truck's payload lies in each band
    of :data:`PAYLOAD_BANDS` (the heaviest in the top band), with their count."""
    frac = np.array([r["vehicle"].get("payload.mass", 0.0) for r in roads]) / max(max_payload, 1e-9)
    out = {}
    for band, (lo, hi) in PAYLOAD_BANDS.items():
        pick = (frac >= lo) & ((frac < hi) | (hi == 1.0))
        out[band] = {"mean": float(np.mean(values[pick])) if pick.any() else None, "roads": int(pick.sum())}
    return out


def _by_class(roads, values):
    """The largest of ``values`` (one per road) on each road class."""
    classes = sorted({r["road_class"] for r in roads})
    return {cls: float(max(v for v, r in zip(values, roads) if r["road_class"] == cls)) for cls in classes}


def table(result) -> str:
    rows = [
        "| controller | Wk rms [m/s²] | vs tuned passive | VDV [m/s^1.75] | comfort | rms stroke [mm] "
        "| max stroke [mm] | worst road [mm] | over limit [s] | on stops [s] | peak stop force [kN] | reward/step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    mpc = result.get("mpc_roads")
    for name, c in result["controllers"].items():
        if name == "mpc":
            name = f"mpc (first {mpc['roads']} roads)"
        rows.append(
            f"| {name} | {c['weighted_rms']:.4f} | {c.get('change_vs_tuned', float('nan')):+.1f} % | {c['vdv']:.3f} | "
            f"{c['comfort']} | "
            f"{1e3 * c['rms_stroke']:.1f} | {1e3 * c['max_stroke']:.1f} | {1e3 * c['max_stroke_worst']:.1f} | "
            f"{c['time_over_limit']:.2f} | {c['stop_contact']:.2f} | {1e-3 * c['peak_stop_force']:.1f} | "
            f"{c['mean_reward']:.4f} |"
        )
    if "gap_closed" in result["controllers"].get("policy", {}):
        g = result["controllers"]["policy"]["gap_closed"]
        rows.append(
            f"\npolicy closes {100 * g:.0f} % of the gap between tuned passive and the bound" if g is not None else ""
        )
    if mpc:
        rows.append(
            f"\nWk rms [m/s²] on mpc's {mpc['roads']} roads: "
            + ", ".join(f"{name} {v:.4f}" for name, v in mpc["weighted_rms"].items())
        )
    classes = result.get("max_stroke_at_max_damping", {})
    if classes:
        rows.append(
            "\nmax stroke [mm] by road class: "
            + "; ".join(
                f"{name} " + ", ".join(f"{k} {1e3 * v:.0f}" for k, v in c["max_stroke_by_class"].items())
                for name, c in result["controllers"].items()
            )
        )
        rows.append(
            "every damper at its maximum (the least stroke a fixed setting gives): "
            + ", ".join(f"{k} {1e3 * v:.0f}" for k, v in classes.items())
        )
    bands = next(iter(result["controllers"].values())).get("by_payload")
    if bands:  # a fleet: the figures by the truck's payload
        rows.append(
            "\n| controller | "
            + " | ".join(f"{b} ({v['roads']} roads) Wk rms" for b, v in bands.items())
            + " |\n|---|"
            + "---|" * len(bands)
        )
        for name, c in result["controllers"].items():
            cells = ["" if v["mean"] is None else f"{v['mean']:.4f}" for v in c["by_payload"].values()]
            rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


_bump_trace = jax.jit(core.rollout, static_argnums=(0, 2), static_argnames=("n_steps",))


PSD_ROWS = ("passive_tuned", "skyhook_tuned", "lqg_fitted", "mpc", "bound", "policy")  # the PSD plot's lines
PSD_COLOURS = {"passive_tuned": "C0", "skyhook_tuned": "C1", "lqg_fitted": "C2", "mpc": "C4", "bound": "C3"}


def plots(result, runs, ctx, out: Path, policy_path) -> None:
    """PSD per controller with |Wk|², time trace over a bump, the policy run's validation curve."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from scipy.signal import welch

    spec, params, acts = ctx  # the controllers evaluate() ran (its baselines file, its loaded policy)
    dt = spec.config.dt
    out.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(9, 5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    # the whole episode in one window (10 s: 0.1 Hz resolution, the ride modes' 1-2 Hz resolved),
    # averaged over the roads; the policy drawn last and thickest, a few references beside it
    shown = [n for n in PSD_ROWS if n in runs]
    for name in sorted(shown, key=lambda n: n == "policy"):
        az = runs[name]["az"]
        f, S = welch(az, 1 / dt, nperseg=az.shape[1])
        style = dict(lw=2.4, color="k", zorder=5) if name == "policy" else dict(lw=1.1, color=PSD_COLOURS[name])
        label = f"mpc (first {az.shape[0]} roads)" if name == "mpc" else name
        ax.semilogy(f[1:], S.mean(axis=0)[1:], label=label, **style)
    ax.set_xlim(0.2, 20)
    ax.set_xscale("log")
    tw = ax.twinx()
    tw.plot(f[1:], np.abs(np.asarray(comfort.weighting("Wk", f[1:]))) ** 2, "--", color="0.5", lw=0.8)
    tw.set_ylabel("ISO 2631-1 |Wk|² (dashed)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("seat vertical acceleration PSD [(m/s²)²/Hz]")
    ax.set_title(f"Driver-seat acceleration PSD, mean over the {len(result['roads'])} held-out roads (0.1 Hz bins)")
    ax.legend(fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    fig.savefig(out / "psd.png", dpi=110)
    # a 60 mm (1 - cos) bump, 1 m long, at 40 km/h on every tyre (the rear axle later)
    from vehjax import road as road_mod

    speed = 40 * core.KMH
    t = dt * np.arange(spec.config.n_steps + 1)
    bump_road = np.asarray(
        road_mod.channels_from_tracks(
            lambda s: road_mod.bump(s, 0.06, 1.0, 1.0, t0=6.0),
            lambda s: road_mod.bump(s, 0.06, 1.0, 1.0, t0=6.0),
            speed,
            np.asarray(spec.x_tyre),
            np.asarray(spec.y_tyre),
            t,
        )
    )
    fig = Figure(figsize=(8, 3.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    n_trace = min(300, spec.config.n_steps)  # 3 s, or the whole of a shorter episode
    for name in ("passive_nominal", "skyhook_tuned", "lqg_tuned", "policy"):
        if name not in acts:
            continue
        c = acts[name]  # in its own environment (the policy's: its action's meaning)
        obs, state = core.reset_with_road(c.spec, c.params, bump_road, speed)
        trace = _bump_trace(c.spec, c.params, c.policy, c.policy_params, c.policy_state, obs, state, n_steps=n_trace)
        ax.plot(t[1 : n_trace + 1], np.asarray(trace.info.seat_acceleration[:, 2]), label=name, lw=1)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("seat vertical acceleration [m/s²]")
    ax.set_title("60 mm bump at 40 km/h")
    ax.legend(fontsize=8)
    ax.grid(True, alpha=0.3)
    fig.savefig(out / "bump.png", dpi=110)
    if policy_path is not None:  # the policy's run: its validation curve (train.curves), if it logged one
        from .curves import figure, read_curve

        try:
            figure([read_curve(Path(policy_path).parent)], out / "training.png")
        except (OSError, ValueError):
            pass


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument(
        "policy", nargs="?", help="DIR/policy.zip from python -m train (omit to evaluate the baselines only)"
    )
    parser.add_argument(
        "--seeds", default="1000-1049", help="held-out road seeds, FIRST-LAST or a list (default 1000-1049)"
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument(
        "--baselines",
        default=None,
        help="tuned baselines file (default: the environment's, train/tuned_baselines.json or on a fleet "
        "train/tuned_baselines_fleet.json)",
    )
    parser.add_argument(
        "--fitted",
        default=None,
        help="LQG gain from python -m train.fit_gain (lqg_fitted; absent: no row; default: the environment's, "
        "train/lqg_fitted.json or on a fleet train/lqg_fitted_fleet.json)",
    )
    parser.add_argument(
        "--preview-fitted",
        default=None,
        help="the preview LQ controller's gains from python -m train.fit_gain --preview (lqg_preview_fitted, on an "
        f"environment with preview; absent: no row; default {LQG_PREVIEW_FITTED.name} in train/)",
    )
    parser.add_argument("--bound-iters", type=int, default=200, help="gradient iterations of the bound (0: skip it)")
    parser.add_argument(
        "--mpc-roads",
        type=int,
        default=9,
        help="run the mpc row (train.mpc: receding-horizon optimisation through the simulator, a residual on "
        "lqg_fitted) on the first N roads (default 9: every class and speed of the default seeds; 0: skip it)",
    )
    parser.add_argument("--plots", type=Path, default=None, help="directory for psd.png, bump.png, training.png")
    parser.add_argument("--duration", type=float, default=None, help="episode length in s (default 10)")
    parser.add_argument(
        "--env",
        default=None,
        help="evaluate on this CabRide variant (default: the one the policy was trained on, else CabRide-v0); on a "
        "fleet each held-out road's truck has its seed",
    )
    args = parser.parse_args(argv)
    compile_cache.enable()

    def log(msg):
        print(msg, file=sys.stderr)

    try:
        seeds = parse_seeds(args.seeds)
        result, runs, ctx = evaluate(
            args.policy,
            seeds,
            args.baselines,
            args.bound_iters,
            log=log,
            duration=args.duration,
            fitted_path=args.fitted,
            preview_fitted_path=args.preview_fitted,
            env_id=args.env,
            mpc_roads=args.mpc_roads,
        )
    except ValueError as err:
        print(f"evaluate: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    if args.plots:
        plots(result, runs, ctx, args.plots, args.policy)
    print(json.dumps(result) if args.json else table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
