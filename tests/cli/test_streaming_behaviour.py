"""The stream's message handling (cli/_streaming.py): behaviours that a seeded mutation sample
(seed 2412, docs/testing.md) found untested.

Truth: the protocol as docs/stream.md states it, and latencies worked out by hand from the
histogram's bins (1/32 octave: bin [m << e, (m + 1) << e) with 32 <= m < 64).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time

import pytest

from needlefuse.cli._streaming import (
    LatencyHistogram,
    StreamBridge,
    _UdpIn,
    parse_udp,
    serve,
    stream_needle,
)
from needlefuse.fusion import OnlineEstimator
from needlefuse.model import Needle, ParameterError

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
FT = {"type": "ft", "time_s": 0.0, "depth_m": 0.05, "wrench": [0.0, 0.05, 0.0, -0.0121375, 0.0, 0.0]}


def _bridge() -> StreamBridge:
    return StreamBridge(OnlineEstimator(NEEDLE, "kf"))


def _reply(bridge: StreamBridge, msg: dict) -> dict:
    return json.loads(bridge.handle(json.dumps(msg)))


@pytest.mark.parametrize(
    ("msg", "text"),
    [(dict(FT, time_s=None), "ft message: time_s must be a number, got null"),
     (dict(FT, depth_m=None), "ft message: missing 'depth_m'"),
     ({"type": "us", "time_s": 0.1, "z_m": None, "deflection_m": 0.0},
      "us message: z_m must be a number, got null"),
     ({"type": "us", "time_s": 0.1, "z_m": 0.1, "deflection_m": [0.0]},
      "us message: deflection_m must be a number, got an array"),
     ({"type": None}, "unknown message type null")],
    ids=["ft-time-null", "ft-depth-null", "us-z-null", "us-deflection-array", "type-null"],
)
def test_a_null_value_is_called_null_in_the_error(msg, text):
    """JSON's ``null`` is named as such (docs/stream.md: the reply says what was wrong), not
    "an object"; a null depth counts as missing."""
    r = _reply(_bridge(), msg)
    assert r["type"] == "error" and r["message"].startswith(text), r


def test_the_histogram_s_minimum_is_exact_and_bounds_the_low_percentiles():
    """1007 ns lies in the bin [992, 1008) ns (m = 62, e = 4), whose midpoint is 1000 ns: below
    every latency counted.  A percentile is never read below the exact minimum."""
    h = LatencyHistogram()
    for ns in (5000, 1007, 1007):
        h.add(ns)
    assert h.min_ns == 1007 and h.max_ns == 5000 and h.count == 3
    assert h.percentile_ns(1) == 1007.0  # rank 1: the order statistic 1007, not the midpoint 1000
    assert h.percentile_ns(50) == 1007.0  # rank 2, the same bin
    assert h.percentile_ns(100) == 5000.0


class _SignalWhileWaiting:
    """A source that gets SIGINT while serve waits in it for the next message (as Ctrl-C on a
    quiet stdin or UDP port), then would deliver one message after a pause."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []
        self.delivered = False

    def messages(self):
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)  # the handler must have ended the wait before this
        self.delivered = True
        yield (json.dumps(FT) + "\n").encode()

    def send(self, data: bytes) -> None:
        self.sent.append(data)

    def close(self) -> None:
        pass


def test_a_signal_while_waiting_for_input_ends_the_stream_at_once():
    """docs/stream.md: the stream ends on SIGINT/SIGTERM, also while no message comes.  The
    handler interrupts the wait; it does not wait for a message that may never come."""
    io = _SignalWhileWaiting()
    before = signal.getsignal(signal.SIGINT)
    summary = serve(NEEDLE, "kf", io, io, handle_signals=True)
    assert signal.getsignal(signal.SIGINT) is before  # the handler put back
    assert not io.delivered and io.sent == [] and summary.messages_in == 0


@pytest.mark.parametrize(
    ("spec", "expected"),
    [("udp://127.0.0.1:9000", ("127.0.0.1", 9000)), ("udp://localhost:0", ("localhost", 0)),
     ("udp://[::1]:65535", ("::1", 65535))],
)
def test_a_udp_endpoint_is_host_and_port(spec, expected):
    """docs/stream.md: ``udp://HOST:PORT`` (an IPv6 host in brackets)."""
    assert parse_udp(spec) == expected


@pytest.mark.parametrize("spec", ["udp://127.0.0.1", "udp://:9000", "udp://host:65536", "udp://host:9x",
                                  "tcp://host:9000", "127.0.0.1:9000"])
def test_a_udp_endpoint_without_host_or_valid_port_is_a_usage_error(spec):
    with pytest.raises(ParameterError) as info:
        parse_udp(spec)
    assert spec in str(info.value) and "udp://HOST:PORT" in str(info.value)


def test_stream_needle_is_the_log_s_needle(short_log, short_log_path):
    got = stream_needle(short_log_path)
    assert isinstance(got, Needle) and got == short_log.needle


@pytest.mark.parametrize("horizon", [0.0, -1.0, float("inf"), float("nan")])
def test_the_ft_horizon_must_be_finite_and_positive(horizon):
    with pytest.raises(ParameterError, match="ft_horizon_s must be finite and > 0"):
        StreamBridge(OnlineEstimator(NEEDLE, "kf"), ft_horizon_s=horizon)
    assert StreamBridge(OnlineEstimator(NEEDLE, "kf"), ft_horizon_s=1e-9).horizon == 1e-9


def _trial_messages(n_ft: int, late_t: float, future_t: float | None) -> list[dict]:
    """n_ft ft samples 1 ms apart, a detection of an earlier sample (late: applied at once) and,
    optionally, one ahead of the newest sample (pending)."""
    msgs = [dict(FT, time_s=0.001 * k) for k in range(n_ft)]
    msgs.append({"type": "us", "time_s": late_t, "z_m": 0.15, "deflection_m": 1e-4, "sigma_m": 2e-4})
    if future_t is not None:
        msgs.append({"type": "us", "time_s": future_t, "z_m": 0.15, "deflection_m": 1e-4, "sigma_m": 2e-4})
    return msgs


def _direct(msgs: list[dict]) -> dict[str, int]:
    """The estimator fed without the bridge: its own counts."""
    est = OnlineEstimator(NEEDLE, "kf-us")
    for m in msgs:
        if m["type"] == "ft":
            est.add_ft(m["time_s"], m["depth_m"], m["wrench"])
        else:
            est.add_us(m["time_s"], m["z_m"], m["deflection_m"], m["sigma_m"])
    return est.ultrasound_summary()


def test_the_detection_counts_add_up_over_a_reset_and_pending_ones_count_as_dropped():
    """docs/stream.md: the summary counts detections since the start of the stream, over every
    reset; a reset drops what was pending."""
    first = _trial_messages(50, 0.02, 0.055)
    second = _trial_messages(30, 0.01, None)
    a, b = _direct(first), _direct(second)
    assert a["pending"] == 1 and a["used"] + a["rejected"] == 1 and b["pending"] == 0  # the setup
    bridge = StreamBridge(OnlineEstimator(NEEDLE, "kf-us"))
    for m in [*first, {"type": "reset"}, *second]:
        assert _reply(bridge, m)["type"] != "error"
    assert bridge.us_summary() == {
        "used": a["used"] + b["used"], "rejected": a["rejected"] + b["rejected"],
        "dropped": a["dropped"] + a["pending"] + b["dropped"], "pending": 0,
    }


def test_a_udp_message_s_time_is_its_arrival_not_its_reading():
    """The kernel's arrival stamp (Linux, SO_TIMESTAMPNS), on the ``time.time_ns`` clock: the
    latency includes the wait in the socket's queue.  Without a stamp (another system, or the
    first datagrams while the kernel switches its stamping on) the moment it was read."""
    src = _UdpIn("127.0.0.1", 0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    queued = []
    try:
        it = src.messages()
        for k in range(3):
            sent_ns = time.time_ns()
            tx.sendto(b'{"type": "hello"}', src.address)
            time.sleep(0.05 * (k + 1))  # queued, unread
            read_ns = time.time_ns()
            assert next(it) == b'{"type": "hello"}'
            # (1 ms: the kernel's stamp and time.time_ns read the same clock at different points)
            assert sent_ns - 1_000_000 <= src.last_ns <= time.time_ns(), (k, sent_ns, src.last_ns)
            queued.append(src.last_ns < read_ns)
    finally:
        tx.close()
        src.close()
    if src.stamped:
        assert any(queued)  # at least one stamped on arrival, before it was read


class _Tap:
    def __init__(self) -> None:
        self.us: list[dict] = []

    def offer(self, kind: str, rec: dict) -> None:
        if kind == "us":
            self.us.append(rec)

    def wants_shape(self) -> bool:
        return False

    def offer_shape(self, est: object) -> None:
        pass


class _Feed:
    def __init__(self, msgs: list[dict]) -> None:
        self.lines = [json.dumps(m).encode() for m in msgs]
        self.sent: list[bytes] = []

    def messages(self):
        yield from self.lines

    def send(self, data: bytes) -> None:
        self.sent.append(data)

    def close(self) -> None:
        pass


def test_a_late_detection_held_for_the_first_update_is_late_in_the_view_not_rejected():
    """Before the first force/torque update (here every sample dropped: null wrench) a
    detection is held, neither used nor rejected (OnlineEstimator.ultrasound_summary): the
    live view must not show it as rejected by the gate."""
    msgs = [dict(FT, time_s=0.001 * k, wrench=[None] * 6) for k in range(20)]
    msgs.append({"type": "us", "time_s": 0.005, "z_m": 0.15, "deflection_m": 1e-4, "sigma_m": 2e-4})
    tap, io = _Tap(), _Feed(msgs)
    summary = serve(NEEDLE, "kf-us", io, io, handle_signals=False, tap=tap)
    assert summary.us == {"used": 0, "rejected": 0, "dropped": 0, "pending": 1}  # held
    assert json.loads(io.sent[-1])["status"] == "applied"
    assert [r["status"] for r in tap.us] == ["late"]


# -- survivors of a second fresh sample (seed 3141) ------------------------------------------


@pytest.mark.parametrize(
    ("msg", "text"),
    [({"type": "ft", "depth_m": 0.05, "wrench": [0.0] * 6}, "ft message: missing 'time_s'"),
     ({"type": "us", "time_s": 0.1, "deflection_m": 0.0}, "us message: missing 'z_m'"),
     ({"type": "us", "time_s": 0.1, "z_m": 0.1}, "us message: missing 'deflection_m'")],
    ids=["ft-time", "us-z", "us-deflection"],
)
def test_a_missing_key_is_called_missing_not_null(msg, text):
    """A key that is not there is missing; one that is there as null is not a number (above)."""
    r = _reply(_bridge(), msg)
    assert r["type"] == "error" and r["message"] == text, r


def test_the_latency_percentiles_in_microseconds():
    """The summary's figures are in µs: 5000 ns is 5 µs (not 5·10^6)."""
    h = LatencyHistogram()
    for ns in (5000, 1007, 1007):
        h.add(ns)
    assert h.percentile_us(100) == 5.0 and h.percentile_us(50) == 1.007


def test_serve_gives_the_garbage_collector_back():
    """The loop runs with the collector off (no pauses); the program after it gets it back."""
    import gc

    assert gc.isenabled()
    io = _Feed([FT])
    serve(NEEDLE, "kf", io, io, handle_signals=False)
    assert gc.isenabled() and len(io.sent) == 1
