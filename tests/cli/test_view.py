"""``needlefuse view`` without a browser: the errors before any server starts (no Bokeh,
a bad log, a bad trial or option), a port in use, the warning for another host, Ctrl-C;
the replay's order and its records against ``OnlineEstimator`` fed directly."""

from __future__ import annotations

import importlib.util
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest
from typer.testing import CliRunner

from needlefuse.cli import _view as V
from needlefuse.cli import app
from needlefuse.data import InsertionProtocol, simulate_log, write_log
from needlefuse.fusion import OnlineEstimator

#: A short insertion: ~4 s of samples.
PROTOCOL = InsertionProtocol(final_depth_m=0.03, rest_before_s=0.2, rest_after_s=0.2)


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("view") / "gel.h5"
    write_log(simulate_log("gelatin-160", n_trials=1, seed=21, protocol=PROTOCOL), path)
    return path


@pytest.fixture
def runner():
    return CliRunner()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def no_server(monkeypatch):
    """Fail the test if a server process is started."""
    def refuse(*a, **k):
        raise AssertionError("a server was started")

    monkeypatch.setattr(V, "_start_child", refuse)


def _one_error_line(res) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in res.output
    return lines[0]


def test_without_bokeh_one_line_naming_the_extra(runner, log_path, monkeypatch, no_server):
    monkeypatch.setitem(sys.modules, "bokeh", None)  # `import bokeh` raises ImportError
    res = runner.invoke(app, ["view", str(log_path)])
    assert res.exit_code == 2
    assert "needlefuse[view]" in _one_error_line(res)


def test_stream_view_without_bokeh_is_a_parameter_error(monkeypatch, log_path):
    from needlefuse.data import read_log
    from needlefuse.model import ParameterError

    monkeypatch.setitem(sys.modules, "bokeh", None)
    with pytest.raises(ParameterError, match=r"needlefuse\[view\]"):
        V.attach_stream_view(host="127.0.0.1", port=0, needle=read_log(log_path).needle,
                             variant="kf-us", planes=2, template_gap_m=None)


def test_bad_log_exit_3_before_any_server(runner, tmp_path, no_server):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an HDF5 file")
    res = runner.invoke(app, ["view", str(bad)])
    assert res.exit_code == 3
    assert "bad.h5" in _one_error_line(res)
    missing = runner.invoke(app, ["view", str(tmp_path / "missing.h5")])
    assert missing.exit_code == 3 and "missing.h5" in _one_error_line(missing)


@pytest.mark.parametrize("args, what", [
    (["--trial", "nope"], "no trial 'nope'"),
    (["--variant", "model3"], "--variant"),
    (["--speed", "0"], "--speed"),
    (["--speed", "nan"], "--speed"),
])
def test_bad_options_exit_2_before_any_server(runner, log_path, no_server, args, what):
    res = runner.invoke(app, ["view", str(log_path), *args])
    assert res.exit_code == 2, res.output
    assert what in _one_error_line(res)


# -- the replay's records against OnlineEstimator fed directly -----------------------------------
class _Recorder:
    """A StreamView stand-in: records what the replay offers."""

    def __init__(self, shape_every: int = 0):
        self.records: list[tuple[str, dict]] = []
        self.shapes = 0

    def offer(self, kind, record):
        self.records.append((kind, record))

    def wants_shape(self):
        return True

    def offer_shape(self, est):
        self.shapes += 1


def _direct(needle, trial, variant):
    """OnlineEstimator fed the trial in live order, written out here independently of the view:
    samples at their time, a detection when available (after a sample of the same time)."""
    ft, us = trial.ft, trial.us
    ev = sorted([(float(t), 0, k) for k, t in enumerate(ft.time_s)]
                + [(float(a), 1, j) for j, a in enumerate(us.available_s)])
    est = OnlineEstimator(needle, variant)
    tips = []
    for _, kind, i in ev:
        if kind == 0:
            tips.append(est.add_ft(ft.time_s[i], ft.depth_m[i], ft.wrench[i]))
        else:
            est.add_us(us.time_s[i], us.z_m[i], us.deflection_m[i], us.sigma_m[i])
    return tips, est


@pytest.mark.parametrize("variant", ["kf-us", "kf"])
def test_replay_offers_every_sample_equal_to_online_estimator(log_path, variant):
    from needlefuse.data import read_log

    lg = read_log(log_path)
    trial = lg.trials["t1"]
    rec = _Recorder()
    est = OnlineEstimator(lg.needle, variant)
    summary = V.ReplaySummary()
    V.replay_log(trial, est, rec, speed=1e9, stop=threading.Event(), summary=summary)
    fts = [r for k, r in rec.records if k == "ft"]
    want, direct = _direct(lg.needle, trial, variant)
    assert len(fts) == len(trial.ft) == summary.samples and summary.finished
    assert [r["seq"] for r in fts] == list(range(len(fts)))
    for got, w in zip(fts, want):
        assert got["time_s"] == w.time_s and got["depth_m"] == w.depth_m and got["skipped"] == w.skipped
        if math.isnan(w.tip_m):
            assert got["tip_m"] is None
        else:
            assert got["tip_m"] == w.tip_m and got["tip_sigma_m"] == w.tip_sigma_m
    assert summary.skipped == sum(w.skipped for w in want) >= 1  # the simulator drops a sample
    dets = [r for k, r in rec.records if k == "us"]
    assert len(dets) == len(trial.us)
    counts = {s: sum(r["status"] == s for r in dets) for s in ("used", "rejected", "late", "ignored")}
    if variant == "kf-us":
        # the statuses add up to the estimator's own counters
        u = direct.ultrasound_summary()
        got = (counts["used"], counts["rejected"], counts["late"])
        assert got == (u["used"], u["rejected"], u["dropped"])
        assert counts["used"] > 0
    else:
        assert counts["ignored"] == len(trial.us)
    refs = [r for k, r in rec.records if k == "ref"]
    assert len(refs) == len(trial.reference.tip.time_s)
    assert rec.records[-1][0] == "end" or rec.records[-2][0] == "end"


def test_replay_runs_at_real_time_times_speed(log_path):
    from needlefuse.data import read_log

    lg = read_log(log_path)
    trial = lg.trials["t1"]
    now = {"t": 0.0}
    waits: list[float] = []

    class _Stop(threading.Event):
        def wait(self, timeout=None):  # a fake clock: waiting advances it
            waits.append(timeout)
            now["t"] += timeout
            return False

    speed = 4.0
    summary = V.ReplaySummary()
    V.replay_log(trial, OnlineEstimator(lg.needle, "kf"), _Recorder(), speed=speed, stop=_Stop(),
                 summary=summary, clock=lambda: now["t"])
    span = float(trial.ft.time_s[-1] - trial.ft.time_s[0])
    first = min(float(trial.ft.time_s[0]), float(trial.reference.tip.time_s[0]))
    last = max(float(trial.ft.time_s[-1]), float(trial.us.available_s[-1]),
               float(trial.reference.tip.time_s[-1]))
    assert span > 3.0
    assert math.isclose(now["t"], (last - first) / speed, rel_tol=1e-9, abs_tol=1e-9)
    assert max(waits) <= 0.05 + 1e-12  # a stop is seen within 50 ms


def test_replay_stops_when_asked(log_path):
    from needlefuse.data import read_log

    lg = read_log(log_path)
    stop = threading.Event()
    stop.set()
    summary = V.ReplaySummary()
    V.replay_log(lg.trials["t1"], OnlineEstimator(lg.needle, "kf"), _Recorder(), speed=1.0, stop=stop,
                 summary=summary)
    assert summary.samples == 0 and not summary.finished


# -- the server process: port in use, another host, Ctrl-C ------------------------------------------
#: Bokeh (the view extra) is in the test extra: CI has it; elsewhere these tests need it.
needs_bokeh = pytest.mark.skipif(importlib.util.find_spec("bokeh") is None and not os.environ.get("CI"),
                                 reason="the view extra (bokeh) is not installed")


def _start(args, **kw):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "needlefuse.cli", "view", *args], stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kw)


def _read_until(proc, needle: str, timeout: float = 120.0) -> list[str]:
    lines: list[str] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if needle in line:
            return lines
    raise AssertionError(f"no {needle!r} on stderr: {lines}")


@pytest.mark.slow
@needs_bokeh
def test_port_in_use_one_line_exit_2(log_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = _start([str(log_path), "--port", str(port)])
        out, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == [f"error: 127.0.0.1:{port}: the port is in use (choose another with --port)"]


@pytest.mark.slow
@needs_bokeh
def test_other_host_warns_and_ctrl_c_exits_0_with_a_summary(log_path):
    port = _free_port()
    proc = _start([str(log_path), "--host", "0.0.0.0", "--port", str(port), "--speed", "4"])
    try:
        lines = _read_until(proc, "view: ready at")
        assert any(ln.startswith("warning:") and "no authentication" in ln for ln in lines), lines
        assert lines[-1].startswith(f"view: ready at http://0.0.0.0:{port}/")
        # the page is served (on loopback too)
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30) as r:
            assert r.status == 200 and b"bokeh" in r.read().lower()
        proc.send_signal(signal.SIGINT)  # (no browser rendered the page: the replay has not started)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith("view: replayed 0 of ") and f"served http://0.0.0.0:{port}/" in last
    # the port is free again: the server's process has gone.  SO_REUSEADDR, as a server binds:
    # the page's closed connection may sit in TIME_WAIT, but no listener may remain
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()


@pytest.mark.slow
@needs_bokeh
def test_ctrl_c_before_a_browser_came_exits_0(log_path):
    proc = _start([str(log_path), "--port", str(_free_port()), "--speed", "0.5"])
    try:
        _read_until(proc, "view: ready at")
        time.sleep(1.0)  # the replay waits for a browser to render the page
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith("view: replayed 0 of "), last
