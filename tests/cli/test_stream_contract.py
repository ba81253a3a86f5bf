"""``needlefuse stream``'s protocol 1 as a contract (docs/stream.md): hostile transport (nesting,
size, binary garbage, epoch stamps), one reply per message echoing ``time_s`` and ``seq``,
``hello`` and protocol versions, ``reset``, the planar default agreeing with OnlineEstimator,
latency statistics in bounded memory, and the live view's tap.

Truth: OnlineEstimator fed the good messages directly (a second path through the library, no
bridge); numpy's order statistics for the histogram; the needle and options as constructed."""

from __future__ import annotations

import io
import json
import math
import socket
import subprocess
import sys

import numpy as np
import pytest

from needlefuse.cli._streaming import (
    MAX_MESSAGE_BYTES,
    PROTOCOL,
    LatencyHistogram,
    StreamBridge,
    _LinesIn,
    _UdpIn,
    read_stream_needle,
    serve,
)
from needlefuse.fusion import OnlineEstimator


@pytest.fixture(scope="module")
def log(simulated_log):
    return simulated_log("gelatin-160", 1, 5)


@pytest.fixture(scope="module")
def needle(log):
    return log.needle


def events(trial, n=None):
    """The trial as a live loop sees it: ft samples at their time, detections when available."""
    ft, us = trial.ft, trial.us
    ev = [(float(t), 0, k) for k, t in enumerate(ft.time_s)]
    ev += [(float(a), 1, j) for j, a in enumerate(us.available_s)]
    ev.sort()
    out = []
    for _, kind, i in ev[:n]:
        if kind == 0:
            w = [None if math.isnan(v) else float(v) for v in ft.wrench[i]]
            out.append({"type": "ft", "time_s": float(ft.time_s[i]), "depth_m": float(ft.depth_m[i]),
                        "wrench": w})
        else:
            out.append({"type": "us", "time_s": float(us.time_s[i]), "z_m": float(us.z_m[i]),
                        "deflection_m": float(us.deflection_m[i]), "sigma_m": float(us.sigma_m[i])})
    return out


def direct(needle, msgs, variant="kf-us", **kw):
    """OnlineEstimator fed the messages directly: the estimates of the ft messages."""
    est = OnlineEstimator(needle, variant, **kw)
    out = []
    for m in msgs:
        if m["type"] == "ft":
            w = [math.nan if v is None else v for v in m["wrench"]]
            out.append(est.add_ft(m["time_s"], m["depth_m"], w, m.get("roll_rad", 0.0)))
        else:
            est.add_us(m["time_s"], m["z_m"], m["deflection_m"], m.get("sigma_m"),
                       deflection_x_m=m.get("deflection_x_m"))
    return out


class _Pipe:
    """An in-memory source and sink."""

    def __init__(self, items):
        self.items = items
        self.sent: list[bytes] = []

    def messages(self):
        yield from self.items

    def send(self, data):
        self.sent.append(data)

    def close(self):
        pass


def _replies(pipe):
    return [json.loads(r) for r in pipe.sent]


def _assert_same(estimates, ref):
    assert len(estimates) == len(ref)
    for got, want in zip(estimates, ref):
        assert got["time_s"] == want.time_s and got["depth_m"] == want.depth_m
        assert abs(got["tip_m"] - want.tip_m) <= 1e-12
        assert abs(got["tip_sigma_m"] - want.tip_sigma_m) <= 1e-12
        assert got["skipped"] == bool(want.skipped)


# -- hostile transport ------------------------------------------------------------------------
HOSTILE = [
    (b"[" * 1000, "arrays and objects"),             # issue 20: was RecursionError, exit 1
    (b'{"type": "ft", "time_s": ' + b"[" * 1500 + b"]" * 1500 + b"}", "arrays and objects"),
    (b'{"type": "ft", "time_s": 1.0, "depth_m": 0.01, "wrench": ' + b"[" * 300 + b"]" * 300 + b"}",
     "arrays and objects"),
    (b"{" * 2000, "arrays and objects"),
    (b'{"type": "ft", "time_s": 1.0, "depth_m": 0.01, "wrench": [[[[[[[[[[[[[0]]]]]]]]]]]]]}', "wrench"),
    (b"\x00\xff\xfe\n\x80garbage\n\n{\n", "not JSON"),  # binary, with newlines: ONE bad message
    (b'{"type": "ft", "pad": "' + b"x" * MAX_MESSAGE_BYTES + b'"}', "longer than"),
    (b'{"type": "ft", "time_s": 1.7e9, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}', "horizon"),
    (b'{"type": "ft", "time_s": 1e400, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}', "not JSON"),
    (b'{"type": "ft", "time_s": NaN, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}', "send null"),
    # 10**400: issue 20's OverflowError in add_ft; JSON numbers must be doubles here
    (b'{"type": "ft", "time_s": 2.0, "depth_m": 1' + b"0" * 400 + b', "wrench": [0, 0, 0, 0, 0, 0]}',
     "not JSON"),
    (b'{"type": "ft", "time_s": 2.0, "depth_m": 0.01, "wrench": [1' + b"0" * 400 + b', 0, 0, 0, 0, 0]}',
     "not JSON"),
    (b'{"type": "ft", "time_s": 2.0, "depth_m": 18446744073709551615, "wrench": [0, 0, 0, 0, 0, 0]}',
     "depth_m"),
    (b'{"type": "ft", "time_s": "soon", "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}', "number"),
    (b'{"type": "ft", "time_s": true, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}', "boolean"),
    (b'{"type": "ft", "time_s": 2.0, "depth_m": 0.01, "wrench": "abcdef"}', "wrench"),
    (b'{"type": "ft", "time_s": 2.0, "depth_m": 0.01, "wrench": {"a": 1}}', "wrench"),
    (b'{"type": "us", "time_s": 1.7e9, "z_m": 0.18, "deflection_m": 0.0}', "horizon"),
    (b'{"type": "us", "time_s": 0.5, "z_m": 0.18, "deflection_m": 0.0, "sigma_m": -1}', "sigma"),
    (b'{"type": [], "time_s": 2.0}', "unknown message type"),
    (b'{"type": "ft", "seq": "one", "time_s": 2.0, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}',
     "seq"),
    (b"", "not JSON"),
    (b"\xef\xbb\xbf{}", "not JSON"),
]


def test_a_flood_of_hostile_messages_never_changes_the_estimates(needle, log):
    msgs = events(log.trials["t1"], 1500)
    good = [json.dumps(m).encode() for m in msgs]
    stream = []
    for k, line in enumerate(good):
        stream.append(line)
        if k >= 500 and k % 50 == 0:  # after 500 good ones: a clock exists to be far ahead of
            stream += [raw for raw, _ in HOSTILE]
    pipe = _Pipe(stream)
    summary = serve(needle, "kf-us", pipe, pipe, handle_signals=False)
    replies = _replies(pipe)
    assert len(replies) == len(stream)  # one reply per message, never silence
    n_bursts = sum(1 for k in range(len(good)) if k >= 500 and k % 50 == 0)
    errors = [r for r in replies if r["type"] == "error"]
    assert len(errors) == summary.bad == n_bursts * len(HOSTILE)
    for k, (raw, text) in enumerate(HOSTILE):
        assert text in errors[k]["message"], (raw[:60], errors[k])
        assert len(errors[k]["message"]) <= 300
    _assert_same([r for r in replies if r["type"] == "estimate"], direct(needle, msgs))


@pytest.mark.slow  # interpreter start-ups
def test_a_nested_line_on_stdin_is_one_error_and_the_stream_goes_on(needle, tmp_path):
    path = tmp_path / "needle.toml"
    path.write_text('format = "needlefuse-import"\nversion = 1\n[needle]\nlength_m = 0.19\n'
                    "clamp_offset_m = 0.05275\nflexural_rigidity_nm2 = 0.0207\n")
    ft = {"type": "ft", "time_s": 0.0, "depth_m": 0.05, "wrench": [0, 0.05, 0, -0.0121375, 0, 0]}
    text = ("[" * 1000 + "\n" + json.dumps(ft) + "\n" + "{" * 100000 + "\n"
            + json.dumps(dict(ft, time_s=0.001)))
    proc = subprocess.run([sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(path)],
                          input=text + "\n", capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    types = [json.loads(ln)["type"] for ln in proc.stdout.splitlines()]
    assert types == ["error", "estimate", "error", "estimate"]
    assert proc.stderr.strip().splitlines()[-1].startswith("stream: 4 messages in, 2 estimates out, 2 bad")


def test_a_udp_datagram_is_one_message(tmp_path):
    src = _UdpIn("127.0.0.1", 0)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        datagrams = [b"[" * 1024, bytes(range(256)) * 4, b'{"a": 1}\n{"b": 2}\n', b"x" * 9000, b""]
        for d in datagrams:
            tx.sendto(d, src.address)
        it = src.messages()
        got = [next(it) for _ in datagrams]
        tx.close()
    finally:
        src.close()
    assert got[:3] == datagrams[:3]
    # a long one is read cut to one byte past the limit (refused by the bridge), never split
    assert len(got[3]) == MAX_MESSAGE_BYTES + 1 and got[4] == b""
    bridge = StreamBridge(OnlineEstimator(_needle(), "kf", warm_up=False))
    assert [json.loads(bridge.handle(d))["type"] for d in got] == ["error"] * 5
    assert "longer than" in json.loads(bridge.handle(got[3]))["message"]


def _needle():
    from needlefuse.model import Needle

    return Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)


def test_a_long_line_is_read_in_bounded_pieces_and_refused():
    long_line = b'{"type": "ft", "x": "' + b"y" * 10 * MAX_MESSAGE_BYTES + b'"}\n'
    src = _LinesIn(io.BytesIO(b"\n" + long_line + b'{"type": "hello", "protocol": 1}\n'))
    got = list(src.messages())
    assert len(got) == 2 and len(got[0]) == MAX_MESSAGE_BYTES + 1
    assert got[1] == b'{"type": "hello", "protocol": 1}\n'


def test_an_epoch_stamp_is_refused_not_adopted_and_reset_starts_a_new_trial(needle, log):
    msgs = [m for m in events(log.trials["t1"], 1200) if m["type"] == "ft"]
    first, second = msgs[:600], msgs[600:]
    lines = [json.dumps(m).encode() for m in first]
    # an epoch stamp in the middle: refused; the next sample goes on as if it never came
    lines.insert(300, json.dumps(dict(first[300], time_s=1.7e9)).encode())
    # a second trial from t = 0 after a reset: a fresh estimator
    lines.append(b'{"type": "reset", "seq": 7}')
    lines += [json.dumps(dict(m, time_s=m["time_s"] - second[0]["time_s"])).encode() for m in second]
    pipe = _Pipe(lines)
    summary = serve(needle, "kf", pipe, pipe, handle_signals=False, ft_horizon_s=60.0)
    replies = _replies(pipe)
    err = replies[300]
    assert err["type"] == "error" and "horizon 60 s" in err["message"] and '"reset"' in err["message"]
    assert err["time_s"] == 1.7e9 and err["reply_to"] == "ft"
    assert replies[601] == {"type": "reset", "time_s": None, "seq": 7, "ft_samples_before": 600}
    est = [r for r in replies if r["type"] == "estimate"]
    _assert_same(est[:600], direct(needle, first, "kf"))
    shifted = [dict(m, time_s=m["time_s"] - second[0]["time_s"]) for m in second]
    _assert_same(est[600:], direct(needle, shifted, "kf"))
    assert summary.bad == 1 and summary.resets == 1 and "1 resets" in summary.line()


def test_without_reset_a_restarted_clock_is_refused_with_the_hint(needle):
    bridge = StreamBridge(OnlineEstimator(needle, "kf"))
    ft = {"type": "ft", "time_s": 5.0, "depth_m": 0.02, "wrench": [0, 0.01, 0, -0.002, 0, 0]}
    assert json.loads(bridge.handle(json.dumps(ft).encode()))["type"] == "estimate"
    r = json.loads(bridge.handle(json.dumps(dict(ft, time_s=0.0)).encode()))
    assert r["type"] == "error" and "must increase" in r["message"] and '"reset"' in r["message"]
    # the horizon is an option: 10 s allows 14.9, refuses 15.1 (from 5.0)
    bridge = StreamBridge(OnlineEstimator(needle, "kf"), ft_horizon_s=10.0)
    for t, kind in ((5.0, "estimate"), (15.1, "error"), (14.9, "estimate"), (24.95, "error")):
        assert json.loads(bridge.handle(json.dumps(dict(ft, time_s=t)).encode()))["type"] == kind, t


# -- replies echo time_s and seq; hello and protocol versions ---------------------------------
def test_every_reply_echoes_time_and_seq(needle):
    bridge = StreamBridge(OnlineEstimator(needle, "kf-us"))
    ft = {"type": "ft", "seq": 1, "time_s": 0.25, "depth_m": 0.03, "wrench": [0, 0.02, 0, -0.004, 0, 0]}
    cases = [
        (ft, "estimate"),
        ({"type": "us", "seq": 2, "time_s": 0.2, "z_m": 0.18, "deflection_m": 1e-4}, "detection"),
        ({"type": "us", "seq": 3, "time_s": 0.3, "z_m": 7.0, "deflection_m": 1e-4}, "error"),
        (dict(ft, seq=4, time_s=0.1), "error"),  # not after the previous
        ({"type": "ft", "seq": 5, "time_s": 0.5}, "error"),  # no depth
        ({"type": "sample", "seq": 2**63 - 1, "time_s": 0.5}, "error"),
        ({"type": "hello", "seq": 6, "protocol": 1}, "hello"),
    ]
    for msg, kind in cases:
        r = json.loads(bridge.handle(json.dumps(msg).encode()))
        assert r["type"] == kind, (msg, r)
        assert r["seq"] == msg["seq"]
        assert r["time_s"] == msg.get("time_s"), (msg, r)
    # without a seq there is none in the reply
    r = json.loads(bridge.handle(json.dumps(dict(ft, time_s=0.3, seq=None)).encode()))
    assert r["type"] == "estimate" and "seq" not in r


def test_detection_replies_say_what_happened(needle):
    bridge = StreamBridge(OnlineEstimator(needle, "kf-us"))
    for k in range(400):
        bridge.handle(json.dumps({"type": "ft", "time_s": k * 1e-3, "depth_m": 0.05,
                                  "wrench": [0, 0.05, 0, -0.0121375, 0, 0]}).encode())
    tip = 0.05 * 0.185**2 * (3 * 0.19 - 0.185) / (6 * needle.flexural_rigidity_nm2)

    def us(t, y):
        return json.loads(bridge.handle(json.dumps({"type": "us", "time_s": t, "z_m": 0.185,
                                                    "deflection_m": y}).encode()))["status"]

    assert us(0.3, tip) == "applied"          # acquired before the newest sample: applied now (replayed)
    assert us(0.4, tip) == "pending"          # after it: applied at the next sample
    assert us(0.35, tip + 0.05) == "applied"  # 50 mm off: applied, and the gate rejects it
    assert us(0.35 - 10.0, tip) == "dropped"  # older than the replay history
    u = bridge.est.ultrasound_summary()
    assert (u["used"], u["rejected"], u["dropped"], u["pending"]) == (1, 1, 1, 1)
    kf = StreamBridge(OnlineEstimator(needle, "kf"))
    kf.handle(b'{"type": "ft", "time_s": 0, "depth_m": 0.05, "wrench": [0, 0, 0, 0, 0, 0]}')
    r = json.loads(kf.handle(b'{"type": "us", "time_s": 0, "z_m": 0.1, "deflection_m": 0}'))
    assert r["status"] == "ignored"


def test_hello_describes_the_server(needle):
    from needlefuse import __version__

    bridge = StreamBridge(OnlineEstimator(needle, "kf", planes=2, template_gap_m=0.01),
                          ft_horizon_s=12.5, describe={"needlefuse": __version__})
    r = json.loads(bridge.handle(b'{"type": "hello", "protocol": 1, "seq": 0}'))
    assert r == {
        "type": "hello", "time_s": None, "seq": 0, "protocol": 1, "needlefuse": __version__,
        "variant": "kf", "planes": 2,
        "needle": {"length_m": needle.length_m, "clamp_offset_m": needle.clamp_offset_m,
                   "flexural_rigidity_nm2": needle.flexural_rigidity_nm2},
        "template_gap_m": 0.01, "ft_horizon_s": 12.5, "max_message_bytes": MAX_MESSAGE_BYTES,
    }
    assert PROTOCOL == 1


@pytest.mark.parametrize("msg, kind, text", [
    (b'{"type": "hello", "protocol": 2}', "hello", "newer than this server's 1"),
    (b'{"type": "hello"}', "hello", "without 'protocol'"),
    (b'{"type": "hello", "protocol": "1"}', "error", "protocol must be an integer"),
    (b'{"type": "hello", "protocol": 0}', "error", "protocol must be an integer"),
    (b'{"type": "ft", "protocol": 9, "time_s": 0, "depth_m": 0.01, "wrench": [0, 0, 0, 0, 0, 0]}',
     "estimate", "newer than this server's 1"),
    (b'{"type": "us", "protocol": 9, "time_s": 0, "z_m": 0.1, "deflection_m": 0}', "detection",
     "newer"),
])
def test_a_newer_protocol_or_none_gets_one_documented_answer(needle, msg, kind, text):
    bridge = StreamBridge(OnlineEstimator(needle, "kf"))
    pipe = _Pipe([msg])
    bridge_replies = [bridge.handle(raw) for raw in pipe.messages()]
    assert len(bridge_replies) == 1
    r = json.loads(bridge_replies[0])
    assert r["type"] == kind
    assert text in (r.get("warning") or r.get("message"))


# -- the planar default (issue 22) -------------------------------------------------------------
@pytest.mark.slow  # four stream commands in process, a log written
def test_planes_default_follows_the_needle_source(tmp_path, short_log_path):
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parents[1]))
    from _rotation import hand_trial, write_hand_log

    roll_log = write_hand_log(tmp_path / "roll.h5", [hand_trial("r1", "gel", seed=1)])
    assert read_stream_needle(roll_log)[1] is True
    assert read_stream_needle(short_log_path)[1] is False
    toml = tmp_path / "n.toml"
    toml.write_text('format = "needlefuse-import"\nversion = 1\n[needle]\nlength_m = 0.19\n'
                    "clamp_offset_m = 0.05275\nflexural_rigidity_nm2 = 0.0207\n")
    assert read_stream_needle(toml)[1] is False

    def planes(*args):
        # in process (CliRunner): the command's own choice, without four interpreter start-ups
        r = _run_cli(["stream", *args], stdin='{"type": "hello", "protocol": 1}\n')
        assert r.exit_code == 0, r.output
        hello = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        return json.loads(hello[0])["planes"]

    assert planes("--needle", str(toml)) == 1
    assert planes("--needle", str(roll_log)) == 2
    assert planes("--needle", str(toml), "--planes", "2") == 2
    assert planes("--needle", str(roll_log), "--planes", "1") == 1


def test_stream_on_planar_data_equals_the_default_online_estimator(needle, log):
    # the library's default (planes=1) and the stream's agree exactly, not to 10 um
    msgs = events(log.trials["t1"], 3000)
    pipe = _Pipe([json.dumps(m).encode() for m in msgs])
    serve(needle, "kf-us", pipe, pipe, handle_signals=False)
    _assert_same([r for r in _replies(pipe) if r["type"] == "estimate"], direct(needle, msgs))


@pytest.mark.slow  # interpreter start-ups
def test_a_toml_nested_5000_deep_is_bad_input(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    proc = subprocess.run([sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(path)],
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 3, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "nested too deeply" in lines[0]


@pytest.mark.slow  # interpreter start-ups
def test_bad_horizon_and_view_options(short_log_path):
    for args, text in ((["--ft-horizon-s", "0"], "--ft-horizon-s"), (["--ft-horizon-s", "inf"], "finite"),
                       (["--planes", "1", "--template-gap-mm", "5"], "both planes")):
        proc = subprocess.run([sys.executable, "-m", "needlefuse.cli", "stream", "--needle",
                               str(short_log_path), *args], capture_output=True, text=True, timeout=120,
                              stdin=subprocess.DEVNULL)
        assert proc.returncode == 2 and text in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1


# -- latency statistics in bounded memory -------------------------------------------------------
def test_latency_histogram_percentiles_match_the_order_statistics():
    rng = np.random.default_rng(3)
    data = np.concatenate([rng.lognormal(11.5, 0.6, 20000), rng.integers(0, 70, 300),
                           [5e9, 3e13, 2**50]]).astype(np.int64)
    h = LatencyHistogram()
    for v in data.tolist():
        h.add(v)
    assert h.count == data.size and h.max_ns == data.max() and h.min_ns == data.min()
    for q in (0.5, 1, 10, 50, 90, 99, 99.9, 100):
        exact = float(np.percentile(data, q, method="inverted_cdf"))
        got = h.percentile_ns(q)
        if exact < 64:
            assert got == exact  # one value per bin down there
        elif exact < 2**44:
            assert abs(got - exact) <= exact / 64 + 0.5, (q, got, exact)
    assert h.percentile_ns(100) == data.max()  # clamped to the exact maximum
    assert math.isnan(LatencyHistogram().percentile_us(50))
    assert len(h.counts) < 2000  # fixed, whatever the count


# -- the live view's tap ------------------------------------------------------------------------
class RecordingTap:
    def __init__(self, shape_every=3):
        self.calls: list[tuple] = []
        self.n = 0
        self.shape_every = shape_every

    def offer(self, kind, rec):
        self.calls.append((kind, dict(rec)))

    def wants_shape(self):
        self.n += 1
        return self.n % self.shape_every == 0

    def offer_shape(self, est):
        self.calls.append(("shape", est))


def test_the_tap_sees_every_message(needle):
    ft = {"type": "ft", "time_s": 0.0, "depth_m": 0.05, "wrench": [0, 0.05, 0, -0.0121375, 0, 0]}
    msgs = [json.dumps(dict(ft, time_s=k * 1e-3, seq=k)).encode() for k in range(6)]
    msgs[2] = json.dumps(dict(ft, time_s=2e-3, wrench=[None] * 6)).encode()
    msgs.insert(4, b'{"type": "us", "time_s": 0.001, "z_m": 0.185, "deflection_m": 0.0053}')
    msgs.insert(5, b'{"type": "us", "time_s": 0.001, "z_m": 9.0, "deflection_m": 0.0053}')
    msgs.insert(6, b'{"type": "us", "time_s": 0.002, "z_m": 0.185, "deflection_m": 0.08}')  # gated
    msgs.insert(7, b'{"type": "us", "time_s": 0.5, "z_m": 0.185, "deflection_m": 0.0053}')  # pending
    msgs.insert(8, b"[[[")
    tap = RecordingTap()
    pipe = _Pipe(msgs)
    est = OnlineEstimator(needle, "kf-us")
    serve(needle, "kf-us", pipe, pipe, handle_signals=False, estimator=est, tap=tap,
          clock=iter(range(0, 10**6, 1000)).__next__)
    kinds = [c[0] for c in tap.calls]
    assert kinds == ["ft", "ft", "ft", "shape", "ft", "us", "us", "bad", "us", "us", "bad", "ft", "ft",
                     "shape"]
    fts = [rec for kind, rec in tap.calls if kind == "ft"]
    replies = [r for r in _replies(pipe) if r["type"] == "estimate"]
    assert len(fts) == len(replies) == 6
    for rec, r, k in zip(fts, replies, range(6)):
        assert set(rec) == {"time_s", "depth_m", "wrench", "roll_rad", "tip_m", "tip_sigma_m", "tip_x_m",
                            "tip_x_sigma_m", "skipped", "latency_ns", "seq"}
        assert rec["time_s"] == r["time_s"] and rec["tip_m"] == r["tip_m"] and rec["roll_rad"] is None
        assert rec["seq"] == (None if k == 2 else k)
    assert fts[0]["latency_ns"] is None
    # the fake clock ticks 1 us per call, two calls per ft message: the previous one's latency
    assert all(rec["latency_ns"] == 1000 for rec in fts[1:])
    assert fts[0]["wrench"] == [0, 0.05, 0, -0.0121375, 0, 0]
    assert fts[2]["skipped"] is True and all(math.isnan(v) for v in fts[2]["wrench"])
    assert tap.calls[3][1] is est
    us = [rec for kind, rec in tap.calls if kind == "us"]
    assert us[0] == {"time_s": 0.001, "z_m": 0.185, "deflection_m": 0.0053, "deflection_x_m": None,
                     "status": "late"}
    assert us[1]["status"] == "invalid" and us[1]["z_m"] == 9.0
    assert us[2]["status"] == "rejected" and us[3]["status"] == "used"
    assert est.ultrasound_summary()["rejected"] == 1
    bad = [rec for kind, rec in tap.calls if kind == "bad"]
    assert "z_m" in bad[0]["message"] and "not JSON" in bad[1]["message"]


# -- --view: the live view is attached lazily; without its extra one line, exit 2 -------------
def _run_cli(args, stdin=""):
    from typer.testing import CliRunner

    from needlefuse.cli._app import app

    return CliRunner().invoke(app, args, input=stdin)


def test_view_without_its_extra_is_one_line_and_exit_2(monkeypatch, short_log_path):
    monkeypatch.setitem(sys.modules, "needlefuse.cli._view", None)  # import fails: ImportError
    r = _run_cli(["stream", "--needle", str(short_log_path), "--view"])
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1  # the project's "error: " prefix, then the message
    assert lines[0].endswith("needlefuse view needs the view extra: pip install 'needlefuse[view]'")


def test_view_gets_the_tap_the_options_and_is_closed(monkeypatch, short_log_path, short_log):
    import types

    seen = {}

    class Tap(RecordingTap):
        url = "http://127.0.0.1:5999/"

        def close(self):
            seen["closed"] = True

    tap = Tap()

    def attach_stream_view(**kw):
        seen.update(kw)
        return tap

    monkeypatch.setitem(sys.modules, "needlefuse.cli._view",
                        types.SimpleNamespace(attach_stream_view=attach_stream_view))
    ft = {"type": "ft", "time_s": 0.0, "depth_m": 0.02, "wrench": [0, 0.01, 0, -0.002, 0, 0]}
    r = _run_cli(["stream", "--needle", str(short_log_path), "--view", "--view-port", "5999",
                  "--variant", "kf"], stdin=json.dumps(ft) + "\n")
    assert r.exit_code == 0, r.output
    assert seen == {"host": "127.0.0.1", "port": 5999, "needle": short_log.needle, "variant": "kf",
                    "planes": 1, "template_gap_m": None, "closed": True}
    assert [c[0] for c in tap.calls] == ["ft"]
    assert "view http://127.0.0.1:5999/" in r.output


# -- seeded transport fuzz (issue 20: nesting, size, stamps, garbage) -------------------------
def _mutate(rng, raw: bytes) -> bytes:
    k = int(rng.integers(0, 9))
    n = len(raw)
    if k == 0:  # flip a byte
        i = int(rng.integers(0, n))
        return raw[:i] + bytes([int(rng.integers(0, 256))]) + raw[i + 1:]
    if k == 1:  # cut
        return raw[: int(rng.integers(0, n))]
    if k == 2:  # brackets somewhere
        i = int(rng.integers(0, n))
        return raw[:i] + b"[" * int(rng.integers(1, 3000)) + raw[i:]
    if k == 3:  # a stamp 100 s to 3e10 s ahead (beyond the horizon: an epoch clock)
        m = json.loads(raw)
        m["time_s"] += 10.0 ** int(rng.integers(2, 11)) * (1 + rng.random())
        return json.dumps(m).encode()
    if k == 4:  # random bytes
        return rng.bytes(int(rng.integers(0, 6000)))
    if k == 5:  # a duplicate key with another value
        return raw[:-1] + b', "depth_m": ' + repr(float(rng.normal(0.05, 0.2))).encode() + b"}"
    if k == 6:  # an odd seq or protocol
        extra = [b'"seq": -1', b'"seq": 1.5', b'"protocol": 99', b'"protocol": null',
                 b'"seq": 18446744073709551615']
        return raw[:-1] + b", " + extra[int(rng.integers(0, len(extra)))] + b"}"
    if k == 7:  # padded past the size limit
        return raw[:-1] + b', "pad": "' + b" " * int(rng.integers(3800, 5000)) + b'"}'
    return raw.replace(b"[", b"{", 1)  # a wrench that is an object (not JSON)


def test_seeded_transport_fuzz_one_reply_each_and_the_library_s_numbers(needle, log):
    import orjson

    rng = np.random.default_rng(2026)
    msgs = events(log.trials["t1"], 2500)
    stream = []
    for m in msgs:
        raw = json.dumps(m).encode()
        stream.append(raw)
        if rng.random() < 0.4:
            stream.append(_mutate(rng, raw))
    pipe = _Pipe(stream)
    summary = serve(needle, "kf-us", pipe, pipe, handle_signals=False)
    replies = _replies(pipe)
    assert len(replies) == len(stream) == summary.messages_in
    ref = OnlineEstimator(needle, "kf-us")
    for raw, r in zip(stream, replies):
        assert r["type"] in ("estimate", "detection", "error")
        assert "time_s" in r
        if r["type"] == "error":
            assert 0 < len(r["message"]) <= 300
            continue
        m = orjson.loads(raw)  # what the bridge accepted, fed to the library directly
        assert r["time_s"] == m["time_s"]
        if r["type"] == "estimate":
            w = [math.nan if v is None else v for v in m["wrench"]]
            e = ref.add_ft(m["time_s"], m["depth_m"], w)
            assert abs(r["tip_m"] - e.tip_m) <= 1e-12 and abs(r["tip_sigma_m"] - e.tip_sigma_m) <= 1e-12
        else:
            ref.add_us(m["time_s"], m["z_m"], m["deflection_m"], m.get("sigma_m"))
    assert summary.bad == sum(r["type"] == "error" for r in replies) > 100
