"""The numbers behind the paper's figures: tip path (Fig. 7) and final shape (Fig. 8).

Data preparation only (numpy, no matplotlib): :func:`tip_path` averages the
measured and estimated tip deflection of every trial of a tissue on a common
depth grid; :func:`final_shape` collects, for one trial, the measured shape at
the last reference snapshot and each variant's estimated shape and loads.
``needlefuse.cli._plots`` draws them.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from needlefuse.data import ExperimentLog, Trial
from needlefuse.model import Needle, PointLoad, TrialEstimate, template_position_m

from ._evaluation import first_reach, reference_tip_mask
from ._variants import series

__all__ = [
    "DEPTH_STEP_M",
    "FLIP_MIN_RAD",
    "FinalShape",
    "PlotRun",
    "RollChange",
    "TipPath",
    "depth_grid",
    "final_shape",
    "has_x_plane",
    "on_depth_grid",
    "roll_changes",
    "tip_path",
    "variant_order",
]

#: Step of the common depth grid on which trials are averaged (Fig. 7).
DEPTH_STEP_M = 0.5e-3

#: One trial to plot: ``(log, trial, estimates by variant name)``; an
#: estimate may be None (the variant could not estimate that trial).
PlotRun = tuple[ExperimentLog, Trial, dict[str, "TrialEstimate | None"]]

#: A roll change smaller than this (rad) is not marked as a flip (encoder noise, drift).
FLIP_MIN_RAD = 0.1

#: Per-sample roll steps below this (rad) count as standing still.
_ROLL_STILL_RAD = 1e-4


def on_depth_grid(grid: NDArray, depth: NDArray, value: NDArray) -> NDArray:
    """``value`` against depth on ``grid`` (NaN outside the depths reached).

    Only the samples where each depth is first reached count
    (:func:`~needlefuse.cli.evaluation.first_reach`).  A grid point takes the
    mean of those samples within half a grid step of it (so 1 kHz
    force/torque estimates are averaged over the bin, not sampled once); a
    point with no sample in its bin is interpolated linearly.

    Examples
    --------
    >>> grid = np.array([0.0, 1.0, 2.0])
    >>> on_depth_grid(grid, np.array([0.0, 0.4, 1.2, 1.4]), np.array([1.0, 3.0, 5.0, 7.0]))
    array([ 2.,  6., nan])
    """
    grid = np.asarray(grid, dtype=float)
    depth = np.asarray(depth, dtype=float)
    value = np.asarray(value, dtype=float)
    ok = np.isfinite(depth) & np.isfinite(value)
    d, v = depth[ok], value[ok]
    keep = first_reach(d)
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


def _measured_tip(trial: Trial, plane: str = "y") -> tuple[NDArray, NDArray] | None:
    """(depth, tip deflection) of the finite reference tip samples within the ft span
    (``plane="x"``: ``deflection_x_m``, None when the reference has none)."""
    keep = reference_tip_mask(trial)
    if keep is None or trial.reference is None or trial.reference.tip is None:
        return None
    ref = trial.reference.tip
    u = ref.deflection_m if plane == "y" else ref.deflection_x_m
    if u is None:
        return None
    keep = keep & np.isfinite(u)
    if not keep.any():
        return None
    t = ref.time_s[keep]
    return np.interp(t, trial.ft.time_s, trial.ft.depth_m), u[keep]


def _plane_tip(est: TrialEstimate, plane: str) -> tuple[NDArray | None, NDArray | None]:
    """(tip, sigma) of an estimate in ``plane`` (None: not estimated)."""
    if plane == "y":
        return est.tip_m, est.tip_sigma_m
    return est.tip_x_m, est.tip_x_sigma_m


def has_x_plane(runs: Sequence[PlotRun]) -> bool:
    """Whether the figures get an ``x`` plane: some trial has format-1.1 content
    and an ``x`` reference tip or a variant's ``tip_x_m`` (a 1.0 log: never)."""
    for _, trial, ests in runs:
        if not trial.is_format_1_1:
            continue
        ref = trial.reference.tip if trial.reference is not None else None
        if ref is not None and ref.deflection_x_m is not None:
            return True
        if any(e is not None and e.tip_x_m is not None for e in ests.values()):
            return True
    return False


@dataclass(frozen=True)
class RollChange:
    """One change of the roll angle during an insertion (a bevel flip when ~π).

    Attributes
    ----------
    start_depth_m, end_depth_m : float
        Inserted length where the roll starts and stops changing.
    delta_rad : float
        Net roll change, radians (``+π``: a 180° flip).
    """

    start_depth_m: float
    end_depth_m: float
    delta_rad: float

    @property
    def depth_m(self) -> float:
        """Where the change is marked: the middle of its depth span."""
        return 0.5 * (self.start_depth_m + self.end_depth_m)


def roll_changes(trial: Trial, min_change_rad: float = FLIP_MIN_RAD) -> list[RollChange]:
    """The roll changes (flips) of a trial, from ``ft/roll_rad``.

    A change is a run of consecutive samples whose roll steps exceed
    ``1e-4`` rad (runs with up to 2 still steps between them are one); runs with a net
    change below ``min_change_rad`` are dropped.  No roll (format 1.0): [].

    Examples
    --------
    A flip of π over samples 2-4 at depths 0.02-0.04 m:

    >>> import dataclasses
    >>> from needlefuse.data import ForceTorqueStream, Trial
    >>> d = np.linspace(0.0, 0.07, 8)
    >>> ft = ForceTorqueStream(np.arange(8.0), d, np.zeros((8, 6)),
    ...                        roll_rad=np.array([0, 0, 0, 1, 2, np.pi, np.pi, np.pi]))
    >>> [(round(c.start_depth_m, 3), round(c.end_depth_m, 3), round(c.delta_rad, 3))
    ...  for c in roll_changes(Trial("t", "gel", ft))]
    [(0.02, 0.05, 3.142)]
    """
    roll = trial.ft.roll_rad
    if roll is None or roll.size < 2:
        return []
    depth = np.asarray(trial.ft.depth_m, dtype=float)
    moving = np.abs(np.diff(roll)) > _ROLL_STILL_RAD  # step k: sample k -> k + 1
    idx = np.flatnonzero(moving)
    out: list[RollChange] = []
    if idx.size == 0:
        return out
    groups = np.split(idx, np.flatnonzero(np.diff(idx) > 3) + 1)
    for g in groups:
        i0, i1 = int(g[0]), int(g[-1]) + 1  # from the last still sample to the first still one
        delta = float(roll[i1] - roll[i0])
        if abs(delta) >= min_change_rad:
            out.append(RollChange(float(depth[i0]), float(depth[i1]), delta))
    return out


def _has_estimate(est: TrialEstimate | None) -> bool:
    return est is not None and bool(np.isfinite(np.asarray(est.tip_m, dtype=float)).any())


def depth_grid(runs: Sequence[PlotRun]) -> NDArray:
    """Every 0.5 mm from the largest starting depth to the smallest final depth.

    When the trials' depth ranges do not overlap, the grid spans all of them.
    """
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


def variant_order(runs: Sequence[PlotRun]) -> list[str]:
    """Variant names in order of first appearance over the runs."""
    names: list[str] = []
    for _, _, ests in runs:
        for name in ests:
            if name not in names:
                names.append(name)
    return names


@dataclass(frozen=True, eq=False)
class TipPath:
    """Fig. 7: mean tip paths of a tissue on a common depth grid (all in m).

    Attributes
    ----------
    grid_m : ndarray
        Depth grid (:func:`depth_grid`).
    measured : (ndarray, ndarray) or None
        Mean and standard deviation over trials of the measured tip (None:
        no trial has a reference tip).
    n_measured, n_trials : int
        Trials with a measured tip; all trials.
    estimated : dict of str to ndarray
        Mean estimated tip per variant (only variants with an estimate).
    n_estimated : dict of str to int
        Trials with an estimate, per variant.
    error : dict of str to ndarray
        Mean of (estimated - measured) over the trials that have both.
    sigma : dict of str to ndarray
        Per variant whose estimates report a 1-sigma (``tip_sigma_m``: the
        Kalman filter variants), the mean over those trials of the binned
        per-trial 1-sigma: the filter's typical uncertainty of one trial,
        drawn as a band ``estimated +- sigma`` (not the uncertainty of the
        mean over trials, which would shrink with the number of trials).
    n_sigma : dict of str to int
        Trials with a 1-sigma, per variant in ``sigma``.
    plane : str
        ``"y"`` (the seed paper's plane) or ``"x"`` (format 1.1).
    """

    grid_m: NDArray
    measured: tuple[NDArray, NDArray] | None
    n_measured: int
    n_trials: int
    estimated: dict[str, NDArray]
    n_estimated: dict[str, int]
    error: dict[str, NDArray]
    sigma: dict[str, NDArray] = field(default_factory=dict)
    n_sigma: dict[str, int] = field(default_factory=dict)
    plane: str = "y"


def tip_path(
    runs: Sequence[PlotRun], names: Sequence[str] | None = None, plane: str = "y"
) -> TipPath:
    """Mean measured and estimated tip path of the trials in ``runs`` (Fig. 7).

    Each trial's curve is put on the :func:`depth_grid` with
    :func:`on_depth_grid` (where the depth is first reached; bin means).
    Trials without a reference tip are left out of the measured mean;
    variants without any finite estimate are left out of ``estimated``.
    The 1-sigma of variants that report one (``tip_sigma_m``) is binned the
    same way, per trial, and averaged over trials (``TipPath.sigma``).

    Parameters
    ----------
    runs : sequence of (log, trial, estimates)
    names : sequence of str, optional
        Variants to include (default: :func:`variant_order`).
    plane : {"y", "x"}
        ``"x"``: the world ``x`` plane (reference ``deflection_x_m``, the
        estimates' ``tip_x_m`` and ``tip_x_sigma_m``), format 1.1.
    """
    if plane not in ("y", "x"):
        raise ValueError(f"plane must be 'y' or 'x', got {plane!r}")
    names = variant_order(runs) if names is None else list(names)
    grid = depth_grid(runs)
    meas_rows: list[NDArray | None] = []
    for _, trial, _ in runs:
        m = _measured_tip(trial, plane)
        meas_rows.append(None if m is None else on_depth_grid(grid, *m))
    have = [r for r in meas_rows if r is not None]
    measured = _nanmean_std(have) if have else None

    estimated: dict[str, NDArray] = {}
    n_est: dict[str, int] = {}
    error: dict[str, NDArray] = {}
    sigma: dict[str, NDArray] = {}
    n_sigma: dict[str, int] = {}
    for name in names:
        rows, diffs, sigmas = [], [], []
        for (_, _, ests), meas in zip(runs, meas_rows):
            est = ests.get(name)
            if est is None or not _has_estimate(est):
                continue
            tip, tip_sigma = _plane_tip(est, plane)
            if tip is None:
                continue
            depth = np.asarray(est.depth_m, float)
            row = on_depth_grid(grid, depth, np.asarray(tip, float))
            rows.append(row)
            if meas is not None:
                diffs.append(row - meas)
            if tip_sigma is not None:
                # the sigma of the samples the tip was taken from (first reach, finite tip)
                sig = np.where(np.isfinite(tip), np.asarray(tip_sigma, float), np.nan)
                sigmas.append(on_depth_grid(grid, depth, sig))
        if not rows:
            continue
        estimated[name] = _nanmean_std(rows)[0]
        n_est[name] = len(rows)
        if diffs:
            error[name] = _nanmean_std(diffs)[0]
        if sigmas:
            sigma[name] = _nanmean_std(sigmas)[0]
            n_sigma[name] = len(sigmas)
    return TipPath(grid, measured, len(have), len(runs), estimated, n_est, error, sigma, n_sigma,
                   plane)


def _last_shape(trial: Trial) -> tuple[float, NDArray, NDArray] | None:
    """(time, z, deflection) of the last reference shape snapshot with data, sorted by z."""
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


def _point_loads(est: TrialEstimate, needle: Needle, i: int) -> list[tuple[str, float, float]]:
    """(kind, position z [m], value [N]) of each point load of the estimate at sample ``i``."""
    out: list[tuple[str, float, float]] = []
    b = float(series(est)[1][i])
    for k, comp in enumerate(est.load_model.components):
        if isinstance(comp, PointLoad):
            z = float(np.asarray(comp.position(needle.length_m, np.asarray(b))))
            out.append((comp.where, z, float(est.params[i, k])))
    tpl = est.template
    if tpl is not None and bool(tpl.acting[i]):  # the measured template reaction (plane y)
        out.append(("template", float(tpl.position_m[i]), float(tpl.force_n[i, 1])))
    return out


@dataclass(frozen=True, eq=False)
class FinalShape:
    """Fig. 8: one trial's measured and estimated shape and the estimated loads (SI units).

    Attributes
    ----------
    trial : str
        The trial's name.
    length_m, depth_m, entry_m : float
        Needle free length ``L``, inserted length ``b`` at the snapshot (or
        at the plotted estimates when there is none), and the tissue entry
        point ``L - b`` (at least 0).
    snapshot_time_s : float or None
        Time of the last reference shape snapshot (None: no measured shape).
    measured : (ndarray, ndarray) or None
        ``(z, deflection)`` of that snapshot, sorted by ``z``.
    z_m : ndarray
        Positions along the needle (0..L, with the entry point and the point
        just after it) at which the estimates are evaluated.
    sample : dict of str to int
        Per variant with an estimate: the force/torque sample used (the last
        finite one at or before the snapshot).
    deflection_m : dict of str to ndarray
        Estimated shape on ``z_m`` per variant in ``sample``.
    load_n_per_m : dict of str to ndarray
        Estimated distributed load on ``z_m`` (variants with a distributed part).
    point_loads : list of (str, str, float, float)
        ``(variant, kind, z [m], force [N])`` of every estimated point load
        (kind ``"tip"`` or ``"centroid"``), and of the measured template
        reaction used by the estimate (kind ``"template"``, plane y).
    template_m : float or None
        Position ``z_g = L - b - gap`` of the grid template's hole at the
        plotted depth (format 1.1); None without a template or where it no
        longer acts (``z_g <= 0``).
    """

    trial: str
    length_m: float
    depth_m: float
    entry_m: float
    snapshot_time_s: float | None
    measured: tuple[NDArray, NDArray] | None
    z_m: NDArray
    sample: dict[str, int]
    deflection_m: dict[str, NDArray]
    load_n_per_m: dict[str, NDArray]
    point_loads: list[tuple[str, str, float, float]]
    template_m: float | None = None


def final_shape(run: PlotRun, names: Sequence[str] | None = None, *, n_points: int = 600) -> FinalShape:
    """Measured and estimated final shape and loads of one trial (Fig. 8).

    Parameters
    ----------
    run : (log, trial, estimates)
    names : sequence of str, optional
        Variants to include (default: every key of ``estimates``).
    n_points : int
        Evenly spaced positions along the needle (plus the entry point).
    """
    log, trial, ests = run
    names = list(ests) if names is None else list(names)
    needle = log.needle
    L = float(needle.length_m)
    shape = _last_shape(trial)
    t_snap = shape[0] if shape is not None else None

    picks: dict[str, int] = {}
    for name in names:
        est = ests.get(name)
        if est is not None and _has_estimate(est):
            i = _sample_at(est, t_snap)
            if i is not None:
                picks[name] = i

    ft_t, ft_d = trial.ft.time_s, trial.ft.depth_m
    if t_snap is not None:
        depth = float(np.interp(t_snap, ft_t, ft_d))
    elif picks:
        first = next(iter(picks))
        first_est = ests[first]
        assert first_est is not None  # picks holds estimates only
        depth = float(series(first_est)[1][picks[first]])
    else:
        finite = ft_d[np.isfinite(ft_d)]
        depth = float(finite[-1]) if finite.size else 0.0
    entry = L - depth
    e0 = max(entry, 0.0)
    just_inside = np.nextafter(e0, L, dtype=float)[None]
    z = np.unique(np.concatenate([np.linspace(0.0, L, n_points), [e0], just_inside]))

    shapes: dict[str, NDArray] = {}
    loads: dict[str, NDArray] = {}
    points: list[tuple[str, str, float, float]] = []
    for name, i in picks.items():
        est = ests[name]
        assert est is not None  # picks holds estimates only
        shapes[name] = est.shape_at(needle, i, z)
        if any(not isinstance(c, PointLoad) for c in est.load_model.components):
            loads[name] = est.load_model.load_density(est.params[i], needle, series(est)[1][i], z)
        points.extend((name, kind, zp, f) for kind, zp, f in _point_loads(est, needle, i))
    return FinalShape(
        trial=trial.name,
        length_m=L,
        depth_m=depth,
        entry_m=entry,
        snapshot_time_s=t_snap,
        measured=None if shape is None else (shape[1], shape[2]),
        z_m=z,
        sample=picks,
        deflection_m=shapes,
        load_n_per_m=loads,
        point_loads=points,
        template_m=_template_at(trial, L, depth),
    )


def _template_at(trial: Trial, length_m: float, depth_m: float) -> float | None:
    if trial.template_gap_m is None:
        return None
    zg = float(template_position_m(length_m, depth_m, trial.template_gap_m))
    return zg if np.isfinite(zg) else None
