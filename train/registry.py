"""The controller registry: every row ``python -m train.evaluate`` reports and every law ``python
-m train.tune_baselines`` tunes, each declared once.

An :class:`Entry` says how to build the row's policy (:attr:`Entry.build`, from a
:class:`Context`: the environment and the tuned and fitted files), where its gains come from
(:attr:`Entry.source`) and, for a tuned law, its tuning space (:attr:`Entry.space`: each gain's
range, searched per group of dampers, :func:`damper_groups`). Oracle entries (``mpc``; ``bound``,
which :mod:`train.bound` registers as it is imported) produce their episodes themselves
(:attr:`Entry.episodes`). Adding a controller is one
:func:`register` call::

    from train import registry
    registry.register(registry.Entry("my_law", "classical", "my law, fixed gains", build=my_build))

and its row appears in ``train.evaluate``'s output.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from envs import core, policies

from . import mpc
from .common import Roads, fitted_weights, run_episodes


class Controller(NamedTuple):
    """A controller to evaluate: the environment it acts in (spec, params: the policy's own, for
    its action's meaning) and a pure policy with its parameters and initial state."""

    spec: core.EnvSpec
    params: core.EnvParams
    policy: object
    policy_params: object
    policy_state: object = ()


@dataclasses.dataclass(frozen=True)
class Range:
    """A tuned gain's search range, in its own units: ``lo``, ``hi``; ``log``: searched in log10;
    ``extend``: the range may be widened (a decade, or by its width) where the optimum lies on that
    edge (a gain may; a coefficient within the damper's range or a share in [0, 1] may not: there
    the edge is the hardware's or the law's)."""

    lo: float
    hi: float
    log: bool = True
    extend: bool = True


_POLICIES: dict = {}  # (spec, name) -> (params, policy): pure_policy's memo


def pure_policy(spec: core.EnvSpec, params: core.EnvParams, name: str):
    """The pure policy ``name`` (a law of :data:`envs.policies.NAMES`, ``"lqg"`` or
    ``"lqg_preview"``) on ``spec`` and ``params``, one function object per environment (per spec,
    and per params object: :func:`envs.core.make_cached`'s), so that every row of a law, the bound's
    warm start and a later evaluation in the process share one compiled episode
    (:func:`train.common.run_episodes` is compiled per policy function)."""
    hit = _POLICIES.get((spec, name))
    if hit is not None and hit[0] is params:
        return hit[1]
    if name == "lqg":
        policy = policies.lqg(spec, params)
    elif name == "lqg_preview":
        policy = policies.lqg_preview(spec, params)
    else:
        policy = policies.reference(spec, params, name)
    _POLICIES[(spec, name)] = (params, policy)
    return policy


@dataclasses.dataclass
class Context:
    """What building a row needs: the environment (``config``, ``spec``, ``params``), the tuned
    baselines (``tuned``: the ``controllers`` of a ``train.tune_baselines`` file, or None) and the
    fitted-gain files (``fitted``: ``lqg_fitted``'s, ``preview_fitted``: ``lqg_preview_fitted``'s,
    None or a path), the oracles' options and a ``log(msg)``."""

    config: core.CabRideConfig
    spec: core.EnvSpec
    params: core.EnvParams
    tuned: dict | None = None
    fitted: Path | None = None
    preview_fitted: Path | None = None
    mpc_roads: int = 0  # the mpc row on the first this many roads (0: none)
    with_bound: bool = False  # the bound row (train.bound: kept per road set, computed where missing)
    bound_dir: Path | None = None  # where kept bounds are (None: train.bound.KEPT)
    log: Callable = print

    def policy(self, name: str):
        """The pure policy ``name`` (a law of :data:`envs.policies.NAMES`, ``"lqg"`` or
        ``"lqg_preview"``) of this context's environment (:func:`pure_policy`)."""
        return pure_policy(self.spec, self.params, name)


@dataclasses.dataclass(frozen=True)
class Entry:
    """One row: ``name`` (the row's key), ``kind`` (``"reference"``, ``"classical"``,
    ``"model-based"`` or ``"oracle"``), ``source`` (one line: what it is and where its gains come
    from). ``build(ctx) -> Controller | None`` (None: not applicable here, e.g. no file, no preview);
    an oracle has ``episodes(ctx, roads, runs) -> arrays | None`` instead (``runs``: the other rows'
    episodes so far). ``law`` and ``space(ctx) -> {gain: Range}``: a tuned law's name in the
    baselines file and its tuning space (``per_group``: one value per damper group, else one for
    all). ``roster``: one of the fixed controllers whose commands warm start the bound
    (:func:`train.bound.roster_actions`; a registered row is not, unless it says so)."""

    name: str
    kind: str
    source: str
    build: Callable | None = None
    episodes: Callable | None = None
    law: str = ""
    space: Callable | None = None
    per_group: bool = True
    roster: bool = False


REGISTRY: dict[str, Entry] = {}


def register(entry: Entry) -> Entry:
    """Add ``entry`` (a clear error if its name is taken)."""
    if entry.name in REGISTRY:
        raise ValueError(f"a controller named {entry.name!r} is registered already")
    if (entry.build is None) == (entry.episodes is None):
        raise ValueError(f"{entry.name}: an entry has build or (an oracle) episodes, one of them")
    REGISTRY[entry.name] = entry
    return entry


def unregister(name: str) -> None:
    REGISTRY.pop(name, None)


def tuned_laws() -> list[Entry]:
    """The entries ``train.tune_baselines`` tunes, in registration order."""
    return [e for e in REGISTRY.values() if e.space is not None]


def damper_groups(ctx: Context) -> list[tuple[str, list[int]]]:
    """The semi-active dampers grouped by their mount's x position (m, front first), named
    ``front``/``rear`` where there are two such groups, else ``x=…``: the groups a tuned law has
    one gain each for."""
    import vehjax

    model = vehjax.load_model(ctx.config.model)
    at = np.asarray(model.params["mount"]["at"])
    x = np.round([at[s.mount, 0] for s in model.topology.semi_active], 3)
    values = sorted(set(x.tolist()), reverse=True)
    names = ["front", "rear"] if len(values) == 2 else [f"x={v:g}" for v in values]
    return [(n, [i for i, xi in enumerate(x) if xi == v]) for n, v in zip(names, values)]


def _classical(law: str):
    def build(ctx: Context):
        if ctx.tuned is None or law not in ctx.tuned:
            return None
        gains = policies.gains_array(ctx.spec, ctx.tuned[law]["gains"])
        return Controller(ctx.spec, ctx.params, ctx.policy(law), gains)

    return build


def _lqg_controller(ctx: Context, arrays: dict) -> Controller:
    return Controller(ctx.spec, ctx.params, ctx.policy("lqg"), arrays, policies.lqg_init(ctx.spec, arrays))


def _preview_controller(ctx: Context, arrays: dict) -> Controller:
    return Controller(
        ctx.spec, ctx.params, ctx.policy("lqg_preview"), arrays, policies.lqg_preview_init(ctx.spec, arrays)
    )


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
    return episode_arrays(r, c.spec.config.dt)


def episode_arrays(r: core.Rollout, dt: float) -> dict:
    """A batched rollout's per-road arrays (NumPy): the score, the weighted seat acceleration, the
    strokes, rewards, vertical seat acceleration, applied actions and the stops' figures."""
    info = r.info
    out = {
        "score": core.episode_cost(r.rewards, r.state.road, dt),
        "aw": info.weighted_acceleration,
        "stroke": info.strokes,
        "reward": r.rewards,
        "az": info.seat_acceleration[..., 2],
        "action": info.action,
        "contact_steps": r.state.contact_steps,  # (roads, n_stops)
        "peak_stop_force": r.state.peak_stop_force,
    }
    return {k: np.asarray(v) for k, v in out.items()}


def mpc_episodes(config, roads: Roads, fitted_path, settings: mpc.MpcSettings = mpc.DEFAULT) -> dict:
    """The ``mpc`` row's episodes (:mod:`train.mpc`): a residual on the fitted LQG (``lqg_fitted``:
    the gain of ``fitted_path``, its design's filter) in the environment ``config`` describes, under
    ``settings`` (:class:`train.mpc.MpcSettings`)."""
    weights = fitted_weights(fitted_path)
    options = dict(observation="estimated", action="lqg_residual", lqg_gain=str(fitted_path), lqg_weights=weights)
    _, spec, params = core.make_cached(dataclasses.replace(config, history=0, **options))
    r = mpc.run_episodes(spec, params, roads.keys, roads.gd0, roads.speed, settings, roads.trucks)
    return episode_arrays(r, spec.config.dt)


def fitted_arrays(spec, params, path, preview: bool = False) -> dict:
    """The LQG's arrays (with ``preview`` the preview LQ controller's) of the design a ``python -m
    train.fit_gain`` file was fitted from, its fitted gains (``K``; with ``preview`` and ``Kw``) in
    place of the design's; a one-line ``ValueError`` naming the file if they do not fit this
    environment: fitted for another model or variant (:func:`envs.core.check_provenance`) or of
    other shapes."""
    from .common import fitted_weights

    lqg_weights = fitted_weights(path)
    weights = {"stroke_weight": lqg_weights[0], "force_weight": lqg_weights[1]}
    design = policies.lqg_params(spec, params, weights, preview=preview)
    names = ("K", "Kw") if preview else ("K",)
    return {
        **design,
        **{k: jnp.asarray(core.load_lqg_gain(path, design[k].shape, k, spec.config), jnp.float32) for k in names},
    }


def _passive_nominal(ctx: Context):
    gains = policies.gains_array(ctx.spec, policies.default_gains(ctx.spec, ctx.params, "passive"))
    return Controller(ctx.spec, ctx.params, ctx.policy("passive"), gains)


def _lqg_tuned(ctx: Context):
    if ctx.tuned is None or "lqg" not in ctx.tuned:
        return None
    return _lqg_controller(ctx, policies.lqg_params(ctx.spec, ctx.params, ctx.tuned["lqg"]["gains"]))


def _lqg_fitted(ctx: Context):
    if ctx.fitted is None or not Path(ctx.fitted).exists():
        return None
    return _lqg_controller(ctx, fitted_arrays(ctx.spec, ctx.params, ctx.fitted))


def _lqg_preview(ctx: Context):
    if not ctx.spec.config.preview or ctx.tuned is None or "lqg" not in ctx.tuned:
        return None
    return _preview_controller(ctx, policies.lqg_params(ctx.spec, ctx.params, ctx.tuned["lqg"]["gains"], preview=True))


def _lqg_preview_fitted(ctx: Context):
    if not ctx.spec.config.preview or ctx.preview_fitted is None or not Path(ctx.preview_fitted).exists():
        return None
    return _preview_controller(ctx, fitted_arrays(ctx.spec, ctx.params, ctx.preview_fitted, preview=True))


def _c_range(ctx: Context) -> tuple[float, float]:
    sys = ctx.params.sys
    return float(np.min(sys.c_min)), float(np.max(sys.c_max))


def _coefficient(ctx):  # a damping coefficient within the dampers' range: its edges are the hardware's
    lo, hi = _c_range(ctx)
    return Range(lo, hi, log=lo > 0, extend=False)  # (log10 needs a positive minimum)


def _gain(ctx):  # a gain (N s/m) whose sky or ground force the damper makes where it can: unbounded above
    lo, hi = _c_range(ctx)
    return Range(lo if lo > 0 else hi / 100, 8 * hi)


SPACES = {
    "passive": lambda ctx: {"c": _coefficient(ctx)},
    "skyhook": lambda ctx: {"c_sky": _gain(ctx)},
    "skyhook_floor": lambda ctx: {"c_sky": _gain(ctx), "c_floor": _coefficient(ctx)},
    "groundhook": lambda ctx: {"c_gnd": _gain(ctx)},
    "hybrid": lambda ctx: {"c_sky": _gain(ctx), "c_gnd": _gain(ctx), "alpha": Range(0.0, 1.0, log=False, extend=False)},
    # k_add (kg): the force k z̈ per the sky gain at 0.5-10 Hz (k = c / ω)
    "add": lambda ctx: {
        "k_add": Range(_gain(ctx).lo / (2 * np.pi * 10), _gain(ctx).hi / (2 * np.pi * 0.5)),
        "c_floor": _coefficient(ctx),
    },
    # alpha (rad/s): the crossover between the skyhook and ADD regimes, 0.3-30 Hz
    "sh_add": lambda ctx: {
        "alpha": Range(2 * np.pi * 0.3, 2 * np.pi * 30),
        "c_low": _coefficient(ctx),
        "c_high": _coefficient(ctx),
    },
}
LAW_SOURCES = {
    "passive": "tuned passive: one constant coefficient per damper group",
    "skyhook": "continuous clipped skyhook (Karnopp)",
    "skyhook_floor": "skyhook over a tuned passive floor",
    "groundhook": "continuous clipped groundhook",
    "hybrid": "hybrid skyhook-groundhook",
    "add": "acceleration-driven damper (Savaresi et al. 2005), continuous, over a passive floor",
    "sh_add": "Mixed skyhook-ADD (Savaresi & Spelta 2007), two-state, its levels tuned",
}


def _lqg_space(ctx):
    # (stroke_weight, force_weight) of envs.core.design_lqg's cost: dimensionless, unbounded either way
    return {"stroke_weight": Range(0.01, 100.0), "force_weight": Range(0.003, 30.0)}


def _mpc_episodes(ctx: Context, roads, runs):
    if ctx.mpc_roads <= 0:
        return None
    if "lqg_fitted" not in runs:  # (it plans a residual on lqg_fitted: no fitted gain's file, no row)
        ctx.log("mpc: no row (it plans a residual on lqg_fitted, and there is no fitted gain's file)")
        return None
    from .protocol import first_roads

    return mpc_episodes(ctx.config, first_roads(roads, ctx.mpc_roads), ctx.fitted)


def _defaults() -> None:
    register(
        Entry("passive_nominal", "reference", "the model file's passive setting", build=_passive_nominal, roster=True)
    )
    for law in policies.NAMES:
        register(
            Entry(
                f"{law}_tuned",
                "classical",
                f"{LAW_SOURCES[law]}; gains tuned on the score (train.tune_baselines)",
                build=_classical(law),
                law=law,
                space=SPACES[law],
                roster=True,
            )
        )
    register(
        Entry(
            "lqg_tuned",
            "model-based",
            "clipped-optimal LQG on the dampers' sensors, its cost weights tuned on the score (train.tune_baselines)",
            build=_lqg_tuned,
            law="lqg",
            space=_lqg_space,
            per_group=False,
            roster=True,
        )
    )
    register(
        Entry(
            "lqg_fitted",
            "model-based",
            "that LQG's gain K fitted to the clipped closed loop on the score (train.fit_gain)",
            build=_lqg_fitted,
            roster=True,
        )
    )
    register(
        Entry(
            "lqg_preview",
            "model-based",
            "the tuned LQG's design with the previewed road fed forward (with preview)",
            build=_lqg_preview,
            roster=True,
        )
    )
    register(
        Entry(
            "lqg_preview_fitted",
            "model-based",
            "the preview LQ controller, K and Kw fitted on the score (train.fit_gain --preview)",
            build=_lqg_preview_fitted,
            roster=True,
        )
    )
    register(
        Entry(
            "mpc",
            "oracle",
            "receding-horizon plans through the simulator from the true state (train.mpc), first --mpc-roads roads",
            episodes=_mpc_episodes,
        )
    )


_defaults()
