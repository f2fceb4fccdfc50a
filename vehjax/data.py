"""Time-series files: the CSV that ``vehjax simulate`` reads and writes (and system identification
reads as measurements).

Format: a header row, then one row per sample. Column ``t`` (s) is uniformly spaced and
increasing; road inputs are columns ``road.<channel>`` (vertical displacement of the tyre's ground
end, m, linearly interpolated between samples), starting at rest (0); other columns are output
channels named as :func:`vehjax.simulate.output_names` names them. Bad data raises
:class:`DataError` with one line naming the file, column and row.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

UNIFORM_TOL = 1e-6  # relative deviation of a time step from the first step


class DataError(ValueError):
    """A time-series file is invalid (one line: ``<file>: <column/row>: <problem>``)."""


def read_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(columns, values)`` of a numeric CSV with a header; every cell must be a finite number."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read: {err}") from None
    if not rows:
        raise DataError(f"{path}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    seen = set()
    for j, name in enumerate(header):
        if not name:
            raise DataError(f"{path}: header: column {j + 1} has no name")
        if name in seen:
            raise DataError(f"{path}: header: duplicate column '{name}'")
        seen.add(name)
    values = np.empty((len(rows) - 1, len(header)))
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(f"{path}: row {i}: {len(row)} cells, the header has {len(header)}")
        for j, cell in enumerate(row):
            try:
                x = float(cell)
            except ValueError:
                raise DataError(f"{path}: column '{header[j]}', row {i}: not a number: {cell!r}") from None
            if not math.isfinite(x):
                raise DataError(f"{path}: column '{header[j]}', row {i}: not finite: {cell.strip()}")
            values[i - 2, j] = x
    return header, values


def _row(path, k: int) -> str:
    """How an error names sample k (0-based): the CSV line (header = row 1), or the NPZ index."""
    return f"index {k}" if str(path).lower().endswith(".npz") else f"row {k + 2}"


def _check_finite(path, columns: list[str], values: np.ndarray) -> None:
    """:class:`DataError` naming the first non-finite value's column and row (arrays given in memory)."""
    bad = np.argwhere(~np.isfinite(values))
    if bad.size:
        k, j = (int(v) for v in bad[0])
        raise DataError(f"{path}: column '{columns[j]}', {_row(path, k)}: not finite: {values[k, j]}")


def uniform_time_step(path, t: np.ndarray, min_samples: int = 2) -> float:
    """The step of a uniform, increasing time column, or :class:`DataError` naming the first bad row."""
    if len(t) < min_samples:
        raise DataError(f"{path}: column 't': {len(t)} samples, need at least {min_samples}")
    steps = np.diff(t)
    for k, d in enumerate(steps):
        if not d > 0:
            raise DataError(f"{path}: column 't', {_row(path, k + 1)}: time does not increase ({t[k]} then {t[k + 1]})")
    off = np.flatnonzero(np.abs(steps - steps[0]) > UNIFORM_TOL * steps[0])
    if off.size:
        k = int(off[0])
        raise DataError(
            f"{path}: column 't', {_row(path, k + 1)}: non-uniform time step {steps[k]:.9g} s (first step "
            f"{steps[0]:.9g} s)"
        )
    return float((t[-1] - t[0]) / (len(t) - 1))


def read_road_input(path, road_channels: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``(t, u)`` from an input CSV: ``t`` and one ``road.<channel>`` column per channel of the
    model (u: (N, n_road) in the model's channel order). Other columns are not allowed."""
    header, values = read_csv(path)
    if "t" not in header:
        raise DataError(f"{path}: header: missing column 't'")
    wanted = [f"road.{c}" for c in road_channels]
    for name in wanted:
        if name not in header:
            raise DataError(f"{path}: header: missing column '{name}' (the model's road channels: {', '.join(wanted)})")
    for name in header:
        if name != "t" and name not in wanted:
            raise DataError(f"{path}: header: unknown column '{name}' (expected 't' and {', '.join(wanted)})")
    t = values[:, header.index("t")]
    uniform_time_step(path, t)
    u = values[:, [header.index(n) for n in wanted]]
    for j, name in enumerate(wanted):
        if u[0, j] != 0.0:
            raise DataError(
                f"{path}: column '{name}', row 2: must start at 0 (the model starts at rest on level road), got "
                f"{u[0, j]}"
            )
    return t, u


def write_csv(path: str | Path, columns: list[str], values: np.ndarray) -> None:
    """Write a CSV atomically (a temporary file renamed into place): nothing half-written."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        writer.writerows([f"{x:.10g}" for x in row] for row in values)
    tmp.replace(path)


# ---------------------------------------------------------------------------------------------
# Measurements for system identification (:mod:`vehjax.sysid`): CSV or NPZ with the same names.

MIN_TIME_SAMPLES = 10  # a time record shorter than this cannot identify anything
MIN_FREQUENCIES = 2
_OUTPUT_FORMS = (
    "<point>.a|v|d<x|y|z>, <body>.<x|y|z|roll|pitch|yaw>, <mount>.stroke<x|y|z>, "
    "<mount>.force<axis> of a semi-active damper"
)


class Measurements(NamedTuple):
    """A time-domain record: ``t`` (N,) uniform, road displacements ``road`` (N, n_road) in the
    model's channel order (starting at rest; a prescribed body's six accelerations, (N, 6), in a
    model with one), measured ``channels`` (names as
    :func:`vehjax.simulate.output_names`) with ``values`` (N, n_channels). ``input_noise``: the
    covariance (n_in, n_in) of the inputs' measurement noise at each sample, where the record shows
    it (a prescribed body's motion from redundant accelerometers,
    :func:`vehjax.prescribed.motion_noise`); None where the inputs are taken as exact."""

    t: np.ndarray
    road: np.ndarray
    channels: tuple[str, ...]
    values: np.ndarray
    source: str = "<data>"
    input_noise: np.ndarray | None = None

    @property
    def dt(self) -> float:
        return float((self.t[-1] - self.t[0]) / (len(self.t) - 1))


class FrfMeasurements(NamedTuple):
    """Measured FRFs: frequencies ``f_hz`` (n_f,), ``pairs`` of (output, input) names, complex
    ``H`` (n_f, n_pairs) in SI units per unit input (as :mod:`vehjax.frf` computes them)."""

    f_hz: np.ndarray
    pairs: tuple[tuple[str, str], ...]
    H: np.ndarray
    source: str = "<data>"

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(f"{o}/{i}" for o, i in self.pairs)


def read_npz(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(columns, values)`` of an NPZ of equal-length 1-D numeric arrays, one per column name."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except (OSError, ValueError, EOFError) as err:
        raise DataError(f"{path}: cannot read as NPZ: {' '.join(str(err).split())}") from None
    if not arrays:
        raise DataError(f"{path}: empty NPZ (expected one array per column)")
    columns = list(arrays)
    n = None
    for name, a in arrays.items():
        if a.ndim != 1 or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise DataError(
                f"{path}: column '{name}': must be a 1-D real numeric array, got shape {a.shape} of {a.dtype}"
            )
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise DataError(f"{path}: column '{name}': {a.shape[0]} samples, column '{columns[0]}' has {n}")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise DataError(f"{path}: column '{name}', index {int(bad[0])}: not finite: {a[bad[0]]}")
    return columns, np.column_stack([arrays[c].astype(float) for c in columns])


def read_table(path: str | Path) -> tuple[list[str], np.ndarray]:
    """``(columns, values)`` of a CSV (:func:`read_csv`) or, for a ``.npz`` file, :func:`read_npz`."""
    return read_npz(path) if str(path).lower().endswith(".npz") else read_csv(path)


def time_measurements(
    path,
    columns,
    values,
    road_channels: tuple[str, ...],
    outputs: tuple[str, ...],
    min_samples: int = MIN_TIME_SAMPLES,
    motion=None,
) -> Measurements:
    """Validate a time-domain table: ``t``, one ``road.<channel>`` per road channel of the model
    (starting at 0), and at least one measured channel among ``outputs``. ``path`` names the data
    in errors (:class:`DataError`, one line naming the column and row). For a model with a
    prescribed body, ``motion = (columns, inputs)``: the names of its motion columns and
    ``inputs(columns, values)``, ``(its accelerations (N, 6), their noise's covariance or None)``
    (:func:`vehjax.prescribed.body_motion`), the record's inputs in place of a road."""
    columns = [str(c) for c in columns]
    values = np.asarray(values, dtype=float).reshape(len(values), len(columns))
    wanted = [f"road.{c}" for c in road_channels]
    driving = () if motion is None else tuple(motion[0])
    roads = ", ".join(road_channels) if road_channels else "none"
    if "f_hz" in columns:
        raise DataError(f"{path}: header: column 'f_hz' belongs to FRF data, not a time record (use one or the other)")
    if "t" not in columns:
        raise DataError(f"{path}: header: missing column 't'")
    measured = []
    for name in columns:
        if name == "t" or name in wanted or name in driving:
            continue
        if name.startswith("road."):
            raise DataError(
                f"{path}: header: column '{name}': the model has no road channel '{name[5:]}' (its road "
                f"channels: {roads})"
            )
        if name in outputs:
            measured.append(name)
        elif "." in name:
            raise DataError(
                f"{path}: header: column '{name}': the model cannot produce this channel (outputs are {_OUTPUT_FORMS}; "
                f"e.g. {', '.join(outputs[:3])})"
            )
        else:
            raise DataError(
                f"{path}: header: unknown column '{name}' (expected 't', road.<channel> and measured output channels)"
            )
    for name in wanted:
        if name not in columns:
            raise DataError(f"{path}: header: missing column '{name}' (the model's road channels: {roads})")
    if not measured:
        raise DataError(
            f"{path}: header: no measured channel (add columns named as the model's outputs, e.g. "
            f"{', '.join(outputs[:2])})"
        )
    _check_finite(path, columns, values)
    t = values[:, columns.index("t")]
    uniform_time_step(path, t, min_samples)
    noise = None
    if motion is not None:
        road, noise = motion[1](columns, values)
    else:
        road = values[:, [columns.index(n) for n in wanted]].reshape(len(t), len(wanted))
    for j, name in enumerate(wanted):
        if road[0, j] != 0.0:
            raise DataError(
                f"{path}: column '{name}', {_row(path, 0)}: must start at 0 (the model starts at "
                f"rest on level road), got {road[0, j]}"
            )
    y = values[:, [columns.index(n) for n in measured]]
    for j, name in enumerate(measured):
        if not np.any(y[:, j] != 0.0):
            raise DataError(f"{path}: column '{name}': all zero (a channel is scaled by its r.m.s.; drop it)")
    return Measurements(t=t, road=road, channels=tuple(measured), values=y, source=str(path), input_noise=noise)


def frf_measurements(
    path, columns, values, inputs: tuple[str, ...], outputs: tuple[str, ...], min_frequencies: int = MIN_FREQUENCIES
) -> FrfMeasurements:
    """Validate an FRF table: ``f_hz`` (increasing, >= 0) and pairs of columns
    ``<output>/<input>.re`` and ``.im`` (``<input>`` as :func:`vehjax.frf.input_names`)."""
    columns = [str(c) for c in columns]
    values = np.asarray(values, dtype=float).reshape(len(values), len(columns))
    if "f_hz" not in columns:
        raise DataError(f"{path}: header: missing column 'f_hz'")
    pairs: list[tuple[str, str]] = []
    for name in columns:
        if name == "f_hz":
            continue
        stem, _, part = name.rpartition(".")
        out, slash, inp = stem.partition("/")
        if part not in ("re", "im") or not slash or not out or not inp:
            raise DataError(
                f"{path}: header: unknown column '{name}' (expected 'f_hz' and '<output>/<input>.re', '.im' pairs)"
            )
        if out not in outputs:
            raise DataError(
                f"{path}: header: column '{name}': the model cannot produce output '{out}' "
                f"(outputs are {_OUTPUT_FORMS})"
            )
        if inp not in inputs:
            raise DataError(
                f"{path}: header: column '{name}': the model has no FRF input '{inp}' (inputs: "
                f"{', '.join(inputs[:8])}{', …' if len(inputs) > 8 else ''})"
            )
        other = f"{stem}.{'im' if part == 're' else 're'}"
        if other not in columns:
            raise DataError(
                f"{path}: header: missing column '{other}' (the "
                f"{'imaginary' if part == 're' else 'real'} part of '{name}')"
            )
        if (out, inp) not in pairs:
            pairs.append((out, inp))
    if not pairs:
        raise DataError(
            f"{path}: header: no measured FRF (add '<output>/<input>.re' and '.im' columns, e.g. "
            f"{outputs[0]}/{inputs[0]}.re)"
        )
    _check_finite(path, columns, values)
    f = values[:, columns.index("f_hz")]
    if len(f) < min_frequencies:
        raise DataError(f"{path}: column 'f_hz': {len(f)} frequencies, need at least {min_frequencies}")
    if f[0] < 0:
        raise DataError(f"{path}: column 'f_hz', {_row(path, 0)}: negative frequency {f[0]}")
    for k in range(len(f) - 1):
        if not f[k + 1] > f[k]:
            raise DataError(
                f"{path}: column 'f_hz', {_row(path, k + 1)}: frequency does not increase ({f[k]} then {f[k + 1]})"
            )
    H = np.column_stack(
        [values[:, columns.index(f"{o}/{i}.re")] + 1j * values[:, columns.index(f"{o}/{i}.im")] for o, i in pairs]
    )
    for j, (o, i) in enumerate(pairs):
        if not np.any(H[:, j] != 0):
            raise DataError(
                f"{path}: column '{o}/{i}.re': this FRF is zero at every frequency (it is scaled "
                "by its r.m.s.; drop it)"
            )
    return FrfMeasurements(f_hz=f, pairs=tuple(pairs), H=H, source=str(path))


def write_frf_csv(path: str | Path, f_hz, pairs, H) -> None:
    """Write FRFs as ``f_hz`` and ``<output>/<input>.re``, ``.im`` columns (what
    :func:`frf_measurements` reads): ``H`` (n_f, n_pairs) complex, ``pairs`` of (output, input)."""
    H = np.asarray(H).reshape(len(f_hz), len(pairs))
    columns = ["f_hz"]
    cols = [np.asarray(f_hz, dtype=float)]
    for j, (o, i) in enumerate(pairs):
        columns += [f"{o}/{i}.re", f"{o}/{i}.im"]
        cols += [H[:, j].real, H[:, j].imag]
    write_csv(path, columns, np.column_stack(cols))
