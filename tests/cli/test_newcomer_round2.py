"""Issue 22 (a newcomer's first hour, round 2) and two items of issue 20: instant usage errors,
reports that do not mislead, every read error of an input exit 3."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.cli._render import evaluation_tables, p_text
from needlefuse.cli.evaluation import evaluate_logs
from needlefuse.data import InsertionProtocol, read_log, write_log
from needlefuse.fusion import VARIANT_CONFIGS, config_to_toml


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def _one_error_line(res) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in res.stderr
    return lines[0]


def _json(res) -> dict:
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


# -- fast everywhere: a usage error never loads the numerical layers ----------------------------

_HEAVY = ("numpy", "scipy", "numba", "h5py", "matplotlib")

_PROBE = """
import sys
from needlefuse.cli._app import app
try:
    app(sys.argv[1:], prog_name="needlefuse")
except SystemExit as done:
    code = done.code
heavy = [m for m in {heavy!r} if m in sys.modules]
print(code, ",".join(heavy) or "-")
"""


@pytest.mark.parametrize("args", [
    ["evaluate", "--models", "model4"],
    ["evaluate", "--depths", "x,1"],
    ["estimate", "nothere.h5", "--model", "kf-usx", "--out", "r.h5"],
    ["plot", "--models", "model4", "--out", "figs"],
    ["tune", "nothere.h5", "--variant", "kf-x", "--out", "t.toml"],
    ["tune", "nothere.h5", "--variant", "kf", "--out", "t.txt"],
    ["identify", "--max-order", "99"],
])
def test_a_usage_error_loads_no_numerical_library(tmp_path, args):
    # the wall time is the benchmark's (benchmarks/bench_cli_startup.py); this is its cause:
    # numpy, scipy, numba, h5py and matplotlib stay unimported on the way to exit 2
    proc = subprocess.run([sys.executable, "-c", _PROBE.format(heavy=_HEAVY), *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    code, heavy = proc.stdout.split()
    assert code == "2", proc.stderr
    assert heavy == "-", f"imported {heavy} before refusing {args}"
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("args", [
    ["evaluate", "--models", "model4"], ["evaluate", "-m", "model1,model4"], ["evaluate", "--models=model4"],
    ["evaluate", "-mmodel4"], ["evaluate", "-m", "model1", "-m", "kf-x"], ["--debug", "evaluate", "-m", "x"],
    ["evaluate", "nothere.h5", "--json", "--models", "model4"],
    ["estimate", "nothere.h5", "--model", "kf-usx", "--out", "r.h5"], ["estimate", "-m", "kf-usx"],
    ["plot", "--models", "model4", "--out", "figs"],
])
def test_an_unknown_variant_is_refused_before_typer_converts_options(tmp_path, args):
    # typer converts every option with pydantic (~0.2 s to import): a wrong variant name is
    # refused from the raw arguments first, however the option is spelled
    probe = _PROBE.format(heavy=_HEAVY + ("pydantic",))
    proc = subprocess.run([sys.executable, "-c", probe, *args], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    code, heavy = proc.stdout.split()
    assert (code, heavy) == ("2", "-"), proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("error: unknown model ") and "known: model1, model2" in line, line


@pytest.mark.parametrize(("args", "fragment"), [
    (["evaluate", "--models"], "--models"),  # no value: the full parse says it
    (["evaluate", "--modelz", "kf"], "--modelz"),
    (["estimate", "nothere.h5", "--out", "r.h5"], "--model"),  # missing: not an unknown name
])
def test_a_malformed_command_line_is_still_the_full_parse_s_one_line(runner, args, fragment):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    line = _one_error_line(res)
    assert fragment in line and "unknown model" not in line, line


def test_check_of_a_missing_file_says_so_before_the_data_layer_loads(tmp_path):
    """`check nothere.h5` is the newcomer's first typo: exit 3, the same line as read_log's, at once."""
    proc = subprocess.run([sys.executable, "-c", _PROBE.format(heavy=_HEAVY), "check", "nothere.h5"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    code, heavy = proc.stdout.split()
    assert code == "3", proc.stderr
    assert heavy == "-", f"imported {heavy} before saying the file is missing"
    assert proc.stderr == "invalid: nothere.h5: no such file\n"
    # several missing files: each named, in order, exit 3
    done = subprocess.run([sys.executable, "-m", "needlefuse.cli", "check", "a.h5", "b.h5"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 3
    assert done.stderr.splitlines() == ["invalid: a.h5: no such file", "invalid: b.h5: no such file"]


def test_the_light_lists_of_names_match_the_real_ones():
    from needlefuse.cli import _app
    from needlefuse.cli.evaluation import VARIANTS
    from needlefuse.cli.evaluation._names import VARIANT_NAMES
    from needlefuse.cli.evaluation._tune import OBJECTIVES, TUNABLE

    assert VARIANT_NAMES == tuple(VARIANTS)
    assert _app._TUNABLE == tuple(TUNABLE) and _app._OBJECTIVES == tuple(OBJECTIVES)


def test_the_version_is_read_on_first_access():
    code = "import sys, needlefuse; a = 'importlib.metadata' in sys.modules; v = needlefuse.__version__; " \
           "print(a, 'importlib.metadata' in sys.modules, v)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    before, after, version = proc.stdout.split()
    assert (before, after) == ("False", "True") and version not in ("", "unknown"), proc.stdout


# -- the --dpi error names the option ------------------------------------------------------------


def test_dpi_error_names_the_option(runner, tmp_path):
    res = runner.invoke(app, ["plot", "--out", str(tmp_path / "f"), "--dpi", "5"])
    assert res.exit_code == 2
    assert _one_error_line(res).startswith("error: --dpi: dpi must be within 50-1200, got 5")


# -- t-tests at the paper's fractions of each tissue's final depth ----------------------------


def test_default_ttest_depths_are_fractions_of_the_final_depth(runner, short_log_path):
    # the short log is inserted to 50 mm (tests/conftest.py): the paper's 1/4, 1/2, 3/4 and 1
    # of it are 12.5, 25, 37.5 and 50 mm, all reached: no "outside every trial" warning
    assert InsertionProtocol(final_depth_m=0.05).final_depth_m == 0.05
    rep = _json(runner.invoke(app, ["evaluate", str(short_log_path), "-m", "model3", "--json"]))
    rows = rep["ttests"]
    assert [r["depth_mm"] for r in rows] == pytest.approx([12.5, 25.0, 37.5, 50.0], abs=1e-9)
    assert [r["depth_fraction"] for r in rows] == [0.25, 0.5, 0.75, 1.0]
    assert all(r["final_depth_mm"] == 50.0 and r["n_trials"] == 2 for r in rows)
    assert not [w for w in rep["warnings"] if "t-test depth" in w]


def test_default_depths_match_the_same_depths_given_explicitly(runner, short_log_path):
    base = ["evaluate", str(short_log_path), "-m", "model1,model3", "--json", "--no-timing"]
    default = _json(runner.invoke(app, base))["ttests"]
    explicit = _json(runner.invoke(app, base + ["--depths", "12.5,25,37.5,50"]))["ttests"]
    strip = [{k: v for k, v in r.items() if k not in ("depth_fraction", "final_depth_mm")} for r in default]
    assert strip == explicit


def test_explicit_depths_keep_the_paper_s_millimetres(runner, short_log_path):
    rep = _json(runner.invoke(app, ["evaluate", str(short_log_path), "-m", "model3", "--json",
                                    "--depths", "34.5,69,103.5,138"]))
    assert [r["depth_mm"] for r in rep["ttests"]] == [34.5, 69.0, 103.5, 138.0]
    assert not any("depth_fraction" in r for r in rep["ttests"])


def test_table_two_says_its_depths_are_fractions(short_log):
    report = evaluate_logs([short_log], ["model3"])
    text = _render_text(evaluation_tables(report))
    assert "1/4 × final" in text and "50.0 mm" in text
    assert "common final depth" in text


def _render_text(tables) -> str:
    from rich.console import Console

    console = Console(width=200, record=True, file=open(os.devnull, "w"))
    for t in tables:
        console.print(t)
    return console.export_text()


# -- p-values: the decision is visible ---------------------------------------------------------


@pytest.mark.parametrize("p, shown", [(0.0497, "0.0497"), (0.0526, "0.053"), (0.04999996, "0.04999996"),
                                      (0.0504, "0.0504"), (0.5, "0.500"), (3e-7, "3.0e-07")])
def test_p_value_shows_its_side_of_five_percent(p, shown):
    assert p_text(p) == shown
    assert (float(shown) < 0.05) == (p < 0.05)


def test_table_two_prints_the_decisive_digit(short_log, monkeypatch):
    # two rows whose p-values straddle 0.05 closely (the 0.0497 vs 0.0525): the bracket
    # must show the side (0.05 next to both was the bug)
    report = evaluate_logs([short_log], ["model3"], depths_mm=[20.0, 40.0])
    report.ttests[0].update(p_value=0.0497, reject=True)
    report.ttests[1].update(p_value=0.0526, reject=False)
    text = _render_text(evaluation_tables(report))
    assert "r (0.0497)" in text and "· (0.053)" in text


# -- duplicate trials are counted once -------------------------------------------------------


def _renamed_copy(src: Path, dst: Path, nudge: float = 0.0) -> Path:
    """``src`` with other trial names and, with ``nudge``, every wrench value scaled by 1 + nudge
    (what a text round trip of the samples does)."""
    log = read_log(src)
    write_log(log, dst)
    with h5py.File(dst, "r+") as f:
        for name in list(f["trials"]):
            f.move(f"trials/{name}", f"trials/copy-{name}")
        if nudge:
            for name in f["trials"]:
                w = f[f"trials/{name}/ft/wrench"]
                w[...] = w[...] * (1.0 + nudge)
    return dst


def test_the_same_log_twice_counts_its_trials_once(runner, short_log_path):
    one = _json(runner.invoke(app, ["evaluate", str(short_log_path), "-m", "model3", "--json",
                                    "--no-timing", "--depths", "20,40"]))
    twice = _json(runner.invoke(app, ["evaluate", str(short_log_path), str(short_log_path), "-m",
                                      "model3", "--json", "--no-timing", "--depths", "20,40"]))
    assert twice["results"] == one["results"] and twice["ttests"] == one["ttests"]
    dup = [w for w in twice["warnings"] if "the same data as" in w]
    assert len(dup) == 2 and all("counted once" in w for w in dup)


def test_a_re_import_with_other_names_counts_once_and_a_t_test_uses_the_true_n(
        runner, short_log_path, tmp_path):
    copy = _renamed_copy(short_log_path, tmp_path / "reimport.h5", nudge=1e-10)
    rep = _json(runner.invoke(app, ["evaluate", str(short_log_path), str(copy), "-m", "model3",
                                    "--json", "--depths", "30"]))
    assert rep["results"][0]["n_trials"] == 2
    (tt,) = rep["ttests"]
    assert tt["n_trials"] == 2
    # the p-value from the two distinct trials, by scipy directly
    report = evaluate_logs([short_log_path], ["model3"], depths_mm=[30.0])
    assert tt["p_value"] == pytest.approx(report.ttests[0]["p_value"], rel=1e-12)
    assert sum("the same data as" in w and "reimport.h5" in w for w in rep["warnings"]) == 2


def test_different_trials_are_not_duplicates(runner, short_log_path, tmp_path):
    # a 1e-3 change of the wrench (sensor-noise size) is other data: all four trials count
    other = _renamed_copy(short_log_path, tmp_path / "other.h5", nudge=1e-3)
    rep = _json(runner.invoke(app, ["evaluate", str(short_log_path), str(other), "-m", "model3",
                                    "--json", "--depths", "30"]))
    assert rep["results"][0]["n_trials"] == 4
    assert not [w for w in rep["warnings"] if "the same data" in w]


def test_duplicates_are_found_with_parallel_workers(short_log_path):
    report = evaluate_logs([short_log_path, short_log_path], ["model3"], depths_mm=[30.0], jobs=2)
    assert report.results[0]["n_trials"] == 2 and report.duplicates == 2


def test_same_data_against_a_hand_built_case():
    from needlefuse.cli.evaluation._evaluation import same_data

    a = np.array([[0.0, 0.1, 1.0], [0.001, 0.1, np.nan], [2.0, 2.0, 2.0]])
    assert same_data(a, a.copy())
    assert same_data(a, a * (1 + 1e-8))  # below 1e-6 of each channel's range
    b = a.copy()
    b[0, 2] += 1e-5 * 2.0  # 1e-5 of that channel's range: other data
    assert not same_data(a, b)
    assert not same_data(a, a[:2])


# -- kf's sigma: the default is a bound until tuned ---------------------------------------------


def test_sigma_is_flagged_default_bound_then_tuned(runner, short_log_path, tmp_path):
    args = ["evaluate", str(short_log_path), "-m", "model3,kf", "--json", "--depths", "30"]
    rows = {r["model"]: r for r in _json(runner.invoke(app, args))["results"]}
    assert rows["kf"]["sigma"] == "default bound" and "sigma" not in rows["model3"]
    # the bound is wide: on these trials kf's 1-sigma band covers nearly every sample
    assert rows["kf"]["coverage_1sigma"] > 0.9
    cfg = tmp_path / "kf.toml"
    cfg.write_text(config_to_toml(VARIANT_CONFIGS["kf"], "kf"), encoding="utf-8")
    rows = {r["model"]: r for r in _json(runner.invoke(app, args + ["--config", str(cfg)]))["results"]}
    assert rows["kf"]["sigma"] == "tuned"


def test_table_three_footnotes_the_default_sigma(short_log):
    report = evaluate_logs([short_log], ["kf", "kf-us"], depths_mm=())
    rows = {r["model"]: r for r in report.results}
    assert (rows["kf"]["sigma"], rows["kf-us"]["sigma"]) == ("default bound", "default")
    text = _render_text(evaluation_tables(report))
    assert "conservative bound" in text and "needlefuse tune" in text
    cov = {r["model"]: f"{r['coverage_1sigma']:.2f}" for r in report.results}
    assert f"{cov['kf']}*" in text and f"{cov['kf-us']}*" not in text  # only kf's is starred


# -- every read error of an input is exit 3 -------------------------------------------------------


@pytest.mark.skipif(not os.path.exists("/proc/self/mem"), reason="needs /proc/self/mem (Linux)")
@pytest.mark.parametrize("command", [["evaluate", "-m", "model1"], ["identify"]])
def test_a_link_to_proc_self_mem_is_exit_3_naming_it(runner, tmp_path, command):
    link = tmp_path / "log.h5"
    link.symlink_to("/proc/self/mem")
    res = runner.invoke(app, [*command, str(link)])
    assert res.exit_code == 3, res.output
    assert str(link) in _one_error_line(res)


def test_a_file_that_fails_while_hashed_is_exit_3(runner, short_log_path, monkeypatch):
    # the SHA-256 of the provenance reads the whole file: an I/O error there is bad input too
    import builtins

    real_open = builtins.open

    def failing(path, *a, **k):
        if os.fspath(path) == os.fspath(short_log_path) and a and a[0] == "rb":
            raise OSError(5, "Input/output error")
        return real_open(path, *a, **k)

    monkeypatch.setattr(builtins, "open", failing)
    res = runner.invoke(app, ["evaluate", str(short_log_path), "-m", "model1"])
    assert res.exit_code == 3, res.output
    line = _one_error_line(res)
    assert str(short_log_path) in line and "Input/output error" in line


# -- evaluate --cv says its figures are held-out --------------------------------------------------


@pytest.mark.slow
def test_cv_says_held_out_in_table_and_json(runner, short_log_path):
    base = ["evaluate", str(short_log_path), "-m", "model3,kf", "--cv", "--cv-evaluations", "2",
            "--depths", "30"]
    rep = _json(runner.invoke(app, base + ["--json"]))
    assert rep["held_out"] == {"scheme": "leave-one-trial-out per tissue", "variants": ["kf"]}
    rows = {r["model"]: r for r in rep["results"]}
    assert rows["kf"]["held_out"] is True and "held_out" not in rows["model3"]
    assert rows["kf"]["sigma"] == "tuned"
    res = runner.invoke(app, base)
    assert res.exit_code == 0 and "(held-out: leave-one-trial-out)" in " ".join(res.stdout.split())



# -- the docs ship with the package: needlefuse docs [TOPIC] ------------------------------------

_ROOT = Path(__file__).resolve().parents[2]


def test_docs_lists_every_page_and_prints_one(runner):
    res = runner.invoke(app, ["docs"])
    assert res.exit_code == 0, res.output
    listed = [ln.split()[0] for ln in res.stdout.splitlines()
              if ln.strip() and not ln.startswith("needlefuse")]
    assert listed == sorted(p.stem for p in (_ROOT / "docs").glob("*.md"))
    for topic in ("stream", "stream.md", "docs/stream.md"):
        res = runner.invoke(app, ["docs", topic])
        assert res.exit_code == 0 and res.stdout == (_ROOT / "docs" / "stream.md").read_text(encoding="utf-8")


def test_docs_unknown_topic_is_one_line_exit_2(runner):
    res = runner.invoke(app, ["docs", "streaming"])
    assert res.exit_code == 2
    line = _one_error_line(res)
    assert "'streaming'" in line and "stream" in line and "import" in line


@pytest.mark.parametrize("command, topic", [("stream", "stream"), ("import", "import"),
                                            ("evaluate", "evaluation"), ("tune", "tuning")])
def test_help_points_at_a_page_the_user_has(runner, command, topic):
    res = runner.invoke(app, [command, "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert f"needlefuse docs {topic}" in " ".join(res.stdout.split())
    assert runner.invoke(app, ["docs", topic]).exit_code == 0


@pytest.mark.slow
def test_docs_ship_in_the_wheel_and_print_from_the_installed_package(tmp_path):
    pytest.importorskip("setuptools")
    pytest.importorskip("wheel")
    import shutil
    import zipfile

    src = tmp_path / "src"
    shutil.copytree(_ROOT, src, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__"))
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps",
                           "--no-build-isolation", "-w", str(tmp_path / "whl"), "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    (wheel,) = (tmp_path / "whl").glob("needlefuse-*.whl")
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    pages = sorted(p.name for p in (_ROOT / "docs").glob("*.md"))
    assert sorted(p.name for p in (site / "needlefuse" / "docs").glob("*.md")) == pages
    assert (site / "needlefuse" / "docs" / "figures" / "fusion-flip-recovery.png").is_file()
    # the installed package (not the source tree) answers: -P and PYTHONPATH = the unpacked wheel
    env = {**os.environ, "PYTHONPATH": str(site)}
    probe = "from needlefuse.cli._docs import docs_folder; print(docs_folder())"
    where = subprocess.run([sys.executable, "-P", "-c", probe], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=120)
    assert str(site) in where.stdout, where.stdout + where.stderr
    shown = subprocess.run([sys.executable, "-P", "-m", "needlefuse.cli", "docs", "import"], cwd=tmp_path,
                           env=env, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0, shown.stderr
    assert shown.stdout == (_ROOT / "docs" / "import.md").read_text(encoding="utf-8")


# -- the test tiers: the README's command is the quick tier, CI runs every tier -----------------


def test_the_default_run_leaves_out_the_slow_tier_and_ci_runs_both():
    import shlex
    import tomllib

    ini = tomllib.loads((_ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    addopts = shlex.split(ini["addopts"])
    assert addopts[addopts.index("-m") + 1] == "not slow"
    assert any(m.startswith("slow:") for m in ini["markers"])
    readme = (_ROOT / "README.md").read_text()
    quick = readme.split("## Quick start", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    commands = [ln for ln in quick.strip().splitlines() if ln.strip()]
    assert len(commands) == 2 and commands[1] == 'pip install ".[test]" && python -m pytest'
    assert "python -m pytest -m slow" in readme
    ci = (_ROOT / ".ci" / "run").read_text()
    default_at = ci.index(commands[1])  # verbatim
    assert ci.index("python -m pytest -m slow") > default_at


# -- docs/cli.md documents every option; README and stream.md agree on Ctrl-C -------------------


def test_cli_md_documents_every_option_of_every_command():
    import re

    import typer

    doc = (_ROOT / "docs" / "cli.md").read_text(encoding="utf-8")
    # each option as a whole word (not a prefix of a longer one: --template-gap vs --template-gap-mm)
    written = set(re.findall(r"(?<![\w-])(--[a-z0-9][a-z0-9-]*)(?![\w-])", doc))
    group = typer.main.get_command(app)
    missing = [f"{name} {opt}" for name, command in group.commands.items() for p in command.params
               for opt in [*getattr(p, "opts", []), *getattr(p, "secondary_opts", [])]
               if opt.startswith("--") and opt not in written and opt != "--help"]
    assert not missing, missing


def test_readme_says_stream_ends_on_ctrl_c_with_exit_0_as_stream_md_does():
    readme = " ".join((_ROOT / "README.md").read_text(encoding="utf-8").split())
    stream_md = " ".join((_ROOT / "docs" / "stream.md").read_text(encoding="utf-8").split())
    assert "on SIGINT/SIGTERM (exit 0)" in stream_md
    assert "130 interrupted (Ctrl-C; `stream`, once it has said `stream: ready`, ends on Ctrl-C" in readme
    assert "summary line and exit 0" in readme
