r"""The benchmark's protocol: its score, its road sets and the statistics every table reports.

**The score** of a controller on a road is :func:`envs.core.episode_cost`, the episode's mean
CabRide cost per step divided by the root of the road's severity:

.. math:: S = \frac{1}{T\,\sqrt{\overline{\dot u^2}}}\sum_{k<T}\Big[\big(a_{wz}/a_{ref}\big)^2
          + \text{(the module docstring of :mod:`envs.core`: lateral, roll, pitch terms)}
          + \text{the penalty past the stops' clearance}\Big]_k

(:math:`a_{wz}` the driver seat's ISO 2631-1 Wk-weighted vertical acceleration, :math:`\dot u`
the road's slopes under every tyre). Lower is better; a table's score is its mean over the
roads. It is what every tuned or fitted controller is optimised for
(``python -m train.tune_baselines``, ``python -m train.fit_gain``), what both trainers select
their saved policy by (on the validation roads), what the bound minimises and picks its warm
starts by, and the tables' headline column. Wk r.m.s. and the time on the stops stand beside it.

Why a ride engineer accepts it: its main term is the ISO 2631-1 weighted mean-square seat
acceleration, the quantity whose root the standard reports, so on every road a lower score is a
lower Wk r.m.s. unless the stops are hit; dividing by the road's severity makes each road count
as much as any other in the mean (an r.m.s. response grows with the road's roughness and speed,
so a plain mean of mean squares would be a class-D road's at 80 km/h, 16 times a class-B road's
at the same speed), and the penalty past the clearance prices the end-stop impacts that an r.m.s.
under-weights (ISO 2631-1 itself warns that r.m.s. under-states shocks, crest factors above 9).

**Road sets** (:mod:`train.common`): tuning and fitting on the first :data:`TUNING_ROADS` of
:data:`train.common.TUNING_SEEDS` (:func:`tuning_roads`, the same roads for every controller: six
of each class and speed), development
comparisons on the validation set (:data:`train.common.VALIDATION_SEEDS`), the reported rows on
the evaluation set (:data:`REPORTED_SEEDS`), evaluated for a final run only.

**Statistics.** A change is a ratio of means, :math:`100\,(\bar x/\bar y - 1)` % (:func:`change`),
and its 95 % interval a paired bootstrap over roads (:func:`paired_change`): the roads are
resampled together for both controllers, so what is shared by the roads cancels.
"""

from __future__ import annotations

import jax
import numpy as np
from scipy import stats

from .common import TUNING_SEEDS, Roads, roads_by_seed

REPORTED_SEEDS = range(1000, 1100)  # the evaluation set's reported roads (100)
MPC_ROADS = 9  # the mpc row's roads (and the bound's mpc warm start): the first of a set, every class and speed
TUNING_ROADS = 54  # every tuned or fitted controller's roads: 6 of each of the 9 (class, speed) cells
SCORE = "episode cost: mean cost per step / road severity's root (envs.core.episode_cost), lower is better"
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0  # a fixed stream: the same roads give the same interval


def tuning_roads(config, n: int = TUNING_ROADS) -> Roads:
    """The roads every controller is tuned or fitted on: the first ``n`` seeds of the tuning set,
    class and speed by seed as the evaluation maps its own (:func:`train.common.roads_by_seed`)."""
    if not 1 <= n <= len(TUNING_SEEDS):
        raise ValueError(f"tuning roads: need 1 to {len(TUNING_SEEDS)} (the tuning set's seeds), got {n}")
    return roads_by_seed(config, TUNING_SEEDS[:n])


def roads_between(roads: Roads, lo: int, hi: int) -> Roads:
    """Roads ``lo`` to ``hi`` (excluded) of a set."""
    cut = lambda x: x[lo:hi]  # noqa: E731
    trucks = None if roads.trucks is None else jax.tree_util.tree_map(cut, roads.trucks)
    return Roads(roads.keys[lo:hi], roads.gd0[lo:hi], roads.speed[lo:hi], roads.infos[lo:hi], trucks)


def first_roads(roads: Roads, n: int) -> Roads:
    """The first ``n`` roads of a set."""
    return roads_between(roads, 0, n)


def change(x, y) -> float:
    """The change of ``x`` against ``y`` (per-road values), %: the ratio of their means, minus one."""
    return float(100.0 * (np.mean(x) / np.mean(y) - 1.0))


def _ratio_change(x, y, axis=-1):
    return 100.0 * (np.mean(x, axis=axis) / np.mean(y, axis=axis) - 1.0)


def paired_change(x, y, confidence: float = 0.95) -> dict:
    """``{"change": %, "ci95": [lo, hi]}``: :func:`change` of per-road ``x`` against per-road ``y``
    (the same roads) with its percentile interval from a paired bootstrap over roads
    (:func:`scipy.stats.bootstrap`, :data:`BOOTSTRAP_RESAMPLES` resamples, a fixed seed). With one
    road the interval is the point."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"paired_change: need two per-road vectors of one length, got {x.shape} and {y.shape}")
    point = change(x, y)
    if len(x) < 2:
        return {"change": point, "ci95": [point, point]}
    return {"change": point, "ci95": _paired_interval((x, y), _ratio_change, confidence)}


def _paired_interval(samples, statistic, confidence: float) -> list[float]:
    """The percentile interval of ``statistic`` over a paired bootstrap of the roads (every
    sample resampled together), :data:`BOOTSTRAP_RESAMPLES` draws from :data:`BOOTSTRAP_SEED`."""
    res = stats.bootstrap(
        samples,
        statistic,
        paired=True,
        vectorized=True,
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=confidence,
        method="percentile",
        random_state=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def _gap(x, ref, bound, axis=-1):
    r = np.mean(ref, axis=axis)
    return (r - np.mean(x, axis=axis)) / (r - np.mean(bound, axis=axis))


def gap_closed(x, ref, bound, confidence: float = 0.95) -> dict | None:
    """``{"value": fraction, "ci95": [lo, hi]}``: the share of the gap between ``ref`` and
    ``bound`` (per-road scores on the same roads) that ``x`` closes, (mean ref − mean x) / (mean
    ref − mean bound), with its paired bootstrap interval; None when the bound is not below ``ref``."""
    x, ref, bound = (np.asarray(a, np.float64) for a in (x, ref, bound))
    if not np.mean(ref) > np.mean(bound):
        return None
    point = float(_gap(x, ref, bound))
    if len(x) < 2:
        return {"value": point, "ci95": [point, point]}
    return {"value": point, "ci95": _paired_interval((x, ref, bound), _gap, confidence)}
