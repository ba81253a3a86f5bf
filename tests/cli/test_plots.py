"""Paper figures (Fig. 7 tip path, Fig. 8 final shape): files, sizes, robustness."""

import os
import stat
from dataclasses import replace

import matplotlib
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest

from needlefuse.cli._plots import plot_tissue
from needlefuse.cli.evaluation import (
    DEPTH_STEP_M,
    depth_grid,
    final_shape,
    get_variant,
    on_depth_grid,
    tip_path,
)
from needlefuse.data import Reference
from needlefuse.model import ForceTorqueStream

VARIANTS = ("model2", "model3", "kf-us")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def log(short_log):
    return short_log


@pytest.fixture(scope="module")
def runs(log):
    return [
        (log, trial, {name: get_variant(name).run(log.needle, trial) for name in VARIANTS})
        for trial in log.trials.values()
    ]


def _check_pngs(paths, out_dir, tissue):
    assert [p.name for p in paths] == [f"{tissue}-tip-path.png", f"{tissue}-final-shape.png"]
    for p in paths:
        assert p.parent == out_dir
        assert p.read_bytes()[:8] == PNG_MAGIC
        h, w = mpimg.imread(p).shape[:2]
        assert w >= 800 and h >= 500, (p.name, w, h)
    assert not list(out_dir.glob("*.tmp")), "temporary files left behind"
    assert plt.get_fignums() == [], "figures left open"


def test_writes_both_figures(runs, tmp_path):
    before = {k: matplotlib.rcParams[k] for k in ("font.size", "axes.grid", "legend.fontsize")}
    paths = plot_tissue("gelatin-160", runs, tmp_path)
    _check_pngs(paths, tmp_path, "gelatin-160")
    assert {k: matplotlib.rcParams[k] for k in before} == before, "style leaked"
    umask = os.umask(0)
    os.umask(umask)
    for p in paths:  # ordinary permissions, not a temporary file's 0600
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask


def test_replaces_old_file_creates_out_dir_and_sanitises_name(runs, tmp_path):
    out = tmp_path / "a" / "b"
    out.mkdir(parents=True)
    stale = out / "porcine_loin-tip-path.png"
    stale.write_bytes(b"old")
    paths = plot_tissue("../porcine loin", runs, out / "c")
    _check_pngs(paths, out / "c", "porcine_loin")
    paths = plot_tissue("porcine_loin", runs[:1], out, dpi=60)  # small dpi: still >= 800x500
    _check_pngs(paths, out, "porcine_loin")
    assert sorted(p.name for p in out.iterdir() if p.is_file()) == sorted(p.name for p in paths)


def _dead(est):
    return replace(est, tip_m=np.full_like(est.tip_m, np.nan),
                   params=np.full_like(est.params, np.nan))


def test_missing_references_and_all_nan_variant(runs, tmp_path):
    """First trial: no reference tip; last trial: no shape; a variant with no estimate."""
    (log, t1, e1), (_, t2, e2) = runs
    t1 = replace(t1, reference=Reference(source="x", tip=None, shape=t1.reference.shape))
    t2 = replace(t2, reference=Reference(source="x", tip=t2.reference.tip, shape=None))
    mixed = [(log, t, {"broken": _dead(e["model2"]), **e}) for t, e in ((t1, e1), (t2, e2))]
    _check_pngs(plot_tissue("gelatin-160", mixed, tmp_path), tmp_path, "gelatin-160")


def test_no_reference_and_no_estimate_at_all(runs, tmp_path):
    bare = [(log, replace(trial, reference=None), {"model3": _dead(ests["model3"])})
            for log, trial, ests in runs]
    _check_pngs(plot_tissue("gelatin-160", bare, tmp_path), tmp_path, "gelatin-160")


def test_model1_point_loads_single_trial(log, tmp_path):
    trial = next(iter(log.trials.values()))
    ests = {n: get_variant(n).run(log.needle, trial) for n in ("model1", "model3")}
    _check_pngs(plot_tissue("gelatin-160", [(log, trial, ests)], tmp_path), tmp_path,
                "gelatin-160")


def test_no_runs_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="no trials"):
        plot_tissue("gelatin-160", [], tmp_path)


def test_depth_grid_uses_first_reach_and_bin_means():
    # insertion to 2 mm, rest, retract to 1 mm, re-advance: only the first pass counts
    depth = np.array([0.0, 0.2, 0.9, 1.1, 1.9, 2.0, 2.0, 1.0, 1.5, 2.0]) * 1e-3
    value = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 99.0, 99.0, 99.0, 99.0])
    grid = np.array([0.0, 1.0, 2.0, 3.0]) * 1e-3
    out = on_depth_grid(grid, depth, value)
    np.testing.assert_allclose(out[:3], [0.5, 2.5, 4.5])  # means within +-0.5 mm bins
    assert np.isnan(out[3])  # never reached


def _shifted(runs, delta_m):
    """The runs with every depth moved by delta_m (simulated depths sit exactly on bin edges)."""
    out = []
    for log, trial, ests in runs:
        ft = ForceTorqueStream(trial.ft.time_s, trial.ft.depth_m + delta_m, trial.ft.wrench)
        out.append((log, replace(trial, ft=ft),
                    {n: replace(e, depth_m=e.depth_m + delta_m) for n, e in ests.items()}))
    return out


def test_tip_path_is_the_mean_of_hand_binned_trials(runs):
    """Fig. 7's numbers: per trial, bin means of the first-reach samples; then the mean over trials."""
    runs = _shifted(runs, 0.1234e-3)
    tp = tip_path(runs)
    grid = tp.grid_m
    # the grid: every 0.5 mm from the largest start to the smallest final depth
    starts = [t.ft.depth_m[0] for _, t, _ in runs]
    ends = [t.ft.depth_m.max() for _, t, _ in runs]
    assert grid[0] >= max(starts) - 1e-12 and grid[-1] <= min(ends) + 1e-12
    np.testing.assert_allclose(np.diff(grid), DEPTH_STEP_M)
    np.testing.assert_array_equal(depth_grid(runs), grid)

    ambiguous = np.zeros(grid.size, dtype=bool)  # a sample on a bin edge (to rounding)

    def binned(depth, value):
        out = np.full(grid.size, np.nan)
        best = -np.inf
        d_keep, v_keep = [], []
        for d, v in zip(depth, value):  # first reach, by a plain loop
            if np.isfinite(d) and np.isfinite(v) and d > best:
                d_keep.append(d)
                v_keep.append(v)
                best = d
        d_keep, v_keep = np.array(d_keep), np.array(v_keep)
        for k, g in enumerate(grid):
            sel = (d_keep >= g - DEPTH_STEP_M / 2) & (d_keep < g + DEPTH_STEP_M / 2)  # [g - h, g + h)
            ambiguous[k] |= bool(np.any(np.abs(np.abs(d_keep - g) - DEPTH_STEP_M / 2) < 1e-12))
            if sel.any():
                out[k] = v_keep[sel].mean()
            elif d_keep[0] <= g <= d_keep[-1]:
                out[k] = np.interp(g, d_keep, v_keep)
        return out

    def same(got, want, rtol=1e-12):
        np.testing.assert_allclose(got, want, rtol=rtol, atol=1e-15)

    for name in VARIANTS:
        rows = [binned(e[name].depth_m, e[name].tip_m) for _, _, e in runs]
        same(tp.estimated[name], np.mean(rows, axis=0))
        assert tp.n_estimated[name] == len(runs)
    meas_rows = []
    for _, trial, _ in runs:
        ref = trial.reference.tip
        keep = (ref.time_s >= trial.ft.time_s[0]) & (ref.time_s <= trial.ft.time_s[-1])
        d = np.interp(ref.time_s[keep], trial.ft.time_s, trial.ft.depth_m)
        meas_rows.append(binned(d, ref.deflection_m[keep]))
    mean, std = tp.measured
    same(mean, np.mean(meas_rows, axis=0))
    same(std, np.std(meas_rows, axis=0, ddof=1), rtol=1e-9)
    diffs = [binned(e["model3"].depth_m, e["model3"].tip_m) - m for (_, _, e), m in zip(runs, meas_rows)]
    same(tp.error["model3"], np.mean(diffs, axis=0), rtol=1e-9)
    assert (tp.n_measured, tp.n_trials) == (2, 2)
    assert not ambiguous.any()


def test_final_shape_numbers(log):
    """Fig. 8's numbers: last snapshot, the estimate at or before it, its shape and point loads."""
    trial = log.trials["t2"]
    ests = {n: get_variant(n).run(log.needle, trial) for n in ("model1", "model3")}
    fs = final_shape((log, trial, ests))
    snap = trial.reference.shape
    t = snap.time_s[-1]
    assert fs.snapshot_time_s == t
    ok = np.isfinite(snap.z_m[-1]) & np.isfinite(snap.deflection_m[-1])
    order = np.argsort(snap.z_m[-1][ok])
    np.testing.assert_array_equal(fs.measured[0], snap.z_m[-1][ok][order])
    np.testing.assert_array_equal(fs.measured[1], snap.deflection_m[-1][ok][order])
    assert fs.depth_m == pytest.approx(np.interp(t, trial.ft.time_s, trial.ft.depth_m))
    assert fs.entry_m == pytest.approx(log.needle.length_m - fs.depth_m)
    for name, est in ests.items():
        i = fs.sample[name]
        assert est.time_s[i] <= t + 1e-12 and np.isfinite(est.tip_m[i])
        later = np.flatnonzero((est.time_s <= t + 1e-12) & np.isfinite(est.tip_m))
        assert i == later[-1]
        np.testing.assert_allclose(fs.deflection_m[name], est.shape_at(log.needle, i, fs.z_m))
        assert fs.deflection_m[name][-1] == pytest.approx(est.tip_m[i], rel=1e-9)
    # model1: two point loads (centroid of the inserted part, tip) whose sum is the base force
    pts = [(kind, z, f) for name, kind, z, f in fs.point_loads if name == "model1"]
    assert sorted(k for k, _, _ in pts) == ["centroid", "tip"]
    i = fs.sample["model1"]
    b = ests["model1"].depth_m[i]
    z_of = {k: z for k, z, _ in pts}
    assert z_of["tip"] == pytest.approx(log.needle.length_m)
    assert z_of["centroid"] == pytest.approx(log.needle.length_m - b / 2)
    np.testing.assert_allclose(sorted(f for *_, f in pts), sorted(ests["model1"].params[i]))
    assert "model3" in fs.load_n_per_m and "model1" not in fs.load_n_per_m
    # model3's distributed load vanishes outside the tissue
    q = fs.load_n_per_m["model3"]
    assert np.all(q[fs.z_m < fs.entry_m - 1e-9] == 0.0)


def test_drawing_does_not_touch_pyplot_or_the_backend():
    import subprocess
    import sys

    code = (
        "import sys, matplotlib; b = matplotlib.rcParams._get_backend_or_none(); "
        "import needlefuse.cli._plots; "
        "assert 'matplotlib.pyplot' not in sys.modules; "
        "assert matplotlib.rcParams._get_backend_or_none() == b; print('ok')"
    )
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr
