"""Paper figures for one tissue: the mean tip path (Fig. 7) and the final shape (Fig. 8).

:func:`plot_tissue` draws, for every trial of a tissue and the estimates of
each requested variant,

* ``<tissue>-tip-path.<fmt>`` (Fig. 7): the mean over trials of the measured
  and estimated tip deflection against insertion depth, with the 1-sigma
  band of the variants that report one (the Kalman filters), and below it
  the error of each variant's mean;
* ``<tissue>-final-shape.<fmt>`` (Fig. 8): for the tissue's last trial, the
  measured needle shape at the last reference shape snapshot with each
  variant's estimated shape, and below it each variant's estimated load
  distribution (distributed load in N/m, point loads in N).

``<fmt>`` is ``png``, ``pdf`` or ``svg`` (:data:`FORMATS`).  Every variant
has one fixed colour, dash pattern and marker (:data:`VARIANT_STYLES`), the
same in every figure and run whichever variants are drawn, so curves that
overlap stay apart in print and in greyscale.

The numbers come from :mod:`needlefuse.cli.evaluation` (:func:`tip_path`,
:func:`final_shape`); this module only draws them (SI inside, mm on the
axes).  Figures are :class:`matplotlib.figure.Figure` objects with an Agg
canvas (PDF and SVG through matplotlib's PDF and SVG canvases at save
time): no pyplot, no global backend selected, style settings local to each
figure.  Every file is written atomically
(:func:`needlefuse.data.atomic_output`); PDF and SVG output is byte-stable
(no creation date, fixed SVG ids).
"""

from __future__ import annotations

import difflib
import hashlib
import math
import re
import zlib
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib as mpl
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from needlefuse.data import atomic_output
from needlefuse.model import ParameterError

from .evaluation import PlotRun, final_shape, has_x_plane, roll_changes, tip_path, variant_order

__all__ = [
    "DEFAULT_DPI",
    "DPI_RANGE",
    "FORMATS",
    "VARIANT_STYLES",
    "LineStyle",
    "check_plot_options",
    "final_shape_figure",
    "plot_stems",
    "plot_tissue",
    "tip_path_figure",
    "variant_label",
    "variant_style",
]

#: Minimum size of every figure, pixels.
_MIN_PX = (800, 500)

#: File formats of :func:`plot_tissue`.
FORMATS = ("png", "pdf", "svg")

#: Default resolution, dots per inch (PNG pixels; rasterised parts of PDF/SVG).
DEFAULT_DPI = 150

#: Accepted resolutions, inclusive.
DPI_RANGE = (50, 1200)

_LABELS = {
    "model1": "Model 1",
    "model2": "Model 2",
    "model3": "Model 3",
    "kf": "KF (F/T)",
    "kf-us": "KF + US",
    "kf-us-smoothed": "KF + US, RTS-smoothed",
}



@dataclass(frozen=True)
class LineStyle:
    """How one variant (or the measurement) is drawn, in every figure.

    Attributes
    ----------
    color : str
        Matplotlib colour.
    dashes : tuple of float, or None
        On/off dash lengths in points (scaled by the line width); None: solid.
    marker : str or None
        Matplotlib marker, placed every :attr:`mark_step` of the axes
        diagonal starting at :attr:`mark_start` (fractions), so markers of
        different variants on the same curve do not sit on top of each other.
    mark_start, mark_step : float
        See :attr:`marker`.
    linewidth : float
        Points.
    """

    color: str
    dashes: tuple[float, ...] | None
    marker: str | None
    mark_start: float = 0.0
    mark_step: float = 0.11
    linewidth: float = 1.8

    @property
    def linestyle(self) -> str | tuple[float, tuple[float, ...]]:
        """The matplotlib ``linestyle`` (``"-"`` or ``(0, dashes)``)."""
        return "-" if self.dashes is None else (0.0, self.dashes)

    def line_kwargs(self, *, lw_scale: float = 1.0, markers: bool = True) -> dict[str, Any]:
        """Keyword arguments of :meth:`matplotlib.axes.Axes.plot` for this style."""
        kw: dict[str, Any] = {
            "color": self.color,
            "ls": self.linestyle,
            "lw": self.linewidth * lw_scale,
            "dash_capstyle": "butt",
        }
        if markers and self.marker is not None:
            kw.update(marker=self.marker, ms=5.5, mec="white", mew=0.7,
                      markevery=(self.mark_start, self.mark_step))
        return kw


# Okabe-Ito palette (colour-blind safe); black is the measurement.  Each
# variant also has its own dash pattern and marker (redundant with the
# colour, for greyscale print and curves on top of each other), and its
# markers start at their own offset along the curve.
VARIANT_STYLES: dict[str, LineStyle] = {
    "model1": LineStyle("#E69F00", (1.2, 1.6), "s", 0.000),          # orange, dotted
    "model2": LineStyle("#56B4E9", (5.0, 2.0), "^", 0.016),          # sky blue, dashed
    "model3": LineStyle("#0072B2", (7.0, 1.8, 1.6, 1.8), "D", 0.032),  # blue, dash-dot
    "kf": LineStyle("#D55E00", (3.0, 1.4, 1.0, 1.4, 1.0, 1.4), "v", 0.048),  # vermillion
    "kf-us": LineStyle("#009E73", None, "o", 0.064),                 # bluish green, solid
    "kf-us-smoothed": LineStyle("#CC79A7", (9.0, 2.5), "P", 0.080),  # purple, long dash
    "reference": LineStyle("#000000", None, "o", 0.0, 0.11, 2.6),    # measured: black
}
"""Colour, dash pattern and marker of every variant and of the measurement
(``"reference"``), the same in every figure and run."""

# variants outside the table: a style picked by a stable hash of the name
_FALLBACK_COLORS = ("#7F7F7F", "#8C564B", "#BCBD22", "#17BECF", "#393B79")
_FALLBACK_DASHES: tuple[tuple[float, ...] | None, ...] = ((2.0, 2.0), (6.0, 1.5, 1.5, 1.5, 1.5, 1.5), None)
_FALLBACK_MARKERS = ("X", "*", "h", "<", ">")

_MEASURED = VARIANT_STYLES["reference"].color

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
    "pdf.fonttype": 42,  # TrueType in PDFs (journals refuse Type 3 fonts)
    "svg.hashsalt": "needlefuse",  # stable ids: the same SVG every run
}

#: Band of the Kalman filters' 1-sigma (alpha) and of the measured trial spread.
_BAND_ALPHA = 0.2

#: The grid template's position in the final-shape figure.
_TEMPLATE_STYLE: dict[str, Any] = {"color": "#B2182B", "ls": (0, (6.0, 1.5, 1.5, 1.5)), "lw": 1.4}


def variant_label(name: str) -> str:
    """Human label of a variant name (``"model2"`` -> ``"Model 2"``)."""
    return _LABELS.get(name, name)


def variant_style(name: str) -> LineStyle:
    """The fixed :class:`LineStyle` of a variant (or ``"reference"``).

    Variants in :data:`VARIANT_STYLES` get their entry; any other name a style
    chosen by a stable hash of the name (the same in every run).
    """
    style = VARIANT_STYLES.get(name)
    if style is not None:
        return style
    h = zlib.crc32(name.encode("utf-8"))
    return LineStyle(
        _FALLBACK_COLORS[h % len(_FALLBACK_COLORS)],
        _FALLBACK_DASHES[(h // 7) % len(_FALLBACK_DASHES)],
        _FALLBACK_MARKERS[(h // 49) % len(_FALLBACK_MARKERS)],
        mark_start=0.096,
    )


def check_plot_options(fmt: str, dpi: int) -> tuple[str, int]:
    """Validate and normalise the file format and resolution of :func:`plot_tissue`.

    Parameters
    ----------
    fmt : str
        ``"png"``, ``"pdf"`` or ``"svg"`` (any case, an optional leading dot).
    dpi : int
        Dots per inch within :data:`DPI_RANGE`.

    Returns
    -------
    (str, int)
        The lower-case format and the resolution.

    Raises
    ------
    needlefuse.model.ParameterError
        For an unknown format or a resolution out of range (one line).
    """
    f = str(fmt).strip().lower().lstrip(".")
    if f not in FORMATS:
        hint = difflib.get_close_matches(f, FORMATS, n=1)
        extra = f"; did you mean {hint[0]!r}?" if hint else ""
        raise ParameterError(f"unknown figure format {fmt!r} (use png, pdf or svg){extra}")
    if isinstance(dpi, bool) or int(dpi) != dpi:
        raise ParameterError(f"dpi must be a whole number, got {dpi!r}")
    lo, hi = DPI_RANGE
    if not lo <= int(dpi) <= hi:
        raise ParameterError(f"dpi must be within {lo}-{hi}, got {dpi}")
    return f, int(dpi)


# -- drawing helpers -----------------------------------------------------------


def _figsize(dpi: int, w_in: float, h_in: float) -> tuple[float, float]:
    return max(w_in, (_MIN_PX[0] + 4) / dpi), max(h_in, (_MIN_PX[1] + 4) / dpi)


def _safe_name(tissue: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", tissue).strip("._")
    return name or "tissue"


def _name_hash(tissue: str) -> str:
    return hashlib.sha256(tissue.encode("utf-8", "surrogatepass")).hexdigest()[:6]


def plot_stems(tissues: Sequence[str]) -> dict[str, str]:
    """A unique file-name stem for every tissue (the figures are ``<stem>-tip-path.<fmt>``, ...).

    A tissue whose name is a safe file name (letters, digits, ``.``, ``_``,
    ``-``) keeps it; any other gets the sanitised name plus ``-`` and the
    first 6 hex digits of the SHA-256 of the original name, so that
    ``"gel/160"`` and ``"gel_160"`` never share a file.  Stems that would
    still coincide, also ignoring case (case-insensitive filesystems), all
    get the hash.

    Parameters
    ----------
    tissues : sequence of str
        Tissue names (duplicates are ignored).

    Returns
    -------
    dict
        Tissue name -> stem, the same in every run.

    Examples
    --------
    >>> plot_stems(["gel_160", "gel/160"])
    {'gel_160': 'gel_160', 'gel/160': 'gel_160-2d1b5e'}
    """
    names = list(dict.fromkeys(tissues))
    stems = {}
    for t in names:
        safe = _safe_name(t)
        stems[t] = safe if safe == t else f"{safe}-{_name_hash(t)}"
    for _ in range(2):  # a hash suffix could (pathologically) meet another name
        folded = Counter(s.casefold() for s in stems.values())
        clashes = [t for t in names if folded[stems[t].casefold()] > 1]
        if not clashes:
            break
        for t in clashes:
            stems[t] = f"{_safe_name(t)}-{_name_hash(t)}"
    return stems


def _figure(dpi: int, w_in: float, h_in: float) -> Figure:
    fig = Figure(figsize=_figsize(dpi, w_in, h_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


#: Metadata that would change from run to run, removed.
_METADATA: dict[str, dict[str, Any]] = {
    "png": {},
    "pdf": {"CreationDate": None, "ModDate": None},
    "svg": {"Date": None},
}


def _save_atomic(fig: Figure, path: Path, fmt: str, dpi: int) -> Path:
    # savefig picks the canvas of ``fmt`` (Agg, PDF, SVG) for this figure only
    with atomic_output(path, suffix=f".{fmt}.tmp") as tmp:
        fig.savefig(tmp, format=fmt, dpi=dpi, metadata=_METADATA[fmt])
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


def _legend_cols(n: int) -> int:
    return 1 if n <= 1 else 2


# -- Fig. 7 ------------------------------------------------------------------


def _band_handle(line: Line2D, color: str) -> tuple[Patch, Line2D]:
    return (Patch(facecolor=color, alpha=_BAND_ALPHA, lw=0), line)


def tip_path_figure(
    tissue: str,
    runs: Sequence[PlotRun],
    *,
    names: Sequence[str] | None = None,
    dpi: int = DEFAULT_DPI,
) -> Figure:
    """Fig. 7 of one tissue as a figure (not saved): mean tip path and its error.

    Parameters
    ----------
    tissue : str
        Tissue name, for the title.
    runs : sequence of (log, trial, estimates)
        Every trial of the tissue.
    names : sequence of str, optional
        Variants to draw, in this order (default: :func:`variant_order`).
    dpi : int
        Resolution the figure is sized for (never smaller than 800 x 500 px).

    Returns
    -------
    matplotlib.figure.Figure
        With an Agg canvas.  Each variant's curves carry the gid
        ``"tip:<name>"`` and ``"error:<name>"``, its 1-sigma band
        ``"band:<name>"``; the measured mean ``"tip:reference"``.  With
        ``x``-plane data (format 1.1, :func:`~needlefuse.cli.evaluation.has_x_plane`)
        a second column draws the ``x`` plane, gids with the suffix ``":x"``;
        every roll change (bevel flip, :func:`~needlefuse.cli.evaluation.roll_changes`)
        of every trial is a vertical line ``"flip:<trial>:<depth mm>"`` in
        every panel.

    Notes
    -----
    The top panel shows the measured mean with the trial-to-trial spread
    (grey, +-1 standard deviation over trials) and each variant's mean
    estimate; variants whose estimates report a 1-sigma (``tip_sigma_m``)
    get the band ``mean +- sigma`` with sigma the mean over trials of the
    binned per-trial 1-sigma (:attr:`TipPath.sigma`).  The same band is
    drawn around the error in the lower panel, so where it contains zero
    the measurement lies within the filter's 1-sigma.
    """
    runs = list(runs)
    names = variant_order(runs) if names is None else list(names)
    with mpl.rc_context(_STYLE):
        return _tip_path_figure(tissue, runs, names, int(dpi))


def _tip_path_figure(tissue: str, runs: Sequence[PlotRun], names: Sequence[str],
                     dpi: int) -> Figure:
    tp = tip_path(runs, names)
    n = tp.n_trials
    with_x = has_x_plane(runs)
    if with_x:  # format 1.1: the y plane (left) and the x plane (right), shared depth axis
        fig = _figure(dpi, 12.4, 6.8)
        axes = fig.subplots(2, 2, sharex=True, gridspec_kw={"height_ratios": [2.3, 1.0]})
        ax, ax_err = axes[0, 0], axes[1, 0]
    else:
        fig = _figure(dpi, 7.2, 6.8)
        ax, ax_err = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2.3, 1.0]})
    handles = _draw_tip_path(ax, ax_err, tp, names)
    x = tp.grid_m * 1e3
    counts = f"mean of {n} trial{'s' if n != 1 else ''}"
    if tp.measured is not None and tp.n_measured < n:
        counts += f" ({tp.n_measured} with measured tip)"
    elif tp.measured is None:
        counts += ", no measured tip"
    flips = [(trial.name, c) for _, trial, _ in runs for c in roll_changes(trial)]
    if with_x:
        tpx = tip_path(runs, names, plane="x")
        ax_x, ax_x_err = axes[0, 1], axes[1, 1]
        _draw_tip_path(ax_x, ax_x_err, tpx, names, gid_suffix=":x")
        no_x = [variant_label(nm) for nm in names if nm in tp.estimated and nm not in tpx.estimated]
        if no_x:  # e.g. a planar filter: estimated in y only
            ax_x.text(0.02, 0.97, "no x estimate: " + ", ".join(no_x), transform=ax_x.transAxes,
                      ha="left", va="top", fontsize=9, color="0.35", gid="no-x-estimate")
        fig.suptitle(f"Tip deflection path, {tissue} ({counts})")
        ax.set_title("plane y (world frame)")
        ax_x.set_title("plane x (world frame)")
        ax_x.set_ylabel("Tip deflection x [mm]")
        ax_x_err.set_ylabel("Error x [mm]")
        ax_x_err.set_xlabel("Insertion depth [mm]")
        ax.set_ylabel("Tip deflection y [mm]")
        ax_err.set_ylabel("Error y [mm]\n(estimated − measured)")
        ax_x.margins(y=0.08)
        fig.align_ylabels([ax_x, ax_x_err])
    else:
        ax.set_title(f"Tip deflection path, {tissue} ({counts})")
        ax.set_ylabel("Tip deflection [mm]")
        ax_err.set_ylabel("Error [mm]\n(estimated − measured)")
    if flips:
        panels = list(axes.flat) if with_x else [ax, ax_err]
        handles.append((_mark_flips(panels, flips), _flip_label(flips)))
    if handles:
        fig.legend([h for h, _ in handles], [lab for _, lab in handles],
                   loc="outside lower center", ncol=_legend_cols(len(handles)),
                   handler_map={tuple: HandlerTuple(ndivide=1)}, handlelength=3.2)
    ax_err.set_xlabel("Insertion depth [mm]")
    if x.size >= 2:
        ax.set_xlim(x[0], x[-1])
    ax.margins(y=0.08)
    fig.align_ylabels([ax, ax_err])
    return fig


def _draw_tip_path(ax: Axes, ax_err: Axes, tp: Any, names: Sequence[str],
                   gid_suffix: str = "") -> list[Any]:
    """One plane's tip path (top) and error (bottom); returns the legend entries."""
    x = tp.grid_m * 1e3
    n = tp.n_trials
    handles: list[Any] = []
    if tp.measured is not None:
        mean, std = tp.measured
        ref = variant_style("reference")
        line = ax.plot(x, mean * 1e3, gid=f"tip:reference{gid_suffix}", zorder=3,
                       **ref.line_kwargs(markers=False))[0]
        label = "measured (mean)"
        if np.isfinite(std).any():
            ax.fill_between(x, (mean - std) * 1e3, (mean + std) * 1e3, color="0.55",
                            alpha=0.28, lw=0, zorder=1, gid=f"band:reference{gid_suffix}")
            handles.append(((Patch(facecolor="0.55", alpha=0.28, lw=0), line),
                            "measured (mean ± 1 std over trials)"))
        else:
            handles.append((line, label))
    for name in names:
        st = variant_style(name)
        label = variant_label(name)
        if name not in tp.estimated:
            h = _no_estimate_handle(label, st.color)
            handles.append((h, h.get_label()))
            continue
        if tp.n_estimated[name] < n:
            label = f"{label} ({tp.n_estimated[name]} of {n} trials)"
        est = tp.estimated[name]
        line = ax.plot(x, est * 1e3, gid=f"tip:{name}{gid_suffix}", zorder=4,
                       **st.line_kwargs())[0]
        sig = tp.sigma.get(name)
        if sig is not None and np.isfinite(sig).any():
            ax.fill_between(x, (est - sig) * 1e3, (est + sig) * 1e3, color=st.color,
                            alpha=_BAND_ALPHA, lw=0, zorder=2, gid=f"band:{name}{gid_suffix}")
            handles.append((_band_handle(line, st.color), f"{label} ± 1σ"))
        else:
            handles.append((line, label))
        if name in tp.error:
            err = tp.error[name]
            ax_err.plot(x, err * 1e3, gid=f"error:{name}{gid_suffix}", zorder=4,
                        **st.line_kwargs(lw_scale=0.9))
            if sig is not None and np.isfinite(sig).any():
                ax_err.fill_between(x, (err - sig) * 1e3, (err + sig) * 1e3, color=st.color,
                                    alpha=_BAND_ALPHA * 0.75, lw=0, zorder=2,
                                    gid=f"error-band:{name}{gid_suffix}")
    ax_err.axhline(0.0, color=_MEASURED, lw=1.0, zorder=1)
    if tp.measured is None:
        ax_err.text(0.5, 0.5, "no measured tip deflection", transform=ax_err.transAxes,
                    ha="center", va="center", color="0.4")
    elif not tp.error:
        ax_err.text(0.5, 0.5, "no estimate", transform=ax_err.transAxes,
                    ha="center", va="center", color="0.4")
    return handles


#: How roll changes (bevel flips) are marked in the tip-path figure.
_FLIP_STYLE: dict[str, Any] = {"color": "#6A3D9A", "ls": (0, (2.0, 2.0)), "lw": 1.1, "alpha": 0.8}


def _mark_flips(panels: Sequence[Axes], flips: Sequence[tuple[str, Any]]) -> Line2D:
    """A vertical line at the depth of every roll change of every trial, in every panel."""
    for a in panels:
        for trial, c in flips:
            a.axvline(c.depth_m * 1e3, zorder=1.5, gid=f"flip:{trial}:{c.depth_m * 1e3:.1f}",
                      **_FLIP_STYLE)
    return Line2D([], [], **_FLIP_STYLE)


def _flip_label(flips: Sequence[tuple[str, Any]]) -> str:
    trials = {t for t, _ in flips}
    degs = sorted({round(abs(math.degrees(c.delta_rad))) for _, c in flips})
    what = ", ".join(f"{d}°" for d in degs)
    return (f"roll change ({what}; {len(flips)} in {len(trials)} "
            f"trial{'s' if len(trials) != 1 else ''})")


# -- Fig. 8 ------------------------------------------------------------------


def final_shape_figure(
    tissue: str,
    run: PlotRun,
    *,
    names: Sequence[str] | None = None,
    dpi: int = DEFAULT_DPI,
) -> Figure:
    """Fig. 8 of one trial as a figure (not saved): final shape and estimated loads.

    Parameters
    ----------
    tissue : str
        Tissue name, for the title.
    run : (log, trial, estimates)
        The trial to draw.
    names : sequence of str, optional
        Variants to draw, in this order (default: every key of ``estimates``).
    dpi : int
        Resolution the figure is sized for (never smaller than 800 x 500 px).

    Returns
    -------
    matplotlib.figure.Figure
        With an Agg canvas.  Each variant's estimated shape carries the gid
        ``"shape:<name>"``, its distributed load ``"load:<name>"``; the
        measured shape ``"shape:reference"``.  A grid template (format 1.1)
        acting at the plotted depth is a vertical line ``"template"`` at
        ``z_g`` with the hole ``"template:hole"`` on the axis.
    """
    names = list(run[2]) if names is None else list(names)
    with mpl.rc_context(_STYLE):
        return _final_shape_figure(tissue, run, names, int(dpi))


def _final_shape_figure(tissue: str, run: PlotRun, names: Sequence[str], dpi: int) -> Figure:
    fs = final_shape(run, names)
    L, depth, entry = fs.length_m, fs.depth_m, fs.entry_m
    zmm = fs.z_m * 1e3

    fig = _figure(dpi, 7.2, 7.6)
    ax, ax_q = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [1.6, 1.0]})
    for a in (ax, ax_q):
        a.axvspan(entry * 1e3, L * 1e3, color="#F2E3C6", alpha=0.55, lw=0, zorder=0)
        a.axvline(entry * 1e3, color="0.35", ls="--", lw=1.2, zorder=1)

    if fs.measured is not None:
        zs, us = fs.measured
        ref = variant_style("reference")
        step = max(1, int(math.ceil(zs.size / 40)))  # keep markers readable
        ax.plot(zs[::step] * 1e3, us[::step] * 1e3, ls="none", marker=ref.marker, ms=5.5,
                mfc="white", mec=ref.color, mew=1.4, color=ref.color, label="measured",
                zorder=5, gid="shape:reference")

    extra: list[Line2D] = []
    for name in names:
        st = variant_style(name)
        label = variant_label(name)
        if name not in fs.sample:
            extra.append(_no_estimate_handle(label, st.color))
            continue
        ax.plot(zmm, fs.deflection_m[name] * 1e3, label=label, zorder=4, gid=f"shape:{name}",
                **st.line_kwargs())
        if name in fs.load_n_per_m:
            ax_q.plot(zmm, fs.load_n_per_m[name], zorder=4, gid=f"load:{name}",
                      **st.line_kwargs())
    ax_q.axhline(0.0, color="0.2", lw=0.9, zorder=2)

    if fs.point_loads:
        point_handles: list[Line2D] = []
        ax_f = ax_q.twinx()
        ax_f.grid(False)
        ax_f.spines["right"].set_visible(True)
        f_max = max(abs(f) for *_, f in fs.point_loads)
        seen: dict[str, int] = {}
        for name, kind, zp, f in fs.point_loads:
            color = variant_style(name).color
            if kind == "template":
                # measured data, the same for every variant: drawn once, in the template's colour
                if "template" in seen:
                    continue
                color = _TEMPLATE_STYLE["color"]
            # coincident stems (several tip loads at z = L) side by side
            k = seen[kind] = seen.get(kind, -1) + 1
            xs = zp * 1e3 - k * 0.02 * L * 1e3
            marker = "^" if kind == "tip" else "s"
            if f < 0 and kind == "tip":
                marker = "v"
            ax_f.plot([xs, xs], [0.0, f], color=color, lw=2.4,
                      solid_capstyle="butt", zorder=5)
            ax_f.plot([xs], [f], marker=marker, ms=8.5, color=color,
                      mec="white", mew=0.8, ls="none", zorder=6)
            what = {"tip": "tip load $F_t$", "centroid": "centroid load $F_q$"}.get(kind)
            label = (f"{variant_label(name)} {what} = {f:+.3f} N" if what is not None
                     else f"template reaction $R$ = {f:+.3f} N (measured)")
            point_handles.append(Line2D([], [], color=color, marker=marker, ms=7.5, lw=0,
                                        label=label))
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
    if fs.template_m is not None:  # the grid template's hole, on the undeflected axis
        zg = fs.template_m * 1e3
        for a in (ax, ax_q):
            a.axvline(zg, gid="template" if a is ax else "template:loads", **_TEMPLATE_STYLE)
        ax.plot([zg], [0.0], ls="none", marker="s", ms=8, mfc="white", mec=_TEMPLATE_STYLE["color"],
                mew=1.6, zorder=6, gid="template:hole")
        t_handle = Line2D([], [], marker="s", ms=7, mfc="white", mec=_TEMPLATE_STYLE["color"],
                          mew=1.6, **_TEMPLATE_STYLE)
        handles.append(t_handle)
        labels.append(f"grid template z_g = L − b − gap = {zg:.0f} mm")
    ax.legend(handles, labels, loc="best", handlelength=3.2)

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
    return fig


# -- entry point ---------------------------------------------------------------


def plot_tissue(
    tissue: str,
    runs: Sequence[PlotRun],
    out_dir: Path,
    *,
    fmt: str = "png",
    dpi: int = DEFAULT_DPI,
    stem: str | None = None,
) -> list[Path]:
    """Write the Fig. 7 and Fig. 8 files of one tissue and return their paths.

    Parameters
    ----------
    tissue : str
        Tissue name, used in titles and file names (characters other than
        letters, digits, ``.``, ``_`` and ``-`` become ``_`` in file names,
        followed by a short hash of the name: :func:`plot_stems`).
    runs : sequence of (log, trial, estimates)
        Every trial of the tissue, ``estimates`` keyed by variant name in the
        order to draw them.
    out_dir : Path
        Output folder (created if missing).
    fmt : {"png", "pdf", "svg"}
        File format (and extension).
    dpi : int
        Resolution within :data:`DPI_RANGE`; figures are never smaller than
        800 x 500 pixels (at 150 dpi the Fig. 7 PNG is 1080 x 1020 px, at 300 dpi
        twice that).
    stem : str, optional
        The file-name stem (default: ``plot_stems([tissue])[tissue]``); pass
        :func:`plot_stems` of all tissues written to one folder.

    Returns
    -------
    list of Path
        ``[<out_dir>/<stem>-tip-path.<fmt>, <out_dir>/<stem>-final-shape.<fmt>]``.

    Raises
    ------
    needlefuse.model.ParameterError
        No runs, an unknown format or a resolution out of range.

    Notes
    -----
    The tip-path figure averages over trials on a depth grid every 0.5 mm
    from the largest starting depth to the smallest final depth, taking each
    trial's curve where the depth is first reached.  The error panel is the
    mean over the trials that have both a measured tip and the estimate of
    (estimated - measured).  Trials without a reference tip are left out of
    the measured mean; variants without any finite estimate are listed as
    "(no estimate)".  Variants that report a 1-sigma are drawn with their
    band (:func:`tip_path_figure`).  The shape figure uses the last trial in
    ``runs``.  Styles come from :func:`variant_style`.
    """
    runs = list(runs)
    if not runs:
        raise ParameterError(f"no trials to plot for tissue {tissue!r}")
    fmt, dpi = check_plot_options(fmt, dpi)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = variant_order(runs)
    if stem is None:
        stem = plot_stems([tissue])[tissue]
    elif _safe_name(stem) != stem:
        raise ParameterError(f"not a safe file-name stem: {stem!r}")
    with mpl.rc_context(_STYLE):
        fig7 = _tip_path_figure(tissue, runs, names, dpi)
        p7 = _save_atomic(fig7, out_dir / f"{stem}-tip-path.{fmt}", fmt, dpi)
        fig8 = _final_shape_figure(tissue, runs[-1], names, dpi)
        p8 = _save_atomic(fig8, out_dir / f"{stem}-final-shape.{fmt}", fmt, dpi)
    return [p7, p8]
