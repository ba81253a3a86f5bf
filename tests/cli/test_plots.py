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
    assert matplotlib.get_backend().lower() == "agg"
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
