"""Paper figures for one tissue: the mean tip path (Fig. 7) and the final shape (Fig. 8).

:func:`plot_tissue` draws, for every trial of a tissue and the estimates of
each requested variant,

* ``<tissue>-tip-path.png`` (Fig. 7): the mean over trials of the measured
  and estimated tip deflection against insertion depth, and below it the
  error of each variant's mean;
* ``<tissue>-final-shape.png`` (Fig. 8): for the tissue's last trial, the
  measured needle shape at the last reference shape snapshot with each
  variant's estimated shape, and below it each variant's estimated load
  distribution (distributed load in N/m, point loads in N).

The numbers come from :mod:`needlefuse.cli.evaluation` (:func:`tip_path`,
:func:`final_shape`); this module only draws them.  Figures are
:class:`matplotlib.figure.Figure` objects rendered by the Agg canvas: no
pyplot, no global backend selected, style settings local to each figure.
Every PNG is written atomically (:func:`needlefuse.data.atomic_output`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from needlefuse.data import atomic_output
from needlefuse.model import ParameterError

from .evaluation import PlotRun, final_shape, tip_path, variant_order

__all__ = ["plot_tissue", "variant_label"]

#: Minimum size of every figure, pixels.
_MIN_PX = (800, 500)

_LABELS = {
    "model1": "Model 1",
    "model2": "Model 2",
    "model3": "Model 3",
    "kf": "KF (F/T)",
    "kf-us": "KF + US",
    "kf-us-smoothed": "KF + US, RTS-smoothed",
}

# Okabe-Ito palette (colour-blind safe); black is reserved for measurements.
_PALETTE = (
    "#0072B2",  # blue
    "#D55E00",  # vermillion
    "#009E73",  # bluish green
    "#CC79A7",  # reddish purple
    "#E69F00",  # orange
    "#56B4E9",  # sky blue
    "#F0E442",  # yellow
    "#7F7F7F",  # grey
)
_MEASURED = "black"

_STYLE: dict[Any, Any] = {  # rcParams keys (matplotlib types them as literals)
    "font.size": 11,
    "axes.titlesize": 12,
    "axes.labelsize": 11,
    "legend.fontsize": 9.5,
    "xtick.labelsize": 10,
    "ytick.labelsize": 10,
    "axes.grid": True,
    "grid.alpha": 0.35,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.framealpha": 0.9,
    "savefig.facecolor": "white",
    "figure.facecolor": "white",
}


def variant_label(name: str) -> str:
    """Human label of a variant name (``"model2"`` -> ``"Model 2"``)."""
    return _LABELS.get(name, name)


# -- drawing helpers -----------------------------------------------------------


def _figsize(dpi: int, w_in: float, h_in: float) -> tuple[float, float]:
    return max(w_in, (_MIN_PX[0] + 4) / dpi), max(h_in, (_MIN_PX[1] + 4) / dpi)


def _safe_name(tissue: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", tissue).strip("._")
    return name or "tissue"


def _figure(dpi: int, w_in: float, h_in: float) -> Figure:
    fig = Figure(figsize=_figsize(dpi, w_in, h_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_atomic(fig: Figure, path: Path, dpi: int) -> Path:
    with atomic_output(path, suffix=".png.tmp") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def _align_zeros(ax_left: Axes, ax_right: Axes) -> None:
    """Put y = 0 at the same height on a twin axis pair, only ever widening ranges."""
    lims = []
    for a in (ax_left, ax_right):
        lo, hi = a.get_ylim()
        lo, hi = min(lo, 0.0), max(hi, 0.0)
        if hi - lo <= 0:
            return
        lims.append((lo, hi))
    fracs = [-lo / (hi - lo) for lo, hi in lims]  # part of each axis below zero
    f = max(fracs) if max(fracs) < 1.0 else (min(fracs) if min(fracs) > 0.0 else 0.5)
    for a, (lo, hi), fa in zip((ax_left, ax_right), lims, fracs):
        if fa < f:
            lo = -f / (1.0 - f) * hi
        elif fa > f:
            hi = -lo * (1.0 - f) / f
        a.set_ylim(lo, hi)


def _no_estimate_handle(label: str, color: str) -> Line2D:
    return Line2D([], [], color=color, lw=2.0, ls=":", alpha=0.6, label=f"{label} (no estimate)")


# -- Fig. 7 ------------------------------------------------------------------


def _plot_tip_path(tissue: str, runs: Sequence[PlotRun], names: Sequence[str],
                   colors: dict[str, str], path: Path, dpi: int) -> Path:
    tp = tip_path(runs, names)
    x = tp.grid_m * 1e3
    n = tp.n_trials
    fig = _figure(dpi, 7.2, 6.0)
    ax, ax_err = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2.3, 1.0]})
    if tp.measured is not None:
        mean, std = tp.measured
        if np.isfinite(std).any():
            ax.fill_between(x, (mean - std) * 1e3, (mean + std) * 1e3, color="0.6",
                            alpha=0.3, lw=0, label="measured ± 1 std")
        ax.plot(x, mean * 1e3, color=_MEASURED, lw=2.8, label="measured (mean)", zorder=3)
    extra: list[Line2D] = []
    for name in names:
        label = variant_label(name)
        if name not in tp.estimated:
            extra.append(_no_estimate_handle(label, colors[name]))
            continue
        if tp.n_estimated[name] < n:
            label = f"{label} ({tp.n_estimated[name]} of {n} trials)"
        ax.plot(x, tp.estimated[name] * 1e3, color=colors[name], lw=1.8, label=label,
                zorder=4)
        if name in tp.error:
            ax_err.plot(x, tp.error[name] * 1e3, color=colors[name], lw=1.6)
    ax_err.axhline(0.0, color=_MEASURED, lw=1.0, zorder=1)

    handles, labels = ax.get_legend_handles_labels()
    handles += extra
    labels += [h.get_label() for h in extra]
    if handles:
        ax.legend(handles, labels, loc="best", ncol=1 if len(handles) <= 4 else 2)
    if tp.measured is None:
        ax_err.text(0.5, 0.5, "no measured tip deflection", transform=ax_err.transAxes,
                    ha="center", va="center", color="0.4")
    elif not tp.error:
        ax_err.text(0.5, 0.5, "no estimate", transform=ax_err.transAxes,
                    ha="center", va="center", color="0.4")

    counts = f"mean of {n} trial{'s' if n != 1 else ''}"
    if tp.measured is not None and tp.n_measured < n:
        counts += f" ({tp.n_measured} with measured tip)"
    elif tp.measured is None:
        counts += ", no measured tip"
    ax.set_title(f"Tip deflection path, {tissue} ({counts})")
    ax.set_ylabel("Tip deflection [mm]")
    ax_err.set_ylabel("Error [mm]\n(estimated − measured)")
    ax_err.set_xlabel("Insertion depth [mm]")
    if x.size >= 2:
        ax.set_xlim(x[0], x[-1])
    ax.margins(y=0.08)
    fig.align_ylabels([ax, ax_err])
    return _save_atomic(fig, path, dpi)


# -- Fig. 8 ------------------------------------------------------------------


def _plot_final_shape(tissue: str, run: PlotRun, names: Sequence[str],
                      colors: dict[str, str], path: Path, dpi: int) -> Path:
    fs = final_shape(run, names)
    L, depth, entry = fs.length_m, fs.depth_m, fs.entry_m
    zmm = fs.z_m * 1e3

    fig = _figure(dpi, 7.2, 7.2)
    ax, ax_q = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.6, 1.0]})
    for a in (ax, ax_q):
        a.axvspan(entry * 1e3, L * 1e3, color="#F2E3C6", alpha=0.55, lw=0, zorder=0)
        a.axvline(entry * 1e3, color="0.35", ls="--", lw=1.2, zorder=1)

    if fs.measured is not None:
        zs, us = fs.measured
        step = max(1, int(math.ceil(zs.size / 40)))  # keep markers readable
        ax.plot(zs[::step] * 1e3, us[::step] * 1e3, ls="none", marker="o", ms=5.5,
                mfc="white", mec=_MEASURED, mew=1.4, color=_MEASURED, label="measured",
                zorder=5)

    extra: list[Line2D] = []
    for name in names:
        label = variant_label(name)
        if name not in fs.sample:
            extra.append(_no_estimate_handle(label, colors[name]))
            continue
        ax.plot(zmm, fs.deflection_m[name] * 1e3, color=colors[name], lw=1.9, label=label, zorder=4)
        if name in fs.load_n_per_m:
            ax_q.plot(zmm, fs.load_n_per_m[name], color=colors[name], lw=1.9, zorder=4)
    ax_q.axhline(0.0, color="0.2", lw=0.9, zorder=2)

    if fs.point_loads:
        point_handles: list[Line2D] = []
        ax_f = ax_q.twinx()
        ax_f.grid(False)
        ax_f.spines["right"].set_visible(True)
        f_max = max(abs(f) for *_, f in fs.point_loads)
        seen: dict[str, int] = {}
        for name, kind, zp, f in fs.point_loads:
            # coincident stems (several tip loads at z = L) side by side
            k = seen[kind] = seen.get(kind, -1) + 1
            xs = zp * 1e3 - k * 0.02 * L * 1e3
            marker = "^" if kind == "tip" else "s"
            if f < 0 and kind == "tip":
                marker = "v"
            ax_f.plot([xs, xs], [0.0, f], color=colors[name], lw=2.4,
                      solid_capstyle="butt", zorder=5)
            ax_f.plot([xs], [f], marker=marker, ms=8.5, color=colors[name],
                      mec="white", mew=0.8, ls="none", zorder=6)
            what = "tip load $F_t$" if kind == "tip" else "centroid load $F_q$"
            point_handles.append(Line2D(
                [], [], color=colors[name], marker=marker, ms=7.5, lw=0,
                label=f"{variant_label(name)} {what} = {f:+.3f} N"))
        ax_f.set_ylabel("Point load [N]")
        lo, hi = ax_f.get_ylim()
        pad = 0.15 * f_max
        ax_f.set_ylim(min(lo, -pad), max(hi, pad))
        ax_q.margins(y=0.1)
        _align_zeros(ax_q, ax_f)
        # below the axes, where it can never hide a load
        fig.legend(handles=point_handles, loc="outside lower center",
                   ncol=2 if len(point_handles) > 1 else 1, fontsize=9.5,
                   title="point loads (right axis)", title_fontsize=9.5)
    elif not fs.sample:
        ax_q.text(0.5, 0.5, "no estimate", transform=ax_q.transAxes,
                  ha="center", va="center", color="0.4")

    entry_handle = Line2D([], [], color="0.35", ls="--", lw=1.2,
                          label=f"tissue entry z = L − b = {entry * 1e3:.0f} mm "
                          "(shaded: inserted)")
    handles, labels = ax.get_legend_handles_labels()
    handles += extra + [entry_handle]
    labels += [str(h.get_label()) for h in extra] + [str(entry_handle.get_label())]
    ax.legend(handles, labels, loc="best")

    where = f"depth {depth * 1e3:.0f} mm"
    if fs.snapshot_time_s is not None:
        where += f", t = {fs.snapshot_time_s:.1f} s"
    title = f"Needle shape, {tissue}, trial {fs.trial} ({where})"
    if fs.measured is None:
        title += "\nno measured shape"
    ax.set_title(title)
    ax.set_ylabel("Deflection [mm]")
    ax_q.set_ylabel("Distributed load [N/m]")
    ax_q.set_xlabel("Position along needle z [mm]  (0: clamp, L: tip)")
    ax.set_xlim(0.0, L * 1e3 * 1.03)
    ax.margins(y=0.08)
    fig.align_ylabels([ax, ax_q])
    return _save_atomic(fig, path, dpi)


# -- entry point ---------------------------------------------------------------


def plot_tissue(
    tissue: str,
    runs: Sequence[PlotRun],
    out_dir: Path,
    *,
    dpi: int = 150,
) -> list[Path]:
    """Write the Fig. 7 and Fig. 8 PNGs of one tissue and return their paths.

    Parameters
    ----------
    tissue : tissue name, used in titles and file names (characters other
        than letters, digits, ``.``, ``_`` and ``-`` become ``_`` in file names).
    runs : every trial of the tissue as ``(log, trial, estimates)`` with
        ``estimates`` keyed by variant name in the order to draw them.
    out_dir : output folder (created if missing).
    dpi : resolution; figures are never smaller than 800 x 500 pixels.

    Returns
    -------
    ``[<out_dir>/<tissue>-tip-path.png, <out_dir>/<tissue>-final-shape.png]``.

    The tip-path figure averages over trials on a depth grid every 0.5 mm
    from the largest starting depth to the smallest final depth, taking each
    trial's curve where the depth is first reached.  The error panel is the
    mean over the trials that have both a measured tip and the estimate of
    (estimated - measured).  Trials without a reference tip are left out of
    the measured mean; variants without any finite estimate are listed as
    "(no estimate)".  The shape figure uses the last trial in ``runs``.
    """
    runs = list(runs)
    if not runs:
        raise ParameterError(f"no trials to plot for tissue {tissue!r}")
    dpi = int(dpi)
    if dpi <= 0:
        raise ParameterError(f"dpi must be positive, got {dpi}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = variant_order(runs)
    colors = {name: _PALETTE[k % len(_PALETTE)] for k, name in enumerate(names)}
    stem = _safe_name(tissue)
    with mpl.rc_context(_STYLE):
        p7 = _plot_tip_path(tissue, runs, names, colors, out_dir / f"{stem}-tip-path.png", dpi)
        p8 = _plot_final_shape(tissue, runs[-1], names, colors,
                               out_dir / f"{stem}-final-shape.png", dpi)
    return [p7, p8]
