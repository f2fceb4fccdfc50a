"""Running a benchmark: :func:`run` (groups of rows, after checking the NumPy reference), its
markdown table (:func:`markdown`) and the command line of a benchmark (:func:`main`), by default
the library's (:mod:`bench.library`); ``train.bench`` runs every row through them."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence

from . import library
from .library import GROUPS, targets
from .reference import check_numpy_reference
from .timing import Row, Settings, fill_ratios, machine_info


def run(settings: Settings, progress=None, only: Sequence[str] | None = None, groups: dict | None = None) -> dict:
    """Run the benchmark groups (``groups``: name -> ``fn(settings) -> rows``, default the
    library's :data:`GROUPS`; ``only``: a subset of their names); returns ``{"machine": ...,
    "rows": [...]}``."""
    groups = GROUPS if groups is None else groups
    say = progress or (lambda msg: None)
    only = set(groups if only is None else only)
    unknown = only - set(groups)
    if unknown:
        raise ValueError(f"unknown benchmark group(s) {', '.join(sorted(unknown))} (valid: {', '.join(groups)})")
    info = machine_info(settings)
    rows: list[Row] = []
    t_start = time.perf_counter()
    check_numpy_reference()
    for label, fn in groups.items():
        if label not in only:
            continue
        say(f"{label} ...")
        t0 = time.perf_counter()
        try:
            rows += fn(settings)
        except ImportError as e:  # a group's optional dependencies (scipy; gymnasium and SB3 for envs.bench)
            say(f"  skipped: {e}")
            continue
        say(f"  {time.perf_counter() - t0:.0f} s")
    fill_ratios(rows)
    info["load_average_at_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    info["total_seconds"] = round(time.perf_counter() - t_start, 1)
    return {"machine": info, "rows": [r.as_dict() for r in rows]}


def _fmt(x, digits=3):
    if x is None:
        return ""
    if x == 0 or 1e-3 <= abs(x) < 1e6:
        return f"{x:.{digits}g}" if abs(x) < 1000 else f"{x:,.0f}"
    return f"{x:.{digits}g}"


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        f"Machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), {m['platform']}; "
        f"jax {m['versions']['jax']} on {', '.join(m['devices'])}; {m['mode']} mode, {m['date']}; "
        f"load average {', '.join(f'{x:.1f}' for x in m['load_average_at_start'] or [])} at start.",
        "",
        "| row | n | seconds | steps/s | ratio | vs | note |",
        "|---|---:|---:|---:|---:|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['name']} | {r['n']} | {_fmt(r['seconds'])} | {_fmt(r['steps_per_s'])} | "
            f"{_fmt(r['ratio'])} | {r['vs'] or ''} | {r['note'] or ''} |"
        )
    checks = result.get("targets") or targets(result)
    quick = m["mode"] == "quick"
    if checks:
        lines += [""]
        if quick:  # small sizes, few repeats: the targets are read off the full mode's rows only
            lines += ["Quick mode: small sizes and few repeats; its targets do not count (the full mode's do).", ""]
        lines += [
            "| target | measured | | the most a simulator at the bare product's cost would show |",
            "|---|---:|---|---:|",
        ]
        verdict = (lambda c: "(quick)") if quick else (lambda c: "pass" if c["pass"] else "**fail**")
        lines += [
            f"| {c['target']} | {c['measured']:.3g}x | {verdict(c)} | "
            f"{'' if c.get('limit') is None else format(c['limit'], '.3g') + 'x'} |"
            for c in checks
        ]
    return "\n".join(lines)


def main(
    argv=None, prog: str = "python -m vehjax.bench", groups: dict | None = None, checks=None, description=None
) -> int:
    """The command line of a benchmark of ``groups`` (default :data:`GROUPS`) whose targets
    ``checks(result)`` reads off its rows (default :func:`targets`)."""
    groups = GROUPS if groups is None else groups
    checks = targets if checks is None else checks
    parser = argparse.ArgumentParser(prog=prog, description=description or library.__doc__.split("\n\n")[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small sizes and few repeats, for tests, not for numbers (its targets do not count; a few minutes on 2 "
        "cores, most of it compiling)",
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a markdown table")
    parser.add_argument("--out", metavar="FILE", help="also write the JSON result to FILE")
    parser.add_argument("--only", metavar="GROUPS", help=f"comma-separated subset of {','.join(groups)} (default: all)")
    args = parser.parse_args(argv)
    settings = Settings.make(args.quick)
    only = None if args.only is None else [g.strip() for g in args.only.split(",") if g.strip()]
    try:
        result = run(settings, progress=lambda msg: print(msg, file=sys.stderr, flush=True), only=only, groups=groups)
    except ValueError as e:
        parser.error(str(e))
    result["targets"] = checks(result)
    if args.out:  # written whole or not at all
        tmp = f"{args.out}.tmp"
        with open(tmp, "w") as f:
            json.dump(result, f, indent=1)
        os.replace(tmp, args.out)
    print(json.dumps(result, indent=1) if args.json else markdown(result))
    return 0
