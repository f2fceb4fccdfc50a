"""Write the README's and docs/results.md's result tables from the saved result files.

    python -m train.report [--check] [--results DIR] [--root DIR]

The result files (``train/results/*.json``) are what ``python -m train.evaluate ... --json --save FILE``
writes. The tables are declared in :data:`TABLES`: each is a block of its target file between the
lines ``<!-- report:NAME -->`` and ``<!-- /report:NAME -->``, which this command rewrites (keeping the
markers), leaving the rest of the file byte for byte as it is. Every cell is formatted here from the
result files, so no figure in those tables is typed by hand.

``--check`` writes nothing, prints the differing lines of each file that differs from what would be
written, and exits 1 if any does (0 otherwise). A missing result file, an unknown controller, a
marker missing or duplicated in a target file (or a block there that no table declares) is a
one-line error naming the file, exit status 2, and nothing is written. ``--results`` and ``--root``
(default: this repository, the folder holding README.md) run it on other copies.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import re
import stat
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = "train/results"  # the result files' folder under the root, as the commands' lists name it
DASH = "—"
MINUS = "−"
DIFF_LINES = 40  # the most diff lines --check prints per file

Source = tuple[str, str]  # (result file in train/results/, controller key)


class ReportError(Exception):
    """A one-line error naming the file (and the key) at fault: exit status 2."""


@dataclass(frozen=True)
class Column:
    """A table column: its header and what its cells show (a key of :data:`QUANTITIES`)."""

    header: str
    quantity: str


@dataclass(frozen=True)
class Row:
    """A table row: its label and its cells' sources, either one ``(result file, controller key)``
    for every column or a tuple of them, one per column (``None``: an em dash)."""

    label: str
    cells: Source | tuple[Source | None, ...]

    def sources(self, n: int) -> tuple[Source | None, ...]:
        """The sources of the row's cells in a table of ``n`` columns."""
        if len(self.cells) == 2 and all(isinstance(c, str) for c in self.cells):
            return (self.cells,) * n
        return tuple(self.cells)


@dataclass(frozen=True)
class Table:
    """A generated table: the block ``name`` of ``target`` (a path under the root), a header cell
    over the rows' labels, the columns and the rows; ``commands``: list each result file's command
    under the table."""

    target: str
    name: str
    label_header: str
    columns: tuple[Column, ...]
    rows: tuple[Row, ...]
    commands: bool = False


@dataclass(frozen=True)
class Commands:
    """A generated list, the block ``name`` of ``target``, of the commands that wrote the result
    files the tables named ``tables`` use."""

    target: str
    name: str
    tables: tuple[str, ...]


# The tables this command writes: the blocks of README.md and docs/results.md. Example:
#   Table("README.md", "cabride", "controller on CabRide-v0",
#         (Column("score", "score"), Column("vs lqg_fitted", "score_change")),
#         (Row("fitted LQG", ("cabride.json", "lqg_fitted")),
#          Row("SHAC, 3 seeds", ("cabride.json", "policy"))), commands=True)
SHAC, PPO = "cabride-shac.json", "cabride-ppo.json"  # CabRide-v0 on the reported roads (docs/results.md)
FLEET = "cabride-fleet-shac.json"  # CabRideFleet-v0 on the reported roads, SHAC's quick profile
PREVIEW = "cabride-preview-shac.json"  # CabRidePreview-v0 on the reported roads, SHAC's quick profile


def classical(file: str) -> tuple[Row, ...]:
    """The registry's classical rows, tuned passive to the fitted LQG, of the result file ``file``."""
    return (
        Row("tuned passive", (file, "passive_tuned")),
        Row("skyhook", (file, "skyhook_tuned")),
        Row("skyhook over a passive floor", (file, "skyhook_floor_tuned")),
        Row("groundhook", (file, "groundhook_tuned")),
        Row("hybrid skyhook-groundhook", (file, "hybrid_tuned")),
        Row("ADD (acceleration-driven damper)", (file, "add_tuned")),
        Row("Mixed skyhook-ADD", (file, "sh_add_tuned")),
        Row("LQG, its weights tuned", (file, "lqg_tuned")),
        Row("LQG, gain fitted in the loop (`lqg_fitted`)", (file, "lqg_fitted")),
    )


def oracles(file: str) -> tuple[Row, ...]:
    """The ``mpc`` and bound rows of the result file ``file``."""
    return (
        Row("`mpc` from the true state", (file, "mpc")),
        Row("bound: each road's commands optimised", (file, "bound")),
    )


def variant(label: str, file: str) -> Row:
    """A row of the variants table: ``file``'s fitted LQG, SHAC (its score, change and gap closed) and bound."""
    return Row(label, ((file, "lqg_fitted"), (file, "policy"), (file, "policy"), (file, "policy"), (file, "bound")))


SHAC_ROW = "SHAC, quick profile"
CLASSICAL, ORACLES = classical(SHAC), oracles(SHAC)
RESULTS_COLUMNS = (  # a variant's full table in docs/results.md
    Column("score", "score_seeds"),
    Column("vs `lqg_fitted` [95 % CI]", "score_change"),
    Column("gap closed", "gap_closed"),
    Column("Wk rms [m/s²]", "weighted_rms_seeds"),
    Column("Wk rms vs `lqg_fitted`", "weighted_rms_change"),
    Column("on the stops [s]", "stop_contact"),
    Column("roads", "roads"),
)
LEARNED = (
    Row("PPO (SB3), quick profile", (PPO, "policy")),
    Row(SHAC_ROW, (SHAC, "policy")),
)
TABLES: list[Table | Commands] = [
    Table(
        "README.md",
        "rl",
        "controller on CabRide-v0",
        (
            Column("score", "score_seeds"),
            Column("vs `lqg_fitted` [95 % CI]", "score_change"),
            Column("gap closed", "gap_closed"),
            Column("Wk rms [m/s²]", "weighted_rms"),
            Column("on the stops [s]", "stop_contact"),
        ),
        (CLASSICAL[0], CLASSICAL[2], CLASSICAL[6], CLASSICAL[8], *LEARNED, ORACLES[1]),
    ),
    Table(
        "README.md",
        "controls",
        "controller",
        (
            Column("Wk rms [m/s²]", "weighted_rms_seeds"),
            Column("vs tuned passive [95 % CI]", "weighted_rms_vs_passive"),
        ),
        (*CLASSICAL, LEARNED[1], *ORACLES),
    ),
    Table(
        "README.md",
        "variants",
        "variant",
        (
            Column("`lqg_fitted`", "score"),
            Column("SHAC, quick profile", "score_seeds"),
            Column("vs `lqg_fitted` [95 % CI]", "score_change"),
            Column("gap closed", "gap_closed"),
            Column("bound", "score"),
        ),
        (variant("`CabRide-v0`", SHAC), variant("`CabRideFleet-v0`", FLEET), variant("`CabRidePreview-v0`", PREVIEW)),
    ),
    Table(
        "docs/results.md",
        "cabride",
        "controller",
        RESULTS_COLUMNS,
        (Row("passive, the model file's setting", (SHAC, "passive_nominal")), *CLASSICAL, *LEARNED, *ORACLES),
        commands=True,
    ),
    Table(
        "docs/results.md",
        "fleet",
        "controller",
        RESULTS_COLUMNS,
        (
            Row("passive, the model file's setting", (FLEET, "passive_nominal")),
            *classical(FLEET),
            Row(SHAC_ROW, (FLEET, "policy")),
            *oracles(FLEET),
        ),
        commands=True,
    ),
    Table(
        "docs/results.md",
        "preview",
        "controller",
        RESULTS_COLUMNS,
        (
            Row("passive, the model file's setting", (PREVIEW, "passive_nominal")),
            *classical(PREVIEW),
            Row("preview LQ, the design's gains (`lqg_preview`)", (PREVIEW, "lqg_preview")),
            Row("preview LQ, gains fitted in the loop (`lqg_preview_fitted`)", (PREVIEW, "lqg_preview_fitted")),
            Row(SHAC_ROW, (PREVIEW, "policy")),
            *oracles(PREVIEW),
        ),
        commands=True,
    ),
]


def number(x: float | None, digits: int, sign: bool = False) -> str:
    """``x`` to ``digits`` decimals with a Unicode minus (and a ``+`` with ``sign``), unsigned when
    it rounds to zero; ``None``: an em dash."""
    if x is None:
        return DASH
    text = f"{x:{'+' if sign else ''}.{digits}f}"
    if float(text) == 0:
        text = text.lstrip("+-")
    return text.replace("-", MINUS)


def interval(x: float, ci: list[float] | None, digits: int, sign: bool = False) -> str:
    """A percentage and its interval: ``−5.9 % [−7.1, −4.6]`` (the interval left out when absent)."""
    text = f"{number(x, digits, sign)} %"
    if ci is None:
        return text
    return f"{text} [{number(ci[0], digits, sign)}, {number(ci[1], digits, sign)}]"


def change(entry: dict | None) -> str:
    """A change against ``lqg_fitted``, ``{"change": %, "ci95": [lo, hi]}``: signed, one decimal."""
    if not entry:
        return DASH
    return interval(entry["change"], entry.get("ci95"), 1, sign=True)


def gap_closed(entry: dict | None) -> str:
    """The fraction of the gap to the bound closed, ``{"value": f, "ci95": [lo, hi]}``, in whole %."""
    if not entry:
        return DASH
    ci = entry.get("ci95")
    return interval(100 * entry["value"], ci and [100 * c for c in ci], 0)


def over_seeds(controller: dict, field: str, digits: int) -> str:
    """A mean over training seeds with their range, ``0.7902 (0.7834–0.7981, 3 seeds)``; the mean
    alone for a row without a range."""
    mean = number(controller[field], digits)
    lo_hi = controller.get("range", {}).get(field)
    if not lo_hi:
        return mean
    n = len(controller.get("seeds", []))
    seeds = f", {n} seed{'s' if n != 1 else ''}" if n else ""
    return f"{mean} ({number(lo_hi[0], digits)}–{number(lo_hi[1], digits)}{seeds})"


# What a cell can show, from its controller's entry in a result file
QUANTITIES = {
    "score": lambda c: number(c["score"], 4),
    "weighted_rms": lambda c: number(c["weighted_rms"], 4),
    "stop_contact": lambda c: number(c["stop_contact"], 2),
    "roads": lambda c: str(c["roads"]),
    "score_change": lambda c: change(c.get("vs_lqg_fitted", {}).get("score")),
    "weighted_rms_change": lambda c: change(c.get("vs_lqg_fitted", {}).get("weighted_rms")),
    "weighted_rms_vs_passive": lambda c: change(c.get("vs_passive_tuned", {}).get("weighted_rms")),
    "gap_closed": lambda c: gap_closed(c.get("gap_closed")),
    "score_seeds": lambda c: over_seeds(c, "score", 4),
    "weighted_rms_seeds": lambda c: over_seeds(c, "weighted_rms", 4),
}


class Results:
    """The result files of a folder, each read once."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.files: dict[str, dict] = {}

    def file(self, name: str) -> dict:
        """The result file ``name``: its JSON."""
        if name not in self.files:
            path = self.folder / name
            if not path.is_file():
                raise ReportError(f"{path}: no such result file")
            try:
                self.files[name] = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as e:
                raise ReportError(f"{path}: not JSON ({e})") from None
        return self.files[name]

    def cell(self, quantity: str, source: Source | None) -> str:
        """The cell showing ``quantity`` of the controller ``source``."""
        if source is None:
            return DASH
        name, key = source
        controllers = self.file(name).get("controllers", {})
        if key not in controllers:
            raise ReportError(f"{self.folder / name}: no controller '{key}' (it has: {', '.join(controllers)})")
        try:
            return QUANTITIES[quantity](controllers[key])
        except KeyError as e:
            raise ReportError(f"{self.folder / name}: controller '{key}' has no '{e.args[0]}'") from None

    def command(self, name: str) -> str:
        """A list item: the variant, roads and command of the result file ``name``."""
        data = self.file(name)
        try:
            return f"- {data['env']}, roads {data['seeds']} (`{RESULTS}/{name}`): `{data['command']}`"
        except KeyError as e:
            raise ReportError(f"{self.folder / name}: no '{e.args[0]}'") from None


def files_of(table: Table) -> list[str]:
    """The result files a table uses, in the order of its rows."""
    sources = (s for row in table.rows for s in row.sources(len(table.columns)))
    return list(dict.fromkeys(s[0] for s in sources if s is not None))


def render_table(table: Table, results: Results) -> str:
    """A table's block: the markdown table (and its commands)."""
    for column in table.columns:
        if column.quantity not in QUANTITIES:
            raise ReportError(f"{table.target}: table '{table.name}': unknown quantity '{column.quantity}'")
    n = len(table.columns)
    lines = [f"| {table.label_header} | " + " | ".join(c.header for c in table.columns) + " |", "|---|" + "---:|" * n]
    for row in table.rows:
        sources = row.sources(n)
        if len(sources) != n:
            raise ReportError(f"{table.target}: table '{table.name}': row '{row.label}' has {len(sources)} cells")
        cells = [results.cell(c.quantity, s) for c, s in zip(table.columns, sources)]
        lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    if table.commands:
        lines += ["", "Result files and the commands that wrote them:", ""]
        lines += [results.command(name) for name in files_of(table)]
    return "\n".join(lines)


def render(spec: Table | Commands, results: Results, tables: dict[str, Table]) -> str:
    """A block's generated text (without its markers)."""
    if isinstance(spec, Table):
        return render_table(spec, results)
    missing = [name for name in spec.tables if name not in tables]
    if missing:
        raise ReportError(f"{spec.target}: block '{spec.name}' lists the commands of no table '{missing[0]}'")
    files = dict.fromkeys(f for name in spec.tables for f in files_of(tables[name]))
    return "\n".join(results.command(name) for name in files)


def replace_block(text: str, name: str, body: str, target: str) -> str:
    """``text`` with the lines between the markers of block ``name`` replaced by ``body``."""
    lines = text.splitlines(keepends=True)
    at = {}
    for marker in (f"<!-- report:{name} -->", f"<!-- /report:{name} -->"):
        found = [i for i, line in enumerate(lines) if line.strip() == marker]
        if len(found) != 1:
            raise ReportError(f"{target}: marker '{marker}' " + (f"appears {len(found)} times" if found else "missing"))
        at[marker] = found[0]
    start, end = at.values()
    if end < start:
        raise ReportError(f"{target}: block '{name}' ends before it starts")
    return "".join(lines[: start + 1]) + "\n" + body + "\n\n" + "".join(lines[end:])


def build(specs: list[Table | Commands], root: Path, results: Results) -> dict[str, tuple[str, str]]:
    """Each target file's text on disk and as generated, ``{target: (old, new)}``."""
    tables = {s.name: s for s in specs if isinstance(s, Table)}
    names: dict[str, str] = {}
    for spec in specs:
        if spec.name in names:
            raise ReportError(f"{spec.target}: block '{spec.name}' declared twice (also in {names[spec.name]})")
        names[spec.name] = spec.target
    out = {}
    for target in dict.fromkeys(s.target for s in specs):
        path = root / target
        if not path.is_file():
            raise ReportError(f"{path}: no such file")
        old = new = path.read_bytes().decode("utf-8")
        for spec in specs:
            if spec.target == target:
                new = replace_block(new, spec.name, render(spec, results, tables), target)
        for found in re.findall(r"^\s*<!-- report:(\S+) -->\s*$", new, flags=re.M):
            if names.get(found) != target:
                raise ReportError(f"{target}: block '{found}' is declared by no table (train/report.py TABLES)")
        out[target] = (old, new)
    return out


def diff(target: str, old: str, new: str) -> str:
    """The differing lines of ``target``, a unified diff without context, cut to :data:`DIFF_LINES`."""
    lines = list(
        difflib.unified_diff(
            old.splitlines(), new.splitlines(), f"{target} (on disk)", f"{target} (generated)", n=0, lineterm=""
        )
    )
    if len(lines) > DIFF_LINES:
        lines = [*lines[:DIFF_LINES], f"… {len(lines) - DIFF_LINES} more lines"]
    return "\n".join(lines)


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file beside it, keeping the file's mode."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(text.encode("utf-8"))
        os.chmod(tmp, stat.S_IMODE(path.stat().st_mode))
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def main(argv: list[str] | None = None, tables: list[Table | Commands] | None = None) -> int:
    """The command line; ``tables`` replaces :data:`TABLES` (tests). Returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m train.report", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file differs")
    parser.add_argument("--results", type=Path, help=f"the result files' folder (default ROOT/{RESULTS})")
    parser.add_argument("--root", type=Path, default=ROOT, help="the folder of the target files (default this repo)")
    args = parser.parse_args(argv)
    specs = TABLES if tables is None else tables
    try:
        files = build(specs, args.root, Results(args.results or args.root / RESULTS))
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stale = [target for target, (old, new) in files.items() if old != new]
    for target in stale:
        if args.check:
            print(f"{target}: differs from the result files (python -m train.report rewrites it)")
            print(diff(target, *files[target]))
        else:
            write_atomic(args.root / target, files[target][1])
            print(f"wrote {target}")
    if not stale:
        print(f"{len(files)} files up to date ({len(specs)} blocks declared)")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
