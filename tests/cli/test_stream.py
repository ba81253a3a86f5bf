"""``needlefuse stream``: every estimate equals OnlineEstimator fed the same samples in the
same order (1e-12 m); every message gets one reply (protocol 1: detections too); bad messages
are answered, counted and skipped; UDP loopback and stdin/stdout as subprocesses; the summary
line at EOF and on SIGTERM/SIGINT.  The hostile-transport, hello/reset/seq and tap cases are in
test_stream_contract.py."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from needlefuse.cli._streaming import StreamBridge, serve
from needlefuse.data import InsertionProtocol, simulate_trial, write_log
from needlefuse.fusion import OnlineEstimator


@pytest.fixture(scope="module")
def trial(simulated_log):
    return simulated_log("gelatin-160", 1, 5).trials["t1"]


@pytest.fixture(scope="module")
def needle(simulated_log):
    return simulated_log("gelatin-160", 1, 5).needle


def events(trial):
    """The trial as a live loop sees it: ft samples at their time, detections when available."""
    ft, us = trial.ft, trial.us
    ev = [(float(t), 0, k) for k, t in enumerate(ft.time_s)]
    ev += [(float(a), 1, j) for j, a in enumerate(us.available_s)]
    ev.sort()
    out = []
    for _, kind, i in ev:
        if kind == 0:
            w = [None if math.isnan(v) else float(v) for v in ft.wrench[i]]
            out.append({"type": "ft", "time_s": float(ft.time_s[i]), "depth_m": float(ft.depth_m[i]),
                        "wrench": w})
        else:
            out.append({"type": "us", "time_s": float(us.time_s[i]), "z_m": float(us.z_m[i]),
                        "deflection_m": float(us.deflection_m[i]), "sigma_m": float(us.sigma_m[i])})
    return out


def reference_estimates(needle, msgs, variant="kf-us"):
    """OnlineEstimator fed directly, in the same order (the bad messages left out)."""
    # as `stream`: planar by default since protocol 1, like OnlineEstimator (issue 22; it was
    # --planes 2, which differed from the library by up to 10 um on the same planar data)
    est = OnlineEstimator(needle, variant)
    out = []
    for m in msgs:
        if m["type"] == "ft":
            w = [math.nan if v is None else v for v in m["wrench"]]
            out.append(est.add_ft(m["time_s"], m["depth_m"], w, m.get("roll_rad", 0.0)))
        else:
            est.add_us(m["time_s"], m["z_m"], m["deflection_m"], m.get("sigma_m"),
                       deflection_x_m=m.get("deflection_x_m"))
    return out, est


class _Lines:
    def __init__(self, lines):
        self.lines = lines
        self.sent = []

    def messages(self):
        yield from self.lines

    def send(self, data):
        self.sent.append(data)

    def close(self):
        pass


def _estimates(replies):
    """The estimate replies (since protocol 1 a detection gets a reply of its own too)."""
    out = [json.loads(r) for r in replies]
    return [r for r in out if r["type"] == "estimate"]


def _check_equal(replies, ref):
    est = _estimates(replies)
    assert len(est) == len(ref)
    for got, want in zip(est, ref):
        assert got["type"] == "estimate"
        assert got["time_s"] == want.time_s and got["depth_m"] == want.depth_m
        assert abs(got["tip_m"] - want.tip_m) <= 1e-12
        assert abs(got["tip_sigma_m"] - want.tip_sigma_m) <= 1e-12
        assert got["skipped"] == want.skipped
        assert got["tip_x_m"] is None or isinstance(got["tip_x_m"], float)


@pytest.mark.slow
def test_stream_equals_online_estimator(needle, trial):
    msgs = events(trial)
    io = _Lines([json.dumps(m).encode() + b"\n" for m in msgs])
    summary = serve(needle, "kf-us", io, io, handle_signals=False)
    ref, est = reference_estimates(needle, msgs)
    _check_equal(io.sent, ref)
    # one reply per message, in order: the detections' replies echo their time_s
    assert len(io.sent) == len(msgs)
    for m, r in zip(msgs, map(json.loads, io.sent)):
        assert r["type"] == ("estimate" if m["type"] == "ft" else "detection")
        assert r["time_s"] == m["time_s"]
    assert summary.messages_in == len(msgs) and summary.estimates_out == len(trial.ft) and summary.bad == 0
    assert summary.us == est.ultrasound_summary() and summary.us["used"] > 0
    assert summary.latency.count == len(trial.ft)
    assert "estimates out" in summary.line() and "p99" in summary.line()


# times 30 s: within the ft horizon (60 s) of the good samples around them, so each is refused
# for the reason named, not as a wrong clock
BAD = [
    (b"{not json", "not JSON"),
    (b"[1, 2]", "JSON object"),
    (b'{"type": "force"}', "unknown message type"),
    (b'{"type": "ft", "time_s": 30.0, "wrench": [0, 0, 0, 0, 0, 0]}', "depth_m"),
    (b'{"type": "ft", "time_s": 30.0, "depth_m": 0.01, "wrench": [0, 0, 0]}', "6 components"),
    (b'{"type": "ft", "time_s": 30.0, "depth_m": "x", "wrench": [0, 0, 0, 0, 0, 0]}', "depth_m"),
    (b'{"type": "ft", "time_s": 0.0, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}', "increase"),
    (b'{"type": "ft", "time_s": 30.0, "depth_m": 5.0, "wrench": [0, 0, 0, 0, 0, 0]}', "within [0, L]"),
    (b'{"type": "us", "time_s": 0.1, "z_m": 0.18}', "deflection_m"),
    (b'{"type": "us", "time_s": 0.1, "z_m": 7.0, "deflection_m": 0.0}', "z_m"),
]


def test_bad_messages_are_answered_counted_and_skipped(needle, trial):
    msgs = events(trial)[:1500]
    lines = [json.dumps(m).encode() for m in msgs]
    # bad messages in the middle (after 600 good ones, so "time must increase" applies)
    stream = lines[:600] + [b for b, _ in BAD] + lines[600:]
    io = _Lines(stream)
    summary = serve(needle, "kf-us", io, io, handle_signals=False)
    replies = [json.loads(r) for r in io.sent]
    errors = [r for r in replies if r["type"] == "error"]
    assert summary.bad == len(BAD) == len(errors)
    for (_, text), err in zip(BAD, errors):
        assert text in err["message"], (text, err)
    ref, _ = reference_estimates(needle, msgs)
    _check_equal([json.dumps(r) for r in replies if r["type"] == "estimate"], ref)
    assert len(replies) == len(stream)


def test_roll_needs_the_two_plane_estimator(needle):
    wrench = [0.0, 0.01, 0.0, -0.002, 0.0, 0.0]
    msg0 = {"type": "ft", "time_s": 0.0, "depth_m": 0.02, "wrench": wrench, "roll_rad": 0.0}
    msg1 = dict(msg0, time_s=0.001, roll_rad=0.3)
    planar = StreamBridge(OnlineEstimator(needle, "kf"))
    assert json.loads(planar.handle(json.dumps(msg0)))["type"] == "estimate"
    r = json.loads(planar.handle(json.dumps(msg1)))
    # the hint names the stream's option now (it was the library's planes=2)
    assert r["type"] == "error" and "--planes 2" in r["message"]
    both = StreamBridge(OnlineEstimator(needle, "kf", planes=2))
    assert json.loads(both.handle(json.dumps(msg0)))["type"] == "estimate"
    r = json.loads(both.handle(json.dumps(msg1)))
    assert r["type"] == "estimate" and math.isfinite(r["tip_x_m"])


# -- subprocesses ---------------------------------------------------------------------------
def _cli(*args):
    return [sys.executable, "-m", "needlefuse.cli", *args]


@pytest.fixture(scope="module")
def log_path(simulated_log, tmp_path_factory):
    path = tmp_path_factory.mktemp("stream") / "needle.h5"
    write_log(simulated_log("gelatin-160", 1, 5), path)
    return path


def test_stdin_stdout_subprocess(needle, trial, log_path):
    msgs = events(trial)[:800]
    text = "".join(json.dumps(m) + "\n" for m in msgs) + "garbage\n"
    proc = subprocess.run(_cli("stream", "--needle", str(log_path)), input=text, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    replies = [json.loads(ln) for ln in proc.stdout.splitlines()]
    assert replies[-1]["type"] == "error"
    ref, est = reference_estimates(needle, msgs)
    _check_equal([json.dumps(r) for r in replies[:-1]], ref)
    assert len(replies) == len(msgs) + 1
    last = proc.stderr.strip().splitlines()[-1]
    n_ft = sum(m["type"] == "ft" for m in msgs)
    assert last.startswith(f"stream: {len(msgs) + 1} messages in, {n_ft} estimates out, 1 bad")
    u = est.ultrasound_summary()
    assert f"ultrasound used {u['used']}, rejected {u['rejected']}, dropped {u['dropped']}" in last


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "ready" in line:
            return
    raise AssertionError(f"stream did not start: {''.join(lines)}")


@pytest.mark.slow
def test_udp_loopback_small_trial_at_1khz(needle, tmp_path):
    tr = simulate_trial("gelatin-160", rng=np.random.default_rng(7), name="t1",
                        protocol=InsertionProtocol(final_depth_m=0.02, rest_before_s=0.1, rest_after_s=0.1))
    log_path = tmp_path / "n.h5"
    from needlefuse.data import ExperimentLog

    write_log(ExperimentLog(needle=needle, trials={"t1": tr}), log_path)
    msgs = events(tr)
    # detections after the last ft sample would race the SIGTERM below (they need no reply)
    last_ft = max(i for i, m in enumerate(msgs) if m["type"] == "ft")
    msgs = msgs[: last_ft + 1]
    port_in, port_out = _free_port(), _free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # room for every reply even if the receiving thread is scheduled late (2 cores,
    # a sender and a server process): the test checks the bridge, not the test's reader
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("127.0.0.1", port_out))
    rx.settimeout(10.0)
    proc = subprocess.Popen(
        _cli("stream", "--needle", str(log_path), "--in", f"udp://127.0.0.1:{port_in}",
             "--out", f"udp://127.0.0.1:{port_out}"),
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_ready(proc)
        got: list[bytes] = []
        n_ft = sum(m["type"] == "ft" for m in msgs)

        def receive():
            try:
                while len(got) < len(msgs):  # one reply per message
                    got.append(rx.recv(65507))
            except TimeoutError:
                pass

        th = threading.Thread(target=receive)
        th.start()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        t0 = time.perf_counter()
        k = 0
        for m in msgs:
            if m["type"] == "ft":
                # steady 1 kHz, sleeping rather than spinning: a spin holds the GIL
                # and starves the receiving thread
                while (wait := t0 + k * 1e-3 - time.perf_counter()) > 0:
                    time.sleep(wait)
                k += 1
            tx.sendto(json.dumps(m).encode(), ("127.0.0.1", port_in))
        th.join(timeout=30)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.close()
    assert proc.returncode == 0, err
    ref, _ = reference_estimates(needle, msgs)
    assert len(got) == len(msgs)  # none lost
    _check_equal(got, ref)
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"stream: {len(msgs)} messages in, {n_ft} estimates out, 0 bad"), last


@pytest.mark.slow
def test_sigint_while_waiting_on_stdin_prints_the_summary(log_path):
    proc = subprocess.Popen(_cli("stream", "--needle", str(log_path)), stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_ready(proc)
        proc.stdin.write(json.dumps({"type": "ft", "time_s": 0.0, "depth_m": 0.01, "wrench": [0] * 6}) + "\n")
        proc.stdin.flush()
        assert json.loads(proc.stdout.readline())["type"] == "estimate"
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert err.strip().splitlines()[-1].startswith("stream: 1 messages in, 1 estimates out, 0 bad")


@pytest.mark.slow
def test_bad_options(log_path, tmp_path):
    r = subprocess.run(_cli("stream", "--needle", str(log_path), "--in", "tcp://x:1"), capture_output=True,
                       text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "udp://HOST:PORT" in r.stderr
    (tmp_path / "bad.h5").write_bytes(b"not hdf5")
    r = subprocess.run(_cli("stream", "--needle", str(tmp_path / "bad.h5")), capture_output=True, text=True,
                       timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 3 and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run(_cli("stream", "--needle", str(log_path), "--variant", "model1"), capture_output=True,
                       text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2, r.stderr


@pytest.mark.slow
@pytest.mark.skipif(os.name != "posix", reason="signals")
def test_sigterm_on_udp_without_messages(log_path):
    port = _free_port()
    proc = subprocess.Popen(_cli("stream", "--needle", str(log_path), "--in", f"udp://127.0.0.1:{port}"),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        _wait_ready(proc)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0
    assert err.strip().splitlines()[-1].startswith("stream: 0 messages in, 0 estimates out, 0 bad")


def test_template_force_reaches_the_estimator(needle):
    # a sensorised template: the bridge hands template_force to add_ft, the result is
    # what the estimator gives when fed directly
    gap = 0.02
    msgs = []
    for k in range(300):
        depth = 0.03 + 1e-4 * k
        msgs.append({"type": "ft", "time_s": k * 1e-3, "depth_m": depth,
                     "wrench": [0.0, 0.05, 0.0, -0.011, 0.0, 0.0], "template_force": [0.0, -0.01]})
    bridge = StreamBridge(OnlineEstimator(needle, "kf", planes=2, template_gap_m=gap))
    direct = OnlineEstimator(needle, "kf", planes=2, template_gap_m=gap)
    for m in msgs:
        r = json.loads(bridge.handle(json.dumps(m)))
        e = direct.add_ft(m["time_s"], m["depth_m"], m["wrench"], 0.0, template_force=m["template_force"])
        assert r["type"] == "estimate" and r["tip_m"] == pytest.approx(e.tip_m, abs=1e-12)
