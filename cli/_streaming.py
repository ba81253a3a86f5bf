"""``needlefuse stream``: a live bridge around :class:`~needlefuse.fusion.OnlineEstimator`.

Newline-delimited JSON in (one message per UDP datagram or per line), one
estimate out per force/torque message, an error message for a bad one (counted
and skipped: the stream goes on).  The message contract is docs/stream.md.
"""

from __future__ import annotations

import gc
import inspect
import json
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

__all__ = [
    "StreamBridge",
    "StreamSummary",
    "open_endpoints",
    "parse_udp",
    "serve",
    "stream_needle",
]

#: Largest datagram read (a message is ~200 bytes).
_MAX_DATAGRAM = 65507
#: Receive buffer asked for: a burst of 1 kHz messages must not overflow it.
_RCVBUF_BYTES = 4 << 20


@dataclass
class StreamSummary:
    """Counts of one stream run and its latencies (receive to estimate sent), ns."""

    messages_in: int = 0
    estimates_out: int = 0
    bad: int = 0
    us: dict[str, int] = field(default_factory=dict)
    latency_ns: list[int] = field(default_factory=list)

    def percentile_us(self, q: float) -> float:
        """The ``q``-th percentile of the ft-to-estimate latency, µs (NaN with no estimate)."""
        if not self.latency_ns:
            return math.nan
        import numpy as np

        return float(np.percentile(np.asarray(self.latency_ns, dtype=np.float64), q)) / 1e3

    def line(self) -> str:
        """The one-line summary printed on stderr at the end."""
        us = self.us
        return (
            f"stream: {self.messages_in} messages in, {self.estimates_out} estimates out, "
            f"{self.bad} bad; ultrasound used {us.get('used', 0)}, rejected {us.get('rejected', 0)}, "
            f"dropped {us.get('dropped', 0)}; latency p50 {self.percentile_us(50):.0f} us, "
            f"p99 {self.percentile_us(99):.0f} us"
        )


def _number(msg: dict, key: str, kind: str) -> Any:
    if key not in msg:
        raise _Bad(f"{kind} message: missing {key!r}")
    return msg[key]


class _Bad(Exception):
    """A message that cannot be used (the text is the error message sent out)."""


def _finite_or_none(x: Any) -> Any:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


class StreamBridge:
    """Turns one message (bytes of JSON) into the reply to send, feeding the estimator.

    Parameters
    ----------
    estimator : OnlineEstimator
        Fed in message order: ``add_ft`` for ``ft`` messages (the reply is its
        estimate), ``add_us`` for ``us`` messages (no reply).
    """

    def __init__(self, estimator: Any) -> None:
        self.est = estimator
        self.summary = StreamSummary()
        # the 1.1 arguments are passed only when the estimator takes them and a message has them
        ft_params = inspect.signature(estimator.add_ft).parameters
        us_params = inspect.signature(estimator.add_us).parameters
        self._ft_roll = "roll_rad" in ft_params
        self._ft_template = "template_force" in ft_params
        self._us_x = "deflection_x_m" in us_params

    def handle(self, raw: bytes | str) -> bytes | None:
        """The reply to one message: an estimate (ft), nothing (us), or an error message."""
        from needlefuse.model import NeedlefuseError

        self.summary.messages_in += 1
        try:
            try:
                msg = json.loads(raw)
            except (ValueError, UnicodeDecodeError) as err:
                raise _Bad(f"not JSON: {err}") from None
            if not isinstance(msg, dict):
                raise _Bad("a message must be a JSON object")
            kind = msg.get("type")
            if kind == "ft":
                return self._ft(msg)
            if kind == "us":
                self._us(msg)
                return None
            raise _Bad(f"unknown message type {kind!r} (expected 'ft' or 'us')")
        except (_Bad, NeedlefuseError, TypeError, OverflowError, ValueError) as err:
            # a bad message never ends the stream (e.g. an integer too large for a float)
            self.summary.bad += 1
            return (json.dumps({"type": "error", "message": str(err)}) + "\n").encode()

    def _ft(self, msg: dict) -> bytes:
        t = _number(msg, "time_s", "ft")
        b = _number(msg, "depth_m", "ft")
        w = _number(msg, "wrench", "ft")
        if isinstance(w, list):
            # a dropped sample may come as nulls (JSON has no NaN)
            w = [math.nan if v is None else v for v in w]
        kw: dict[str, Any] = {}
        roll = msg.get("roll_rad")
        if roll is not None:
            if self._ft_roll:
                kw["roll_rad"] = roll
            elif roll != 0:
                raise _Bad("ft message: roll_rad is not supported by this needlefuse's estimator")
        template = msg.get("template_force")
        if template is not None:
            if not self._ft_template:
                raise _Bad("ft message: template_force is not supported by this needlefuse's estimator")
            kw["template_force"] = template
        e = self.est.add_ft(t, b, w, **kw)
        self.summary.estimates_out += 1
        out = {
            "type": "estimate",
            "time_s": e.time_s,
            "depth_m": e.depth_m,
            "tip_m": _finite_or_none(e.tip_m),
            "tip_sigma_m": _finite_or_none(e.tip_sigma_m),
            "tip_x_m": _finite_or_none(getattr(e, "tip_x_m", None)),
            "tip_x_sigma_m": _finite_or_none(getattr(e, "tip_x_sigma_m", None)),
            "skipped": bool(e.skipped),
        }
        return (json.dumps(out) + "\n").encode()

    def _us(self, msg: dict) -> None:
        t = _number(msg, "time_s", "us")
        z = _number(msg, "z_m", "us")
        y = _number(msg, "deflection_m", "us")
        kw: dict[str, Any] = {}
        sigma = msg.get("sigma_m")
        x = msg.get("deflection_x_m")
        if x is not None:
            if not self._us_x:
                raise _Bad("us message: deflection_x_m is not supported by this needlefuse's estimator")
            kw["deflection_x_m"] = x
        self.est.add_us(t, z, y, sigma, **kw)


def stream_needle(path: str | os.PathLike) -> Any:
    """The needle of a log (``.h5``) or of a mapping file (``.toml``)."""
    from needlefuse.data import read_log, read_mapping_needle

    p = Path(path)
    if p.suffix.lower() == ".toml":
        return read_mapping_needle(p)
    return read_log(p).needle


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
    """Datagrams from a bound UDP socket.

    Where the kernel stamps arrivals (Linux), :attr:`last_ns` is the arrival
    of the newest datagram (``time.time_ns`` clock), so the latency includes
    any wait in the socket's queue; elsewhere it is the moment it was read.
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
        while True:
            data, anc, _, _ = recvmsg(_MAX_DATAGRAM, space)
            now = time.time_ns()
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == stamp and len(payload) >= 16:
                    sec, nsec = struct.unpack("qq", payload[:16])
                    now = sec * 1_000_000_000 + nsec
            self.last_ns = now
            for line in data.splitlines():
                if line.strip():
                    yield line

    def close(self) -> None:
        self.sock.close()


class _LinesIn:
    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream

    def messages(self) -> Iterator[bytes]:
        readline = self.stream.readline
        while True:
            line = readline()
            if not line:
                return
            if line.strip():
                yield line

    def close(self) -> None:
        pass


class _UdpOut:
    def __init__(self, host: str, port: int) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self.sock = socket.socket(family, socket.SOCK_DGRAM)
        self.target = (host, port)

    def send(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.target)
        except (ConnectionRefusedError, BlockingIOError):
            pass  # nobody listening (yet), or a full buffer: UDP drops, the stream goes on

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
    planes: int = 2,
    config: Any = None,
    template_gap_m: float | None = None,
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
        2 (default): both planes, the roll of each message honoured, ``tip_x_m``
        estimated; 1: the planar filter (a message with a non-zero roll or an x
        detection is then a bad message).
    config : FilterConfig, optional
        The variant's configuration (``stream --config``); default its defaults.
    template_gap_m : float, optional
        The grid template's gap in front of the tissue (m); ``ft`` messages may
        then carry ``template_force`` (a sensorised template).
    on_ready : callable, optional
        Called once the estimator is built and warm, before the first read.
    """
    from needlefuse.fusion import OnlineEstimator

    est = estimator
    if est is None:
        est = OnlineEstimator(needle, variant, config=config, planes=planes, template_gap_m=template_gap_m)
    bridge = StreamBridge(est)
    summary = bridge.summary
    lat = summary.latency_ns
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
        while not state["stop"]:
            state["waiting"] = True
            try:
                raw = next(it)
            except StopIteration:
                break
            finally:
                state["waiting"] = False
            t0 = source.last_ns if stamped else clock()
            reply = handle(raw)
            if reply is not None:
                send(reply)
                if reply.startswith(b'{"type": "estimate"'):
                    lat.append(end_clock() - t0)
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
    summary.us = est.ultrasound_summary()
    return summary
