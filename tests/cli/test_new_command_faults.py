"""Bad input to the new commands (stream, tune, simulate --3d/--template-gap): one line on
stderr, the documented exit code (also with --debug), nothing half-written.

The stream test reproduces a failure found by hand (it fails on the code before the fix); the
disk-full tests guard the new writers (tune's TOML, the 3D and template logs) that had none.
"""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

import needlefuse.data._atomic as atomic
from needlefuse.cli import app
from needlefuse.data._atomic import TEMP_MARK


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _one_line(stderr: str, *parts: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: "), stderr
    for p in parts:
        assert p in lines[0], stderr
    return lines[0]


@pytest.mark.parametrize("debug", [False, True], ids=["plain", "debug"])
def test_stream_infinite_template_gap_is_a_usage_error(runner, short_log_path, debug):
    # typer's min=0.0 let inf through; the filter then refused it as bad data (exit 3)
    args = (["--debug"] if debug else []) + ["stream", "--needle", str(short_log_path),
                                             "--template-gap-mm", "inf"]
    res = runner.invoke(app, args, input="")
    assert res.exit_code == 2, res.output
    assert "ready" not in res.stderr  # refused before anything is served
    if not debug:
        _one_line(res.stderr, "--template-gap-mm", "inf")
    else:
        assert "--template-gap-mm" in res.stderr


def test_tune_disk_full_is_exit_4_and_leaves_nothing(fail_replace, runner, short_log_path, tmp_path):
    out = tmp_path / "tuned.toml"
    fail_replace(atomic, _no_space)
    res = runner.invoke(app, ["tune", str(short_log_path), "--variant", "kf", "--max-evaluations", "2",
                              "-j", "1", "-o", str(out)])
    assert res.exit_code == 4, res.output
    _one_line(res.stderr, str(out), "cannot write output", os.strerror(errno.ENOSPC))
    assert not out.exists() and [p for p in tmp_path.iterdir() if TEMP_MARK in p.name] == []


@pytest.mark.parametrize("extra", [["--3d"], ["--template-gap", "5"]], ids=["3d", "template"])
def test_simulate_new_modes_disk_full_is_exit_4(fail_replace, runner, tmp_path, extra):
    out = tmp_path / "logs"
    fail_replace(atomic, _no_space)
    res = runner.invoke(app, ["simulate", str(out), "-t", "gelatin-160", "--trials", "1",
                              "--final-depth-mm", "10", *extra])
    assert res.exit_code == 4, res.output
    _one_line(res.stderr, str(out / "gelatin-160.h5"), os.strerror(errno.ENOSPC))
    assert list(Path(out).iterdir()) == []


_MAPPING = """format = "needlefuse-import"
version = 1
[needle]
length_m = {length}
clamp_offset_m = 0.05275
flexural_rigidity_nm2 = 0.7
[[trial]]
name = "t1"
tissue = "gelatin-160"
  [trial.ft]
  source = "ft.csv"
  time = "t"
  depth = "pos"
  wrench = ["fx", "fy", "fz", "mx", "my", "mz"]
"""


def _bad_mappings(folder: Path) -> dict[str, tuple[Path, str]]:
    """Mapping files the importer once let through as internal errors (exit 1), and the words
    their one line must carry."""
    (folder / "ft.csv").write_text("t,pos,fx,fy,fz,mx,my,mz\n0,0,0,0,0,0,0,0\n0.01,0.001,0,0,0,0,0,0\n")
    negative = folder / "negative.toml"
    negative.write_text(_MAPPING.format(length="-0.19"))
    latin1 = folder / "latin1.toml"
    latin1.write_bytes(_MAPPING.format(length="0.19").replace('"t1"', '"t\xe9"').encode("latin-1"))
    return {"negative": (negative, "length_m"), "latin1": (latin1, "UTF-8")}


@pytest.mark.parametrize("case", ["negative", "latin1"])
@pytest.mark.parametrize("command", ["import", "stream"])
def test_bad_mapping_needle_or_encoding_is_bad_input(runner, tmp_path, case, command):
    path, word = _bad_mappings(tmp_path)[case]
    out = tmp_path / "log.h5"
    args = (["import", str(path), "-o", str(out)] if command == "import"
            else ["stream", "--needle", str(path)])
    res = runner.invoke(app, args, input="")
    assert res.exit_code == 3, res.output
    _one_line(res.stderr, str(path), word)
    assert not out.exists() and [p for p in tmp_path.iterdir() if TEMP_MARK in p.name] == []
    debug = runner.invoke(app, ["--debug", *args], input="")
    assert debug.exit_code == 3 and "Traceback" in debug.stderr, debug.output
