"""``needlefuse stream`` under a flood (issue 20): RSS flat over a long flood of valid and
hostile messages; a UDP burst at full rate leaves the server answering.  The 10^6-message
run with every estimate checked against OnlineEstimator is
``benchmarks/bench_stream.py --flood 1000000`` (docs/performance.md); this is its short form."""

from __future__ import annotations

import os

import pytest

from needlefuse.cli._streaming import MAX_MESSAGE_BYTES, serve


def _rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="RSS read from /proc")
def test_rss_stays_flat_over_a_long_flood():
    from needlefuse.model import Needle

    needle = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
    n = 300_000
    hostile = [b"[" * 1000, bytes(range(256)), b"x" * (MAX_MESSAGE_BYTES + 10),
               b'{"type": "ft", "time_s": 1.7e9, "depth_m": 0.05, "wrench": [0, 0, 0, 0, 0, 0]}']
    head = b'{"type": "ft", "time_s": '
    tail = b', "depth_m": 0.05, "wrench": [0.0, 0.05, 0.0, -0.0121375, 0.0, 0.0]}'

    def messages():
        for k in range(n // 2):
            yield head + repr(k * 1e-3).encode() + tail
            yield hostile[k % len(hostile)]

    rss = {}

    class Sink:
        count = 0

        def send(self, data):
            self.count += 1
            if self.count in (n // 4, n):
                rss[self.count] = _rss_mb()

        def close(self):
            pass

    class Source:
        def messages(self):
            return messages()

        def close(self):
            pass

    summary = serve(needle, "kf", Source(), Sink(), handle_signals=False)
    assert summary.messages_in == n and summary.estimates_out == n // 2 and summary.bad == n // 2
    assert summary.latency.count == n // 2
    # 112k estimates between the two readings: a latency list (the old 39 bytes a message)
    # alone would add 4.4 MB
    assert rss[n] - rss[n // 4] < 2.0, rss


@pytest.mark.slow
def test_a_udp_burst_of_hostile_datagrams_leaves_the_server_answering(short_log_path):
    # rate: datagrams as fast as a socket sends them (the kernel may drop some: UDP), hostile
    # ones among them; afterwards the server still answers, and exits 0 with its summary
    import re
    import signal
    import socket
    import subprocess
    import sys
    import threading
    import time

    def free_port():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    port_in, port_out = free_port(), free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("127.0.0.1", port_out))
    rx.settimeout(0.2)
    proc = subprocess.Popen([sys.executable, "-m", "needlefuse.cli", "stream", "--needle",
                             str(short_log_path), "--in", f"udp://127.0.0.1:{port_in}",
                             "--out", f"udp://127.0.0.1:{port_out}"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    hello_back = threading.Event()

    def receive():
        while not hello_back.is_set():
            try:
                data = rx.recv(65536)
            except TimeoutError:
                continue
            if data.startswith(b'{"type":"hello"') and b'"seq":424242' in data:
                hello_back.set()

    th = threading.Thread(target=receive, daemon=True)
    try:
        while "ready" not in (line := proc.stderr.readline()):
            assert line, "stream did not start"
        th.start()
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        burst = [b"[" * 1024, bytes(range(256)) * 4, b"x" * 9000, b"",
                 b'{"type": "ft", "time_s": 1.7e9, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}',
                 b'{"type": "ft", "time_s": 0.0, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}']
        n = 20000
        for k in range(n):
            tx.sendto(burst[k % len(burst)], ("127.0.0.1", port_in))
        deadline = time.monotonic() + 60
        hellos = 0
        while not hello_back.wait(0.5) and time.monotonic() < deadline:
            tx.sendto(b'{"type": "hello", "protocol": 1, "seq": 424242}', ("127.0.0.1", port_in))
            hellos += 1
        assert hello_back.is_set(), "no answer after the burst"
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=60)[1]
    finally:
        hello_back.set()
        if proc.poll() is None:
            proc.kill()
        rx.close()
    assert proc.returncode == 0, err
    m = re.match(r"stream: (\d+) messages in, (\d+) estimates out, (\d+) bad", err.strip().splitlines()[-1])
    assert m, err
    got, estimates, bad = (int(v) for v in m.groups())
    # every message that was neither the one valid ft nor a hello was answered as bad
    assert got <= n + hellos and estimates <= 1 and 0 < got - estimates - hellos <= bad <= got - estimates
