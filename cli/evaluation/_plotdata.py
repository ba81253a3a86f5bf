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

Rendering is headless (Agg) and style settings are local to each figure;
every PNG is written atomically (temporary ``.png.tmp`` file in the output
folder, then ``os.replace``).
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

from needlefuse.data import ExperimentLog, Trial  # noqa: E402
from needlefuse.model import Needle, PointLoad  # noqa: E402

from needlefuse.data import atomic_output  # noqa: E402
from ._variants import TrialEstimate  # noqa: E402

__all__ = ["plot_tissue", "variant_label"]

#: Step of the common depth grid on which trials are averaged (Fig. 7).
DEPTH_STEP_M = 0.5e-3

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

_STYLE = {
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


Run = tuple[ExperimentLog, Trial, dict[str, TrialEstimate]]


# -- data preparation ----------------------------------------------------------


def _first_reach(depth: NDArray) -> NDArray:
    """Mask of the samples where the depth first exceeds all earlier depths.

    The kept subsequence is strictly increasing, so rests at constant depth
    and retractions do not make depth ambiguous.
    """
    if depth.size == 0:
        return np.zeros(0, dtype=bool)
    run_max = np.maximum.accumulate(depth)
    return np.concatenate([[True], depth[1:] > run_max[:-1]])


def _on_grid(grid: NDArray, depth: NDArray, value: NDArray) -> NDArray:
    """``value`` against depth on ``grid`` (NaN outside the depths reached).

    Only the samples where each depth is first reached count.  A grid point
    takes the mean of those samples within half a grid step of it (so
    1 kHz force/torque estimates are averaged over the bin, not sampled once);
    a point with no sample in its bin is interpolated linearly.
    """
    ok = np.isfinite(depth) & np.isfinite(value)
    d, v = depth[ok], value[ok]
    keep = _first_reach(d)
    d, v = d[keep], v[keep]
    out = np.full(grid.shape, np.nan)
    if d.size == 0 or grid.size == 0:
        return out
    if d.size == 1:
        out[np.isclose(grid, d[0], atol=DEPTH_STEP_M / 2)] = v[0]
        return out
    inside = (grid >= d[0] - 1e-12) & (grid <= d[-1] + 1e-12)
    out[inside] = np.interp(grid[inside], d, v)
    if grid.size >= 2:
        half = np.diff(grid) / 2.0
        edges = np.concatenate([[grid[0] - half[0]], grid[:-1] + half, [grid[-1] + half[-1]]])
        k = np.searchsorted(edges, d, side="right") - 1
        in_bin = (k >= 0) & (k < grid.size)
        counts = np.bincount(k[in_bin], minlength=grid.size)
        sums = np.bincount(k[in_bin], weights=v[in_bin], minlength=grid.size)
        has = (counts > 0) & inside
        out[has] = sums[has] / counts[has]
    return out


def _measured_tip(trial: Trial) -> tuple[NDArray, NDArray] | None:
    """(depth, tip deflection) of the reference tip samples within the ft span."""
    ref = trial.reference.tip if trial.reference is not None else None
    if ref is None or ref.time_s.size == 0:
        return None
    ft_t = trial.ft.time_s
    keep = (ref.time_s >= ft_t[0]) & (ref.time_s <= ft_t[-1]) & np.isfinite(ref.deflection_m)
    if not keep.any():
        return None
    t = ref.time_s[keep]
    return np.interp(t, ft_t, trial.ft.depth_m), ref.deflection_m[keep]


def _has_estimate(est: TrialEstimate | None) -> bool:
    return est is not None and bool(np.isfinite(np.asarray(est.tip_m, dtype=float)).any())


def _depth_grid(runs: Sequence[Run]) -> NDArray:
    """Every 0.5 mm from the largest starting depth to the smallest final depth."""
    starts, ends = [], []
    for _, trial, _ in runs:
        d = np.asarray(trial.ft.depth_m, dtype=float)
        d = d[np.isfinite(d)]
        if d.size:
            starts.append(d[0])
            ends.append(d.max())
    if not starts:
        return np.zeros(0)
    lo, hi = max(starts), min(ends)
    if hi - lo < DEPTH_STEP_M:  # trials do not overlap: average where they exist
        lo, hi = min(starts), max(ends)
    k0 = math.ceil(lo / DEPTH_STEP_M - 1e-9)
    k1 = math.floor(hi / DEPTH_STEP_M + 1e-9)
    grid = np.arange(k0, k1 + 1) * DEPTH_STEP_M
    return grid if grid.size else np.array([lo])


def _nanmean_std(rows: list[NDArray]) -> tuple[NDArray, NDArray]:
    a = np.vstack(rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(a, axis=0)
        n = np.sum(np.isfinite(a), axis=0)
        std = np.where(n >= 2, np.nanstd(a, axis=0, ddof=min(1, a.shape[0] - 1)), np.nan)
    return mean, std


def _variant_order(runs: Sequence[Run]) -> list[str]:
    names: list[str] = []
    for _, _, ests in runs:
        for name in ests:
            if name not in names:
                names.append(name)
    return names


@dataclass(frozen=True)
class _TipPath:
    grid_m: NDArray
    measured: tuple[NDArray, NDArray] | None  # mean, std
    n_measured: int
    estimated: dict[str, NDArray]  # mean per variant (only variants with an estimate)
    n_estimated: dict[str, int]
    error: dict[str, NDArray]  # mean of (estimated - measured) over paired trials


def _tip_path(runs: Sequence[Run], names: Sequence[str]) -> _TipPath:
    grid = _depth_grid(runs)
    meas_rows: list[NDArray | None] = []
    for _, trial, _ in runs:
        m = _measured_tip(trial)
        meas_rows.append(None if m is None else _on_grid(grid, *m))
    have = [r for r in meas_rows if r is not None]
    measured = _nanmean_std(have) if have else None

    estimated, n_est, error = {}, {}, {}
    for name in names:
        rows, diffs = [], []
        for (_, _, ests), meas in zip(runs, meas_rows):
            est = ests.get(name)
            if not _has_estimate(est):
                continue
            row = _on_grid(grid, np.asarray(est.depth_m, float), np.asarray(est.tip_m, float))
            rows.append(row)
            if meas is not None:
                diffs.append(row - meas)
        if not rows:
            continue
        estimated[name] = _nanmean_std(rows)[0]
        n_est[name] = len(rows)
        if diffs:
            error[name] = _nanmean_std(diffs)[0]
    return _TipPath(grid, measured, len(have), estimated, n_est, error)


def _last_shape(trial: Trial) -> tuple[float, NDArray, NDArray] | None:
    """(time, z, deflection) of the last reference shape snapshot with data."""
    ref = trial.reference.shape if trial.reference is not None else None
    if ref is None or ref.time_s.size == 0:
        return None
    ft_t = trial.ft.time_s
    for s in range(ref.time_s.size - 1, -1, -1):
        z = np.asarray(ref.z_m[s], dtype=float)
        u = np.asarray(ref.deflection_m[s], dtype=float)
        ok = np.isfinite(z) & np.isfinite(u)
        if ok.sum() >= 1 and ref.time_s[s] >= ft_t[0]:
            order = np.argsort(z[ok])
            return float(ref.time_s[s]), z[ok][order], u[ok][order]
    return None


def _sample_at(est: TrialEstimate, t_s: float | None) -> int | None:
    """Last ft sample at or before ``t_s`` with a finite estimate (last valid if None)."""
    ok = np.isfinite(np.asarray(est.tip_m, dtype=float))
    ok &= np.isfinite(np.asarray(est.params, dtype=float)).all(axis=1)
    if t_s is not None:
        ok &= np.asarray(est.time_s) <= t_s + 1e-12
    idx = np.flatnonzero(ok)
    return int(idx[-1]) if idx.size else None


# -- drawing helpers -----------------------------------------------------------


def _figsize(dpi: int, w_in: float, h_in: float) -> tuple[float, float]:
    return max(w_in, (_MIN_PX[0] + 4) / dpi), max(h_in, (_MIN_PX[1] + 4) / dpi)


def _safe_name(tissue: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", tissue).strip("._")
    return name or "tissue"


def _save_atomic(fig, path: Path, dpi: int) -> Path:
    with atomic_output(path, suffix=".png.tmp") as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def _align_zeros(ax_left, ax_right) -> None:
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


def _plot_tip_path(tissue: str, runs: Sequence[Run], names: Sequence[str],
                   colors: dict[str, str], path: Path, dpi: int) -> Path:
    tp = _tip_path(runs, names)
    x = tp.grid_m * 1e3
    n = len(runs)
    fig, (ax, ax_err) = plt.subplots(
        2, 1, sharex=True, figsize=_figsize(dpi, 7.2, 6.0),
        gridspec_kw={"height_ratios": [2.3, 1.0]}, layout="constrained",
    )
    try:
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
    finally:
        plt.close(fig)


# -- Fig. 8 ------------------------------------------------------------------


def _point_loads(est: TrialEstimate, needle: Needle, i: int) -> list[tuple[str, float, float]]:
    """(kind, position z [m], value [N]) of each point load of the estimate at sample ``i``."""
    out = []
    b = float(est.depth_m[i])
    for k, comp in enumerate(est.load_model.components):
        if isinstance(comp, PointLoad):
            z = float(np.asarray(comp.position(needle.length_m, np.asarray(b))))
            out.append((comp.where, z, float(est.params[i, k])))
    return out


def _plot_final_shape(tissue: str, run: Run, names: Sequence[str],
                      colors: dict[str, str], path: Path, dpi: int) -> Path:
    log, trial, ests = run
    needle = log.needle
    L = float(needle.length_m)
    shape = _last_shape(trial)
    t_snap = shape[0] if shape is not None else None

    picks: dict[str, int] = {}
    for name in names:
        est = ests.get(name)
        if _has_estimate(est):
            i = _sample_at(est, t_snap)
            if i is not None:
                picks[name] = i

    # depth at the snapshot (or at the plotted estimates when there is none)
    ft_t, ft_d = trial.ft.time_s, trial.ft.depth_m
    if t_snap is not None:
        depth = float(np.interp(t_snap, ft_t, ft_d))
    elif picks:
        depth = float(ests[next(iter(picks))].depth_m[next(iter(picks.values()))])
    else:
        finite = ft_d[np.isfinite(ft_d)]
        depth = float(finite[-1]) if finite.size else 0.0
    entry = L - depth

    z = np.unique(np.concatenate([np.linspace(0.0, L, 600), [max(entry, 0.0)],
                                  np.nextafter(max(entry, 0.0), L, dtype=float)[None]]))
    zmm = z * 1e3

    fig, (ax, ax_q) = plt.subplots(
        2, 1, sharex=True, figsize=_figsize(dpi, 7.2, 7.2),
        gridspec_kw={"height_ratios": [1.6, 1.0]}, layout="constrained",
    )
    try:
        for a in (ax, ax_q):
            a.axvspan(entry * 1e3, L * 1e3, color="#F2E3C6", alpha=0.55, lw=0, zorder=0)
            a.axvline(entry * 1e3, color="0.35", ls="--", lw=1.2, zorder=1)

        if shape is not None:
            _, zs, us = shape
            step = max(1, int(math.ceil(zs.size / 40)))  # keep markers readable
            ax.plot(zs[::step] * 1e3, us[::step] * 1e3, ls="none", marker="o", ms=5.5,
                    mfc="white", mec=_MEASURED, mew=1.4, color=_MEASURED, label="measured",
                    zorder=5)

        extra: list[Line2D] = []
        point_handles: list[Line2D] = []
        points: list[tuple[str, str, float, float]] = []  # variant, kind, z, F
        for name in names:
            label = variant_label(name)
            if name not in picks:
                extra.append(_no_estimate_handle(label, colors[name]))
                continue
            est, i = ests[name], picks[name]
            u = est.shape_at(needle, i, z)
            ax.plot(zmm, u * 1e3, color=colors[name], lw=1.9, label=label, zorder=4)
            if any(not isinstance(c, PointLoad) for c in est.load_model.components):
                q = est.load_model.load_density(est.params[i], needle, est.depth_m[i], z)
                ax_q.plot(zmm, q, color=colors[name], lw=1.9, zorder=4)
            for kind, zp, f in _point_loads(est, needle, i):
                points.append((name, kind, zp, f))
        ax_q.axhline(0.0, color="0.2", lw=0.9, zorder=2)

        ax_f = None
        if points:
            ax_f = ax_q.twinx()
            ax_f.grid(False)
            ax_f.spines["right"].set_visible(True)
            f_max = max(abs(f) for *_, f in points)
            seen: dict[str, int] = {}
            for name, kind, zp, f in points:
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
        elif not picks:
            ax_q.text(0.5, 0.5, "no estimate", transform=ax_q.transAxes,
                      ha="center", va="center", color="0.4")

        entry_handle = Line2D([], [], color="0.35", ls="--", lw=1.2,
                              label=f"tissue entry z = L − b = {entry * 1e3:.0f} mm "
                              "(shaded: inserted)")
        handles, labels = ax.get_legend_handles_labels()
        handles += extra + [entry_handle]
        labels += [h.get_label() for h in extra] + [entry_handle.get_label()]
        ax.legend(handles, labels, loc="best")

        where = f"depth {depth * 1e3:.0f} mm"
        if t_snap is not None:
            where += f", t = {t_snap:.1f} s"
        title = f"Needle shape, {tissue}, trial {trial.name} ({where})"
        if shape is None:
            title += "\nno measured shape"
        ax.set_title(title)
        ax.set_ylabel("Deflection [mm]")
        ax_q.set_ylabel("Distributed load [N/m]")
        ax_q.set_xlabel("Position along needle z [mm]  (0: clamp, L: tip)")
        ax.set_xlim(0.0, L * 1e3 * 1.03)
        ax.margins(y=0.08)
        fig.align_ylabels([ax, ax_q])
        return _save_atomic(fig, path, dpi)
    finally:
        plt.close(fig)


# -- entry point ---------------------------------------------------------------


def plot_tissue(
    tissue: str,
    runs: list[tuple[ExperimentLog, Trial, dict[str, TrialEstimate]]],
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
        raise ValueError(f"no trials to plot for tissue {tissue!r}")
    dpi = int(dpi)
    if dpi <= 0:
        raise ValueError(f"dpi must be positive, got {dpi}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = _variant_order(runs)
    colors = {name: _PALETTE[k % len(_PALETTE)] for k, name in enumerate(names)}
    stem = _safe_name(tissue)
    with plt.rc_context(_STYLE):
        p7 = _plot_tip_path(tissue, runs, names, colors, out_dir / f"{stem}-tip-path.png", dpi)
        p8 = _plot_final_shape(tissue, runs[-1], names, colors,
                               out_dir / f"{stem}-final-shape.png", dpi)
    return [p7, p8]
