"""Learning curves: the validation cost of training runs against environment steps and wall time.

    python -m train.curves RUN_DIR [RUN_DIR ...] --out curves.png

Each run's curve is what its trainer logged while it ran: the deterministic policy's mean training
objective (:func:`train.common.validation_cost`) on the validation roads, ``validation.csv`` for
``python -m train`` (PPO, SAC) and the ``val_cost`` rows of ``progress.csv`` for ``python -m
train --algo shac``; lower is better, the same roads and the same objective for every run, so
the curves of PPO and SHAC can be read against each other. Wall time includes the validations,
and the compilation at the start.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import NamedTuple

import numpy as np


class Curve(NamedTuple):
    label: str
    steps: np.ndarray  # environment steps
    wall_s: np.ndarray  # s since the run started
    cost: np.ndarray  # the validation roads' mean training objective


def read_curve(run: Path) -> Curve:
    """The validation curve a run logged (module docstring). ValueError if it logged none."""
    run = Path(run)
    info = json.loads((run / "run.json").read_text()) if (run / "run.json").exists() else {}
    label = f"{info.get('algo', 'ppo')} ({info.get('profile', '?')}, {run.name})"
    for name, steps, wall in (("validation.csv", "env_steps", "wall_s"), ("progress.csv", "env_steps", "wall_s")):
        path = run / name
        if not path.exists():
            continue
        rows = [r for r in csv.DictReader(path.open()) if r.get("val_cost") and r.get(steps)]
        if rows:
            cols = [np.array([float(r[k]) for r in rows]) for k in (steps, wall, "val_cost")]
            return Curve(label, *cols)
    raise ValueError(f"{run}: no validation curve (validation.csv or progress.csv with val_cost)")


def figure(curves: list[Curve], out: Path, title: str | None = None) -> None:
    """The curves against environment steps and wall time, side by side, written to ``out``."""
    from vehjax.extras import needs_extra

    with needs_extra("plot", "plotting needs matplotlib"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), layout="constrained")
    FigureCanvasAgg(fig)
    by_steps, by_time = fig.subplots(1, 2, sharey=True)
    for c in curves:
        by_steps.plot(c.steps / 1e6, c.cost, marker=".", lw=1.5, label=c.label)
        by_time.plot(c.wall_s / 60, c.cost, marker=".", lw=1.5, label=c.label)
    by_steps.set_xlabel("environment steps [millions]")
    by_time.set_xlabel("wall time [min]")
    by_steps.set_ylabel("validation cost (training objective, lower is better)")
    for ax in (by_steps, by_time):
        ax.grid(True, alpha=0.3)
    by_time.legend(fontsize=9)
    fig.suptitle(title or "Learning curves: the policy on the validation roads as training goes")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m train.curves", description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories of python -m train (any --algo)")
    parser.add_argument("--out", type=Path, default=Path("curves.png"), help="the figure (default %(default)s)")
    parser.add_argument("--title", default=None)
    args = parser.parse_args(argv)
    try:
        curves = [read_curve(r) for r in args.runs]
    except (OSError, ValueError) as err:
        print(f"train.curves: error: {err}", file=sys.stderr)
        return 2
    figure(curves, args.out, args.title)
    for c in curves:
        print(f"{c.label}: {len(c.cost)} validations, best {c.cost.min():.4f} at {c.steps[c.cost.argmin()]:.0f} steps")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
