"""How the benchmark times and tabulates: a :class:`Row` of results, the :class:`Settings` of a
run (full or quick), :func:`measure` (best of interleaved repeats), compile times, the machine,
and the ratios and targets read off the rows."""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import subprocess
import time
from collections.abc import Callable

import jax
import numpy as np

SCHEMA_KEYS = ("name", "n", "seconds", "steps_per_s", "ratio", "vs")


@dataclasses.dataclass
class Row:
    name: str
    n: int
    seconds: float
    work: float | None  # units of work in one run (environment-steps, variants); None: no rate
    vs: str | None = None
    note: str | None = None
    ratio: float | None = None

    @property
    def key(self) -> str:
        return f"{self.name}@{self.n}"

    @property
    def steps_per_s(self) -> float | None:
        return None if self.work is None else self.work / self.seconds

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "n": self.n,
            "seconds": self.seconds,
            "steps_per_s": self.steps_per_s,
            "ratio": self.ratio,
            "vs": self.vs,
            "note": self.note,
        }


@dataclasses.dataclass(frozen=True)
class Settings:
    quick: bool
    assembly_n: int
    sizes: tuple[int, ...]  # sim/limit batch sizes
    steps: int  # simulated steps per run
    numpy_loop_max_envs: int  # the NumPy loop is timed on at most this many environments, then scaled
    numpy_vector_sizes: tuple[int, ...]
    env_sizes: tuple[int, ...]  # these four: the environments' rows (envs.bench), which share the settings
    sync_n: int
    env_steps: int  # vector steps per timed sample
    sync_steps: int
    grad_steps: int
    repeats: int
    f64_size: int | None  # also run the float64 simulation at this size (None: skip)
    min_sample_s: float  # a timed sample repeats fast calls until it lasts this long

    @staticmethod
    def make(quick: bool) -> Settings:
        if quick:
            return Settings(True, 500, (1, 64), 200, 4, (64,), (16,), 16, 20, 3, 200, 2, None, 0.05)
        return Settings(
            False, 10_000, (1, 64, 1024, 4096), 1000, 32, (64, 1024), (64, 4096), 64, 50, 10, 1000, 5, 1024, 0.2
        )


def block(x):
    return jax.block_until_ready(x)


def _sample(fn: Callable[[], object], number: int) -> float:
    t0 = time.perf_counter()
    for _ in range(number):
        out = block(fn())
    dt = (time.perf_counter() - t0) / number
    del out
    return dt


def measure(
    fns: dict[str, Callable[[], object]], repeats: int, min_sample_s: float = 0.1, budget_s: float = 40.0
) -> dict[str, float]:
    """Best time of one call of each function. Warm-up call first; then up to ``repeats`` rounds
    in which every function is timed once (interleaved, so a burst of load hits all of them
    alike; a function slower than ``budget_s / repeats`` gets fewer rounds, at least 2); calls
    faster than ``min_sample_s`` are repeated within a sample and averaged."""
    number, rounds = {}, {}
    for k, f in fns.items():
        t = _sample(f, 1)
        number[k] = max(1, math.ceil(min_sample_s / max(t, 1e-6))) if t < min_sample_s else 1
        rounds[k] = min(repeats, max(2, int(budget_s / max(t * number[k], 1e-9))))
    best = {k: math.inf for k in fns}
    for i in range(repeats):
        for k, f in fns.items():
            if i < rounds[k]:
                best[k] = min(best[k], _sample(f, number[k]))
    return best


def compile_seconds(jitted, *args):
    """``(seconds, compiled)``: lowering plus XLA compilation of ``jitted`` for ``args``."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return time.perf_counter() - t0, compiled


def machine_info(settings: Settings) -> dict:
    model = platform.processor() or platform.machine()
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    versions = {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__}
    for mod in ("jaxlib", "scipy", "gymnasium", "stable_baselines3"):
        try:
            versions[mod] = __import__(mod).__version__
        except ImportError:
            pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "platform": platform.platform(),
        "devices": [str(d) for d in jax.devices()],
        "versions": versions,
        "load_average_at_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "mode": "quick" if settings.quick else "full",
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
    }


def fill_ratios(rows: list[Row]) -> None:
    by_key = {r.key: r for r in rows}
    for r in rows:
        if r.vs is None:
            continue
        other = by_key[r.vs]
        if r.work is None:  # compile rows: seconds over one run of the row they compile
            r.ratio = r.seconds / other.seconds
        else:
            r.ratio = other.steps_per_s / r.steps_per_s


def slowdown(result: dict):
    """``slower(a, b)``: the time per unit of work of row ``a`` (``"name@n"``) over that of row
    ``b`` in ``result`` (None if either is missing)."""
    by = {f"{r['name']}@{r['n']}": r for r in result["rows"]}

    def slower(a, b):
        return by[b]["steps_per_s"] / by[a]["steps_per_s"] if a in by and b in by else None

    return slower


def target_rows(checks) -> list[dict]:
    """``[{"target", "measured", "pass", "limit"}]`` of ``(target, measured, passes, limit)``
    checks, those whose rows are missing (measured None) left out."""
    return [
        {"target": t, "measured": float(x), "pass": bool(ok(x)), "limit": None if lim is None else float(lim)}
        for t, x, ok, lim in checks
        if x is not None
    ]
