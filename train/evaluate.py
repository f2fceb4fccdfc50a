"""Evaluate trained policies against every registered controller and the bound on held-out roads.

    python -m train.evaluate [POLICY ...] [--seeds 1000-1099] [--json] [--save FILE] [--plots DIR]

Held-out roads: seed s (of the evaluation's range, :mod:`train.common`, never used in training,
tuning or fitting) gives road class B, C, D for s mod 3 and speed 40, 60, 80 km/h for (s div 3)
mod 3; the reported rows are the evaluation set's :data:`train.protocol.REPORTED_SEEDS` (the
default). On every road each controller drives the same episode, all of them pure JAX policies
in :func:`envs.core.rollout` (one compiled scan per controller).

The rows: ``policy``, when POLICY files are given (each a ``DIR/policy.zip`` of ``python -m
train``, an SB3 policy with its VecNormalize statistics, read from their data-only files,
``--trust-pickle`` for SB3's pickled ones: :mod:`train.policy_files`, run in JAX by
:func:`train.networks.from_sb3`, in an environment with the options of the ``run.json`` beside
it; several files, one per training seed, of one environment: the row is their mean per road, with
each seed's figures and their range), then every entry of :data:`train.registry.REGISTRY` in its
order (the model file's passive setting, the tuned classical laws and LQG of ``--baselines``, the
fitted LQG of ``--fitted``, with preview the preview LQ controllers, ``mpc`` on the first
``--mpc-roads`` roads and the ``bound``, kept per road set, :mod:`train.bound`). A registered
controller's row appears here without any change to this module.

Figures per row, averaged over the roads: the benchmark's **score** (:func:`envs.core.episode_cost`,
:mod:`train.protocol`), the driver-seat Wk-weighted r.m.s. (m/s²), and against ``lqg_fitted`` and
``passive_tuned`` (``vs_lqg_fitted``, ``vs_passive_tuned``) each of their changes, the ratio of the
means minus one (%, :func:`train.protocol.change`), with its 95 % paired bootstrap interval over
the roads (``mpc``: on its roads); for every row on all the roads, ``gap_closed``: the share of
the score's gap between ``passive_tuned`` and the bound it closes, with its interval. Also VDV (m/s^1.75), ISO 2631-1
comfort reaction, r.m.s. and max semi-active stroke (m: the largest |stroke| of any semi-active
mount on each road, averaged like the rest; also the largest over the roads, ``max_stroke_worst``,
and per road class, ``max_stroke_by_class``), time over the stroke limit (s), the time in contact
summed over every bump stop of the model (s, ``stop_contact``), the largest bump-stop force (N,
``peak_stop_force``), mean reward per step, and ``per_road`` each of them road by road.
``bound_violations``: the rows and roads that score under the bound (none, if the bound holds).
``max_stroke_at_max_damping``: the largest stroke per road class with every damper held at its
maximum, about the least a fixed setting gives.

``--road`` evaluates on another road (a road spec: a measured road or events, the held-out roads'
seeds drawing its windows or its random profile, docs/environments.md). ``--env`` evaluates on a
CabRide variant (default the policy's own, from its ``run.json``, else
CabRide-v0); on a fleet each held-out road's truck has the road's seed, every controller knows
only the nominal truck, and the figures are also given by the trucks' payload (``by_payload``).
``--save FILE`` writes the JSON result with the command that made it (what ``python -m
train.report`` builds the tables from). Plots (``--plots``): seat acceleration PSD per controller
with |Wk|², a time trace over a bump, the training curve.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import core, policies
from envs.cabride import make_config
from vehjax import comfort, compile_cache
from vehjax.extras import needs_extra

from . import bound as _bound  # noqa: F401 - (importing train.bound registers the bound's row)
from . import protocol, registry
from .common import (
    ENV_OPTIONS,
    EVALUATION_SEEDS,
    LQG_PREVIEW_FITTED,
    atomic_save,
    roads_by_seed,
    seeds_in,
    tuned_controllers,
    variant,
    variant_files,
)
from .networks import from_sb3
from .policy_files import load
from .registry import Controller, episode_arrays, mpc_episodes, run  # noqa: F401 - (evaluate's API too)

REFERENCES = ("lqg_fitted", "passive_tuned")  # the rows every other is compared with (vs_<name>)
COMPARED = ("score", "weighted_rms")  # the figures compared
BOUND_TOLERANCE = 1e-6  # relative: a row scoring under the bound by more is a violation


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
        "score": np.asarray(run["score"], np.float64),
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
    environment options it was trained on (``run.json`` beside it), as a pure JAX policy; its
    data-only files, the pickled ones only with ``trust_pickle`` (:func:`train.policy_files.load`)."""

    def __init__(self, path: Path, trust_pickle: bool = False):
        path = Path(path)
        with needs_extra("train", "evaluating a policy file needs stable_baselines3"):
            self.sb3_policy, self.norm = load(path, trust_pickle)
        self.policy, self.policy_params = from_sb3(self.sb3_policy, self.norm)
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
        from .common import resolve_run_gain  # (its base gain: the run's own copy, named relative to the run)

        options = {k: env[k] for k in ("action", "lqg_weights", "lqg_gain", "residual_scale") if k in env}
        self.action_options = resolve_run_gain(path.parent, options)

    def controller(self, config) -> Controller:
        """The policy in its own environment: ``config``'s dynamics, roads and reward, its
        action's meaning (``lqg_residual``: a residual on the LQG it was trained with)."""
        _, spec, params = core.make_cached(make_config(**{**dataclasses.asdict(config), **self.action_options}))
        return Controller(spec, params, self.policy, self.policy_params)

    def check(self, spec) -> None:
        """A clear error when the policy's observation does not match the environment's."""
        shape = tuple(self.sb3_policy.observation_space.shape)
        if shape != (spec.obs_size,):
            raise ValueError(
                f"policy observes {shape}, the evaluation environment gives ({spec.obs_size},) "
                f"(history={spec.config.history})"
            )


def load_policies(paths, trust_pickle: bool = False) -> list[LearnedPolicy]:
    """The policy files of one row (one per training seed): a ``ValueError`` where they were
    trained on different environments or actions."""
    learned = [LearnedPolicy(p, trust_pickle) for p in paths]
    for other, path in zip(learned[1:], paths[1:]):
        if (other.env_options, _meaning(other.action_options)) != (
            learned[0].env_options,
            _meaning(learned[0].action_options),
        ):
            raise ValueError(f"{path}: trained on another environment or action than {paths[0]} (one row, one env)")
    return learned


def _meaning(action_options: dict) -> dict:
    """What a policy's action options mean: its base gain by the gains its file holds (each run
    keeps its own copy of the file), the rest as they are."""
    out = dict(action_options)
    if out.get("lqg_gain"):
        try:
            saved = json.loads(Path(out["lqg_gain"]).read_text())
        except (OSError, ValueError) as err:
            raise ValueError(f"{out['lqg_gain']}: not a train.fit_gain gain file ({err})") from None
        out["lqg_gain"] = {k: saved.get(k) for k in ("K", "Kw")}
    return out


def evaluate(
    policy_paths=(),
    seeds=protocol.REPORTED_SEEDS,
    baselines_path=None,
    log=print,
    duration=None,
    fitted_path=None,
    model=None,
    env_id=None,
    mpc_roads=0,
    preview_fitted_path=None,
    bound: bool = True,
    bound_dir=None,
    trust_pickle: bool = False,
    road=None,
):
    """The rows of the module docstring on the roads of ``seeds`` (``trust_pickle``: a policy may be
    read from SB3's pickled files, :class:`LearnedPolicy`; ``road``: a road spec, envs.core's road
    protocol, in place of the environment's). Returns ``(result, runs, (spec, params,
    controllers))``: the JSON-able result, each row's episode arrays and what ran them."""
    if policy_paths is None:
        policy_paths = ()
    if isinstance(policy_paths, (str, Path)):
        policy_paths = [policy_paths]
    policy_paths = [Path(p) for p in policy_paths]
    learned = load_policies(policy_paths, trust_pickle)
    config = _environment(learned, env_id, model, duration, road)
    _, spec, params = core.make_cached(config)
    for one in learned:
        one.check(spec)  # (the action options do not change the observation)
    tuned, fitted_path, preview_fitted_path = roster_sources(config, baselines_path, fitted_path, preview_fitted_path)
    seeds = seeds_in(seeds, EVALUATION_SEEDS, "evaluation")
    roads = roads_by_seed(config, seeds)
    ctx = registry.Context(
        config,
        spec,
        params,
        tuned=tuned,
        fitted=fitted_path,
        preview_fitted=preview_fitted_path,
        mpc_roads=min(int(mpc_roads), len(seeds)),
        with_bound=bound,
        bound_dir=None if bound_dir is None else Path(bound_dir),
        log=log,
    )
    acts, runs, seed_runs = _run_rows(ctx, learned, policy_paths, roads)
    limits = np.asarray(params.stroke_limits)
    per = {name: summarise(r, limits, config.dt) for name, r in runs.items()}
    each = [summarise(r, limits, config.dt) for r in seed_runs]
    if seed_runs:  # the policy row: each road's mean over the training seeds
        per = {"policy": {k: np.mean([e[k] for e in each], axis=0) for k in each[0]}, **per}
        runs = {"policy": seed_runs[0], **runs}
    result = {
        "env": env_id or _variant_name(config),
        "seeds": _seed_text(seeds),
        "n_roads": len(seeds),
        "score": protocol.SCORE,
        "roads": roads.infos,
        "controllers": {name: _row(name, m, per, runs, roads.infos, spec) for name, m in per.items()},
    }
    c = result["controllers"]
    if seed_runs:
        c["policy"]["seeds"] = [
            {"run": str(path.parent), **{q: float(np.mean(e[q])) for q in COMPARED}}
            for path, e in zip(policy_paths, each)
        ]
        c["policy"]["range"] = {
            q: [min(e[q] for e in c["policy"]["seeds"]), max(e[q] for e in c["policy"]["seeds"])] for q in COMPARED
        }
    if "bound" in per:
        result["bound_violations"] = _violations(per)
        if "passive_tuned" in per:
            for name in c:
                if name not in ("bound", "passive_tuned") and c[name]["roads"] == len(seeds):
                    c[name]["gap_closed"] = protocol.gap_closed(
                        per[name]["score"], per["passive_tuned"]["score"], per["bound"]["score"]
                    )
    # the least stroke any damper setting gives, for scale: every damper held at its maximum
    ones = jnp.ones((config.n_steps, spec.n_dampers), jnp.float32)
    stiff = run(Controller(spec, params, policies.open_loop, ones, jnp.zeros((), jnp.int32)), roads)
    result["max_stroke_at_max_damping"] = _by_class(roads.infos, summarise(stiff, limits, config.dt)["max_stroke"])
    return result, runs, (spec, params, acts)


def roster_sources(config: core.CabRideConfig, baselines_path=None, fitted_path=None, preview_fitted_path=None):
    """``(tuned controllers or None, lqg_fitted's file, lqg_preview_fitted's file)`` for ``config``:
    each given path, else the variant's shipped file (:func:`train.common.variant_files`). A given
    baselines file that does not exist is a one-line ``ValueError`` (the rows it tunes are asked for)."""
    defaults = variant_files(bool(config.fleet))
    if baselines_path is not None and not Path(baselines_path).is_file():
        raise ValueError(f"--baselines {baselines_path}: no such file")
    baselines_path = Path(defaults[0] if baselines_path is None else baselines_path)
    tuned = tuned_controllers(baselines_path, config) if baselines_path.exists() else None
    fitted = Path(defaults[1] if fitted_path is None else fitted_path)
    return tuned, fitted, Path(LQG_PREVIEW_FITTED if preview_fitted_path is None else preview_fitted_path)


def _environment(learned, env_id, model, duration, road) -> core.CabRideConfig:
    """The evaluation's environment: the policies' own (their observation history: the same
    dynamics and reward), with a variant's truck, sensors and preview (``env_id``), a model, an
    episode length or a road spec in place of its own where given."""
    options = {} if not learned else dict(learned[0].env_options)
    if env_id is not None:  # a variant's truck, sensors and preview instead of the policy's own
        options = {**{k: v for k, v in options.items() if k not in ENV_OPTIONS}, **variant(env_id)}
    if model is not None:  # a preset name or model file instead of the environment's own
        options["model"] = model
    if road is not None:
        options["road"] = road
    return make_config(**options) if duration is None else make_config(duration=duration, **options)


def _run_rows(ctx, learned, policy_paths, roads):
    """Every row's episodes on ``roads``: ``(controllers by row, runs by row, the policy's runs,
    one per training seed)``."""
    acts, runs, seed_runs = {}, {}, []
    for one, path in zip(learned, policy_paths):
        # the policy's own environment: the same dynamics, roads and reward, its action's meaning (``lqg_residual``)
        t0 = time.perf_counter()
        acts.setdefault("policy", one.controller(ctx.config))
        seed_runs.append(run(one.controller(ctx.config), roads))
        ctx.log(f"policy {path}: {len(roads.infos)} roads in {time.perf_counter() - t0:.1f} s")
    for name, entry in registry.REGISTRY.items():
        t0 = time.perf_counter()
        if entry.build is not None:
            controller = entry.build(ctx)
            if controller is None:
                continue
            acts[name] = controller
            runs[name] = run(controller, roads)
        else:
            out = entry.episodes(ctx, roads, runs)
            if out is None:
                continue
            runs[name] = out
        ctx.log(f"{name}: {len(runs[name]['score'])} roads in {time.perf_counter() - t0:.1f} s")
    return acts, runs, seed_runs


def _row(name: str, m: dict, per: dict, runs: dict, infos: list, spec) -> dict:
    """One row of the result: ``m``'s per-road figures (:func:`summarise`) averaged, with their
    changes against the references, the stroke's worst and by class, and each road's figures."""
    n = len(m["score"])  # (mpc: its first roads)
    infos = infos[:n]
    entry = {k: float(np.mean(v)) for k, v in m.items()}
    entry["roads"] = n
    if name == "bound":
        entry["record"] = {k: v for k, v in runs["bound"]["record"].items() if k not in ("scores", "warm_start")}
    for ref in REFERENCES:
        if ref in per and ref != name:
            entry[f"vs_{ref}"] = {q: protocol.paired_change(m[q], per[ref][q][:n]) for q in COMPARED}
    entry["max_stroke_worst"] = float(np.max(m["max_stroke"]))
    entry["comfort"] = comfort.comfort_reaction(entry["weighted_rms"])
    entry["max_stroke_by_class"] = _by_class(infos, m["max_stroke"])
    entry["per_road"] = {k: [float(x) for x in v] for k, v in m.items()}
    if spec.fleet is not None:
        entry["by_payload"] = _by_payload(infos, spec.fleet.max_payload, m["weighted_rms"])
    return entry


def _violations(per: dict) -> dict:
    """``{row: [road index, …]}``: the roads on which a row scores under the bound (by more than
    :data:`BOUND_TOLERANCE`, relative)."""
    bound = per["bound"]["score"]
    out = {}
    for name, m in per.items():
        if name == "bound":
            continue
        under = np.flatnonzero(m["score"] < bound[: len(m["score"])] * (1 - BOUND_TOLERANCE))
        if under.size:
            out[name] = under.tolist()
    return out


def _variant_name(config) -> str:
    """The registered variant ``config`` is (its truck, sensors and preview), else ``"custom"``."""
    from envs import VARIANTS

    for env_id, kwargs in VARIANTS.items():
        if all(getattr(config, k) == getattr(make_config(**kwargs), k) for k in ENV_OPTIONS):
            return env_id
    return "custom"


def _seed_text(seeds) -> str:
    """``"1000-1099"`` for a run of consecutive seeds, else the comma list."""
    if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 1:
        return f"{seeds[0]}-{seeds[-1]}"
    return ",".join(map(str, seeds))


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


def _change_cell(entry: dict | None) -> str:
    if not entry:
        return "—"
    lo, hi = entry["ci95"]
    return f"{entry['change']:+.1f} % [{lo:+.1f}, {hi:+.1f}]"


def table(result) -> str:
    """The result as Markdown: one row per controller, then the gap closed, the bound's record."""
    rows = [
        "| controller | roads | score | vs lqg_fitted | Wk rms [m/s²] | vs lqg_fitted | VDV [m/s^1.75] | comfort "
        "| rms stroke [mm] | max stroke [mm] | worst road [mm] | over limit [s] | on stops [s] "
        "| peak stop force [kN] | reward/step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, c in result["controllers"].items():
        vs = c.get("vs_lqg_fitted", {})
        rows.append(
            f"| {name} | {c['roads']} | {c['score']:.4f} | {_change_cell(vs.get('score'))} | {c['weighted_rms']:.4f} | "
            f"{_change_cell(vs.get('weighted_rms'))} | {c['vdv']:.3f} | {c['comfort']} | "
            f"{1e3 * c['rms_stroke']:.1f} | {1e3 * c['max_stroke']:.1f} | {1e3 * c['max_stroke_worst']:.1f} | "
            f"{c['time_over_limit']:.2f} | {c['stop_contact']:.2f} | {1e-3 * c['peak_stop_force']:.1f} | "
            f"{c['mean_reward']:.4f} |"
        )
    policy = result["controllers"].get("policy", {})
    if policy.get("seeds"):
        rows.append(
            f"\npolicy: {len(policy['seeds'])} training seeds, score "
            + ", ".join(f"{s['score']:.4f}" for s in policy["seeds"])
            + f" (range {policy['range']['score'][0]:.4f}–{policy['range']['score'][1]:.4f})"
        )
    if policy.get("gap_closed"):
        g = policy["gap_closed"]
        rows.append(
            f"policy closes {100 * g['value']:.0f} % [{100 * g['ci95'][0]:.0f}, {100 * g['ci95'][1]:.0f}] "
            "of the score's gap between tuned passive and the bound"
        )
    if "bound" in result["controllers"]:
        r = result["controllers"]["bound"]["record"]["convergence"]
        rows.append(
            f"\nbound: {r['optimiser']}, {r['iterations']} iterations, {r['message']}; its last {r['window']} "
            f"iterations improved it by {100 * r['last_improvement']:.2g} %"
        )
        violations = result.get("bound_violations", {})
        rows.append(
            "no row scores under the bound on any road"
            if not violations
            else "UNDER THE BOUND: " + "; ".join(f"{k} on {len(v)} roads" for k, v in violations.items())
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
    from scipy.signal import welch

    with needs_extra("plot", "plotting needs matplotlib"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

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


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m train.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument(
        "policy",
        nargs="*",
        help="DIR/policy.zip from python -m train, one per training seed of one row (none: the baselines only)",
    )
    reported = protocol.REPORTED_SEEDS
    parser.add_argument(
        "--seeds",
        default=f"{reported.start}-{reported.stop - 1}",
        help="held-out road seeds, FIRST-LAST or a list (default %(default)s, the reported roads)",
    )
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--save", type=Path, default=None, help="also write the JSON result, with its command, here")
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
    parser.add_argument(
        "--no-bound",
        action="store_true",
        help="leave out the bound row (default: the road set's kept bound, train/bounds/, computed once where missing)",
    )
    parser.add_argument("--bound-dir", type=Path, default=None, help="kept bounds' folder (default train/bounds/)")
    parser.add_argument(
        "--mpc-roads",
        type=int,
        default=protocol.MPC_ROADS,
        help="run the mpc row (train.mpc: receding-horizon optimisation through the simulator, a residual on "
        "lqg_fitted) on the first N roads (default 9: every class and speed, the bound's mpc warm start; beyond "
        "them the bound is only checked against it; 0: skip it)",
    )
    parser.add_argument("--plots", type=Path, default=None, help="directory for psd.png, bump.png, training.png")
    parser.add_argument("--duration", type=float, default=None, help="episode length in s (default 10)")
    parser.add_argument(
        "--trust-pickle",
        action="store_true",
        help="read a policy from SB3's pickled policy.zip and vecnormalize.pkl where it has no data-only policy.npz "
        "and vecnormalize.npz (a run of before them): unpickling runs any code a file holds (docs/training.md)",
    )
    parser.add_argument(
        "--env",
        default=None,
        help="evaluate on this CabRide variant (default: the one the policy was trained on, else CabRide-v0); on a "
        "fleet each held-out road's truck has its seed",
    )
    parser.add_argument(
        "--road",
        default=None,
        help="a road spec in place of the environment's (envs.core's road protocol: iso8608, measured('f.csv'), "
        "bump(...), pothole(...), step(...); docs/environments.md)",
    )
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    compile_cache.enable()

    def log(msg):
        print(msg, file=sys.stderr)

    try:
        seeds = parse_seeds(args.seeds)
        result, runs, ctx = evaluate(
            args.policy,
            seeds,
            args.baselines,
            log=log,
            duration=args.duration,
            fitted_path=args.fitted,
            preview_fitted_path=args.preview_fitted,
            env_id=args.env,
            mpc_roads=args.mpc_roads,
            bound=not args.no_bound,
            bound_dir=args.bound_dir,
            trust_pickle=args.trust_pickle,
            road=args.road,
        )
    except ValueError as err:
        print(f"evaluate: error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    if args.plots:
        plots(result, runs, ctx, args.plots, args.policy[0] if args.policy else None)
    if args.save:
        command = "python -m train.evaluate " + shlex.join(sys.argv[1:] if argv is None else argv)
        saved = {"command": command, **result}
        atomic_save(lambda tmp: tmp.write_text(json.dumps(saved) + "\n"), args.save)
    print(json.dumps(result) if args.json else table(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
