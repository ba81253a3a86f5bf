"""needlefuse.data._atomic: failed writes are one OutputError; leftovers of killed writers go."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import pytest

from needlefuse.data import atomic_output
from needlefuse.data._atomic import (
    DEAD_WRITER_AGE_S,
    LEGACY_AGE_S,
    TEMP_MARK,
    OutputError,
    ensure_room,
    remove_stale_temp_files,
)


def _temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if TEMP_MARK in p.name)


def _age(path: Path, seconds: float) -> None:
    t = time.time() - seconds
    os.utime(path, (t, t))


def test_h5py_runtime_error_while_writing_is_an_output_error(tmp_path):
    """h5py reports some failed writes (ENOSPC) as RuntimeError: one OutputError naming the file."""
    out = tmp_path / "r.h5"
    with pytest.raises(OutputError) as info:
        with atomic_output(out) as tmp, h5py.File(tmp, "w"):
            raise RuntimeError("Can't decrement id ref count (file write failed: time = x\n, "
                               "errno = 28, error message = 'No space left on device')")
    assert str(info.value) == f"{out}: cannot write output (No space left on device)"
    assert info.value.errno == errno.ENOSPC and isinstance(info.value, OSError)
    assert not out.exists() and _temps(tmp_path) == []


def test_folder_that_is_a_file_is_an_output_error(tmp_path):
    blocker = tmp_path / "f"
    blocker.write_text("x")
    with pytest.raises(OutputError, match="cannot write output"):
        with atomic_output(blocker / "out.txt") as tmp:
            tmp.write_text("never")


def test_ensure_room_refuses_what_cannot_fit(tmp_path):
    ensure_room(tmp_path / "small", 10)
    with pytest.raises(OutputError) as info:
        ensure_room(tmp_path / "huge", 1 << 62)
    assert info.value.errno == errno.ENOSPC and "huge" in str(info.value)


_KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    from needlefuse.data import atomic_output
    with atomic_output(sys.argv[1]) as tmp:
        tmp.write_bytes(b"half of a file")
        os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.slow
def test_leftover_of_a_writer_killed_mid_write_is_removed_on_the_next_write(tmp_path):
    """The reproduction: SIGKILL during a write left the hidden temporary file forever."""
    target = tmp_path / "log.h5"
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(target)], timeout=120)
    assert proc.returncode == -signal.SIGKILL
    (left,) = _temps(tmp_path)
    assert left.startswith(".log.h5" + TEMP_MARK)
    _age(tmp_path / left, DEAD_WRITER_AGE_S + 5)
    with atomic_output(tmp_path / "other.txt") as tmp:
        tmp.write_text("next write")
    assert _temps(tmp_path) == [] and (tmp_path / "other.txt").read_text() == "next write"
    assert not target.exists()


def test_temp_file_of_a_live_writer_is_never_removed(tmp_path):
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        mine = tmp_path / f".a.h5{TEMP_MARK}{os.getpid()}-{'0' * 12}.h5.tmp"
        theirs = tmp_path / f".b.h5{TEMP_MARK}{live.pid}-{'1' * 12}.h5.tmp"
        for p in (mine, theirs):
            p.write_bytes(b"in progress")
            _age(p, 10 * LEGACY_AGE_S)  # however old
        assert remove_stale_temp_files(tmp_path) == []
        assert _temps(tmp_path) == sorted([mine.name, theirs.name])
    finally:
        live.kill()
        live.wait()
    # its writer gone: removed (once past the grace period)
    assert remove_stale_temp_files(tmp_path) == [theirs]


def test_recently_dead_writer_and_legacy_names(tmp_path):
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, timeout=60)
    pid = int(gone.stdout)
    fresh = tmp_path / f".c.png{TEMP_MARK}{pid}-{'2' * 12}.png.tmp"
    fresh.write_bytes(b"x")  # just now: a writer on another host may share the folder
    legacy_old = tmp_path / f".d.h5{TEMP_MARK}{'3' * 12}.h5.tmp"
    legacy_new = tmp_path / f".e.h5{TEMP_MARK}{'4' * 12}.tmp"
    for p in (legacy_old, legacy_new):
        p.write_bytes(b"x")
    _age(legacy_old, LEGACY_AGE_S + 5)
    unrelated = tmp_path / ".notes.needlefuse-keep.txt"
    unrelated.write_text("not ours")
    _age(unrelated, 10 * LEGACY_AGE_S)
    assert remove_stale_temp_files(tmp_path) == [legacy_old]
    assert remove_stale_temp_files(tmp_path, now=time.time() + DEAD_WRITER_AGE_S + 5) == [fresh]
    assert legacy_new.exists() and unrelated.exists()


def test_other_errors_pass_unchanged(tmp_path):
    """Only failed writes become OutputError: a bug's RuntimeError stays what it is."""
    with pytest.raises(RuntimeError, match="a bug") as info:
        with atomic_output(tmp_path / "x.txt") as tmp:
            tmp.write_text("partial")
            raise RuntimeError("a bug")
    assert not isinstance(info.value, OSError)
    assert _temps(tmp_path) == [] and not (tmp_path / "x.txt").exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["estimate", "{log}", "--model", "model3", "--out", "{fifo}", "--force"],
        ["tune", "{log}", "--variant", "kf", "--out", "{fifo}", "--force", "--max-evaluations", "1"],
    ],
)
def test_force_onto_a_fifo_is_a_usage_error_and_the_fifo_stays(tmp_path, argv):
    """--force replaces a regular file only: a FIFO (or /dev/null) is exit 2, one line, left as it was."""
    import os
    import stat

    from typer.testing import CliRunner

    from needlefuse.cli._app import app

    fifo = tmp_path / ("out.toml" if argv[0] == "tune" else "out.h5")
    os.mkfifo(fifo)
    log = tmp_path / "missing-is-fine.h5"  # the output is checked before any input is read
    args = [a.format(log=log, fifo=fifo) for a in argv]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = [ln for ln in result.stderr.splitlines() if ln]
    assert len(lines) == 1 and "not a regular file" in lines[0] and str(fifo) in lines[0]
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
