"""Fit the LQG controller's feedback gain to the clipped closed loop, through the differentiable simulator.

    python -m train.fit_gain [--iters 200] [--roads 54] [--env CabRide-v0] [--model M] [--out runs/lqg_fitted.json]

The clipped-optimal LQG (:func:`vehjax.control.lqg`) commands the force deviation
:math:`g = -K\\hat X` (:math:`\\hat X` its Kalman filter's estimate), which the damper makes where it
can, clipped to its range. Its K solves a Riccati equation for an *active* actuator: the clipped
closed loop is not what it optimises. Here K itself is fitted to that closed loop: Adam on

.. math:: J(K) = \\frac{1}{R}\\sum_{roads} \\frac{-\\bar r(K)}{\\sqrt{S_{road}}}

(:math:`\\bar r` the mean CabRide reward per step of the episode driven by the LQG with gain K and
its own filter, with the environment's bump-stop penalty unless ``--stroke-penalty``;
:math:`S_{road}` the road's severity, :func:`envs.core.episode_cost`: the benchmark's score,
:mod:`train.protocol`, one objective for every controller), over the first ``--roads`` (default
all 54) of the protocol's tuning roads (:func:`train.protocol.tuning_roads`: the roads every
tuned controller is tuned on; never the evaluation's), the gradient taken through the simulator,
the filter and the clip (zero where a damper is clipped). The filter and the starting K are the
design at the LQG's tuned cost weights (its ``gains`` in the variant's tuned file,
``train/tuned_baselines.json`` or on a fleet ``train/tuned_baselines_fleet.json``, or
``--baselines``: tuned for the same model and variant); the best iterate on the training roads
is kept. The file written records the model (its name and file's sha256) and the variant it was
fitted for (:func:`train.common.provenance`): loading it for another is an error. ``--model`` fits
another truck's (the shipped files are truck48's). ``train.evaluate --fitted FILE`` reports the
result as ``lqg_fitted`` (by default it reads the one shipped, ``train/lqg_fitted.json``, which
``--out`` that file remakes; the default ``--out`` writes beside the runs, over no tracked file).

``--preview`` (on an environment with preview, e.g. ``--env CabRidePreview-v0``) fits the preview LQ
controller (:func:`envs.policies.lqg_preview`: the LQG's command with the previewed road's slopes fed
forward, :math:`g = -K\\hat X - \\sum_j K^w_j w_j`) instead: K and the preview gains :math:`K^w` of
the same design, together, on the same cost (``train/lqg_preview_fitted.json``, which
``train.evaluate`` reports as ``lqg_preview_fitted`` and ``action="lqg_preview_residual"`` adds to).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from envs import core, policies
from envs.cabride import make_config
from vehjax import compile_cache

from .common import (
    LQG_FITTED,
    LQG_FITTED_FLEET,
    LQG_PREVIEW_FITTED,
    Roads,
    atomic_save,
    episodes,
    provenance,
    tuned_lqg_weights,
    variant,
    variant_files,
)
from .optim import adam_keep_best
from .protocol import TUNING_ROADS, tuning_roads


def closed_loop_cost(spec, params, K, roads: Roads):
    """Pure: J(K) of the module docstring over ``roads``; ``spec`` an ``observation="estimated",
    action="lqg_residual"`` environment (a zero residual: the LQG itself)."""
    p = params._replace(lqg={**params.lqg, "K": K})
    r = episodes(spec, p, policies.zero(spec), (), (), roads.keys, roads.gd0, roads.speed, trucks=roads.trucks)
    return jnp.mean(core.episode_cost(r.rewards, r.state.road, spec.config.dt))


def preview_loop_cost(spec, params, arrays: dict, gains: dict, roads: Roads):
    """Pure: J of the preview LQ controller (:func:`envs.policies.lqg_preview`, its design
    ``arrays``) with its feedback gain ``K`` and preview gains ``Kw`` replaced by ``gains``, over
    ``roads``; ``spec`` an environment with ``preview`` and ``action="damping"``."""
    a = {**arrays, **gains}
    policy = policies.lqg_preview(spec, params)
    r = episodes(
        spec,
        params,
        policy,
        a,
        policies.lqg_preview_init(spec, a),
        roads.keys,
        roads.gd0,
        roads.speed,
        trucks=roads.trucks,
    )
    return jnp.mean(core.episode_cost(r.rewards, r.state.road, spec.config.dt))


def fit(config, roads=TUNING_ROADS, iters=200, lr=0.01, log=print, preview=False):
    """Fit the gains from the design at the config's ``lqg_weights`` (stroke, force) on the first
    ``roads`` of the tuning roads (:func:`train.protocol.tuning_roads`) for ``config``: K of the
    LQG (``config`` an ``"estimated"`` / ``"lqg_residual"`` CabRideConfig), or with ``preview`` K
    and the preview gains Kw of the preview LQ controller (``config`` with ``preview``). Adam
    steps of ``lr`` times each gain's mean |·| at the start. Returns ``(gains, start, costs)``:
    the best and the starting gains (dicts of float32 arrays, ``"K"`` and with ``preview``
    ``"Kw"``) and J per iteration."""
    _, spec, params = core.make_cached(config)
    train_roads = tuning_roads(config, roads)  # (the protocol's: the roads every tuned controller is tuned on)
    if preview:
        if not config.preview:
            raise ValueError("--preview fits the preview LQ controller: it needs an environment with preview")
        arrays = policies.lqg_params(spec, params, preview=True)  # (the design at the config's lqg_weights)
        start = {"K": arrays["K"], "Kw": arrays["Kw"]}

        def cost(gains):
            return preview_loop_cost(spec, params, arrays, gains, train_roads)
    else:
        start = {"K": params.lqg["K"]}

        def cost(gains):
            return closed_loop_cost(spec, params, gains["K"], train_roads)

    scale = {k: jnp.mean(jnp.abs(v)) for k, v in start.items()}  # Adam steps each gain relative to its size
    x0, unravel = ravel_pytree({k: v / scale[k] for k, v in start.items()})

    def gains_of(x):
        return {k: v * scale[k] for k, v in unravel(x).items()}

    value_grad = jax.jit(jax.value_and_grad(lambda x: cost(gains_of(x))))

    def progress(i, cost, best):
        if log is not None and (i == 1 or i % 10 == 0):
            log(f"fit_gain: iteration {i}/{iters}, J {float(cost):.4f}")

    best, costs = adam_keep_best(value_grad, x0, iters, lr, 1e-12, progress)
    as_numpy = {k: np.asarray(v) for k, v in gains_of(best).items()}
    return as_numpy, {k: np.asarray(v) for k, v in start.items()}, [float(c) for c in costs]


def _named(path: Path) -> dict:
    """A file a fit started from, as its record keeps it: its path (relative to the repository
    where it lies in it, so the record is the same on every clone) and its content's sha256."""
    path = Path(path).resolve()
    root = Path(__file__).resolve().parent.parent
    shown = path.relative_to(root) if path.is_relative_to(root) else path
    return {"path": str(shown), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.fit_gain", description=__doc__.split("\n\n")[0])
    parser.add_argument("--iters", type=int, default=200, help="Adam iterations (the best iterate is kept)")
    parser.add_argument(
        "--roads",
        type=int,
        default=TUNING_ROADS,
        help=f"the first N of the protocol's tuning roads (default {TUNING_ROADS}: all; train.protocol.tuning_roads)",
    )
    parser.add_argument("--duration", type=float, default=10.0, help="episode length in s")
    parser.add_argument(
        "--stroke-penalty",
        type=float,
        default=core.CabRideConfig.stroke_penalty,
        help=f"bump-stop penalty of the fitted cost (default the environment's, {core.CabRideConfig.stroke_penalty}: "
        "the score every controller is tuned on)",
    )
    parser.add_argument("--lr", type=float, default=0.01, help="Adam step, relative to each starting gain's mean |.|")
    parser.add_argument(
        "--preview",
        action="store_true",
        help="fit the preview LQ controller's feedback and preview gains (K, Kw) on an environment with preview "
        f"(the shipped one: {LQG_PREVIEW_FITTED})",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="JSON file to write (default runs/lqg_fitted.json, with --preview runs/lqg_preview_fitted.json; "
        f"the shipped ones, which the others read: {LQG_FITTED}, {LQG_FITTED_FLEET})",
    )
    parser.add_argument(
        "--env",
        default="CabRide-v0",
        help="the CabRide variant to fit on (on a fleet: the LQG designed on the nominal truck, its gains fitted "
        "over the tuning roads' trucks)",
    )
    parser.add_argument(
        "--model", default=None, help="CabRide model= to fit for: a preset or a model file (default truck48)"
    )
    parser.add_argument(
        "--baselines",
        type=Path,
        default=None,
        help="the train.tune_baselines file whose LQG cost weights design the filter and the starting gain, tuned "
        "for the same model and variant (default the variant's shipped one)",
    )
    args = parser.parse_args(argv)
    compile_cache.enable()
    for name, value, ok in (
        ("--iters", args.iters, args.iters >= 1),
        ("--roads", args.roads, args.roads >= 1),
        ("--duration", args.duration, np.isfinite(args.duration) and args.duration > 0),
        ("--stroke-penalty", args.stroke_penalty, np.isfinite(args.stroke_penalty) and args.stroke_penalty >= 0),
        ("--lr", args.lr, np.isfinite(args.lr) and args.lr > 0),
    ):
        if not ok:
            print(f"fit_gain: error: {name} must be positive (a penalty may be 0), got {value}", file=sys.stderr)
            return 2
    out = args.out or Path("runs/lqg_preview_fitted.json" if args.preview else "runs/lqg_fitted.json")
    options = {} if args.preview else {"observation": "estimated", "action": "lqg_residual"}
    t0 = time.perf_counter()
    try:
        env = variant(args.env)
        if args.model is not None:
            env["model"] = args.model
        kwargs = {**env, **options, "duration": args.duration, "stroke_penalty": args.stroke_penalty}
        baselines = args.baselines or variant_files(bool(kwargs.get("fleet")))[0]
        weights = tuned_lqg_weights(baselines, make_config(**kwargs))  # (tuned for this model and variant)
        config = make_config(**kwargs, lqg_weights=tuple(weights))
        gains, _, costs = fit(
            config,
            roads=args.roads,
            iters=args.iters,
            lr=args.lr,
            log=lambda m: print(m, file=sys.stderr),
            preview=args.preview,
        )
    except ValueError as err:
        print(f"fit_gain: error: {err}", file=sys.stderr)
        return 2
    settings = ("iters", "roads", "duration", "stroke_penalty", "lr", "env", "preview")
    result = {
        **provenance(config),  # the model and variant it is fitted for: loading it for another is an error
        **{k: v.tolist() for k, v in gains.items()},
        "lqg_weights": weights,
        "cost_start": costs[0],
        "cost_best": min(costs),
        "settings": {**{k: getattr(args, k) for k in settings}, "baselines": _named(baselines)},
        "minutes": (time.perf_counter() - t0) / 60,
    }
    atomic_save(lambda tmp: tmp.write_text(json.dumps(result) + "\n"), out)
    print(f"fitted {', '.join(gains)}: J {costs[0]:.4f} -> {min(costs):.4f} in {result['minutes']:.1f} min; {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
