"""``needlefuse stream`` over UDP loopback: a client sends a simulated insertion's F/T samples
at a steady 1 kHz (detections when they become available) and receives the estimates.

Target (issue 12): latency from receiving an ft datagram to sending its estimate (measured by
the server, its summary line) p99 <= 1 ms over 60 s, no message lost.  The client also
reports its own round trip (send to the kernel's receive stamp of the reply) and how late
its sends were, and checks every estimate against ``OnlineEstimator`` fed the same samples
(its default, planar, as the stream's since protocol 1).

``--inprocess``: the in-process handling of one ft message (parse, step, serialise:
``StreamBridge.handle``) side by side with a bare ``OnlineEstimator.add_ft`` on the same
samples, and the parts that are not the step (issue 19: handle <= 15 us median).

``--flood N``: N messages (10^6 for issue 20) through ``serve`` in process, a third of them
hostile (malformed, nested, oversized, epoch-stamped); every estimate compared with
``OnlineEstimator`` fed the valid ones, RSS (/proc/self/statm) sampled as it runs (target: flat
within 10 MB).

Run: ``python benchmarks/bench_stream.py [--duration 60] [--inprocess] [--flood 1000000]``
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import re
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _pacing import send_paced  # (this folder: on sys.path when run as a script)
from _proc import rss_mb

from needlefuse.data import ExperimentLog, InsertionProtocol, simulate_trial, write_log

#: Linux's SO_TIMESTAMPNS (socket module may not export it).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _messages(trial) -> list[tuple[bool, bytes]]:
    """(is_ft, datagram) in live order: ft at its time, a detection when it is available."""
    ft, us = trial.ft, trial.us
    ev = [(float(t), 0, k) for k, t in enumerate(ft.time_s)]
    ev += [(float(a), 1, j) for j, a in enumerate(us.available_s)]
    ev.sort()
    out = []
    for _, kind, i in ev:
        if kind == 0:
            w = [None if math.isnan(v) else float(v) for v in ft.wrench[i]]
            m = {"type": "ft", "time_s": float(ft.time_s[i]), "depth_m": float(ft.depth_m[i]), "wrench": w}
        else:
            m = {"type": "us", "time_s": float(us.time_s[i]), "z_m": float(us.z_m[i]),
                 "deflection_m": float(us.deflection_m[i]), "sigma_m": float(us.sigma_m[i])}
        out.append((kind == 0, json.dumps(m).encode()))
    return out


def main(duration_s: float = 60.0, rate_hz: float = 1000.0, variant: str = "kf-us") -> dict:
    # the simulator starts ~10 mm deep and rests 1 s in all: ~duration_s of samples
    protocol = InsertionProtocol(final_depth_m=0.14, speed_m_per_s=0.13 / max(duration_s - 1.0, 1.0))
    trial = simulate_trial("gelatin-160", rng=np.random.default_rng(12), name="t1", protocol=protocol)
    from needlefuse.data import paper_needle

    needle = paper_needle()
    msgs = _messages(trial)
    n_ft = sum(1 for is_ft, _ in msgs if is_ft)
    tmp = Path(tempfile.mkdtemp(prefix="bench-stream-"))
    log_path = tmp / "needle.h5"
    write_log(ExperimentLog(needle=needle, trials={"t1": trial}), log_path)

    port_in, port_out = _free_port(), _free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
    rx.bind(("127.0.0.1", port_out))
    rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    rx.setblocking(False)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    proc = subprocess.Popen(
        [sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(log_path), "--variant", variant,
         "--in", f"udp://127.0.0.1:{port_in}", "--out", f"udp://127.0.0.1:{port_out}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    while "ready" not in (line := proc.stderr.readline()):
        if not line:
            raise SystemExit(f"stream did not start (exit {proc.wait()})")

    sent_ns = np.zeros(n_ft, dtype=np.int64)
    recv_ns = np.zeros(n_ft, dtype=np.int64)
    late_ns = np.zeros(n_ft, dtype=np.int64)
    got = 0
    errors = 0
    replies: list[bytes] = []

    def drain() -> None:
        nonlocal got, errors
        while True:
            try:
                data, anc, _, _ = rx.recvmsg(65507, socket.CMSG_SPACE(16))
            except BlockingIOError:
                return
            # the kernel's receive time: not when this (sleeping) client got round to reading it
            now = time.time_ns()
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                    sec, nsec = struct.unpack("qq", payload[:16])
                    now = sec * 1_000_000_000 + nsec
            # one reply per message (protocol 1): estimates, detections' statuses, errors
            if data.startswith(b'{"type":"estimate"'):
                if got < n_ft:
                    recv_ns[got] = now
                    replies.append(data)
                got += 1
            elif data.startswith(b'{"type":"error"'):
                errors += 1

    def on_ft(k: int, late: int) -> None:
        late_ns[k] = late
        sent_ns[k] = time.time_ns()

    send_paced(msgs, rate_hz, lambda data: tx.sendto(data, ("127.0.0.1", port_in)), drain, on_ft)
    end = time.perf_counter_ns() + 500_000_000
    while time.perf_counter_ns() < end and got < n_ft:
        drain()
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=60)[1]
    summary = err.strip().splitlines()[-1] if err.strip() else ""
    m = re.search(r"p50 (\d+) us, p99 (\d+) us", summary)
    # estimates come back in order (one socket, one loop): the k-th reply answers the k-th ft message
    n = min(got, n_ft)
    rtt_us = (recv_ns[:n] - sent_ns[:n]) / 1e3
    # every estimate against OnlineEstimator fed the same samples in the same order, in process
    from needlefuse.fusion import OnlineEstimator

    est = OnlineEstimator(needle, variant)  # planar, the default of both
    mismatched = 0
    j = 0
    for is_ft, data in msgs:
        m_in = json.loads(data)
        if not is_ft:
            est.add_us(m_in["time_s"], m_in["z_m"], m_in["deflection_m"], m_in["sigma_m"])
            continue
        w = [math.nan if v is None else v for v in m_in["wrench"]]
        e = est.add_ft(m_in["time_s"], m_in["depth_m"], w)
        if j < len(replies):
            r = json.loads(replies[j])
            if (r["time_s"] != e.time_s or abs(r["tip_m"] - e.tip_m) > 1e-12
                    or abs(r["tip_sigma_m"] - e.tip_sigma_m) > 1e-12):
                mismatched += 1
        j += 1
    result = {
        "duration_s": round(n_ft / rate_hz, 3),
        "rate_hz": rate_hz,
        "ft_sent": n_ft,
        "messages_sent": len(msgs),
        "estimates_received": got,
        "lost": n_ft - got,
        "error_replies": errors,
        "estimates_off_by_more_than_1e-12_m": mismatched,
        "server_p50_us": int(m.group(1)) if m else None,
        "server_p99_us": int(m.group(2)) if m else None,
        "client_rtt_p50_us": float(np.percentile(rtt_us, 50)) if n else None,
        "client_rtt_p99_us": float(np.percentile(rtt_us, 99)) if n else None,
        "client_send_late_p99_us": float(np.percentile(late_ns / 1e3, 99)),
        "server_summary": summary,
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    return result


def inprocess(n: int = 20000, repeat: int = 5, variant: str = "kf-us") -> dict:
    """Median µs per ft message: handle (parse + step + serialise) vs a bare add_ft, side by side."""
    import orjson

    from needlefuse.cli._streaming import StreamBridge
    from needlefuse.data import paper_needle
    from needlefuse.fusion import OnlineEstimator

    trial = simulate_trial("gelatin-160", rng=np.random.default_rng(1), name="t1")
    needle = paper_needle()
    ft = trial.ft
    n = min(n, ft.time_s.size, 50_000)  # within the ft horizon of the stub's time 0
    raws = []
    for i in range(n):
        w = [None if math.isnan(v) else float(v) for v in ft.wrench[i]]
        raws.append(json.dumps({"type": "ft", "time_s": float(ft.time_s[i]), "depth_m": float(ft.depth_m[i]),
                                "wrench": w}).encode())
    args = [(float(ft.time_s[i]), float(ft.depth_m[i]), ft.wrench[i].tolist()) for i in range(n)]
    clock = time.perf_counter_ns
    rows: dict[str, list[float]] = {"handle": [], "add_ft": [], "handle, stub estimator": [],
                                    "orjson.loads": [], "orjson.dumps": [],
                                    "json.loads (stdlib)": [], "json.dumps (stdlib)": []}
    reply = {"type": "estimate", "time_s": 1.25, "depth_m": 0.0325, "tip_m": 0.0012345678901234567,
             "tip_sigma_m": 0.00031234567890123456, "tip_x_m": math.nan, "tip_x_sigma_m": math.nan,
             "skipped": False}
    opt = orjson.OPT_APPEND_NEWLINE | orjson.OPT_SERIALIZE_NUMPY
    import gc

    gc.disable()  # as in the stream's loop (serve): no collector pauses in the figures
    for _ in range(repeat):
        d = np.empty(n)
        handle = StreamBridge(OnlineEstimator(needle, variant)).handle
        for i, r in enumerate(raws):
            t0 = clock()
            handle(r)
            d[i] = clock() - t0
        rows["handle"].append(float(np.median(d)) / 1e3)
        add = OnlineEstimator(needle, variant).add_ft
        for i, (t, b, w) in enumerate(args):
            t0 = clock()
            add(t, b, w)
            d[i] = clock() - t0
        rows["add_ft"].append(float(np.median(d)) / 1e3)
        # the bridge alone: the same messages to an estimator whose add_ft returns a stored estimate
        handle = StreamBridge(_StubEstimator(needle, variant)).handle
        for i, r in enumerate(raws):
            t0 = clock()
            handle(r)
            d[i] = clock() - t0
        rows["handle, stub estimator"].append(float(np.median(d)) / 1e3)
        for name, fn in (("orjson.loads", orjson.loads), ("json.loads (stdlib)", json.loads)):
            for i, r in enumerate(raws):
                t0 = clock()
                fn(r)
                d[i] = clock() - t0
            rows[name].append(float(np.median(d)) / 1e3)
        for name, fn in (("orjson.dumps", lambda o: orjson.dumps(o, option=opt)),
                         ("json.dumps (stdlib)", lambda o: (json.dumps(o) + "\n").encode())):
            for i in range(n):
                t0 = clock()
                fn(reply)
                d[i] = clock() - t0
            rows[name].append(float(np.median(d)) / 1e3)
    gc.enable()
    out = {f"{k} median us (median of {repeat})": round(float(np.median(v)), 2) for k, v in rows.items()}
    handle_us = float(np.median(rows["handle"]))
    step_us = float(np.median(rows["add_ft"]))
    out["handle - add_ft us"] = round(handle_us - step_us, 2)
    out["target (handle <= 15 us)"] = "met" if handle_us <= 15 else "NOT met"
    return out


class _StubEstimator:
    """An estimator whose add_ft costs nothing: what is left of handle is the bridge's own work."""

    def __init__(self, needle, variant: str) -> None:
        from needlefuse.fusion import Estimate, OnlineEstimator

        real = OnlineEstimator(needle, variant)
        self.planes, self.config, self.needle, self.variant = real.planes, real.config, needle, variant
        self.template_gap_m = None
        self._e = Estimate(0.0, 0.05, 1.2345678901234567e-3, 3.1234567890123456e-4, False)

    def add_ft(self, t, depth, w, roll=0.0, template_force=None):
        return self._e  # (time 0: the bridge's clock checks stay satisfied within the horizon)


def flood(n_messages: int = 1_000_000, variant: str = "kf-us", samples: int = 10) -> dict:
    """N messages through serve() in process, a third hostile; estimates checked, RSS sampled."""
    from needlefuse.cli._streaming import MAX_MESSAGE_BYTES, serve
    from needlefuse.data import paper_needle
    from needlefuse.fusion import OnlineEstimator

    needle = paper_needle()
    trial = simulate_trial("gelatin-160", rng=np.random.default_rng(3), name="t1",
                           protocol=InsertionProtocol(final_depth_m=0.08))
    cycle = [json.loads(d) for _, d in _messages(trial)]
    period = float(trial.ft.time_s[-1]) + 1e-3
    hostile = [b"[" * 1000, b"{" * 3000, bytes(range(256)) * 3, b"x" * (MAX_MESSAGE_BYTES + 500),
               b'{"type": "ft", "time_s": 1.7e9, "depth_m": 0.05, "wrench": [0, 0, 0, 0, 0, 0]}',
               b'{"type": "ft", "time_s": ' + b"[" * 900 + b"]" * 900 + b"}",
               b'{"type": "us", "time_s": 1.7e9, "z_m": 0.1, "deflection_m": 0}', b"{not json",
               b'{"type": "ft", "time_s": 1.0, "depth_m": 0.01, "wrench": [NaN, 0, 0, 0, 0, 0]}']
    good: list[dict] = []  # the valid messages in order, as the checker feeds them

    def source_messages():
        k = 0
        c = 0
        while True:
            for m in cycle:
                if k >= n_messages:
                    return
                m = dict(m, time_s=m["time_s"] + c * period)
                good.append(m)
                yield json.dumps(m).encode()
                k += 1
                if k % 2 == 0 and k < n_messages:  # one hostile message per two valid ones
                    yield hostile[(k // 2) % len(hostile)]
                    k += 1
            c += 1

    ref = OnlineEstimator(needle, variant)
    state = {"mismatched": 0, "estimates": 0, "errors": 0, "seen": 0, "rss": []}
    every = max(n_messages // samples, 1)

    class Pipe:
        def messages(self):
            return source_messages()

        def send(self, data: bytes) -> None:
            state["seen"] += 1
            if state["seen"] % every == 0:
                state["rss"].append(round(rss_mb(), 2))
            if data.startswith(b'{"type":"error"'):
                state["errors"] += 1
                return
            # the reply answers the newest valid message: feed it to the reference
            m = good.pop()
            if m["type"] == "us":
                ref.add_us(m["time_s"], m["z_m"], m["deflection_m"], m.get("sigma_m"))
                return
            w = [math.nan if v is None else v for v in m["wrench"]]
            e = ref.add_ft(m["time_s"], m["depth_m"], w)
            r = json.loads(data)
            state["estimates"] += 1
            if (r["time_s"] != e.time_s or not _close(r["tip_m"], e.tip_m)
                    or not _close(r["tip_sigma_m"], e.tip_sigma_m)):
                state["mismatched"] += 1

        def close(self) -> None:
            pass

    pipe = Pipe()
    rss0 = rss_mb()
    t0 = time.perf_counter()
    summary = serve(needle, variant, pipe, pipe, handle_signals=False)
    wall = time.perf_counter() - t0
    rss = state["rss"]
    growth = max(rss) - min(rss) if rss else math.nan
    return {
        "messages": summary.messages_in, "estimates": summary.estimates_out, "bad": summary.bad,
        "estimates_off_by_more_than_1e-12_m": state["mismatched"], "wall_s": round(wall, 1),
        "us_per_message": round(wall / max(summary.messages_in, 1) * 1e6, 2),
        "rss_mb_before": round(rss0, 1), "rss_mb_samples": rss, "rss_growth_mb": round(growth, 2),
        "target (all equal, RSS flat within 10 MB)": "met" if state["mismatched"] == 0 and growth <= 10
        else "NOT met",
    }


def _close(a: float | None, b: float) -> bool:
    if a is None:
        return not math.isfinite(b)
    return abs(a - b) <= 1e-12


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of 1 kHz F/T (default 60)")
    ap.add_argument("--variant", default="kf-us")
    ap.add_argument("--inprocess", action="store_true", help="only the in-process cost of one ft message")
    ap.add_argument("--flood", type=int, default=0, metavar="N", help="only the flood of N messages")
    args = ap.parse_args()
    if args.inprocess or args.flood:
        res = inprocess(variant=args.variant) if args.inprocess else flood(args.flood, args.variant)
        for key, value in res.items():
            print(f"{key:>45}: {value}")
        raise SystemExit(0)
    res = main(args.duration, variant=args.variant)
    for key, value in res.items():
        print(f"{key:>26}: {value}")
    p99 = res["server_p99_us"]
    equal = res["estimates_off_by_more_than_1e-12_m"] == 0
    ok = res["lost"] == 0 and equal and p99 is not None and p99 <= 1000
    print("target (p99 <= 1 ms, none lost, all equal to OnlineEstimator):", "met" if ok else "NOT met")
