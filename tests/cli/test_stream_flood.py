"""``needlefuse stream`` in bounded memory (issue 20): RSS flat over a long flood of valid and
hostile messages.  The 10^6-message run with every estimate checked against OnlineEstimator is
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
