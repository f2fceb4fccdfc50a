"""Plots an engineer expects (matplotlib, the ``plot`` extra): FRF magnitude in dB with phase,
response and acceleration PSDs with the ISO 2631 weighting, time traces with the comfort figure in the title.

Figures are drawn on the Agg canvas and written to a file; no global matplotlib state is changed.
"""

from __future__ import annotations

import numpy as np

from .extras import needs_extra


def _figure(rows: int, height: float = 3.0):
    """An Agg figure with ``rows`` stacked axes."""
    with needs_extra("plot", "plotting needs matplotlib"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    fig = Figure(figsize=(8, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, 1, squeeze=False)[:, 0]


def _unit(channel: str) -> str:
    kind = channel.rsplit(".", 1)[-1]
    if kind in ("x", "y", "z") or kind.startswith("stroke"):  # a body's translation, a mount's stroke
        return "m"
    if kind in ("roll", "pitch", "yaw"):
        return "rad"
    return {"a": "m/s²", "v": "m/s", "d": "m"}.get(kind[:1], "") if len(kind) == 2 else ""


def frf_figure(f_hz, H, source: str, target: str, path) -> None:
    """|H| in dB (re 1 SI unit per unit input) and phase (deg) on a log frequency axis."""
    fig, (ax_mag, ax_ph) = _figure(2)
    ax_ph.sharex(ax_mag)
    mag = 20 * np.log10(np.maximum(np.abs(H), 1e-300))
    ax_mag.semilogx(f_hz, mag, color="C0")
    per = "m" if source.startswith("road.") else ("N" if ".f" in source else "N m")
    ax_mag.set_ylabel(f"|H| [dB re 1 {_unit(target) or 'unit'}/{per}]")
    ax_mag.set_title(f"FRF {source} → {target}")
    ax_mag.grid(True, which="both", alpha=0.3)
    ax_ph.semilogx(f_hz, np.degrees(np.unwrap(np.angle(H))), color="C1")
    ax_ph.set_ylabel("phase [deg]")
    ax_ph.set_xlabel("frequency [Hz]")
    ax_ph.grid(True, which="both", alpha=0.3)
    fig.savefig(path, dpi=110)


def psd_figure(f_hz, psds: dict, title: str, path) -> None:
    """Response PSDs (one-sided, SI units² per Hz) on log axes, with the ISO 2631-1 weightings'
    |W|² (Wk, Wd) on a second axis."""
    from .comfort import weighting as iso_weighting

    fig, (ax,) = _figure(1, 4.0)
    for name, S in psds.items():
        S = np.asarray(S, dtype=float)
        ax.loglog(f_hz, np.where(S > 0, S, np.nan), lw=0.9, label=f"{name} [{_unit(name) or '-'}]")  # 0 off the band
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD [units²/Hz]")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    tw = ax.twinx()
    for w, style in (("Wk", "--"), ("Wd", ":")):
        tw.loglog(f_hz, np.abs(np.asarray(iso_weighting(w, f_hz))) ** 2, color="C3", lw=0.8, ls=style, label=f"|{w}|²")
    tw.set_ylabel("|W(f)|²", color="C3")
    lines = ax.get_lines() + tw.get_lines()
    ax.legend(lines, [line.get_label() for line in lines], loc="lower left", fontsize=8)
    fig.savefig(path, dpi=110)


def time_figure(
    t, accel, weighted, channel: str, title: str, path, extra: dict | None = None, weighting: str = "Wk"
) -> None:
    """Acceleration trace (raw and weighted), optional extra traces, and its PSD with |W|."""
    from scipy.signal import welch

    from .comfort import weighting as iso_weighting

    rows = 2 + (1 if extra else 0)
    fig, axes = _figure(rows, 2.6)
    ax, ax_psd = axes[0], axes[-1]
    ax.plot(t, accel, lw=0.6, color="0.6", label=f"{channel}")
    ax.plot(t, weighted, lw=0.8, color="C0", label=f"{weighting}-weighted")
    ax.set_ylabel("acceleration [m/s²]")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("time [s]")
    if extra:
        axes[1].sharex(ax)
        for name, y in extra.items():
            axes[1].plot(t, 1e3 * np.asarray(y), lw=0.7, label=name)
        axes[1].set_ylabel("stroke [mm]")
        axes[1].set_xlabel("time [s]")
        axes[1].legend(loc="upper right", fontsize=7, ncol=2)
        axes[1].grid(True, alpha=0.3)
    dt = float(t[1] - t[0])
    f, S = welch(accel, 1 / dt, nperseg=min(len(accel), round(10 / dt)))  # 0.1 Hz resolution (a 10 s window)
    keep = f > 0
    ax_psd.loglog(f[keep], S[keep], color="C0", lw=0.8, label=f"PSD {channel}")
    ax_psd.set_xlabel("frequency [Hz]")
    ax_psd.set_ylabel("PSD [(m/s²)²/Hz]")
    ax_psd.grid(True, which="both", alpha=0.3)
    tw = ax_psd.twinx()
    tw.loglog(
        f[keep],
        np.abs(np.asarray(iso_weighting(weighting, f[keep]))) ** 2,
        color="C3",
        lw=0.8,
        ls="--",
        label=f"|{weighting}|²",
    )
    tw.set_ylabel(f"|{weighting}(f)|²", color="C3")
    lines = ax_psd.get_lines() + tw.get_lines()
    ax_psd.legend(lines, [line.get_label() for line in lines], loc="lower left", fontsize=8)
    fig.savefig(path, dpi=110)


def fit_figure(
    x,
    measured,
    fitted,
    channels,
    path,
    *,
    initial=None,
    nrmse=None,
    title: str = "",
    frf: bool = False,
    window: float = 5.0,
) -> None:
    """Measured against fitted (and, if given, initial) responses of a system-identification fit,
    one row per channel (at most six). Time records: ``x`` is t (s) and a ``window`` (s) from the
    middle of the record is shown; FRF data (``frf=True``): ``x`` is f (Hz), complex responses,
    magnitudes on log axes."""
    channels = list(channels)[:6]
    measured, fitted = np.asarray(measured)[:, : len(channels)], np.asarray(fitted)[:, : len(channels)]
    initial = None if initial is None else np.asarray(initial)[:, : len(channels)]
    x = np.asarray(x, dtype=float)
    fig, axes = _figure(len(channels), 2.0 if not frf else 2.4)
    if frf:
        keep = slice(None)
    else:
        span = x[-1] - x[0]
        t0 = x[0] + max(0.0, 0.5 * (span - window))
        keep = (x >= t0) & (x <= t0 + window)
    for j, (ax, name) in enumerate(zip(axes, channels)):
        label = f"fitted (NRMSE {nrmse[name]:.3f})" if nrmse and name in nrmse else "fitted"
        if frf:
            ax.loglog(x, np.abs(measured[:, j]), ".", ms=3, color="0.45", label="measured")
            if initial is not None:
                ax.loglog(x, np.abs(initial[:, j]), "--", lw=0.9, color="C3", label="initial model")
            ax.loglog(x, np.abs(fitted[:, j]), lw=1.1, color="C0", label=label)
            ax.set_ylabel(f"|{name}|", fontsize=8)
        else:
            ax.plot(x[keep], measured[keep, j], lw=1.8, color="0.72", label="measured")
            if initial is not None:
                ax.plot(x[keep], initial[keep, j], "--", lw=0.8, color="C3", label="initial model")
            ax.plot(x[keep], fitted[keep, j], lw=0.9, color="C0", label=label)
            ax.set_ylabel(f"{name} [{_unit(name) or '-'}]", fontsize=8)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1].set_xlabel("frequency [Hz]" if frf else "time [s]")
    if title:
        axes[0].set_title(title, fontsize=10)
    fig.savefig(path, dpi=110)
