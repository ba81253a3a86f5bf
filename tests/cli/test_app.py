"""The command line: thin commands, exit codes, one-line errors, untouched inputs."""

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


@pytest.fixture(scope="module")
def good_log(short_log_path) -> Path:
    return short_log_path


@pytest.fixture
def runner():
    return CliRunner()


def _digest(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _copy(src: Path, dst: Path) -> Path:
    dst.write_bytes(src.read_bytes())
    return dst


def test_help_documents_exit_codes(runner):
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    text = " ".join(res.output.split())  # the help wraps
    for code in ("0 success", "1 internal error", "2 usage error", "3 bad input data",
                 "4 cannot write output"):
        assert code in text


def test_version(runner):
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.stdout.startswith("needlefuse ")


def test_check_valid_log(runner, good_log):
    res = runner.invoke(app, ["check", str(good_log)])
    assert res.exit_code == 0, res.output
    assert "ok:" in res.stdout and "2 trials" in res.stdout


def test_evaluate_json_report(runner, good_log):
    res = runner.invoke(app, ["evaluate", str(good_log), "--json"])
    assert res.exit_code == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["report"] == "needlefuse-evaluation" and report["version"] == 1
    models = [r["model"] for r in report["results"]]
    assert models == ["model1", "model2", "model3"]
    for r in report["results"]:
        assert r["tissue"] == "gelatin-160" and r["n_trials"] == 2
        assert 0 < r["mae_mm"] <= r["rmse_mm"] <= r["max_abs_mm"]
        assert "coverage_1sigma" not in r
    assert set(report["timing"]) == set(models)
    assert all(t["us_per_sample"] > 0 for t in report["timing"].values())


def test_evaluate_human_table(runner, good_log):
    res = runner.invoke(app, ["evaluate", str(good_log), "--models", "model3"])
    assert res.exit_code == 0, res.stderr
    assert "Table III" in res.stdout and "model3" in res.stdout and "gelatin-160" in res.stdout


def test_evaluate_unknown_model_is_a_usage_error(runner, good_log):
    res = runner.invoke(app, ["evaluate", str(good_log), "--models", "model9"])
    assert res.exit_code == 2
    assert "model9" in res.stderr


def _malformed(tmp_path: Path, good: Path):
    """Logs the spec says a reader must reject, each with the object it breaks."""
    cases = {}

    def mutate(name, fn):
        p = _copy(good, tmp_path / f"{name}.h5")
        with h5py.File(p, "r+") as f:
            fn(f)
        cases[name] = p

    mutate("no-format", lambda f: f.attrs.__delitem__("format"))
    mutate("version-2", lambda f: f.attrs.__setitem__("format_version", "2.0"))
    mutate("no-needle", lambda f: f.__delitem__("needle"))
    mutate("bad-length", lambda f: f["needle"].attrs.__setitem__("length_m", -1.0))

    def backwards(f):
        t = f["trials/t1/ft/time_s"][...]
        t[10] = t[9]
        f["trials/t1/ft/time_s"][...] = t

    mutate("time-not-increasing", backwards)

    def partly_nan(f):
        w = f["trials/t2/ft/wrench"][...]
        w[7, 1] = np.nan
        f["trials/t2/ft/wrench"][...] = w

    mutate("partly-nan-wrench", partly_nan)

    def deep(f):
        d = f["trials/t1/ft/depth_m"][...]
        d[-1] = 0.5
        f["trials/t1/ft/depth_m"][...] = d

    mutate("depth-beyond-L", deep)
    mutate("wrong-unit", lambda f: f["trials/t1/ft/depth_m"].attrs.__setitem__("unit", "mm"))
    text = tmp_path / "notes.h5"
    text.write_text("this is not HDF5\n")
    cases["not-hdf5"] = text
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    cases["empty"] = empty
    trunc = tmp_path / "truncated.h5"
    data = good.read_bytes()
    trunc.write_bytes(data[: len(data) // 2])
    cases["truncated"] = trunc
    return cases


@pytest.mark.parametrize("command", ["check", "evaluate"])
def test_bad_logs_exit_3_with_one_line_naming_the_file(runner, good_log, tmp_path, command):
    for name, path in _malformed(tmp_path, good_log).items():
        before = _digest(path)
        res = runner.invoke(app, [command, str(path)])
        assert res.exit_code == 3, (name, res.output)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1, (name, res.stderr)
        assert path.name in lines[0], (name, lines[0])
        assert "Traceback" not in res.output
        assert res.stdout == ""
        assert _digest(path) == before, name


def test_check_reports_each_bad_file_and_exits_3(runner, good_log, tmp_path):
    cases = _malformed(tmp_path, good_log)
    paths = [str(good_log)] + [str(p) for p in cases.values()]
    res = runner.invoke(app, ["check", *paths])
    assert res.exit_code == 3
    assert len([ln for ln in res.stderr.splitlines() if ln.startswith("invalid:")]) == len(cases)
    assert "ok:" in res.stdout


def test_missing_file(runner, tmp_path):
    res = runner.invoke(app, ["evaluate", str(tmp_path / "nope.h5")])
    assert res.exit_code == 3 and "nope.h5" in res.stderr


def test_dropped_wrench_rows_are_accepted(runner, good_log, tmp_path):
    p = _copy(good_log, tmp_path / "dropped.h5")
    with h5py.File(p, "r+") as f:
        w = f["trials/t1/ft/wrench"][...]
        w[100:140] = np.nan
        f["trials/t1/ft/wrench"][...] = w
    assert runner.invoke(app, ["check", str(p)]).exit_code == 0
    res = runner.invoke(app, ["evaluate", str(p), "--json"])
    assert res.exit_code == 0, res.stderr


def test_simulate_writes_one_log_per_tissue_and_refuses_to_overwrite(runner, tmp_path):
    out = tmp_path / "sim"
    args = ["simulate", str(out), "--trials", "1", "--tissue", "gelatin-194", "--final-depth-mm", "40"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    log = read_log(out / "gelatin-194.h5")
    assert list(log.trials) == ["t1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "--force" in res.stderr
    assert runner.invoke(app, args + ["--force"]).exit_code == 0
    res = runner.invoke(app, ["simulate", str(out), "--tissue", "jelly"])
    assert res.exit_code == 2 and "jelly" in res.stderr


def test_no_reference_means_nothing_to_evaluate(runner, tmp_path, simulated_log):
    log = simulated_log("gelatin-160", 1, 1, sensors=SensorModel(include_reference=False))
    p = tmp_path / "noref.h5"
    write_log(log, p)
    res = runner.invoke(app, ["evaluate", str(p)])
    assert res.exit_code == 3 and "reference" in res.stderr


@pytest.mark.slow
def test_real_subprocess_console_script(good_log, tmp_path):
    """One real process: the installed entry point, exit code and streams."""
    exe = Path(sys.executable).with_name("needlefuse")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "needlefuse.cli"]
    ok = subprocess.run(cmd + ["evaluate", str(good_log), "--json"], capture_output=True, text=True,
                        timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["results"]
    bad = tmp_path / "bad.h5"
    bad.write_text("nope")
    res = subprocess.run(cmd + ["check", str(bad)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 3
    assert res.stdout == "" and "bad.h5" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.slow
def test_quick_start_main_job_evaluates_the_builtin_benchmark(runner, tmp_path, monkeypatch):
    """`needlefuse evaluate` with no log: the built-in benchmark, simulated once, then cached."""
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "cache"))
    res = runner.invoke(app, ["evaluate"])
    assert res.exit_code == 0, res.stderr
    assert "simulating the built-in benchmark" in res.stderr
    for tissue in ("gelatin-160", "gelatin-194", "porcine-loin"):
        assert tissue in res.stdout
    assert "Table III" in res.stdout and "Table II" in res.stdout
    cached = sorted(p.name for p in (tmp_path / "cache").rglob("*.h5"))
    assert cached == ["gelatin-160.h5", "gelatin-194.h5", "porcine-loin.h5"]
    again = runner.invoke(app, ["evaluate", "--json"])
    assert again.exit_code == 0 and "simulating" not in again.stderr
    rep = json.loads(again.stdout)
    assert {r["n_trials"] for r in rep["results"]} == {6}


def test_internal_error_is_one_line_and_exit_1(good_log, monkeypatch, capsys):
    import needlefuse.cli._app as app_mod
    import needlefuse.cli.evaluation as ev

    def boom(*a, **k):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(ev, "evaluate_logs", boom)
    monkeypatch.setattr(sys, "argv", ["needlefuse", "evaluate", str(good_log)])
    with pytest.raises(SystemExit) as exc:
        app_mod.main()
    assert exc.value.code == 1
    err = capsys.readouterr().err
    assert "internal error: RuntimeError: simulated bug" in err and "Traceback" not in err
    monkeypatch.setattr(sys, "argv", ["needlefuse", "--debug", "evaluate", str(good_log)])
    with pytest.raises(RuntimeError, match="simulated bug"):
        app_mod.main()


def _python_prints_ok(code: str) -> None:
    """Run ``code`` in a fresh interpreter; it must exit 0 and print ``ok``."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_cli_start_up_imports_nothing_heavy():
    """Issue 8: ``needlefuse --help`` stays fast: the app module loads no numerics."""
    _python_prints_ok(
        "import sys, needlefuse.cli._app; "
        "heavy = sorted(m for m in ('numba', 'scipy.stats', 'scipy', 'matplotlib', 'h5py', 'numpy', "
        "'needlefuse.model', 'needlefuse.data', 'needlefuse.fusion', 'needlefuse.cli.evaluation') "
        "if m in sys.modules); assert not heavy, heavy; print('ok')"
    )


def test_evaluation_library_imports_without_typer_or_rich():
    code = (
        "import sys, needlefuse.cli, needlefuse.cli.evaluation; "
        "heavy = sorted(m for m in sys.modules if m.split('.')[0] in ('typer', 'rich', 'click')); "
        "assert not heavy, heavy; "
        "assert 'needlefuse.cli._app' not in sys.modules; print('ok')"
    )
    _python_prints_ok(code)
    import needlefuse.cli

    assert needlefuse.cli.app is app  # loaded on first access


def test_simulate_depth_beyond_the_needle_is_a_usage_error(runner, tmp_path):
    res = runner.invoke(app, ["simulate", str(tmp_path / "out"), "--final-depth-mm", "500"])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "500" in lines[0]
    assert not (tmp_path / "out").exists()


def test_simulate_depth_beyond_the_needle_real_process(tmp_path):
    exe = Path(sys.executable).with_name("needlefuse")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "needlefuse.cli"]
    res = subprocess.run(cmd + ["simulate", str(tmp_path / "out"), "--final-depth-mm", "500"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert res.stdout == "" and len(res.stderr.strip().splitlines()) == 1, res.stderr


@pytest.mark.parametrize(
    ("error", "code"),
    [("ParameterError", 2), ("DataError", 3), ("NeedlefuseError", 3), ("UnidentifiableError", 3)],
)
def test_library_errors_map_to_exit_codes(good_log, runner, monkeypatch, error, code):
    import needlefuse.cli.evaluation as ev
    import needlefuse.model as model

    def fail(*a, **k):
        raise getattr(model, error)("bad thing\nsecond line")

    monkeypatch.setattr(ev, "evaluate_logs", fail)
    res = runner.invoke(app, ["evaluate", str(good_log)])
    assert res.exit_code == code
    # one line: the message's newline is escaped (a name in it cannot forge a second line)
    assert res.stderr == "error: bad thing\\nsecond line\n"


def test_log_format_error_in_a_worker_is_exit_3(good_log, runner, tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    res = runner.invoke(app, ["evaluate", str(good_log), str(bad), "--jobs", "2"])
    assert res.exit_code == 3
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.h5" in lines[0]


def test_evaluate_with_jobs_sends_paths_to_workers(good_log, monkeypatch):
    """The worker function receives the path, not a pickled log."""
    from concurrent.futures import ProcessPoolExecutor

    import needlefuse.cli.evaluation._evaluation as ev

    sent = []
    real_submit = ProcessPoolExecutor.submit

    def spy(self, fn, *args, **kwargs):
        sent.append(args[0])
        return real_submit(self, fn, *args, **kwargs)

    monkeypatch.setattr(ProcessPoolExecutor, "submit", spy)
    report = ev.evaluate_logs([good_log, str(good_log)], ["model2"], jobs=2)
    assert sent == [good_log, str(good_log)]
    assert report.files == [str(good_log)] * 2
    # the same log twice: its trials count once (issue 22: duplicates never inflate n)
    assert report.results[0]["n_trials"] == 2 and report.duplicates == 2
