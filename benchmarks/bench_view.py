"""``needlefuse stream --view``: the stream's p99 latency with a browser attached to the live page,
against the same run without the view (issue 21: within 10 %), and no estimate lost or changed.

A UDP client sends a simulated insertion's F/T samples at a steady 1 kHz (detections when
available) as benchmarks/bench_stream.py does; the server's summary line gives its latency
(datagram arrival to estimate sent).  Runs alternate (without, with, without, with, ...) so
that the machine's load drifts over both alike; the medians over rounds are compared.  With
the view, headless Chromium (the distribution's, through selenium) shows the page all along.

Needs the stream's ``--view`` (``serve(tap=...)``); run:
``python benchmarks/bench_view.py [--duration 20] [--rounds 3]``
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import json
import math
import os
import platform
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _pacing import send_paced  # (this folder: on sys.path when run as a script)

from needlefuse.data import ExperimentLog, InsertionProtocol, paper_needle, simulate_trial, write_log

_HERE = Path(__file__).resolve().parent
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def _bench_stream():
    spec = importlib.util.spec_from_file_location("bench_stream", _HERE / "bench_stream.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _browser(url: str, profile: Path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ.setdefault("SE_OFFLINE", "true")
    opts = webdriver.ChromeOptions()
    opts.binary_location = "/usr/bin/chromium"
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1400,1000"):
        opts.add_argument(arg)
    driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
    driver.get(url)
    return driver


def one_run(log_path: Path, msgs, needle, *, view: bool, rate_hz: float = 1000.0) -> dict:
    """One stream run: server p50/p99 (µs), estimates lost, estimates not equal to OnlineEstimator."""
    n_ft = sum(1 for is_ft, _ in msgs if is_ft)
    port_in, port_out = _free_port(), _free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind(("127.0.0.1", port_out))
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cmd = [sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(log_path),
           "--in", f"udp://127.0.0.1:{port_in}", "--out", f"udp://127.0.0.1:{port_out}"]
    if view:
        cmd += ["--view", "--view-port", str(_free_port(socket.SOCK_STREAM))]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    url = None
    seen: list[str] = []
    while True:
        line = proc.stderr.readline()
        if not line:
            raise SystemExit(f"stream did not start (exit {proc.wait()}): {seen}")
        seen.append(line)
        if url is None and (m := re.search(r"(http://\S+)", line)):
            url = m.group(1).rstrip(".,;)")
        if "ready" in line and line.startswith("stream:") and (url is not None or not view):
            break
    driver = None
    if view:
        driver = _browser(url, Path(tempfile.mkdtemp(prefix="bench-view-chromium-")))
        time.sleep(2.0)  # the page loaded and its session streaming
    replies: list[bytes] = []

    def drain() -> None:
        while True:
            try:
                data = rx.recv(65507)
            except BlockingIOError:
                return
            if data.startswith((b'{"type":"estimate"', b'{"type": "estimate"')):  # protocol 1: compact
                replies.append(data)

    send_paced(msgs, rate_hz, lambda data: tx.sendto(data, ("127.0.0.1", port_in)), drain)
    end = time.perf_counter_ns() + 1_000_000_000
    while time.perf_counter_ns() < end and len(replies) < n_ft:
        drain()
    page = None
    if driver is not None:
        page = driver.execute_script(
            "function f(r,s){const e=r.querySelector(s);if(e)return e;for(const n of r.querySelectorAll('*'))"
            "{if(n.shadowRoot){const g=f(n.shadowRoot,s);if(g)return g;}}return null;}"
            "const e=f(document,'#nf-samples');return e?e.textContent:null;")
        driver.quit()
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=60)[1]
    summary = [ln for ln in err.splitlines() if ln.startswith("stream:")][-1]
    m = re.search(r"p50 (\d+) us, p99 (\d+) us", summary)
    from needlefuse.fusion import OnlineEstimator

    est = OnlineEstimator(needle, "kf-us")  # as the stream on a 1.0 log: planar
    mismatched = j = 0
    for is_ft, data in msgs:
        msg = json.loads(data)
        if not is_ft:
            est.add_us(msg["time_s"], msg["z_m"], msg["deflection_m"], msg["sigma_m"])
            continue
        e = est.add_ft(msg["time_s"], msg["depth_m"], [math.nan if v is None else v for v in msg["wrench"]])
        if j < len(replies):
            r = json.loads(replies[j])
            tip = r["tip_m"]
            if r["time_s"] != e.time_s or (tip is None) != math.isnan(e.tip_m) or (
                    tip is not None and abs(tip - e.tip_m) > 1e-12):
                mismatched += 1
        j += 1
    return {"view": view, "p50_us": int(m.group(1)), "p99_us": int(m.group(2)), "lost": n_ft - len(replies),
            "mismatched": mismatched, "page_samples": page, "ft_sent": n_ft}


def main(duration_s: float = 20.0, rounds: int = 3) -> dict:
    from needlefuse.cli._streaming import serve

    if "tap" not in inspect.signature(serve).parameters:
        raise SystemExit("bench_view: this needlefuse's stream has no --view yet (serve() takes no tap)")
    protocol = InsertionProtocol(final_depth_m=0.14, speed_m_per_s=0.13 / max(duration_s - 1.0, 1.0))
    trial = simulate_trial("gelatin-160", rng=np.random.default_rng(12), name="t1", protocol=protocol)
    needle = paper_needle()
    tmp = Path(tempfile.mkdtemp(prefix="bench-view-"))
    log_path = tmp / "needle.h5"
    write_log(ExperimentLog(needle=needle, trials={"t1": trial}), log_path)
    msgs = _bench_stream()._messages(trial)
    runs = []
    for _ in range(rounds):
        for view in (False, True):
            r = one_run(log_path, msgs, needle, view=view)
            print(json.dumps(r), flush=True)
            runs.append(r)
    without = float(np.median([r["p99_us"] for r in runs if not r["view"]]))
    with_view = float(np.median([r["p99_us"] for r in runs if r["view"]]))
    return {
        "duration_s": duration_s, "rounds": rounds,
        "p99_us_without_view": without, "p99_us_with_browser": with_view,
        "ratio": with_view / without,
        "lost": sum(r["lost"] for r in runs), "mismatched": sum(r["mismatched"] for r in runs),
        "page_counts_every_sample": all(r["page_samples"] == str(r["ft_sent"]) for r in runs if r["view"]),
        "python": platform.python_version(), "machine": platform.machine(),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of 1 kHz F/T per run (default 20)")
    ap.add_argument("--rounds", type=int, default=3, help="runs without and with the view (default 3 each)")
    args = ap.parse_args()
    res = main(args.duration, args.rounds)
    for key, value in res.items():
        print(f"{key:>26}: {value}")
    ok = res["ratio"] <= 1.10 and res["lost"] == 0 and res["mismatched"] == 0
    print("target (p99 with a browser within 10 %, none lost, all equal):", "met" if ok else "NOT met")
