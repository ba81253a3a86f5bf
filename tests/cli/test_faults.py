"""Faults and environment (issue 9): failed writes exit 4, a damaged benchmark cache is
rebuilt, Ctrl-C is one line and exit 130, names from files cannot forge lines or reach
the terminal raw, and plot file names never collide.

Each test is the reproduction of the issue: it fails on the code before the fix.
"""

from __future__ import annotations

import collections
import errno
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
from typer.testing import CliRunner

import needlefuse.data._atomic as atomic
from needlefuse.cli import EXIT_CODES, app
from needlefuse.cli.evaluation import _benchmark as bm
from needlefuse.data import InsertionProtocol, read_log, simulate_log, write_log
from needlefuse.data._atomic import TEMP_MARK

_TINY = InsertionProtocol(final_depth_m=0.02, rest_before_s=0.0, rest_after_s=0.0)


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def _cmd() -> list[str]:
    exe = Path(sys.executable).with_name("needlefuse")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "needlefuse.cli"]


def _one_error_line(stderr: str, *parts: str) -> None:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: ") and "cannot write output" in lines[0], stderr
    for p in parts:
        assert p in lines[0], stderr


def _leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if TEMP_MARK in p.name]


def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _read_only(*args, **kwargs):
    raise OSError(errno.EROFS, os.strerror(errno.EROFS))


# -- 1. exit 4: cannot write output --------------------------------------------------


def test_exit_code_4_is_documented():
    assert EXIT_CODES[4].startswith("cannot write output")
    root = Path(__file__).resolve().parents[2]
    for doc in (root / "README.md", root / "docs" / "cli.md"):
        assert "cannot write output" in doc.read_text(), doc


@pytest.mark.parametrize(("fault", "code"), [(_no_space, errno.ENOSPC), (_read_only, errno.EROFS)],
                         ids=["ENOSPC", "EROFS"])
def test_estimate_disk_full_or_read_only_is_exit_4(fail_replace, runner, short_log_path, tmp_path,
                                                   fault, code):
    out = tmp_path / "results.h5"
    fail_replace(atomic, fault)
    res = runner.invoke(app, ["estimate", str(short_log_path), "-m", "model1", "--out", str(out)])
    assert res.exit_code == 4, res.output
    _one_error_line(res.stderr, str(out), os.strerror(code))
    assert not out.exists() and _leftovers(tmp_path) == []
    assert res.stdout == ""


def test_estimate_into_a_file_instead_of_a_folder_is_exit_4(runner, short_log_path, tmp_path):
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file, not a folder")
    out = blocker / "results.h5"
    res = runner.invoke(app, ["estimate", str(short_log_path), "-m", "model1", "--out", str(out)])
    assert res.exit_code == 4, res.output
    _one_error_line(res.stderr, str(out))


def _limit_file_size() -> None:  # in the child: a 64 KiB file-size limit, like a full disk
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))


@pytest.mark.slow
def test_estimate_on_a_full_disk_real_process_no_segfault(short_log_path, tmp_path):
    """The reproduction: h5py writing to a full disk segfaulted (exit 139) after two lines."""
    out = tmp_path / "results.h5"
    # first without the limit: numba's kernel cache (NUMBA_CACHE_DIR in CI, empty
    # at first) must not be what hits the file-size limit
    warm = tmp_path / "warm" / "results.h5"
    warm.parent.mkdir()
    subprocess.run(_cmd() + ["estimate", str(short_log_path), "-m", "kf", "--out", str(warm)],
                   capture_output=True, text=True, timeout=300, check=True)
    res = subprocess.run(_cmd() + ["estimate", str(short_log_path), "-m", "kf", "--out", str(out)],
                         preexec_fn=_limit_file_size, capture_output=True, text=True, timeout=300)
    assert res.returncode == 4, (res.returncode, res.stderr[-2000:])
    _one_error_line(res.stderr, str(out), "File too large")
    assert not out.exists() and _leftovers(tmp_path) == []


@pytest.mark.slow
def test_simulate_on_a_full_disk_real_process(tmp_path):
    out = tmp_path / "logs"
    res = subprocess.run(_cmd() + ["simulate", str(out), "-t", "gelatin-160", "--trials", "1",
                                   "--final-depth-mm", "30"],
                         preexec_fn=_limit_file_size, capture_output=True, text=True, timeout=300)
    assert res.returncode == 4, (res.returncode, res.stderr[-2000:])
    _one_error_line(res.stderr, str(out / "gelatin-160.h5"))
    assert list(out.iterdir()) == []


def test_simulate_disk_full_and_folder_under_a_file_are_exit_4(fail_replace, runner, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    res = runner.invoke(app, ["simulate", str(blocker / "logs"), "-t", "gelatin-160", "--trials", "1",
                              "--final-depth-mm", "10"])
    assert res.exit_code == 4, res.output
    _one_error_line(res.stderr, str(blocker / "logs"))
    fail_replace(atomic, _no_space)
    out = tmp_path / "logs"
    res = runner.invoke(app, ["simulate", str(out), "-t", "gelatin-160", "--trials", "1",
                              "--final-depth-mm", "10"])
    assert res.exit_code == 4, res.output
    _one_error_line(res.stderr, str(out / "gelatin-160.h5"), "No space left on device")
    assert list(out.iterdir()) == []


def test_plot_disk_full_is_exit_4(fail_replace, runner, short_log_path, tmp_path):
    fail_replace(atomic, _no_space)
    out = tmp_path / "figs"
    res = runner.invoke(app, ["plot", str(short_log_path), "--out", str(out), "-m", "model1"])
    assert res.exit_code == 4, res.output
    _one_error_line(res.stderr, str(out / "gelatin-160-tip-path.png"))
    assert list(out.iterdir()) == []


def _evaluate_json(short_log_path: Path) -> list[str]:
    return _cmd() + ["evaluate", str(short_log_path), "-m", "model1", "--json", "--depths", "20"]


@pytest.mark.slow
def test_evaluate_json_to_a_full_stdout_is_exit_4(short_log_path):
    with open("/dev/full", "w") as full:
        res = subprocess.run(_evaluate_json(short_log_path), stdout=full, stderr=subprocess.PIPE,
                             text=True, timeout=300)
    assert res.returncode == 4, res.stderr
    _one_error_line(res.stderr, "<stdout>", "No space left on device")


@pytest.mark.slow
@pytest.mark.parametrize("json_out", [True, False], ids=["json", "table"])
def test_evaluate_to_a_closed_pipe_is_exit_4(short_log_path, json_out):
    """``needlefuse evaluate ... | head -c 10`` once head has gone: one line, exit 4."""
    cmd = _evaluate_json(short_log_path) if json_out else _evaluate_json(short_log_path)[:-3]
    r, w = os.pipe()
    os.close(r)  # the reader is gone before anything is written
    try:
        res = subprocess.run(cmd + ([] if json_out else ["--depths", "20"]), stdout=w,
                             stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(w)
    assert res.returncode == 4, res.stderr
    _one_error_line(res.stderr, "<stdout>", "Broken pipe")


def test_benchmark_cache_that_cannot_be_written_is_exit_4(runner, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(blocker / "cache"))
    res = runner.invoke(app, ["evaluate", "-m", "model1"])
    assert res.exit_code == 4, res.output
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: {blocker / 'cache'}")
    assert "cannot write output" in res.stderr


def _fake_benchmark(calls: list[int]):
    def simulate(seed, progress=None):
        calls.append(seed)
        return {t: simulate_log(t, n_trials=2, seed=seed, protocol=_TINY) for t in bm.TISSUES}

    return simulate


def test_benchmark_cache_disk_full_is_exit_4(fail_replace, runner, tmp_path, monkeypatch):
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(bm, "simulate_benchmark", _fake_benchmark([]))
    fail_replace(atomic, _no_space)
    res = runner.invoke(app, ["evaluate", "-m", "model1"])
    assert res.exit_code == 4, res.output
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: {bm.benchmark_dir()}")
    assert not list(bm.benchmark_dir().iterdir())


# -- 2. a corrupt cached benchmark is rebuilt ---------------------------------------------


def test_corrupt_cached_benchmark_is_rebuilt_saying_so(runner, tmp_path, monkeypatch):
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "cache"))
    calls: list[int] = []
    monkeypatch.setattr(bm, "simulate_benchmark", _fake_benchmark(calls))
    args = ["evaluate", "-m", "model1", "--json", "--no-timing", "--depths", "10"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.stderr
    assert (bm.benchmark_dir() / bm.MANIFEST).is_file() and len(calls) == 1
    victim = bm.benchmark_dir() / "gelatin-194.h5"
    data = bytearray(victim.read_bytes())
    data[:4096] = bytes(4096)  # the superblock and root group: unreadable
    victim.write_bytes(bytes(data))
    again = runner.invoke(app, args)
    assert again.exit_code == 0, again.stderr
    rebuilding = [ln for ln in again.stderr.splitlines() if "rebuilding" in ln]
    assert len(rebuilding) == 1 and "gelatin-194.h5" in rebuilding[0], again.stderr
    assert rebuilding[0].startswith("warning: ")
    assert json.loads(again.stdout)["results"] == json.loads(first.stdout)["results"]
    third = runner.invoke(app, args)
    assert third.exit_code == 0 and "rebuilding" not in third.stderr and len(calls) == 2


def test_cache_without_manifest_is_rebuilt_not_adopted(tmp_path, monkeypatch):
    """Issue 20: valid logs in the cache folder but no manifest (here: 1 trial each, not the
    benchmark's) were adopted as the benchmark; only simulating can tell, so it is rebuilt."""
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "cache"))
    calls: list[int] = []
    monkeypatch.setattr(bm, "simulate_benchmark", _fake_benchmark(calls))
    folder = bm.benchmark_dir()
    folder.mkdir(parents=True)
    for t in bm.TISSUES:  # valid logs, but not what the benchmark simulates
        write_log(simulate_log(t, n_trials=1, seed=7, protocol=_TINY), folder / f"{t}.h5")
    assert bm.benchmark_problem() == bm.NO_MANIFEST
    notes: list[str | None] = []
    paths = bm.benchmark_logs(notify=notes.append)
    assert notes == [bm.NO_MANIFEST] and calls == [bm.BENCHMARK_SEED] and bm.benchmark_cached()
    assert all(len(read_log(p).trials) == 2 for p in paths)  # the (fake) simulator's 2 trials each


def test_unreadable_cached_log_is_rebuilt(tmp_path, monkeypatch):
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "cache"))
    calls: list[int] = []
    monkeypatch.setattr(bm, "simulate_benchmark", _fake_benchmark(calls))
    bm.benchmark_logs()
    real_open = open

    def failing_open(path, *a, **k):
        if str(path).endswith("porcine-loin.h5"):
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr("builtins.open", failing_open)
    problem = bm.benchmark_problem()
    assert problem is not None and "porcine-loin.h5" in problem and "unreadable" in problem
    monkeypatch.setattr("builtins.open", real_open)


# -- 3. SIGINT at start-up: one line, exit 130 ----------------------------------------------


def _estimate_cmd(log: Path, out: Path) -> list[str]:
    return _cmd() + ["estimate", str(log), "-m", "kf", "--out", str(out)]


@pytest.fixture(scope="module")
def full_run(short_log_path, tmp_path_factory) -> tuple[float, bytes]:
    """The wall time of one whole `estimate -m kf` here (it also warms the caches), and its
    output's bytes (the file is byte-stable from run to run): the signals below come at
    fractions of that time, so they land while the command runs on a fast machine too (fixed
    delays of up to 1.5 s once hit its shutdown: killed by SIGINT, -2).
    Two runs, the second timed: the first may compile the kernels into a cold numba cache
    (in CI's fresh cache it took long enough that every signal came after the warm runs
    had finished: all three skipped)."""
    out = tmp_path_factory.mktemp("sigint") / "r.h5"
    subprocess.run(_estimate_cmd(short_log_path, out), check=True, capture_output=True)
    first = out.read_bytes()
    out.unlink()
    t0 = time.perf_counter()
    subprocess.run(_estimate_cmd(short_log_path, out), check=True, capture_output=True)
    seconds = time.perf_counter() - t0
    assert out.read_bytes() == first  # byte-stable: a complete output can be recognised
    return seconds, first


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.15, 0.3, 0.6])  # imports, kernels, work
def test_sigint_soon_after_start_is_one_line_and_exit_130(short_log_path, full_run, tmp_path, fraction):
    seconds, complete = full_run
    out = tmp_path / "r.h5"
    # SIGINT's default action in the child, whatever this process inherited (a job started in
    # the background by a non-interactive shell ignores SIGINT, and so would the command:
    # every run then finished, all three skipped)
    proc = subprocess.Popen(_estimate_cmd(short_log_path, out), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # not before 0.3 s: until the interpreter has installed its own SIGINT handler the
    # default action (killed, -2) is the operating system's, not needlefuse's
    time.sleep(max(0.3, fraction * seconds))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    # finished before the signal, or it came during the interpreter's shutdown (after the
    # results were written, Python's default handler is back: killed by SIGINT)
    if proc.returncode == 0 or (proc.returncode == -signal.SIGINT and out.exists()):  # pragma: no cover
        pytest.skip("the command finished before the signal")
    assert proc.returncode == 130, (proc.returncode, err[-2000:])
    assert _leftovers(tmp_path) == []
    if out.exists():
        # the signal came after the rename (CI once hit this at 0.6): the output is whole, and
        # the one line says so
        assert err == f"interrupted after writing {out} in full\n"
        assert out.read_bytes() == complete
    else:
        assert err == "interrupted\n"


def test_sigint_just_after_the_rename_still_counts_the_file_as_written(tmp_path, fail_replace):
    """Ctrl-C whose handler runs after ``os.replace`` and before the file is recorded (a Python
    handler runs between two bytecodes) unwinds through :func:`atomic_output`: the file is
    whole, it stays, and it is recorded as committed, so the command can name it."""
    class Stop(BaseException):
        pass

    def handler(signum, frame):
        raise Stop()

    real_replace = os.replace

    def replace_then_sigint(src, dst):
        real_replace(src, dst)
        os.kill(os.getpid(), signal.SIGINT)  # the handler runs on the next bytecode, here

    fail_replace(atomic, replace_then_sigint)
    previous = signal.signal(signal.SIGINT, handler)
    try:
        before, _ = atomic.committed()
        out = tmp_path / "r.txt"
        with pytest.raises(Stop):
            with atomic.atomic_output(out) as tmp:
                tmp.write_text("whole")
    finally:
        signal.signal(signal.SIGINT, previous)
    count, recent = atomic.committed()
    assert count == before + 1 and recent[-1] == out
    assert out.read_text() == "whole" and _leftovers(tmp_path) == []
    # an interruption before the rename: nothing written, nothing recorded
    out2 = tmp_path / "r2.txt"
    with pytest.raises(Stop):
        with atomic.atomic_output(out2) as tmp:
            tmp.write_text("half")
            raise Stop()
    assert atomic.committed()[0] == count and not out2.exists() and _leftovers(tmp_path) == []


def test_interrupted_names_the_outputs_already_written(monkeypatch, capsys, tmp_path):
    from needlefuse.cli import _app

    class Fresh:  # this process's own history of writes, replaced by a known one
        count = 0
        recent: collections.deque = collections.deque(maxlen=atomic._RECENT)

    monkeypatch.setattr(atomic, "_Commits", Fresh)
    with pytest.raises(SystemExit) as done:
        _app._interrupted()
    assert done.value.code == 130 and capsys.readouterr().err == "interrupted\n"
    for i in range(10):  # 10 writes, the last two of the same file
        with atomic.atomic_output(tmp_path / f"f{min(i, 8)}.txt") as tmp:
            tmp.write_text(str(i))
    with pytest.raises(SystemExit) as done:
        _app._interrupted()
    names = ", ".join(str(tmp_path / f"f{i}.txt") for i in range(2, 9))  # 8 remembered: f2..f8, f8
    assert done.value.code == 130
    assert capsys.readouterr().err == f"interrupted after writing {names} in full (and 2 more)\n"


# -- 4. names from a file are escaped -------------------------------------------------------

_FORGED = "t1\nerror: forged line"
_ANSI = "\x1b[31mgel\x1b[0m"


@pytest.fixture
def hostile_log(short_log_path, tmp_path) -> Path:
    """The short log with a trial named ``"t1\\nerror: forged line"`` and ANSI in a tissue name."""
    p = tmp_path / "hostile.h5"
    shutil.copy(short_log_path, p)
    with h5py.File(p, "r+") as f:
        first, second = sorted(f["trials"])
        f.move(f"trials/{first}", f"trials/{_FORGED}")
        f[f"trials/{second}"].attrs["tissue"] = _ANSI
    return p


def test_forged_trial_name_cannot_forge_an_error_line(runner, hostile_log, tmp_path):
    with h5py.File(hostile_log, "r+") as f:
        t = f[f"trials/{_FORGED}/ft/time_s"]
        t[1] = t[0]  # not strictly increasing: an error that names the trial
    for cmd in (["check"], ["evaluate", "-m", "model1"]):
        res = runner.invoke(app, [*cmd, str(hostile_log)])
        assert res.exit_code == 3, res.output
        lines = res.stderr.splitlines()
        assert len(lines) == 1, res.stderr
        assert "t1\\nerror: forged line" in lines[0]
        assert not any(ln.startswith("error: forged") for ln in lines)


def test_ansi_escapes_never_reach_the_terminal(runner, hostile_log):
    for cmd in (["check"], ["evaluate", "-m", "model1", "--depths", "20"]):
        res = runner.invoke(app, [*cmd, str(hostile_log)])
        assert res.exit_code == 0, res.output
        assert "\x1b" not in res.stdout and "\x1b" not in res.stderr
        assert "\\x1b[31mgel\\x1b[0m" in res.stdout
    # a warning naming the trial: one line per warning, the newline escaped
    with h5py.File(hostile_log, "r+") as f:
        w = f[f"trials/{_FORGED}/ft/wrench"]
        w[...] = float("nan")
    res = runner.invoke(app, ["check", str(hostile_log)])
    assert res.exit_code == 0, res.output
    assert res.stderr.count("\n") == 1 and "t1\\nerror: forged line" in res.stderr


def test_printable_escapes_control_characters_only():
    from needlefuse.cli._text import printable

    raw = "a\nb\rc\td\x1b[0m\x7f\x9b\u2028\u202e"
    assert printable(raw) == "a\\nb\\rc\\td\\x1b[0m\\x7f\\x9b\\u2028\\u202e"
    assert printable("gelatin-160 σ μm ±") == "gelatin-160 σ μm ±"


# -- 5. plot file names never collide ------------------------------------------------------


def test_plot_tissues_that_sanitise_alike_get_distinct_files(runner, short_log_path, tmp_path):
    logs = []
    for tissue in ("gel/160", "gel_160"):
        p = tmp_path / f"{tissue.replace('/', '-')}.h5"
        shutil.copy(short_log_path, p)
        with h5py.File(p, "r+") as f:
            for g in f["trials"].values():
                g.attrs["tissue"] = tissue
        logs.append(str(p))
    out = tmp_path / "figs"
    res = runner.invoke(app, ["plot", *logs, "--out", str(out), "-m", "model1"])
    assert res.exit_code == 0, res.stderr
    files = sorted(p.name for p in out.iterdir())
    assert len(files) == 4, files
    assert "gel_160-tip-path.png" in files and "gel_160-final-shape.png" in files
    # which tissue went to which file
    assert len(res.stdout.splitlines()) == 4
    mapping: dict[str, set[str]] = {}
    for line in res.stdout.splitlines():
        path, tissue = line.rsplit("  ", 1)
        mapping.setdefault(tissue, set()).add(Path(path).name)
    assert mapping["gel_160"] == {"gel_160-tip-path.png", "gel_160-final-shape.png"}
    assert len(mapping["gel/160"]) == 2 and not mapping["gel/160"] & mapping["gel_160"]


def test_plot_stems_unique_also_ignoring_case():
    from needlefuse.cli._plots import plot_stems

    stems = plot_stems(["Gel", "gel", "a b", "a_b", "a?b"])
    assert len({s.casefold() for s in stems.values()}) == 5
    assert plot_stems(["gelatin-160"]) == {"gelatin-160": "gelatin-160"}


def test_write_log_is_unaffected_by_stale_cleanup(tmp_path, short_log):
    """A plain write still works next to another process's live temporary file."""
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        keep = tmp_path / f".x.h5{TEMP_MARK}{live.pid}-{'ab' * 6}.h5.tmp"
        keep.write_bytes(b"partial")
        os.utime(keep, (time.time() - 7200, time.time() - 7200))
        write_log(short_log, tmp_path / "x.h5")
        assert keep.exists() and (tmp_path / "x.h5").is_file()
    finally:
        live.kill()
        live.wait()
