"""Issue 8, a newcomer's first hour: one-line errors, honest warnings, provenance, a light start."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import SensorModel, read_log, write_log


@pytest.fixture
def runner():
    return CliRunner()


def _copy(src: Path, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes())
    return dst


def _one_error_line(res) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: "), lines[0]
    assert "╭" not in res.stderr and "Usage:" not in res.stderr and "Traceback" not in res.stderr
    return lines[0]


def _cmd() -> list[str]:
    exe = Path(sys.executable).with_name("needlefuse")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "needlefuse.cli"]


# item 1 -------------------------------------------------------------------------------------------


def test_debug_keeps_the_exit_code_of_a_data_error(runner, tmp_path):
    res = runner.invoke(app, ["--debug", "evaluate", str(tmp_path / "nosuch.h5")])
    assert res.exit_code == 3, res.output
    assert "Traceback" in res.stderr
    assert res.stderr.strip().splitlines()[-1] == f"error: {tmp_path / 'nosuch.h5'}: no such file"


def test_debug_keeps_the_exit_code_real_process(tmp_path):
    res = subprocess.run(_cmd() + ["--debug", "evaluate", str(tmp_path / "nosuch.h5")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 3, res.stderr
    assert "nosuch.h5" in res.stderr.strip().splitlines()[-1]


# item 2 -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["evaluate", "--model", "kf"], "--models"),  # click's hint names the right option
        (["evaluate", "--jobs", "0"], "--jobs"),
        (["identify", "--max-order", "9"], "--max-order"),
        (["estimate", "x.h5", "--model", "model1"], "--out"),
        (["nosuch"], "nosuch"),
        (["evaluate", "--jobs", "many"], "--jobs"),
        (["evaluate", "--depths"], "--depths"),
    ],
)
def test_usage_errors_are_one_line_exit_2(runner, args, needle):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert needle in _one_error_line(res)
    assert res.stdout == ""


def test_usage_error_one_line_real_process_and_help_on_stdout():
    res = subprocess.run(_cmd() + ["evaluate", "--model", "kf"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert res.stdout == "" and len(res.stderr.strip().splitlines()) == 1 and "--models" in res.stderr
    ok = subprocess.run(_cmd() + ["evaluate", "--help"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0 and "--models" in ok.stdout and ok.stderr == ""


# item 3 -------------------------------------------------------------------------------------------


@pytest.fixture
def all_dropped(short_log_path, tmp_path) -> Path:
    p = _copy(short_log_path, tmp_path / "dropped-all.h5")
    with h5py.File(p, "r+") as f:
        w = f["trials/t1/ft/wrench"][...]
        w[:] = np.nan
        f["trials/t1/ft/wrench"][...] = w
    return p


def test_check_warns_about_a_trial_without_force_torque(runner, all_dropped):
    res = runner.invoke(app, ["check", str(all_dropped)])
    assert res.exit_code == 0, res.output
    (line,) = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert line.startswith("warning: ") and "dropped-all.h5" in line and "/trials/t1" in line
    assert "no usable force/torque sample" in line


def test_evaluate_names_file_and_trial_without_force_torque(runner, all_dropped):
    res = runner.invoke(app, ["evaluate", str(all_dropped), "--json"])
    assert res.exit_code == 0, res.stderr
    expected = f"{all_dropped}: /trials/t1: no usable force/torque sample"
    assert any(ln.startswith(f"warning: {expected}") for ln in res.stderr.splitlines()), res.stderr
    assert any(w.startswith(expected) for w in json.loads(res.stdout)["warnings"])


# item 4 -------------------------------------------------------------------------------------------


def test_estimate_out_is_an_existing_directory(runner, short_log_path, tmp_path):
    res = runner.invoke(app, ["estimate", str(short_log_path), "-m", "model1", "--out", str(tmp_path)])
    assert res.exit_code == 2
    assert "is a directory" in _one_error_line(res)


@pytest.mark.parametrize("name", ["bench/file.h5", "file.h5"])
def test_simulate_refuses_a_file_name_for_its_folder(runner, tmp_path, name):
    target = tmp_path / name
    res = runner.invoke(app, ["simulate", str(target), "--trials", "1", "--final-depth-mm", "30"])
    assert res.exit_code == 2
    assert target.name in _one_error_line(res)
    assert not target.exists() and not (tmp_path / "bench").exists()


@pytest.mark.parametrize("name", ["fig.png", "figs.PDF", "a.svg"])
def test_plot_refuses_a_file_name_for_its_folder(runner, short_log_path, tmp_path, name):
    target = tmp_path / name
    res = runner.invoke(app, ["plot", str(short_log_path), "--out", str(target)])
    assert res.exit_code == 2
    assert name in _one_error_line(res)
    assert not target.exists()


# item 5 -------------------------------------------------------------------------------------------


def test_ultrasound_variant_without_ultrasound_warns(runner, tmp_path, simulated_log):
    p = tmp_path / "no-us.h5"
    write_log(simulated_log("gelatin-160", 2, 1, sensors=SensorModel(include_us=False)), p)
    res = runner.invoke(app, ["evaluate", str(p), "-m", "kf-us", "--json"])
    assert res.exit_code == 0, res.stderr
    warnings = json.loads(res.stdout)["warnings"]
    assert any("no ultrasound" in w and "kf-us" in w and "no-us.h5" in w for w in warnings), warnings
    assert any(ln.startswith("warning: ") and "no ultrasound" in ln for ln in res.stderr.splitlines())


def test_depths_beyond_every_trial_warn(runner, short_log_path):
    args = ["evaluate", str(short_log_path), "-m", "model3", "--depths", "30,500", "--json"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.stderr
    warnings = json.loads(res.stdout)["warnings"]
    assert [w for w in warnings if "500 mm" in w and "outside every trial" in w], warnings
    assert not [w for w in warnings if "30 mm" in w]
    assert "500 mm" in res.stderr


def test_single_trial_tissue_warns_about_the_t_test(runner, tmp_path, simulated_log):
    p = tmp_path / "one.h5"
    write_log(simulated_log("gelatin-194", 1, 3), p)
    res = runner.invoke(app, ["evaluate", str(p), "-m", "model3", "--json"])
    assert res.exit_code == 0, res.stderr
    warnings = json.loads(res.stdout)["warnings"]
    assert [w for w in warnings if "gelatin-194" in w and "1 trial" in w and "t-test" in w], warnings
    assert "t-test" in res.stderr


# item 6 -------------------------------------------------------------------------------------------


def test_json_provenance_and_byte_stable_without_timing(runner, short_log_path):
    args = ["evaluate", str(short_log_path), "-m", "model2", "--json", "--no-timing"]
    first, second = runner.invoke(app, args), runner.invoke(app, args)
    assert first.exit_code == 0, first.stderr
    assert first.stdout_bytes == second.stdout_bytes
    report = json.loads(first.stdout)
    assert "timing" not in report
    import needlefuse

    prov = report["provenance"]
    assert prov["needlefuse_version"] == needlefuse.__version__
    assert prov["files"] == [
        {"path": str(short_log_path), "sha256": hashlib.sha256(short_log_path.read_bytes()).hexdigest()}
    ]
    assert "benchmark" not in prov
    timed = json.loads(runner.invoke(app, args[:-1]).stdout)
    assert "timing" in timed


def test_benchmark_provenance_names_simulator_and_seed(runner, tmp_path, monkeypatch):
    import needlefuse.cli.evaluation as ev
    from needlefuse.data import SIMULATOR_VERSION

    # a tiny stand-in for the cached benchmark: only the provenance is under test here
    p = tmp_path / "gelatin-160.h5"
    write_log(read_log(_short(tmp_path)), p)
    monkeypatch.setattr(ev, "benchmark_logs", lambda progress=None, notify=None: [p])
    monkeypatch.setattr(ev, "benchmark_cached", lambda: True)
    res = runner.invoke(app, ["evaluate", "-m", "model1", "--json", "--no-timing"])
    assert res.exit_code == 0, res.stderr
    bench = json.loads(res.stdout)["provenance"]["benchmark"]
    assert bench["simulator_version"] == SIMULATOR_VERSION and bench["seed"] == ev.BENCHMARK_SEED


def _short(tmp_path: Path) -> Path:
    from needlefuse.data import InsertionProtocol, simulate_log

    p = tmp_path / "short.h5"
    write_log(simulate_log("gelatin-160", n_trials=2, seed=4,
                           protocol=InsertionProtocol(final_depth_m=0.03, rest_before_s=0.1,
                                                      rest_after_s=0.1)), p)
    return p


# item 7: test_app.py::test_cli_start_up_imports_nothing_heavy (structural), benchmarks/bench_cli_startup.py


# item 8 -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("command", "expected"),
    [
        ("simulate", ["OUT_DIR"]),
        ("check", ["LOG"]),
        ("evaluate", ["[LOG]...", "LIST", "needlefuse docs evaluation", "--no-timing"]),
        ("estimate", ["LOG", "FILE", "VARIANT"]),
        ("plot", ["OUT_DIR", "LIST"]),
        ("identify", ["needlefuse docs evaluation"]),
    ],
)
def test_help_metavars_and_no_bool_types(runner, command, expected):
    res = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    for word in expected:
        assert word in res.stdout, (command, word)
    assert "<bool>" not in res.stdout and "BOOLEAN" not in res.stdout
    assert "(evaluation.md)" not in res.stdout


def test_evaluation_doc_exists_where_the_help_points():
    root = Path(__file__).resolve().parents[2]
    text = (root / "docs" / "evaluation.md").read_text()
    for word in ("coverage_1sigma", "rmse_mm", "t-test", "provenance", "identification"):
        assert word in text


# item 10 ------------------------------------------------------------------------------------------


def test_table_three_shows_its_unit(short_log):
    from needlefuse.cli._render import evaluation_tables
    from needlefuse.cli.evaluation import evaluate_logs

    (t3, *_rest) = evaluation_tables(evaluate_logs([short_log], ["model3"]))
    assert "mm" in str(t3.title) and "mm" in str(t3.caption)


def test_version_attribute_and_completion_in_help(runner):
    import needlefuse

    assert isinstance(needlefuse.__version__, str) and needlefuse.__version__[0].isdigit()
    res = runner.invoke(app, ["--help"], env={"COLUMNS": "200"})
    assert "--install-completion" in res.stdout and "--show-completion" in res.stdout
    assert runner.invoke(app, ["--version"]).stdout.strip() == f"needlefuse {needlefuse.__version__}"


# item 11 ------------------------------------------------------------------------------------------


def test_printing_a_log_is_a_short_summary(short_log_path):
    log = read_log(short_log_path)
    text = str(log)
    lines = text.splitlines()
    assert len(lines) == 1 + len(log.trials)
    assert str(short_log_path) in lines[0] and "format 1.0" in lines[0] and "2 trials" in lines[0]
    t1 = log.trials["t1"]
    assert f"{len(t1.ft)} force/torque samples" in lines[1] and "ultrasound detections" in lines[1]
    assert "array(" not in repr(log) and len(repr(log)) < 1000
    assert repr(t1).startswith("<Trial t1 ")


def test_results_file_groups_sort_and_datasets_are_checksummed(runner, short_log_path, tmp_path):
    out = tmp_path / "res.h5"
    res = runner.invoke(app, ["estimate", str(short_log_path), "-m", "kf", "--out", str(out)])
    assert res.exit_code == 0, res.stderr
    with h5py.File(out, "r") as f:
        names = list(f["trials"])
        assert names == ["trial-000", "trial-001"]
        assert [f["trials"][n].attrs["trial"] for n in names] == ["t1", "t2"]
        for ds_name in ("time_s", "tip_m", "tip_sigma_m", "params", "final_shape/deflection_m"):
            ds = f["trials/trial-000"][ds_name]
            assert ds.compression == "gzip" and ds.fletcher32 and ds.chunks is not None, ds_name


# issue 9: spikes reach the user as warnings -------------------------------------------------


@pytest.fixture
def spiked(short_log_path, tmp_path) -> Path:
    """The short log with one 1000 N / -1000 N·m glitch row in trial t1."""
    p = _copy(short_log_path, tmp_path / "spiked.h5")
    with h5py.File(p, "r+") as f:
        w = f["trials/t1/ft/wrench"][...]
        k = int(np.flatnonzero(np.isfinite(w).all(axis=1))[len(w) // 2])
        w[k, 1], w[k, 3] = 1000.0, -1000.0
        f["trials/t1/ft/wrench"][...] = w
    return p


def test_check_warns_about_an_implausible_sample(runner, spiked):
    res = runner.invoke(app, ["check", str(spiked)])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines and all(ln.startswith("warning: ") for ln in lines)
    assert any("spiked.h5" in ln and "/trials/t1/ft" in ln for ln in lines), res.stderr


def test_evaluate_warns_about_a_sample_the_filter_did_not_use(runner, spiked, short_log_path):
    res = runner.invoke(app, ["evaluate", str(spiked), "--models", "model3,kf,kf-us", "--json"])
    assert res.exit_code == 0, res.stderr
    warnings = json.loads(res.stdout)["warnings"]
    for model in ("kf", "kf-us"):
        expected = f"{spiked}: /trials/t1: {model}: 1 F/T sample beyond the plausibility bound"
        assert any(w.startswith(expected) for w in warnings), warnings
        assert any(ln == f"warning: {w}" for w in warnings for ln in res.stderr.splitlines())
    # a clean log gives no such warning
    clean = runner.invoke(app, ["evaluate", str(short_log_path), "--models", "kf,kf-us", "--json"])
    assert not [w for w in json.loads(clean.stdout)["warnings"] if "F/T sample" in w]


def test_json_report_never_holds_nan_or_infinity():
    """issue 9: an extreme log can make a metric non-finite: JSON gets null and a warning."""
    from needlefuse.cli._app import _finite_json

    doc, where = _finite_json({"a": [1.0, float("nan")], "b": {"c": float("inf")}, "d": "x"})
    assert doc == {"a": [1.0, None], "b": {"c": None}, "d": "x"}
    assert where == ["/a/1", "/b/c"]
    assert json.loads(json.dumps(doc, allow_nan=False)) == doc


def test_evaluate_json_with_a_non_finite_metric_is_valid_json(runner, short_log_path, monkeypatch):
    import needlefuse.cli.evaluation._evaluation as ev

    real = ev._metrics

    def overflowing(errors):
        out = real(errors)
        out["max_abs_mm"] = float("inf")  # as an overflowed 1e300 m estimate would give
        return out

    monkeypatch.setattr(ev, "_metrics", overflowing)
    res = runner.invoke(app, ["evaluate", str(short_log_path), "--models", "model3", "--json"])
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert doc["results"][0]["max_abs_mm"] is None
    assert any("non-finite" in w for w in doc["warnings"])
    assert "non-finite" in res.stderr
