"""``needlefuse stream``: a live bridge around :class:`~needlefuse.fusion.OnlineEstimator`.

One JSON object per UDP datagram (or per line of stdin) in, exactly one reply
out per message: an estimate for a force/torque sample, a status for a
detection, the server's description for a ``hello``, an error for a message
that cannot be used (counted and skipped: the stream goes on, whatever the
message holds).  The contract, protocol version :data:`PROTOCOL`, is
docs/stream.md.
"""

from __future__ import annotations

import gc
import math
import os
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import orjson

__all__ = [
    "MAX_CONTAINERS",
    "MAX_MESSAGE_BYTES",
    "PROTOCOL",
    "FT_HORIZON_S",
    "LatencyHistogram",
    "StreamBridge",
    "StreamSummary",
    "open_endpoints",
    "parse_udp",
    "read_stream_needle",
    "serve",
    "stream_needle",
]

#: The message protocol's version (docs/stream.md: keys may be added, never renamed or
#: given another meaning; anything else is a new version).
PROTOCOL = 1
#: Largest message read (an ft message is ~250 bytes); a longer one is one bad message.
MAX_MESSAGE_BYTES = 4096
#: Most arrays and objects in a message longer than _NEST_CHECK_BYTES (an ft message has 2 or
#: 3): more is refused before parsing, whose cost grows steeply with nesting (1.5 ms for 900
#: levels: a cheap flood).  A shorter message cannot nest deep enough to cost much (~15 us at
#: 256 levels), and counting brackets in every message would cost more than that saves.
MAX_CONTAINERS = 16
_NEST_CHECK_BYTES = 512
#: Default largest step of ft time from the previous accepted sample (s): further is a wrong
#: clock (an epoch stamp), refused rather than adopted (which would brick the stream).
FT_HORIZON_S = 60.0
#: Receive buffer asked for: a burst of 1 kHz messages must not overflow it.
_RCVBUF_BYTES = 4 << 20
#: Error replies quote at most this much of a message's problem.
_MAX_ERROR_CHARS = 300

_OPT = orjson.OPT_APPEND_NEWLINE | orjson.OPT_SERIALIZE_NUMPY
_dumps = orjson.dumps
_loads = orjson.loads
_JSONError = orjson.JSONDecodeError

# what StreamBridge.handle did with the last message (read by serve)
_BAD, _FT, _US, _OTHER = 0, 1, 2, 3

# a bin per 1/32 octave: bin k >= 64 holds [m << e, (m + 1) << e) with e = k // 32 - 1
# and m = 32 + k % 32, so a bin is at most 1/32 of its lower edge wide
_SUB_BITS = 5
_SUB = 1 << _SUB_BITS
_MAX_BITS = 44  # 2^44 ns = 4.9 hours: longer is counted in the last bin
_N_BINS = (_MAX_BITS - _SUB_BITS) * _SUB + 2 * _SUB


class LatencyHistogram:
    """Latencies (ns) counted in log-spaced bins: bounded memory, however long the stream.

    Bins are 1/32 of an octave wide (exact below 64 ns), so a percentile read
    from them is the midpoint of the bin that holds the exact order statistic:
    within 1/64 (1.6 %) of it.  The count, minimum and maximum are exact.
    """

    __slots__ = ("counts", "count", "max_ns", "min_ns")

    def __init__(self) -> None:
        self.counts = [0] * _N_BINS
        self.count = 0
        self.max_ns = 0
        self.min_ns = 0

    def add(self, ns: int) -> None:
        """Count one latency of ``ns`` nanoseconds (negative counts as 0)."""
        if ns < 2 * _SUB:
            k = ns if ns > 0 else 0
        else:
            e = ns.bit_length() - _SUB_BITS - 1
            k = (e << _SUB_BITS) + (ns >> e) if e < _MAX_BITS - _SUB_BITS else _N_BINS - 1
        self.counts[k] += 1
        if self.count == 0 or ns < self.min_ns:
            self.min_ns = ns
        if ns > self.max_ns:
            self.max_ns = ns
        self.count += 1

    def percentile_ns(self, q: float) -> float:
        """The ``q``-th percentile (0-100): the order statistic ``ceil(q/100 n)``, read from its bin.

        NaN with no latency counted.
        """
        n = self.count
        if n == 0:
            return math.nan
        rank = min(max(math.ceil(q / 100.0 * n), 1), n)
        if rank == n:
            return float(self.max_ns)  # exact (and the last bin, beyond 2^44 ns, has no width)
        seen = 0
        k = -1
        while seen < rank:
            k += 1
            seen += self.counts[k]
        if k < 2 * _SUB:
            return float(k)
        e = (k >> _SUB_BITS) - 1
        m = _SUB + (k & (_SUB - 1))
        # the midpoint of the bin, never beyond the exact extremes
        return min(max((m + 0.5) * (1 << e), float(self.min_ns)), float(self.max_ns))

    def percentile_us(self, q: float) -> float:
        """:meth:`percentile_ns` in µs."""
        return self.percentile_ns(q) / 1e3


@dataclass
class StreamSummary:
    """Counts of one stream run and its ft latencies (receive to estimate sent)."""

    messages_in: int = 0
    estimates_out: int = 0
    bad: int = 0
    resets: int = 0
    us: dict[str, int] = field(default_factory=dict)
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)

    def percentile_us(self, q: float) -> float:
        """The ``q``-th percentile of the ft-to-estimate latency, µs (NaN with no estimate)."""
        return self.latency.percentile_us(q)

    def line(self) -> str:
        """The one-line summary printed on stderr at the end."""
        us = self.us
        resets = f"; {self.resets} resets" if self.resets else ""
        return (
            f"stream: {self.messages_in} messages in, {self.estimates_out} estimates out, "
            f"{self.bad} bad; ultrasound used {us.get('used', 0)}, rejected {us.get('rejected', 0)}, "
            f"dropped {us.get('dropped', 0)}{resets}; latency p50 {self.percentile_us(50):.0f} us, "
            f"p99 {self.percentile_us(99):.0f} us"
        )


class _Bad(Exception):
    """A message that cannot be used (the text is the error message sent out)."""


def _short(text: str) -> str:
    return text if len(text) <= _MAX_ERROR_CHARS else text[: _MAX_ERROR_CHARS - 3] + "..."


def _kind_of(value: Any) -> str:
    """A value's JSON kind for an error message (never its repr: it may be nested 500 deep)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return f"{value!r}"
    if isinstance(value, str):
        return "a string" if len(value) > 40 else f"{value!r}"
    return "an array" if isinstance(value, list) else "an object"


def _number(msg: dict, key: str, kind: str) -> float:
    """``msg[key]`` as a float, or _Bad naming the message kind and the key."""
    v = msg.get(key)
    if type(v) is float:
        return v
    if type(v) is int:
        return float(v)  # orjson's integers fit 64 bits: no OverflowError
    if v is None and key not in msg:
        raise _Bad(f"{kind} message: missing {key!r}")
    raise _Bad(f"{kind} message: {key} must be a number, got {_kind_of(v)}")


#: the live view's words for a detection's status (cli/_view.py)
_TAP_US_STATUS = {"pending": "used", "applied": "late", "rejected": "rejected", "dropped": "rejected",
                  "ignored": "ignored"}


class StreamBridge:
    """Turns one message (bytes of JSON) into its reply, feeding the estimator.

    Parameters
    ----------
    estimator : OnlineEstimator
        Fed in message order: ``add_ft`` for ``ft`` messages (the reply is its
        estimate), ``add_us`` for ``us`` messages (the reply is the detection's
        status).  A ``reset`` message replaces it by a new one built alike.
    ft_horizon_s : float
        An ft message more than this after the previous accepted one is
        refused (a wrong clock); ``reset`` starts over.
    describe : dict, optional
        Extra keys of the ``hello`` reply (e.g. the needlefuse version).

    Attributes
    ----------
    outcome : int
        What the last message was: ``_FT`` (an estimate sent), ``_US``,
        ``_OTHER`` (hello, reset) or ``_BAD``.  ``msg``, ``wrench``,
        ``estimate``, ``us_status`` and ``error`` describe it (for a tap).
    """

    def __init__(self, estimator: Any, *, ft_horizon_s: float = FT_HORIZON_S,
                 describe: dict[str, Any] | None = None) -> None:
        from needlefuse.model import NeedlefuseError

        if not (ft_horizon_s > 0 and math.isfinite(ft_horizon_s)):
            from needlefuse.model import ParameterError

            raise ParameterError(f"ft_horizon_s must be finite and > 0, got {ft_horizon_s!r}")
        self.est = estimator
        self.summary = StreamSummary()
        self.horizon = float(ft_horizon_s)
        self._describe = dict(describe or {})
        self._domain = NeedlefuseError
        self._start()
        self.outcome = _BAD
        self.msg: dict[str, Any] | None = None
        self.wrench: list[float] | None = None
        self.estimate: Any = None
        self.us_status = ""
        self.error = ""
        #: Find the gate's verdict on a late detection (``gated``), for the live view: two
        #: ``ultrasound_summary`` calls a detection.
        self.gate_verdicts = False
        self.gated = False
        self._us_before: dict[str, int] = {}

    def _start(self) -> None:
        self._last_t = -math.inf  # the newest accepted ft time
        self._limit_t = math.inf  # accepted ft times stay below this (the horizon)
        self._two = self.est.planes == 2

    def handle(self, raw: bytes | str) -> bytes:
        """The reply to one message (a JSON line, newline included)."""
        self.summary.messages_in += 1
        self.msg = msg = None
        data = raw.encode() if isinstance(raw, str) else raw
        try:
            if len(data) > MAX_MESSAGE_BYTES:
                raise _Bad(f"message longer than {MAX_MESSAGE_BYTES} bytes (the limit of protocol "
                           f"{PROTOCOL}): skipped")
            if len(data) > _NEST_CHECK_BYTES and data.count(b"[") + data.count(b"{") > MAX_CONTAINERS:
                raise _Bad(f"more than {MAX_CONTAINERS} arrays and objects in a message of more than "
                           f"{_NEST_CHECK_BYTES} bytes (the limit of protocol {PROTOCOL}): skipped")
            try:
                msg = _loads(data)
            except _JSONError as err:
                hint = " (NaN is not JSON: send null for a dropped value)" if b"NaN" in data else ""
                raise _Bad(f"not JSON: {err}{hint}") from None
            if type(msg) is not dict:
                raise _Bad("a message must be a JSON object")
            self.msg = msg
            kind = msg.get("type")
            if kind == "ft":
                return self._ft(msg)
            if kind == "us":
                return self._us(msg)
            if kind == "hello":
                return self._hello(msg)
            if kind == "reset":
                return self._reset(msg)
            raise _Bad(f"unknown message type {_kind_of(kind)} (expected 'ft', 'us', 'hello' or 'reset')")
        except _Bad as err:
            return self._error(msg, str(err))
        except self._domain as err:  # the estimator's verdict on the values (DataError, ParameterError)
            return self._error(msg, str(err))
        except Exception as err:  # noqa: BLE001 - a live stream never dies of one message
            return self._error(msg, f"cannot use the message ({type(err).__name__}: {err})")

    def _tags(self, msg: dict, out: dict[str, Any]) -> dict[str, Any]:
        """``out`` with the message's ``seq`` and a protocol warning, if any (checked first)."""
        seq = msg.get("seq")
        if seq is not None:
            if type(seq) is not int:
                raise _Bad(f"seq must be an integer, got {_kind_of(seq)}")
            out["seq"] = seq
        proto = msg.get("protocol")
        if proto is not None:
            out.update(self._protocol(proto))
        return out

    @staticmethod
    def _protocol(proto: Any) -> dict[str, str]:
        if type(proto) is not int or proto < 1:
            raise _Bad(f"protocol must be an integer >= 1, got {_kind_of(proto)}")
        if proto > PROTOCOL:
            return {"warning": f"protocol {proto} is newer than this server's {PROTOCOL}: read as "
                    f"protocol {PROTOCOL} (keys it does not know are ignored)"}
        return {}

    def _ft(self, msg: dict) -> bytes:
        get = msg.get
        t = get("time_s")
        if type(t) is not float:
            t = _number(msg, "time_s", "ft")
        if t > self._limit_t:
            raise _Bad(
                f"ft message: time_s {t!r} s is more than the horizon {self.horizon:g} s after the "
                f"previous sample ({self._last_t!r} s): a wrong clock (an epoch stamp?); after a real "
                'pause or for a new trial send {"type": "reset"} first'
            )
        if t <= self._last_t:
            raise _Bad(f"ft message: time_s must increase: {t!r} is not after the previous sample "
                       f'({self._last_t!r}); for a new trial send {{"type": "reset"}} first')
        w = get("wrench")
        if type(w) is list and None in w:
            # a dropped sample may come as nulls (JSON has no NaN)
            w = [math.nan if v is None else v for v in w]
        tags = self._tags(msg, {}) if "seq" in msg or "protocol" in msg else None
        roll = get("roll_rad")
        if roll is None:
            roll = 0.0
        elif not self._two and type(roll) in (float, int) and roll != 0:
            raise _Bad("ft message: a non-zero roll_rad needs both planes: start the stream with "
                       "--planes 2 (or with a format-1.1 log as --needle)")
        depth = get("depth_m")
        if depth is None or w is None:
            raise _Bad(f"ft message: missing {'depth_m' if depth is None else 'wrench'!r}")
        template = get("template_force")
        if template is None:
            e = self.est.add_ft(t, depth, w, roll)
        else:
            e = self.est.add_ft(t, depth, w, roll, template_force=template)
        t = e.time_s
        self._last_t = t
        self._limit_t = t + self.horizon
        self.summary.estimates_out += 1
        self.outcome = _FT
        self.wrench = w
        self.estimate = e
        # NaN (no out-of-plane state, a sigma not finite) is written as null
        out = {"type": "estimate", "time_s": t, "depth_m": e.depth_m, "tip_m": e.tip_m,
               "tip_sigma_m": e.tip_sigma_m, "tip_x_m": e.tip_x_m, "tip_x_sigma_m": e.tip_x_sigma_m,
               "skipped": bool(e.skipped)}
        if tags:
            out = {"type": "estimate", **tags, **out}
        return _dumps(out, option=_OPT)

    def _us(self, msg: dict) -> bytes:
        t = _number(msg, "time_s", "us")
        z = _number(msg, "z_m", "us")
        y = _number(msg, "deflection_m", "us")
        sigma = msg.get("sigma_m")
        x = msg.get("deflection_x_m")
        out = self._tags(msg, {"type": "detection", "time_s": t})
        if x is not None and not self._two:
            raise _Bad("us message: an x detection (deflection_x_m) needs both planes: start the stream "
                       "with --planes 2 (or with a format-1.1 log as --needle)")
        est = self.est
        # what the arrival did, from cheap signals (ultrasound_summary costs ~0.1 ms: it would
        # delay the next ft message); the gate's verdicts are in the summary line
        dropped = getattr(est, "n_us_dropped", 0)
        late = t <= self._last_t
        self.gated = False
        before = est.ultrasound_summary() if self.gate_verdicts and late else None
        est.add_us(t, z, y, sigma, deflection_x_m=x)
        if not est.config.use_ultrasound:
            status = "ignored"
        elif getattr(est, "n_us_dropped", 0) > dropped:
            status = "dropped"
        elif late:
            status = "applied"
            if before is not None:  # for the live view: did the gate take it?
                after = est.ultrasound_summary()
                self.gated = after["rejected"] > before["rejected"] and after["used"] <= before["used"]
        else:
            status = "pending"
        out["status"] = status
        self.outcome = _US
        self.us_status = status
        return _dumps(out, option=_OPT)

    def description(self) -> dict[str, Any]:
        """What a ``hello`` reply says: protocol, variant, planes, needle, limits."""
        est = self.est
        n = est.needle
        return {
            "protocol": PROTOCOL,
            **self._describe,
            "variant": est.variant,
            "planes": est.planes,
            "needle": {"length_m": n.length_m, "clamp_offset_m": n.clamp_offset_m,
                       "flexural_rigidity_nm2": n.flexural_rigidity_nm2},
            "template_gap_m": est.template_gap_m,
            "ft_horizon_s": self.horizon,
            "max_message_bytes": MAX_MESSAGE_BYTES,
        }

    def _hello(self, msg: dict) -> bytes:
        out: dict[str, Any] = {"type": "hello", "time_s": _echo_time(msg)}
        if "protocol" not in msg:
            out["warning"] = f"hello without 'protocol': this server speaks protocol {PROTOCOL}"
        self._tags(msg, out)
        out.update(self.description())
        self.outcome = _OTHER
        return _dumps(out, option=_OPT)

    def _reset(self, msg: dict) -> bytes:
        out = self._tags(msg, {"type": "reset", "time_s": _echo_time(msg)})
        old = self.est
        self._add_us_counts(old.ultrasound_summary())
        from needlefuse.fusion import OnlineEstimator

        self.est = OnlineEstimator(old.needle, old.variant, config=old.config, planes=old.planes,
                                   template_gap_m=old.template_gap_m)
        self._start()
        self.summary.resets += 1
        out["ft_samples_before"] = old.n_samples
        self.outcome = _OTHER
        return _dumps(out, option=_OPT)

    def _add_us_counts(self, counts: dict[str, int]) -> None:
        for key, v in counts.items():
            if key != "pending":  # a reset drops what was pending
                self._us_before[key] = self._us_before.get(key, 0) + v
            elif v:
                self._us_before["dropped"] = self._us_before.get("dropped", 0) + v

    def us_summary(self) -> dict[str, int]:
        """Detections since the start of the stream, over every reset."""
        now = self.est.ultrasound_summary()
        return {key: now.get(key, 0) + self._us_before.get(key, 0) for key in {**now, **self._us_before}}

    def _error(self, msg: Any, text: str) -> bytes:
        self.summary.bad += 1
        self.outcome = _BAD
        self.error = text = _short(text)
        out: dict[str, Any] = {"type": "error", "message": text, "time_s": None}
        if type(msg) is dict:
            out["time_s"] = _echo_time(msg)
            kind = msg.get("type")
            out["reply_to"] = kind if type(kind) is str and len(kind) <= 40 else None
            seq = msg.get("seq")
            if type(seq) is int:
                out["seq"] = seq
        try:
            return _dumps(out, option=_OPT)
        except Exception:  # noqa: BLE001 - never: the values are orjson's own; but never die either
            return b'{"type":"error","message":"unusable message","time_s":null}\n'


def _echo_time(msg: dict) -> float | int | None:
    t = msg.get("time_s")
    return t if type(t) in (float, int) else None


def read_stream_needle(path: str | os.PathLike) -> tuple[Any, bool]:
    """The needle of a log (``.h5``) or of a mapping file (``.toml``), and whether to use both planes.

    Both planes when the source is a log whose trials carry a roll or x
    detections (format 1.1): the stream then sees what the log's trials saw.
    A mapping file gives only the needle: planar.
    """
    from needlefuse.data import read_log, read_mapping_needle
    from needlefuse.model import DataError

    p = Path(path)
    try:
        if p.suffix.lower() == ".toml":
            return read_mapping_needle(p), False
        log = read_log(p)
    except RecursionError:
        # tomllib recurses per nesting level: a table nested thousands deep is bad input, not a crash
        raise DataError(f"{p}: nested too deeply to read (not a needlefuse mapping or log)") from None
    except MemoryError:
        raise DataError(f"{p}: too large to read") from None
    two = any(t.has_roll or t.has_x_data for t in log.trials.values())
    return log.needle, two


def stream_needle(path: str | os.PathLike) -> Any:
    """The needle of a log (``.h5``) or of a mapping file (``.toml``)."""
    return read_stream_needle(path)[0]


def parse_udp(spec: str) -> tuple[str, int]:
    """``"udp://HOST:PORT"`` -> (host, port); anything else is a ParameterError."""
    from needlefuse.model import ParameterError

    if not spec.startswith("udp://"):
        raise ParameterError(f"{spec!r}: expected udp://HOST:PORT or -")
    host, sep, port = spec[len("udp://"):].rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ParameterError(f"{spec!r}: expected udp://HOST:PORT (a port 0-65535)")
    return host.strip("[]"), int(port)


#: Linux's SO_TIMESTAMPNS: the kernel stamps each datagram as it arrives.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)


class _UdpIn:
    """Datagrams from a bound UDP socket: one datagram is one message.

    Where the kernel stamps arrivals (Linux), :attr:`last_ns` is the arrival
    of the newest datagram (``time.time_ns`` clock), so the latency includes
    any wait in the socket's queue; elsewhere it is the moment it was read.
    A datagram longer than :data:`MAX_MESSAGE_BYTES` is read cut to one byte
    more (the bridge refuses it), never split.
    """

    def __init__(self, host: str, port: int) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF_BYTES)
        except OSError:
            pass
        self.stamped = False
        if _SO_TIMESTAMPNS is not None:
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self.stamped = True
            except OSError:
                pass
        self.sock.bind((host, port))
        self.address = self.sock.getsockname()
        self.last_ns = 0

    def messages(self) -> Iterator[bytes]:
        recvmsg = self.sock.recvmsg
        space = socket.CMSG_SPACE(16)
        stamp = _SO_TIMESTAMPNS
        sol = socket.SOL_SOCKET
        unpack = struct.unpack
        size = MAX_MESSAGE_BYTES + 1
        while True:
            data, anc, _, _ = recvmsg(size, space)
            now = 0
            for level, kind, payload in anc:
                if level == sol and kind == stamp and len(payload) >= 16:
                    sec, nsec = unpack("qq", payload[:16])
                    now = sec * 1_000_000_000 + nsec
            self.last_ns = now or time.time_ns()
            yield data

    def close(self) -> None:
        self.sock.close()


class _LinesIn:
    """Lines of a byte stream (stdin): one line is one message; blank lines are skipped.

    A line longer than :data:`MAX_MESSAGE_BYTES` is read cut to one byte more
    (the bridge refuses it) and the rest of it is discarded in bounded chunks.
    """

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream

    def messages(self) -> Iterator[bytes]:
        readline = self.stream.readline
        size = MAX_MESSAGE_BYTES + 1
        while True:
            line = readline(size)
            if not line:
                return
            if len(line) == size and not line.endswith(b"\n"):
                rest = line
                while rest and not rest.endswith(b"\n"):
                    rest = readline(1 << 16)
            if line.strip():
                yield line

    def close(self) -> None:
        pass


class _UdpOut:
    def __init__(self, host: str, port: int) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        # resolved once, here: a name that does not resolve is a bad --out at the start
        # (OSError), not a silent drop of every reply
        self.target = socket.getaddrinfo(host, port, family, socket.SOCK_DGRAM)[0][4]
        self.sock = socket.socket(family, socket.SOCK_DGRAM)

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.target)
        except OSError:
            # nobody listening (yet), a full buffer, no route for a moment: UDP drops the
            # reply, the stream goes on (the client matches replies by seq)
            pass

    def close(self) -> None:
        self.sock.close()


class _LinesOut:
    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream

    def send(self, data: bytes) -> None:
        self.stream.write(data)
        self.stream.flush()

    def close(self) -> None:
        pass


def open_endpoints(source: str, sink: str) -> tuple[Any, Any]:
    """The input (``udp://HOST:PORT`` to bind, or ``-`` for stdin) and the output (or ``-``)."""
    from needlefuse.model import ParameterError

    inp: Any = _LinesIn(sys.stdin.buffer) if source == "-" else _UdpIn(*parse_udp(source))
    try:
        out: Any = _LinesOut(sys.stdout.buffer) if sink == "-" else _UdpOut(*parse_udp(sink))
    except ParameterError:
        inp.close()
        raise
    return inp, out


class _Stop(Exception):
    pass


def _offer_tap(tap: Any, bridge: StreamBridge, outcome: int, prev_latency_ns: int | None) -> None:
    """Hand the live view (cli/_view.py) what the last message did; its methods never block."""
    if outcome == _FT:
        msg = bridge.msg or {}
        e = bridge.estimate
        roll = msg.get("roll_rad")
        tap.offer("ft", {
            "time_s": e.time_s, "depth_m": e.depth_m, "wrench": [float(v) for v in bridge.wrench or ()],
            "roll_rad": float(roll) if isinstance(roll, (float, int)) else None,
            "tip_m": e.tip_m, "tip_sigma_m": e.tip_sigma_m,
            "tip_x_m": e.tip_x_m, "tip_x_sigma_m": e.tip_x_sigma_m, "skipped": bool(e.skipped),
            "latency_ns": prev_latency_ns, "seq": msg.get("seq"),
        })
        if tap.wants_shape():
            tap.offer_shape(bridge.est)
    elif outcome == _US:
        status = "rejected" if bridge.us_status == "applied" and bridge.gated else bridge.us_status
        tap.offer("us", _us_record(bridge.msg or {}, _TAP_US_STATUS[status]))
    elif outcome == _BAD:
        bad = bridge.msg
        if type(bad) is dict and bad.get("type") == "us":
            tap.offer("us", _us_record(bad, "invalid"))
        tap.offer("bad", {"message": bridge.error})


def _us_record(msg: dict, status: str) -> dict[str, Any]:
    def num(key: str) -> float | None:
        v = msg.get(key)
        return float(v) if isinstance(v, (float, int)) and not isinstance(v, bool) else None

    return {"time_s": num("time_s"), "z_m": num("z_m"), "deflection_m": num("deflection_m"),
            "deflection_x_m": num("deflection_x_m"), "status": status}


def serve(
    needle: Any,
    variant: str,
    source: Any,
    sink: Any,
    *,
    handle_signals: bool = True,
    clock: Callable[[], int] = time.perf_counter_ns,
    estimator: Any = None,
    on_ready: Callable[[], None] | None = None,
    planes: int = 1,
    config: Any = None,
    template_gap_m: float | None = None,
    ft_horizon_s: float = FT_HORIZON_S,
    tap: Any = None,
) -> StreamSummary:
    """Run the bridge until the input ends (EOF) or SIGINT/SIGTERM; returns the summary.

    Parameters
    ----------
    needle : Needle
    variant : str
        The online variant (``"kf-us"`` or ``"kf"``).
    source, sink
        Endpoints from :func:`open_endpoints`, or anything with ``messages()``
        (an iterator of bytes) and ``send(bytes)``.
    handle_signals : bool
        Install SIGINT/SIGTERM handlers that end the stream (main thread only).
    estimator : OnlineEstimator, optional
        Use this estimator instead of a new one for ``needle`` and ``variant``.
    planes : {1, 2}
        1 (default, as :class:`~needlefuse.fusion.OnlineEstimator`): the
        planar filter (a message with a non-zero roll or an x detection is
        then a bad message); 2: both planes, the roll of each message
        honoured, ``tip_x_m`` estimated.
    config : FilterConfig, optional
        The variant's configuration (``stream --config``); default its defaults.
    template_gap_m : float, optional
        The grid template's gap in front of the tissue (m); ``ft`` messages may
        then carry ``template_force`` (a sensorised template; needs ``planes=2``).
    ft_horizon_s : float
        Largest step of ft time from the previous accepted sample (s).
    tap : object, optional
        The live view's tap (cli/_view.py): after each reply is sent, told
        what the message did with ``offer(kind, record)`` (``"ft"``, ``"us"``,
        ``"bad"``) and, when ``wants_shape()``, ``offer_shape(estimator)``.
    on_ready : callable, optional
        Called once the estimator is built and warm, before the first read.
    """
    from needlefuse import __version__
    from needlefuse.fusion import OnlineEstimator

    est = estimator
    if est is None:
        est = OnlineEstimator(needle, variant, config=config, planes=planes, template_gap_m=template_gap_m)
    bridge = StreamBridge(est, ft_horizon_s=ft_horizon_s, describe={"needlefuse": __version__})
    bridge.gate_verdicts = tap is not None
    summary = bridge.summary
    add_latency = summary.latency.add
    state = {"stop": False, "waiting": False}

    def on_signal(signum: int, frame: Any) -> None:
        state["stop"] = True
        if state["waiting"]:
            raise _Stop()

    previous = {}
    if handle_signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    # no collector pauses inside the loop: messages are acyclic and freed by reference counts
    gc_was = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        if on_ready is not None:
            on_ready()
        it = source.messages()
        send = sink.send
        handle = bridge.handle
        # UDP with kernel arrival stamps: latency from the datagram's arrival (wall clock)
        stamped = getattr(source, "stamped", False) and clock is time.perf_counter_ns
        end_clock = time.time_ns if stamped else clock
        prev_latency: int | None = None
        while not state["stop"]:
            state["waiting"] = True
            try:
                raw = next(it)
            except StopIteration:
                break
            finally:
                state["waiting"] = False
            t0 = source.last_ns if stamped else clock()
            bridge.outcome = _BAD
            send(handle(raw))
            if bridge.outcome == _FT:
                latency = end_clock() - t0
                add_latency(latency)
                if tap is not None:
                    _offer_tap(tap, bridge, _FT, prev_latency)
                prev_latency = latency
            elif tap is not None:
                _offer_tap(tap, bridge, bridge.outcome, prev_latency)
    except _Stop:
        pass
    finally:
        if gc_was:
            gc.enable()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for end in (source, sink):
            try:
                end.close()
            except OSError:
                pass
    summary.us = bridge.us_summary()
    return summary
