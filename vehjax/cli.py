"""The ``vehjax`` command line. MODEL is a preset name or a TOML path.

Bad input prints one line on stderr naming what is wrong and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from . import compile_cache
from .assembly import assemble
from .data import DataError, FrfMeasurements
from .model import ModelError
from .modelfile import load_model
from .modes import modes
from .road import DEFAULT_TRACK_WIDTH


def _matrices(args) -> int:
    model = load_model(args.model)
    M, C, K = assemble(model)
    if args.json:
        print(json.dumps({"dofs": list(model.dofs), "M": M.tolist(), "C": C.tolist(), "K": K.tolist()}))
        return 0
    with np.printoptions(precision=4, suppress=False, linewidth=200, threshold=100000):
        for name, A in (("M", M), ("C", C), ("K", K)):
            print(f"{name} ({A.shape[0]}x{A.shape[1]}), DOFs: {', '.join(model.dofs)}")
            print(A)
    return 0


def modes_table(result) -> str:
    """The readable table of ``vehjax modes``."""
    lines = [
        f"{'mode':>4}  {'f_n [Hz]':>9}  {'f_d [Hz]':>9}  {'zeta [%]':>8}  kinetic energy (largest shares)",
    ]
    for j, fn in enumerate(result.natural_frequency_hz):
        if result.rigid[j]:
            fd = zeta = "-"
            label = "rigid-body mode: " + result.describe(j + 1)
        else:
            fd = f"{result.damped_frequency_hz[j]:.3f}"
            zeta = f"{100 * result.damping_ratio[j]:.1f}"
            label = result.describe(j + 1)
        lines.append(f"{j + 1:>4}  {fn:>9.3f}  {fd:>9}  {zeta:>8}  {label}")
    return "\n".join(lines)


def _linear_note(model, what: str) -> None:
    """On stderr: a model's bump stops are not in the linear analyses (the free-stroke system)."""
    if model.topology.bump_stops:
        print(
            f"note: {what} are those of the linear, free-stroke system: the model's "
            f"{len(model.topology.bump_stops)} bump stop(s) act only in time-domain simulation",
            file=sys.stderr,
        )


def _modes(args) -> int:
    model = load_model(args.model)
    result = modes(model)
    # one write: where a pipe's reader stops early (`| head`), a second write (print's own newline,
    # unbuffered) could meet the closed pipe and lose the note that follows on stderr
    sys.stdout.write((json.dumps(result.to_dict()) if args.json else modes_table(result)) + "\n")
    _linear_note(model, "modes")
    return 0


def _eom(args) -> int:
    from . import eom

    model = load_model(args.model)
    eom.select(model.dofs, args.dof)  # a bad --dof fails before the symbolic assembly
    eqs = eom.symbolic(model) if args.symbolic else eom.numeric(model)
    if args.json:
        rows = [eqs.dofs[i] for i in eom.select(eqs.dofs, args.dof)]
        equations = [{"dof": d, "text": eom.to_text(eqs, [d]), "latex": eom.to_latex(eqs, [d])} for d in rows]
        print(json.dumps({"model": model.source, "symbolic": args.symbolic, "equations": equations}))
    else:
        print(eom.to_latex(eqs, args.dof) if args.latex else eom.to_text(eqs, args.dof))
    return 0


def parse_freqs(text: str) -> np.ndarray:
    """``START:STOP:STEP`` in Hz, STOP included (to within STEP/1000)."""
    try:
        start, stop, step = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--freqs: expected START:STOP:STEP in Hz, got '{text}'") from None
    if not (np.isfinite([start, stop, step]).all() and step > 0 and 0 <= start <= stop):
        raise ValueError(f"--freqs: need 0 <= START <= STOP and STEP > 0, got '{text}'")
    n = int(np.floor((stop - start) / step + 1e-3)) + 1
    return start + step * np.arange(n)


def _frf(args) -> int:
    from . import frf

    model = load_model(args.model)
    f = parse_freqs(args.freqs)
    H = frf.frf(model, [args.source], [args.target], f)[:, 0, 0]
    if not np.all(np.isfinite(H)):
        bad = f[~np.isfinite(H)][0]
        raise ValueError(
            f"the FRF is singular at {bad:g} Hz (a rigid-body mode responds without bound); start above 0 Hz"
        )
    if args.plot:
        from .plot import frf_figure

        frf_figure(f, H, args.source, args.target, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        print(json.dumps({"f_hz": f.tolist(), "re": H.real.tolist(), "im": H.imag.tolist()}))
    else:
        print(f"# FRF {args.source} -> {args.target} (SI units per unit input)")
        print(f"{'f [Hz]':>10}  {'|H|':>12}  {'phase [deg]':>11}  {'re':>12}  {'im':>12}")
        for fi, h in zip(f, H):
            print(f"{fi:10.4f}  {abs(h):12.6g}  {np.degrees(np.angle(h)):11.2f}  {h.real:12.6g}  {h.imag:12.6g}")
    _linear_note(model, "FRFs")  # after the result: a bad input's error stays one line
    return 0


WEIGHTING_OF_AXIS = {"az": "Wk", "ax": "Wd", "ay": "Wd"}  # ISO 2631-1, seated: vertical Wk, horizontal Wd


def _psd(args) -> int:
    import jax

    from . import comfort, frf
    from . import road as road_mod

    model = load_model(args.model)
    if not model.topology.road_channels:
        raise ValueError(f"{model.source}: the model has no road channels (no mount with 'road'); nothing to drive")
    if not (args.speed > 0 and args.track_width > 0 and (args.dt is None or args.dt > 0)):
        raise ValueError("--speed, --track-width and --dt must be > 0")
    gd0 = float(road_mod.iso8608_gd0(args.road))
    f = parse_freqs(args.freqs)
    if f[0] <= 0:
        raise ValueError("--freqs: start above 0 Hz (a rigid-body mode responds without bound at 0 Hz)")
    outputs = list(dict.fromkeys(args.target))
    frf.frf(model, ["road." + model.topology.road_channels[0]], outputs, f[:1])  # a bad --to fails here, in one line
    S = frf.road_response(model, outputs, args.speed / 3.6, gd0, f, dt=args.dt, track_width=args.track_width)
    channels = []
    for j, name in enumerate(outputs):
        w = WEIGHTING_OF_AXIS.get(name.rsplit(".", 1)[-1])
        rms = float(np.sqrt(np.trapezoid(S[:, j], f)))
        with jax.enable_x64(True):
            weighted = None if w is None else float(comfort.weighted_rms_from_psd(f, S[:, j], w))
        reaction = None if weighted is None else comfort.comfort_reaction(weighted)
        channels.append({"channel": name, "rms": rms, "weighting": w, "weighted_rms": weighted, "comfort": reaction})
    band = f"{f[0]:g}-{f[-1]:g} Hz"
    sampled = "" if args.dt is None else f", sampled at dt = {args.dt:g} s"
    road = f"ISO 8608 class {args.road}, {args.speed:g} km/h, tracks {args.track_width:g} m apart{sampled}"
    if args.plot:
        from .plot import psd_figure

        psd_figure(f, {c["channel"]: S[:, j] for j, c in enumerate(channels)}, f"{model.source}: {road}", args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    if args.json:
        report = {
            "model": model.source,
            "road": {"class": args.road, "gd0_m3": gd0, "speed_kmh": args.speed, "track_width_m": args.track_width},
            "dt": args.dt,
            "f_hz": f.tolist(),
            "channels": [{**c, "psd": S[:, j].tolist()} for j, c in enumerate(channels)],
        }
        print(json.dumps(report))
    else:
        print(f"# {model.source}: {road}; response PSD over {band} (one-sided, SI units² per Hz)")
        print(f"{'channel':<24} {'rms':>12} {'weighting':>9} {'weighted rms':>13}  ISO 2631-1 comfort")
        for c in channels:
            weighted = "-" if c["weighted_rms"] is None else f"{c['weighted_rms']:.4f}"
            weighting, reaction = c["weighting"] or "-", c["comfort"] or "-"
            print(f"{c['channel']:<24} {c['rms']:12.5g} {weighting:>9} {weighted:>13}  {reaction}")
    _linear_note(model, "PSDs")
    return 0


def _progress(done: int, total: int) -> None:
    """A one-line progress bar on stderr."""
    width = 30
    filled = int(width * done / total)
    end = "\n" if done >= total else ""
    print(
        f"\rsimulating [{'#' * filled}{'.' * (width - filled)}] {100 * done / total:5.1f} %",
        end=end,
        file=sys.stderr,
        flush=True,
    )


def _simulate(args) -> int:
    from . import control
    from .data import write_csv
    from .simulate import SimConfig, simulate, stop_contacts

    model = load_model(args.model)
    topo = model.topology
    t, u, dt, source = _simulation_road(args, model)
    if args.controller != "passive" and not topo.semi_active:
        raise ValueError(f"--controller {args.controller}: the model has no semi-active dampers")
    ctrl = control.BY_NAME[args.controller]
    config = SimConfig(dt=dt, damper_lag=args.lag)
    gains = (
        control.lqg_default_params(model, dt, args.lag)
        if args.controller == "lqg"
        else control.default_params(args.controller, model)
    )
    names, y = simulate(
        model, u, ctrl, gains, config, progress=_progress if len(t) > 20000 and sys.stderr.isatty() else None
    )
    names = list(names)
    stops = stop_contacts(model, names, y, dt)
    names, y = _chosen_outputs(args, names, y)
    if args.out:
        write_csv(args.out, ["t"] + list(topo.input_channels) + names, np.column_stack([t, u, y]))
        print(f"wrote {args.out}", file=sys.stderr)
    summary = _comfort_summary(names, y, dt)
    if args.plot:
        _plot_simulation(args, model, source, t, names, y, summary)
    if args.json:
        report = {
            "model": model.source,
            "road": source,
            "duration_s": float(t[-1] - t[0]),
            "dt": dt,
            "controller": args.controller,
            "comfort": [{"channel": n, "weighted_rms": r, "vdv": v, "comfort": lab} for n, r, v, lab, _ in summary],
            "bump_stops": stops,
        }
        print(json.dumps(report, indent=1))
    else:
        _print_simulation(args, model, source, t, dt, summary, stops)
    return 0


def _simulation_road(args, model):
    """``(t, u, dt, source)``: the road of ``vehjax simulate``, read from ``--input`` or generated
    (ISO 8608 ``--road`` at ``--speed``), with the time step and a description of its source."""
    import jax

    from . import road as road_mod
    from .data import read_road_input
    from .prescribed import read_motion

    topo = model.topology
    if args.input:  # a road, or the measured motion of a prescribed body
        t, u = (
            read_road_input(args.input, topo.road_channels)
            if topo.prescribed is None
            else read_motion(args.input, model)
        )
        dt = float((t[-1] - t[0]) / (len(t) - 1))
        return t, u, dt, args.input
    if topo.prescribed is not None:
        raise ValueError(
            f"{model.source}: body '{topo.prescribed}' is prescribed: give its measured motion with --input "
            "(a road does not drive it)"
        )
    if not topo.road_channels:
        raise ValueError(
            f"{model.source}: the model has no road channels (no mount with 'road'); use --input or add tyres"
        )
    if not (args.speed > 0 and args.duration > 0 and args.dt > 0):
        raise ValueError("--speed, --duration and --dt must be > 0")
    dt = args.dt
    n = int(round(args.duration / dt))
    x, y = model.road_channel_positions()
    with jax.enable_x64(True):
        u = np.asarray(
            road_mod.iso8608_channels(
                jax.random.PRNGKey(args.seed),
                args.road,
                args.speed / 3.6,
                dt,
                n,
                x,
                y,
                options=road_mod.Iso8608Options(track_width=args.track_width),
            )
        )
    t = dt * np.arange(n + 1)
    return t, u, dt, f"ISO 8608 class {args.road}, {args.speed:g} km/h, seed {args.seed}"


def _chosen_outputs(args, names: list[str], y: np.ndarray):
    """``(names, y)``: the channels ``--outputs`` keeps (all without it), with ``--noise``'s white
    measurement noise added."""
    if args.outputs:
        wanted = [o.strip() for o in args.outputs.split(",") if o.strip()]
        for w in wanted:
            if w not in names:
                raise ValueError(f"--outputs: unknown channel '{w}' (e.g. {', '.join(names[:6])}, ...)")
        cols = [names.index(w) for w in wanted]
        names, y = wanted, y[:, cols]
    if args.noise is not None:
        rng = np.random.default_rng(args.seed)
        rms = np.sqrt(np.mean(y**2, axis=0))
        y = y + rng.normal(size=y.shape) * (rms / 10 ** (args.noise / 20))[None, :]
    return names, y


def _comfort_summary(names: list[str], y: np.ndarray, dt: float) -> list[tuple]:
    """A comfort summary for each point's vertical acceleration: ``(channel, Wk r.m.s., VDV,
    ISO 2631-1 comfort reaction, the Wk-weighted signal)``."""
    import jax

    from . import comfort

    filt = comfort.design_discrete("Wk", dt)
    summary = []
    for name in names:
        if name.endswith(".az"):
            with jax.enable_x64(True):
                aw = np.asarray(comfort.filter_signal(filt, y[:, names.index(name)]))
            rms = float(np.sqrt(np.mean(aw**2)))
            summary.append((name, rms, float(np.asarray(comfort.vdv(aw, dt))), comfort.comfort_reaction(rms), aw))
    return summary


def _plot_simulation(args, model, source: str, t, names: list[str], y, summary) -> None:
    """``--plot``: the driver seat's (else the first) vertical acceleration, raw and Wk-weighted,
    with the semi-active dampers' strokes."""
    from .plot import time_figure

    topo = model.topology
    if not summary:
        raise ValueError("--plot: no point acceleration (<point>.az) among the outputs to plot")
    pick = next((s for s in summary if s[0] == "driver_seat.az"), summary[0])
    name, rms, v, label, aw = pick
    damper_strokes = [f"{topo.mount_names[s.mount]}.stroke{'xyz'[s.axis]}" for s in topo.semi_active]
    strokes = {n: y[:, names.index(n)] for n in damper_strokes if n in names}
    title = (
        f"{model.source}: {source}, {args.controller}\n{name}: Wk rms {rms:.3f} m/s² ({label}), VDV {v:.2f} m/s^1.75"
    )
    time_figure(t, y[:, names.index(name)], aw, name, title, args.plot, extra=strokes or None)
    print(f"wrote {args.plot}", file=sys.stderr)


def _print_simulation(args, model, source: str, t, dt: float, summary, stops: list[dict]) -> None:
    """The comfort table of a run and, for a model with bump stops, their contacts."""
    print(f"# {model.source}: {source}, {t[-1] - t[0]:g} s at dt = {dt:g} s, controller {args.controller}")
    print(f"{'channel':<24} {'Wk rms [m/s2]':>14} {'VDV [m/s1.75]':>14}  ISO 2631-1 comfort")
    for name, rms, v, label, _ in summary:
        print(f"{name:<24} {rms:14.4f} {v:14.4f}  {label}")
    if stops:
        head = f"{'bump stop':<24} {'contact [s]':>12} {'contact [%]':>12} {'max penetration [mm]':>21}"
        print(f"\n{head} {'peak force [kN]':>16}")
        for st in stops:
            print(
                f"{st['mount']:<24} {st['contact_s']:12.2f} {100 * st['contact_fraction']:12.1f} "
                f"{1e3 * st['max_penetration']:21.1f} {1e-3 * st['peak_force']:16.2f}"
            )


def _fit(args) -> int:
    from . import sysid

    model = load_model(args.model)
    bounds = {}
    for text in args.bound or []:
        pattern, eq, span = text.partition("=")
        lo, colon, hi = span.partition(":")
        try:
            if not (pattern and eq and colon):
                raise ValueError
            bounds[pattern] = (float(lo) if lo.strip() else None, float(hi) if hi.strip() else None)
        except ValueError:
            raise ValueError(
                f"--bound: expected PATTERN=LO:HI in parameter units (either side may be empty), got '{text}'"
            ) from None
    if args.starts < 1 or args.max_iter < 1:
        raise ValueError("--starts and --max-iter must be >= 1")
    data = sysid.load_data(args.data, model)

    def progress(iteration, cost, done, total):
        tail = f", {done}/{total} starts done" if total > 1 else ""
        print(f"fit: iteration {iteration}: cost {cost:.8g}{tail}", file=sys.stderr, flush=True)

    options = sysid.FitOptions(
        bounds=bounds or None,
        n_starts=args.starts,
        seed=args.seed,
        max_iter=args.max_iter,
        linear=args.linear,
        settle=args.settle,
    )
    result = sysid.fit(model, data, args.free, options, progress=progress)
    if args.out:
        result.write(args.out)
        print(f"wrote {args.out}", file=sys.stderr)
    if args.plot:
        from .plot import fit_figure

        frf_data = isinstance(data, FrfMeasurements)
        fit_figure(
            data.f_hz if frf_data else data.t,
            data.H if frf_data else data.values,
            sysid.predict(result.model, data),
            data.channels,
            args.plot,
            initial=sysid.predict(model, data),
            nrmse=result.nrmse,
            frf=frf_data,
            title=f"{model.source} fitted to {data.source}: {', '.join(args.free)}",
        )
        print(f"wrote {args.plot}", file=sys.stderr)
    print(result.to_json() if args.json else result.table())
    return 0


def _version() -> str:
    import jax

    from . import __version__

    return f"vehjax {__version__} (jax {jax.__version__}, Python {sys.version.split()[0]})"


TRACK_HELP = (
    "m between the road's two wheel tracks, for their isotropic coherence (default 1.8); a tyre with "
    "y > 0 rides the left track, y < 0 the right, y = 0 their mean, whatever the model's axle tracks"
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vehjax", description="Vehicle rigid-body ride dynamics in JAX.")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True)
    _add_matrices(sub)
    _add_modes(sub)
    _add_eom(sub)
    _add_frf(sub)
    _add_simulate(sub)
    _add_psd(sub)
    _add_fit(sub)
    return parser


def _add_matrices(sub) -> None:
    """The ``vehjax matrices`` subcommand."""
    p = sub.add_parser("matrices", help="print the mass, damping and stiffness matrices")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file")
    p.add_argument("--json", action="store_true", help='print {"dofs", "M", "C", "K"} as JSON')
    p.set_defaults(run=_matrices)


def _add_modes(sub) -> None:
    """The ``vehjax modes`` subcommand."""
    p = sub.add_parser("modes", help="natural frequencies, damping and kinetic-energy shares")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file")
    p.add_argument("--json", action="store_true", help="print the modal results as JSON")
    p.set_defaults(run=_modes)


def _add_eom(sub) -> None:
    """The ``vehjax eom`` subcommand."""
    p = sub.add_parser("eom", help="print the equations of motion, one row per DOF, numeric or in symbols")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file")
    p.add_argument(
        "--symbolic",
        action="store_true",
        help="masses, inertias, mount positions, stiffness and damping as symbols (needs sympy)",
    )
    form = p.add_mutually_exclusive_group()
    form.add_argument("--latex", action="store_true", help="print a LaTeX align* environment (amsmath)")
    form.add_argument(
        "--json", action="store_true", help='print {"model", "symbolic", "equations": [{"dof", "text", "latex"}]}'
    )
    p.add_argument(
        "--dof", action="append", metavar="BODY.DOF", help="print only this DOF's row, e.g. cab.z (repeatable)"
    )
    p.set_defaults(run=_eom)


def _add_frf(sub) -> None:
    """The ``vehjax frf`` subcommand."""
    p = sub.add_parser("frf", help="frequency response function from one input to one output")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file")
    p.add_argument("--from", dest="source", required=True, help="road.<channel>, <point>.f<x|y|z> or <body>.m<x|y|z>")
    p.add_argument("--to", dest="target", required=True, help="an output channel, e.g. driver_seat.az")
    p.add_argument("--freqs", default="0.5:30:0.1", help="START:STOP:STEP in Hz, STOP included (default 0.5:30:0.1)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--json", action="store_true", help='print {"f_hz", "re", "im"} as JSON')
    group.add_argument("--plot", metavar="FILE.png", help="write magnitude (dB) and phase plot")
    p.set_defaults(run=_frf)


def _add_simulate(sub) -> None:
    """The ``vehjax simulate`` subcommand."""
    from .control import BY_NAME

    p = sub.add_parser("simulate", help="time response over a random road or an input file")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--road", metavar="CLASS", help="ISO 8608 road class A-H")
    source.add_argument("--input", metavar="FILE.csv", help="CSV with t and road.<channel> columns")
    p.add_argument("--speed", type=float, default=60.0, help="km/h (with --road; default 60)")
    p.add_argument("--duration", type=float, default=20.0, help="s (with --road; default 20)")
    p.add_argument("--dt", type=float, default=0.01, help="time step in s (with --road; default 0.01)")
    p.add_argument("--track-width", type=float, default=DEFAULT_TRACK_WIDTH, help=TRACK_HELP)
    p.add_argument("--seed", type=int, default=1, help="road and noise seed (default 1)")
    p.add_argument(
        "--controller", choices=sorted(BY_NAME), default="passive", help="semi-active damper control (default passive)"
    )
    p.add_argument("--lag", type=float, default=0.015, help="damper lag time constant in s, 0 for none (default 0.015)")
    p.add_argument("--outputs", metavar="a,b,c", help="output channels to keep (default all)")
    p.add_argument(
        "--noise", type=float, metavar="SNR_DB", help="add white measurement noise at this SNR per output channel"
    )
    p.add_argument("--out", metavar="FILE.csv", help="write t, the inputs and the outputs")
    p.add_argument("--plot", metavar="FILE.png", help="write time traces and PSD with the ISO weighting")
    p.add_argument("--json", action="store_true", help="print the comfort and bump-stop summary as JSON")
    p.set_defaults(run=_simulate)


def _add_psd(sub) -> None:
    """The ``vehjax psd`` subcommand."""
    p = sub.add_parser("psd", help="response PSDs on an ISO 8608 road and their ISO 2631-1 weighted r.m.s.")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file")
    p.add_argument("--road", metavar="CLASS", required=True, help="ISO 8608 road class A-H")
    p.add_argument("--speed", type=float, default=60.0, help="km/h (default 60)")
    p.add_argument(
        "--to", dest="target", action="append", required=True, help="output channel, e.g. driver_seat.az (repeatable)"
    )
    p.add_argument("--track-width", type=float, default=DEFAULT_TRACK_WIDTH, help=TRACK_HELP)
    p.add_argument(
        "--dt",
        type=float,
        help="band-limit the road below the sampling Nyquist 1/(2 v dt) as `vehjax simulate --dt` generates it "
        "(default: the whole ISO band, 0.01-10 cycles/m)",
    )
    p.add_argument("--freqs", default="0.05:80:0.01", help="START:STOP:STEP in Hz (default 0.05:80:0.01)")
    p.add_argument("--json", action="store_true", help='print {"road", "f_hz", "channels": [{"psd", ...}]} as JSON')
    p.add_argument("--plot", metavar="FILE.png", help="write the PSDs with the ISO 2631-1 weighting")
    p.set_defaults(run=_psd)


def _add_fit(sub) -> None:
    """The ``vehjax fit`` subcommand."""
    p = sub.add_parser("fit", help="fit mount/body parameters to measured responses (system identification)")
    p.add_argument("model", metavar="MODEL", help="preset name or TOML model file (its values are the starting point)")
    p.add_argument(
        "data",
        metavar="DATA",
        help="CSV or NPZ: t, road.<channel> and measured outputs; or f_hz and <output>/<input>.re, .im FRF columns",
    )
    p.add_argument(
        "--free",
        action="append",
        required=True,
        metavar="PATTERN",
        help="parameters to fit (repeatable): <mount>.stiffness|damping[.x|y|z], <body>.mass, "
        "<body>.inertia[.xx|yy|zz]; shell patterns, e.g. 'cab_*.stiffness.z'",
    )
    p.add_argument(
        "--bound",
        action="append",
        metavar="PATTERN=LO:HI",
        help="keep matching parameters in [LO, HI] (either side may be empty; repeatable)",
    )
    p.add_argument(
        "--starts",
        type=int,
        default=1,
        help="random starts within a factor 2 of the model's values, best kept (default 1: the model's values only)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the random starts (default 0)")
    p.add_argument("--max-iter", type=int, default=100, help="Levenberg-Marquardt iterations at most (default 100)")
    p.add_argument(
        "--settle",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="leave a time record's first SECONDS out of the residuals (the model starts at rest: a record "
        "that does not, as a road test's, has a start-up transient there; default 0)",
    )
    p.add_argument(
        "--linear",
        action="store_true",
        help="fit MODEL without its bump stops, and warn of each the fitted motion would have touched",
    )
    p.add_argument("--out", metavar="FITTED.toml", help="write MODEL with the fitted values")
    p.add_argument(
        "--json", action="store_true", help='print {"parameters", "nrmse", "converged", "warnings", ...} as JSON'
    )
    p.add_argument("--plot", metavar="FILE.png", help="write measured vs initial and fitted responses")
    p.set_defaults(run=_fit)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compile_cache.enable()
    try:
        for name in ("out", "plot"):  # an output's folder is made (runs/sysid/fit.png)
            if getattr(args, name, None):
                Path(getattr(args, name)).parent.mkdir(parents=True, exist_ok=True)
        return args.run(args)
    except BrokenPipeError:  # the reader closed the pipe (`vehjax modes truck48 | head`): end quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # (the exit's flush would fail again)
        return 141  # as a shell's command killed by SIGPIPE
    except (ModelError, DataError, ValueError, OSError, ImportError) as err:
        message = " ".join(str(err).split())  # always one line
        print(f"vehjax {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
