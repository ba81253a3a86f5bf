"""Paper figures (Fig. 7 tip path, Fig. 8 final shape): files, formats, styles, robustness."""

import os
import stat
import xml.etree.ElementTree as ET
from dataclasses import replace

import matplotlib
import matplotlib.image as mpimg
import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.collections import PolyCollection
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.cli._plots import (
    DEFAULT_DPI,
    VARIANT_STYLES,
    check_plot_options,
    final_shape_figure,
    plot_stems,
    plot_tissue,
    tip_path_figure,
    variant_style,
)
from needlefuse.cli.evaluation import (
    DEPTH_STEP_M,
    depth_grid,
    final_shape,
    get_variant,
    on_depth_grid,
    tip_path,
)
from needlefuse.data import Reference
from needlefuse.model import ForceTorqueStream, ParameterError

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
    _check_pngs(paths, out / "c", plot_stems(["../porcine loin"])["../porcine loin"])
    assert paths[0].name.startswith("porcine_loin-")  # sanitised, plus a hash of the real name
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


def _hand_binned(grid, depth, value, ambiguous):
    """Per grid point, the mean of the first-reach samples in [g - h, g + h), by plain loops.

    Sets ``ambiguous[k]`` when a sample sits on a bin edge (to rounding).
    """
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
        return _hand_binned(grid, depth, value, ambiguous)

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


def test_tip_path_sigma_band_is_the_mean_of_hand_binned_sigmas(runs):
    """The 1-sigma band of Fig. 7: per trial the binned tip_sigma_m (like the tip), then the mean."""
    runs = _shifted(runs, 0.1234e-3)
    tp = tip_path(runs)
    grid = tp.grid_m
    ambiguous = np.zeros(grid.size, dtype=bool)
    rows = []
    for _, _, e in runs:
        est = e["kf-us"]
        assert est.tip_sigma_m is not None
        sig = np.where(np.isfinite(est.tip_m), est.tip_sigma_m, np.nan)  # samples with a tip
        rows.append(_hand_binned(grid, est.depth_m, sig, ambiguous))
    same(tp.sigma["kf-us"], np.mean(rows, axis=0))
    assert tp.n_sigma == {"kf-us": 2}
    assert np.all(tp.sigma["kf-us"][np.isfinite(tp.sigma["kf-us"])] > 0)
    assert "model2" not in tp.sigma and "model3" not in tp.sigma  # closed forms: no sigma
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


@pytest.mark.slow
def test_drawing_does_not_touch_pyplot_or_the_backend():
    import subprocess
    import sys

    code = (
        "import sys, tempfile, pathlib, matplotlib; b = matplotlib.rcParams._get_backend_or_none(); "
        "import needlefuse.cli._plots as P; "
        "assert 'matplotlib.pyplot' not in sys.modules; "
        "assert matplotlib.rcParams._get_backend_or_none() == b; "
        # drawing and saving in every format selects no backend either
        "from needlefuse.data import InsertionProtocol, simulate_log; "
        "from needlefuse.cli.evaluation import get_variant; "
        "log = simulate_log('gelatin-160', n_trials=1, seed=1, "
        "protocol=InsertionProtocol(final_depth_m=0.02, rest_before_s=0.1, rest_after_s=0.1)); "
        "t = next(iter(log.trials.values())); "
        "runs = [(log, t, {'kf': get_variant('kf').run(log.needle, t)})]; "
        "d = pathlib.Path(tempfile.mkdtemp()); "
        "[P.plot_tissue('g', runs, d, fmt=f, dpi=50) for f in P.FORMATS]; "
        "assert len(list(d.iterdir())) == 6; "
        "assert 'matplotlib.pyplot' not in sys.modules; "
        "assert matplotlib.rcParams._get_backend_or_none() == b; print('ok')"
    )
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


# -- formats, resolution, styles -----------------------------------------------


@pytest.mark.slow
def test_pdf_and_svg_are_valid_and_byte_stable(runs, tmp_path):
    one = runs[:1]
    pdfs = plot_tissue("gelatin-160", one, tmp_path / "a", fmt="pdf")
    svgs = plot_tissue("gelatin-160", one, tmp_path / "a", fmt="svg")
    assert [p.name for p in pdfs] == ["gelatin-160-tip-path.pdf", "gelatin-160-final-shape.pdf"]
    assert [p.name for p in svgs] == ["gelatin-160-tip-path.svg", "gelatin-160-final-shape.svg"]
    for p in pdfs:
        data = p.read_bytes()
        assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")
        assert b"/FontFile2" in data  # TrueType fonts embedded (pdf.fonttype 42), not Type 3
    for p in svgs:
        root = ET.parse(p).getroot()
        assert root.tag.rsplit("}", 1)[-1] == "svg"
        assert root.tag.startswith("{http://www.w3.org/2000/svg}")
    # the same figure twice: the same bytes (no dates, fixed ids)
    again = plot_tissue("gelatin-160", one, tmp_path / "b", fmt="pdf")
    again += plot_tissue("gelatin-160", one, tmp_path / "b", fmt="svg")
    for p, q in zip(pdfs + svgs, again):
        assert p.read_bytes() == q.read_bytes(), p.name
    assert not list((tmp_path / "a").glob("*.tmp")) and plt.get_fignums() == []


def test_png_size_follows_dpi(runs, tmp_path):
    one = runs[:1]
    sizes = {}
    for dpi in (150, 300):
        for p in plot_tissue("g", one, tmp_path / str(dpi), dpi=dpi):
            sizes[p.name, dpi] = mpimg.imread(p).shape[:2]
    for name in ("g-tip-path.png", "g-final-shape.png"):
        h, w = sizes[name, 150]
        assert sizes[name, 300] == (2 * h, 2 * w)
    fig = tip_path_figure("g", one, dpi=150)
    w_in, h_in = fig.get_size_inches()
    assert sizes["g-tip-path.png", 150] == (round(h_in * 150), round(w_in * 150))


@pytest.mark.parametrize(("fmt", "dpi", "match"), [
    ("png", 49, "dpi must be within 50-1200"),
    ("png", 1201, "dpi must be within 50-1200"),
    ("png", 2.5, "whole number"),
    ("jpg", 150, "unknown figure format 'jpg'"),
    ("pnf", 150, "did you mean 'png'"),
])
def test_bad_format_or_dpi_is_a_parameter_error(runs, tmp_path, fmt, dpi, match):
    with pytest.raises(ParameterError, match=match):
        plot_tissue("g", runs[:1], tmp_path / "out", fmt=fmt, dpi=dpi)
    assert not (tmp_path / "out").exists()


def test_check_plot_options_normalises():
    assert check_plot_options("PDF", 50) == ("pdf", 50)
    assert check_plot_options(".svg", 1200) == ("svg", 1200)
    assert check_plot_options("png", DEFAULT_DPI) == ("png", 150)


def _styles(fig):
    """{gid: (colour, linestyle, dash pattern, marker, markevery, width)} of the figure's lines."""
    out = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            gid = line.get_gid()
            if gid:
                out[gid] = (matplotlib.colors.to_hex(line.get_color()), line.get_linestyle(),
                            line._unscaled_dash_pattern,  # matplotlib's stored (offset, dashes)
                            line.get_marker(), line.get_markevery(), line.get_linewidth())
    return out


def _bands(fig):
    return {c.get_gid(): c for ax in fig.axes for c in ax.collections
            if isinstance(c, PolyCollection) and c.get_gid()}


def test_variant_style_is_fixed_across_figures_and_subsets(runs):
    """Two figures with other variants, in another order: each variant drawn the same way."""
    sub_a = [(lg, t, {n: e[n] for n in ("kf-us", "model2")}) for lg, t, e in runs]
    sub_b = [(lg, t, {n: e[n] for n in ("model3", "model2", "kf-us")}) for lg, t, e in runs]
    figs_a = [tip_path_figure("g", sub_a), final_shape_figure("g", sub_a[-1])]
    figs_b = [tip_path_figure("g", sub_b), final_shape_figure("g", sub_b[-1])]
    a = {k: v for f in figs_a for k, v in _styles(f).items()}
    b = {k: v for f in figs_b for k, v in _styles(f).items()}
    assert {"tip:kf-us", "tip:model2", "error:model2", "shape:kf-us", "tip:reference"} <= a.keys()
    assert "tip:model3" in b and "tip:model3" not in a

    def base(style):  # the error panel is drawn 0.9x as wide, otherwise alike
        return style[:5]

    for kind in ("tip", "error", "shape"):
        for name in ("kf-us", "model2"):
            assert a[f"{kind}:{name}"] == b[f"{kind}:{name}"], (kind, name)
    for name in ("kf-us", "model2", "model3"):
        st = VARIANT_STYLES[name]
        got = b[f"tip:{name}"]
        assert got[0] == matplotlib.colors.to_hex(st.color) and got[3] == st.marker
        assert got[4] == (st.mark_start, st.mark_step) and got[5] == st.linewidth
        assert base(b[f"error:{name}"]) == base(got) == base(b[f"shape:{name}"])
    assert a["tip:kf-us"][1] == "-" and a["tip:model2"][1] == "--"  # solid vs dashed
    assert a["tip:reference"][0] == "#000000"
    # the Kalman filter has its 1-sigma band in its own colour; the closed forms have none
    for figs in (figs_a, figs_b):
        bands = _bands(figs[0])
        assert "band:kf-us" in bands and "band:model2" not in bands and "band:model3" not in bands
        colour = matplotlib.colors.to_hex(bands["band:kf-us"].get_facecolor()[0], keep_alpha=False)
        assert colour == matplotlib.colors.to_hex(VARIANT_STYLES["kf-us"].color)
    assert plt.get_fignums() == []


def test_band_drawn_is_mean_plus_minus_sigma(runs):
    tp = tip_path(runs)
    fig = tip_path_figure("g", runs)
    band = _bands(fig)["band:kf-us"]
    verts = np.concatenate([p.vertices for p in band.get_paths()])
    est, sig = tp.estimated["kf-us"], tp.sigma["kf-us"]
    ok = np.isfinite(est) & np.isfinite(sig)
    assert verts[:, 1].max() == pytest.approx(np.max((est + sig)[ok]) * 1e3, rel=1e-9)
    assert verts[:, 1].min() == pytest.approx(np.min((est - sig)[ok]) * 1e3, rel=1e-9)
    assert fig.legends, "legend outside the axes (below them)"
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "KF + US ± 1σ" in texts and "Model 2" in texts
    for ax in fig.axes:
        assert "[mm]" in ax.get_ylabel()
    assert fig.axes[1].get_xlabel() == "Insertion depth [mm]"


def test_table_styles_are_distinct_and_unknown_names_stable():
    names = ["model1", "model2", "model3", "kf", "kf-us", "kf-us-smoothed", "reference"]
    assert set(VARIANT_STYLES) == set(names)
    for key in ("color", "marker", "mark_start"):
        vals = [getattr(VARIANT_STYLES[n], key) for n in names if n != "reference"]
        assert len(set(vals)) == len(vals), key
    dashes = [VARIANT_STYLES[n].dashes for n in names if n != "reference"]
    assert len(set(dashes)) == len(dashes)
    assert variant_style("my-variant") == variant_style("my-variant")
    assert variant_style("my-variant").color not in {s.color for s in VARIANT_STYLES.values()}


def test_plot_cli_format_and_dpi(short_log_path, tmp_path):
    out = tmp_path / "figs"
    r = CliRunner().invoke(app, ["plot", str(short_log_path), "--out", str(out), "--models",
                                 "model3,kf", "--format", "svg", "--dpi", "100"])
    assert r.exit_code == 0, r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == ["gelatin-160-final-shape.svg", "gelatin-160-tip-path.svg"]
    assert r.stdout.splitlines() == [f"{out / 'gelatin-160-tip-path.svg'}  gelatin-160",
                                     f"{out / 'gelatin-160-final-shape.svg'}  gelatin-160"]
    for p in out.iterdir():
        assert ET.parse(p).getroot().tag.endswith("svg")


@pytest.mark.parametrize(("args", "match"), [
    (["--dpi", "20"], "error: --dpi: dpi must be within 50-1200, got 20"),
    (["--dpi", "5000"], "error: --dpi: dpi must be within 50-1200, got 5000"),
    (["--format", "jpeg"], "error: --format: unknown figure format 'jpeg'"),
])
def test_plot_cli_bad_format_or_dpi_is_one_line_exit_2(short_log_path, tmp_path, args, match):
    out = tmp_path / "figs"
    r = CliRunner().invoke(app, ["plot", str(short_log_path), "--out", str(out), *args])
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == [r.stderr.strip()]
    assert r.stderr.startswith(match)
    assert not out.exists(), "nothing written for a bad option"


# -- format 1.1: x plane, roll changes, template ------------------------------------


@pytest.fixture(scope="module")
def rot_runs(tmp_path_factory):
    from _rotation import hand_trial, write_hand_log

    from needlefuse.data import read_log

    p = write_hand_log(tmp_path_factory.mktemp("rot") / "rot.h5", [
        hand_trial("g1", "gelatin", seed=1, flips_m=(0.06,), roll0=0.4),
        hand_trial("g2", "gelatin", seed=2, flips_m=(0.045, 0.09), roll0=-1.0),
    ])
    lg = read_log(p)
    return [(lg, t, {n: get_variant(n).run(lg.needle, t) for n in ("model2", "kf-us")})
            for t in lg.trials.values()]


def test_x_tip_path_is_the_mean_of_hand_binned_trials(rot_runs):
    """The x plane of Fig. 7: the estimates' tip_x_m and the reference deflection_x_m,
    binned like the y plane."""
    runs = rot_runs
    tp = tip_path(runs, plane="x")
    assert tp.plane == "x"
    grid = tp.grid_m
    ambiguous = np.zeros(grid.size, dtype=bool)
    def binned(depth, value):  # bins of the depths reached only (NaN beyond: on_depth_grid's doc)
        out = _hand_binned(grid, depth, value, ambiguous)
        ok = np.isfinite(depth) & np.isfinite(value)
        return np.where((grid >= depth[ok].min()) & (grid <= depth[ok].max()), out, np.nan)

    rows = [binned(e["model2"].depth_m, e["model2"].tip_x_m) for _, _, e in runs]
    same(tp.estimated["model2"], np.mean(rows, axis=0))
    meas = []
    for _, trial, _ in runs:
        ref = trial.reference.tip
        keep = (ref.time_s >= trial.ft.time_s[0]) & (ref.time_s <= trial.ft.time_s[-1])
        d = np.interp(ref.time_s[keep], trial.ft.time_s, trial.ft.depth_m)
        meas.append(binned(d, ref.deflection_x_m[keep]))
    same(tp.measured[0], np.mean(meas, axis=0))
    same(tp.error["model2"], np.mean([r - m for r, m in zip(rows, meas)], axis=0), rtol=1e-9)
    # the y plane is another curve
    assert not np.allclose(tip_path(runs).estimated["model2"], tp.estimated["model2"])
    # a variant without an x estimate (today's planar filter) is left out of the x plane
    if runs[0][2]["kf-us"].tip_x_m is None:
        assert "kf-us" not in tp.estimated and "kf-us" in tip_path(runs).estimated
    assert not ambiguous.any()
    with pytest.raises(ValueError, match="plane"):
        tip_path(runs, plane="z")


def test_roll_changes_by_hand(rot_runs):
    from needlefuse.cli.evaluation import roll_changes

    (_, t1, _), (_, t2, _) = rot_runs
    for trial, flips in ((t1, (0.06,)), (t2, (0.045, 0.09))):
        got = roll_changes(trial)
        b = trial.ft.depth_m
        assert len(got) == len(flips)
        for c, d in zip(got, flips):
            k = int(np.searchsorted(b, d))  # the hand log ramps pi over samples k .. k + 10
            assert (c.start_depth_m, c.end_depth_m) == (b[k], b[k + 10])
            assert c.delta_rad == pytest.approx(np.pi)
            assert c.depth_m == pytest.approx((b[k] + b[k + 10]) / 2)
    # constant roll, sub-threshold wobble, no roll at all: nothing to mark
    n = t1.ft.time_s.size
    wobble = 0.4 + 1e-5 * np.sin(np.arange(n))
    small = 0.4 + 0.05 * np.clip((np.arange(n) - 100) / 5.0, 0, 1)
    for roll in (np.full(n, 0.4), wobble, small):
        assert roll_changes(replace(t1, ft=replace(t1.ft, roll_rad=roll))) == []
    assert roll_changes(replace(t1, ft=replace(t1.ft, roll_rad=None))) == []
    # two steps with 2 still steps between are one change; with 3, two changes
    roll = np.zeros(n)
    roll[101:] += 1.0  # step 100 -> 101
    roll[104:] += 1.0  # step 103 -> 104 (still: 101 -> 102, 102 -> 103)
    got = roll_changes(replace(t1, ft=replace(t1.ft, roll_rad=roll)))
    b = t1.ft.depth_m
    assert [(c.start_depth_m, c.end_depth_m, c.delta_rad) for c in got] == [(b[100], b[104], 2.0)]
    roll[108:] += 1.0  # step 107 -> 108, 3 still steps after 103 -> 104
    got = roll_changes(replace(t1, ft=replace(t1.ft, roll_rad=roll)))
    assert [c.delta_rad for c in got] == [2.0, 1.0]


def _gids(fig):
    out = set()
    for ax in fig.axes:
        for a in list(ax.lines) + list(ax.collections):
            if a.get_gid():
                out.add(a.get_gid())
    return out


def test_rotation_figure_has_both_planes_and_the_flips(rot_runs, runs):
    from needlefuse.cli.evaluation import has_x_plane

    assert has_x_plane(rot_runs) and not has_x_plane(runs)
    fig = tip_path_figure("gelatin", rot_runs)
    g = _gids(fig)
    assert {"tip:model2", "tip:model2:x", "error:model2:x", "tip:reference:x"} <= g
    flips = {x for x in g if x.startswith("flip:")}
    b1, b2 = rot_runs[0][1].ft.depth_m, rot_runs[1][1].ft.depth_m
    k = int(np.searchsorted(b1, 0.06))
    assert f"flip:g1:{(b1[k] + b1[k + 10]) / 2 * 1e3:.1f}" in flips and len(flips) == 3
    lines = [ln for ln in fig.axes[0].lines if str(ln.get_gid()).startswith("flip:g1")]
    assert lines[0].get_xdata()[0] == pytest.approx((b1[k] + b1[k + 10]) / 2 * 1e3)
    assert all(sum(str(ln.get_gid()).startswith("flip:") for ln in ax.lines) == 3 for ax in fig.axes)
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "roll change (180°; 3 in 2 trials)" in texts
    assert b2.size  # (both trials contribute)
    note = [t.get_text() for t in fig.axes[1].texts if t.get_gid() == "no-x-estimate"]
    if rot_runs[0][2]["kf-us"].tip_x_m is None:  # today's planar filter: y only, said in the x panel
        assert note == ["no x estimate: KF + US"]
    else:
        assert note == []
    # a 1.0 log: one column, no x, no flips (the figure of before)
    fig0 = tip_path_figure("gelatin", runs)
    g0 = _gids(fig0)
    assert len(fig0.axes) == 2 and not [x for x in g0 if x.endswith(":x") or x.startswith("flip:")]
    plt.close("all")


def test_template_on_the_final_shape(tmp_path):
    from _template_logs import template_trial, write_template_log

    from needlefuse.data import read_log

    p = write_template_log(tmp_path / "t.h5", [template_trial("g1", "gelatin", seed=1)])
    lg = read_log(p)
    trial = lg.trials["g1"]
    ests = {n: get_variant(n).run(lg.needle, trial) for n in ("model3",)}
    fs = final_shape((lg, trial, ests))
    assert fs.template_m == pytest.approx(lg.needle.length_m - fs.depth_m - 0.02)
    i = fs.sample["model3"]
    tpl = [(z, f) for name, kind, z, f in fs.point_loads if kind == "template"]
    assert tpl == [(pytest.approx(fs.template_m), trial.ft.template_force[i, 1])]
    fig = final_shape_figure("gelatin", (lg, trial, ests))
    line = next(ln for ln in fig.axes[0].lines if ln.get_gid() == "template")
    assert line.get_xdata()[0] == pytest.approx(fs.template_m * 1e3)
    assert "template:hole" in _gids(fig)
    # the template no longer acts at the plotted depth, or there is none: no marker
    deep = replace(trial, template_gap_m=0.1)
    assert final_shape((lg, deep, {})).template_m is None
    assert final_shape((lg, replace(trial, template_gap_m=None), {})).template_m is None
    plt.close("all")


def test_plot_cli_on_an_unsensed_template_log(tmp_path):
    from _rotation import mutate
    from _template_logs import template_trial, write_template_log

    p = write_template_log(tmp_path / "t.h5", [template_trial("g1", "gelatin", seed=1)])
    p = mutate(p, tmp_path / "u.h5", lambda f: f.__delitem__("trials/g1/ft/template_force"))
    res = CliRunner().invoke(app, ["plot", str(p), "-o", str(tmp_path / "figs"),
                                   "-m", "model3,kf-us"])
    assert res.exit_code == 0, res.stderr
    # kf-us estimates the template reaction (a filter state, resolved by ultrasound)
    assert "model3 unidentifiable" in res.stderr and "kf-us unidentifiable" not in res.stderr
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == [
        "gelatin-final-shape.png", "gelatin-tip-path.png"]
