"""What a fit reports: :class:`FitResult` (values, uncertainties, fit quality, warnings, the fitted
model) and its per-parameter :class:`Estimate`, with the table, JSON and model-file header of
``vehjax fit``. Values are in parameter units (N/m, N s/m, kg, kg m², m); see
:mod:`vehjax.sysid.uncertainty` for what the standard errors and intervals mean."""

from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import numpy as np

from ..model import Model


class Estimate(NamedTuple):
    """One fitted parameter: ``initial`` (the model file's), ``value``, ``stderr`` (inf when not
    identifiable) and ``ci95`` (lo, hi), in the parameter's units."""

    initial: float
    value: float
    stderr: float
    ci95: tuple[float, float]


@dataclasses.dataclass
class FitResult:
    """What :func:`vehjax.sysid.fit` found. Arrays follow :attr:`names`; ``correlation`` is the parameters'
    correlation matrix (NaN rows for unidentifiable ones); ``nrmse`` per measured channel is
    r.m.s.(fitted − measured) / r.m.s.(measured); ``model`` has the fitted values (write it with
    :meth:`write`)."""

    names: tuple[str, ...]
    initial: np.ndarray
    value: np.ndarray
    stderr: np.ndarray
    ci95: np.ndarray  # (n, 2)
    correlation: np.ndarray
    nrmse: dict
    iterations: int
    converged: bool
    warnings: list
    cost: float
    model: Model
    data: object = dataclasses.field(repr=False, default=None)
    starts: int = 1
    stops: list = dataclasses.field(default_factory=list)  # vehjax.simulate.stop_contacts of the fitted motion

    @property
    def parameters(self) -> dict:
        return {
            n: Estimate(
                float(self.initial[k]),
                float(self.value[k]),
                float(self.stderr[k]),
                (float(self.ci95[k, 0]), float(self.ci95[k, 1])),
            )
            for k, n in enumerate(self.names)
        }

    def write(self, path) -> None:
        """Write the fitted model file (atomically): the starting file with the fitted values set in
        place, its comments kept, each fitted value's line marked ``fitted`` (with the value it
        replaced and its interval), a new ``description`` and :meth:`comment` as the header."""
        from ..modelfile import write_model
        from .parameters import _file_index, lookup

        marks: dict = {}
        for k, p in enumerate(lookup(self.model.topology, self.names)):
            table, entry, field = p.group, p.index[0], p.leaf
            if table == "body":
                entry = _file_index(self.model, entry)
            elif table == "bump_stop":  # on its mount's line
                table, entry, field = "mount", self.model.topology.bump_stops[entry].mount, "bump_stop"
            part = self.names[k].split(".", 1)[1]
            ci = self.ci95[k]
            interval = f", 95 % [{ci[0]:.5g}, {ci[1]:.5g}]" if np.all(np.isfinite(ci)) else ", not identifiable"
            note = f"{part} {self.value[k]:.6g} (was {self.initial[k]:.6g}{interval})"
            key = (table, entry, field)
            marks[key] = f"{marks[key]}; {note}" if key in marks else f"fitted: {note}"
        source = self.data.source if self.data is not None else "data"
        described = self.model.document.get("description")
        document = dict(self.model.document)
        document["description"] = f"fitted by vehjax fit to {source} ({len(self.names)} values, marked 'fitted')" + (
            f"; the starting model: {described}" if described else ""
        )
        after = "The comments below are the starting file's; the values marked 'fitted' are this fit's."
        header = f"{self.comment()}\n\n{after}"
        write_model(path, dataclasses.replace(self.model, document=document), comment=header, marks=marks)

    def to_dict(self) -> dict:
        """The JSON of ``vehjax fit --json`` (strict JSON: null where a number is not finite)."""

        def num(x):
            return float(x) if np.isfinite(x) else None

        pars = {}
        for k, n in enumerate(self.names):
            ci = [num(self.ci95[k, 0]), num(self.ci95[k, 1])]
            pars[n] = {
                "initial": float(self.initial[k]),
                "value": float(self.value[k]),
                "stderr": num(self.stderr[k]),
                "ci95": None if None in ci else ci,
            }
        return {
            "parameters": pars,
            "nrmse": {c: float(v) for c, v in self.nrmse.items()},
            "converged": bool(self.converged),
            "warnings": list(self.warnings),
            "iterations": int(self.iterations),
            "correlation": {"names": list(self.names), "matrix": [[num(x) for x in row] for row in self.correlation]},
            "bump_stops": list(self.stops),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    def table(self) -> str:
        """The readable summary of ``vehjax fit``."""
        from .parameters import lookup

        w = max([9] + [len(n) for n in self.names])
        lines = [f"{'parameter':<{w}}  {'initial':>11}  {'fitted':>11}  {'change':>8}  {'std err':>9}  95 % interval"]
        param = lookup(self.model.topology, self.names)
        for k, n in enumerate(self.names):
            v, p0, se = self.value[k], self.initial[k], self.stderr[k]
            if param[k].leaf == "cg":  # a position: the change in mm
                change = f"{1000 * (v - p0):+6.1f}mm"
            elif param[k].linear:  # a product of inertia, signed, often from 0: the change in kg m^2
                change = f"{v - p0:+8.3g}"
            else:
                change = f"{100 * (v / p0 - 1):+7.1f}%"
            ci = f"[{self.ci95[k, 0]:.5g}, {self.ci95[k, 1]:.5g}]" if np.all(np.isfinite(self.ci95[k])) else "unbounded"
            se_text = f"{se:9.3g}" if np.isfinite(se) else f"{'inf':>9}"
            lines.append(f"{n:<{w}}  {p0:11.5g}  {v:11.5g}  {change}  {se_text}  {ci}")
        lines.append("")
        wc = max([7] + [len(c) for c in self.nrmse])
        lines.append(f"{'channel':<{wc}}  NRMSE")
        lines += [f"{c:<{wc}}  {v:6.4f}" for c, v in self.nrmse.items()]
        lines.append("")
        if self.stops:
            wm = max(len(st["mount"]) for st in self.stops)
            lines.append(f"{'bump stop':<{wm}}  contact in the fitted motion: compression, rebound (s)")
            lines += [f"{st['mount']:<{wm}}  {st['compression_s']:.3f}, {st['rebound_s']:.3f}" for st in self.stops]
            lines.append("")
        starts = f", best of {self.starts} starts" if self.starts > 1 else ""
        lines.append(f"{'converged' if self.converged else 'NOT converged'} after {self.iterations} iterations{starts}")
        lines += [f"warning: {w_}" for w_ in self.warnings]
        return "\n".join(lines)

    def comment(self) -> str:
        """A header for the fitted model file: what was fitted to what, with the uncertainties."""
        source = self.data.source if self.data is not None else "data"
        lines = [f"Fitted by vehjax fit to {source}, starting from {self.model.source}.", ""]
        for k, n in enumerate(self.names):
            ci = (
                f"95 % [{self.ci95[k, 0]:.6g}, {self.ci95[k, 1]:.6g}]"
                if np.all(np.isfinite(self.ci95[k]))
                else "not identifiable"
            )
            lines.append(f"{n} = {self.value[k]:.6g} (was {self.initial[k]:.6g}; {ci})")
        lines.append("NRMSE: " + ", ".join(f"{c} {v:.4f}" for c, v in self.nrmse.items()))
        lines += [f"warning: {w_}" for w_ in self.warnings]
        return "\n".join(lines)
