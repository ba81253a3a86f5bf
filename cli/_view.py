"""The live view in the browser: ``needlefuse view LOG`` and ``needlefuse stream --view``.

The page is a Bokeh server application (``needlefuse.cli._view_server``).  It
runs in a **child process**, not in a thread of the estimating process: a
Bokeh server spends milliseconds of Python per frame (document patches, JSON,
the websocket), and any Python running in another thread of the stream's
process holds the GIL the control loop needs; a waiting thread gets it back
only after the switch interval (5 ms), which would put those milliseconds into
the stream's latency tail.  In the child they run on their own interpreter.

The estimating process only

* appends records to a deque (:meth:`StreamView.offer`, O(1), on the control
  thread), and now and then computes the needle's shape on a coarse grid
  (:meth:`StreamView.offer_shape`, when :meth:`StreamView.wants_shape`);
* in a forwarding thread, every 10 ms: takes what the deque holds, keeps only
  the newest shape (frames are dropped, samples never), pickles the batch and
  writes it to the child's stdin (a pipe write releases the GIL).

The page is the same for a replayed log (:func:`replay_log`) and for a live
stream.  The message records are those of docs/view.md.
"""

from __future__ import annotations

import collections
import math
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "VIEW_EXTRA_HINT",
    "ReplaySummary",
    "StreamView",
    "attach_stream_view",
    "replay_events",
    "replay_log",
    "require_bokeh",
]

#: The one line said when Bokeh is missing.
VIEW_EXTRA_HINT = "the live view needs Bokeh: install the extra with pip install 'needlefuse[view]'"

#: Points of the coarse grid along the needle the shape is drawn on.
SHAPE_POINTS = 25

#: At most this many shapes a second (the page redraws at 25 Hz).
_SHAPE_MAX_HZ = 10.0

#: In a live stream, at most one shape per this many force/torque samples.
#: ``deflection`` costs 0.1-0.7 ms (10-50 samples' worth of ``add_ft``) on the
#: control thread: once in 200 samples (0.5 %, 5 Hz at 1 kHz) stays out of
#: the p99 of the stream's latency.
STREAM_SHAPE_MIN_SAMPLES = 200

#: How often the forwarding thread sends what the deque holds (s).
_FORWARD_PERIOD_S = 0.01

#: How long the child may take to import Bokeh and bind its port (s).
_START_TIMEOUT_S = 90.0


def require_bokeh() -> None:
    """Raise :class:`~needlefuse.model.ParameterError` (exit 2, one line) when Bokeh is missing."""
    from needlefuse.model import ParameterError

    try:
        import bokeh  # noqa: F401
    except ImportError:
        raise ParameterError(VIEW_EXTRA_HINT) from None


def _url(host: str, port: int) -> str:
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/"


class StreamView:
    """A live page fed from the estimating process; see :func:`attach_stream_view`.

    Attributes
    ----------
    url : str
        Where the page is served.
    """

    url: str

    def __init__(self, proc: subprocess.Popen, url: str, *, planes: int, length_m: float,
                 shape_min_samples: int = STREAM_SHAPE_MIN_SAMPLES) -> None:
        import numpy as np

        self.url = url
        self._proc = proc
        self._pipe = proc.stdin
        self._q: collections.deque = collections.deque()
        self._planes = int(planes)
        self._z = np.linspace(0.0, float(length_m), SHAPE_POINTS)
        self._n_ft = 0
        self._shape_n = -(10**9)
        self._shape_next = 0.0
        self._shape_min = int(shape_min_samples)
        self._shape_every = 1.0 / _SHAPE_MAX_HZ
        self._tpl: tuple[int, int] | None = None
        self._tpl_checked = False
        self.offered = 0
        self.dead: str | None = None
        #: Set once a browser has rendered the page (a replay waits for it).
        self.page_opened = threading.Event()
        self._watch = threading.Thread(target=self._watch_child, name="needlefuse-view-watch", daemon=True)
        self._watch.start()
        self._closed = threading.Event()
        self._lock = threading.Lock()  # the pipe: forwarding thread and close()
        self._thread = threading.Thread(target=self._forward, name="needlefuse-view-forward", daemon=True)
        self._thread.start()

    # -- the control thread's side -------------------------------------------------------------
    def offer(self, kind: str, record: dict) -> None:
        """Queue one record (``"ft"``, ``"us"``, ``"bad"``, ...): O(1), never blocks, never raises."""
        try:
            if kind == "ft":
                self._n_ft += 1
            self._q.append((kind, record))
        except Exception:  # noqa: BLE001 - the view never breaks the stream
            pass

    def wants_shape(self) -> bool:
        """Whether a shape is due (at most 10 a second; in a stream, at most one per 200 samples)."""
        if self._n_ft - self._shape_n < self._shape_min or self.dead is not None:
            return False
        return time.monotonic() >= self._shape_next

    def offer_shape(self, estimator: Any) -> None:
        """Queue the estimator's current shape on the coarse grid (never raises)."""
        self._shape_n = self._n_ft
        self._shape_next = time.monotonic() + self._shape_every
        try:
            est = estimator
            if self._planes == 2:
                uy, sy, ux, sx = est.deflection(self._z, planes="both")
            else:
                uy, sy = est.deflection(self._z)
                ux = sx = None
            rec: dict[str, Any] = {"n": self._n_ft, "z_m": self._z, "u_y_m": uy, "sigma_y_m": sy,
                                   "u_x_m": ux, "sigma_x_m": sx, "template_nm": None}
            tpl = self._template_columns(est)
            if tpl is not None:
                st = est.state
                rec["template_nm"] = (float(st[tpl[0]]), float(st[tpl[1]]))
            self._q.append(("shape", rec))
        except Exception:  # noqa: BLE001 - no shape this time (e.g. no sample yet)
            pass

    def _template_columns(self, est: Any) -> tuple[int, int] | None:
        # the template state m = R z_g per plane (fusion's state names), looked up once
        if not self._tpl_checked:
            self._tpl_checked = True
            names = list(getattr(est, "state_names", ()) or ())
            if "template_nm_y" in names and "template_nm_x" in names:
                self._tpl = (names.index("template_nm_y"), names.index("template_nm_x"))
        return self._tpl

    def _watch_child(self) -> None:
        # the child's stdout after "ready": one "session" line per page opened
        out = self._proc.stdout
        if out is None:
            return
        for line in out:
            if line.startswith(b"session"):
                self.page_opened.set()

    # -- the forwarding thread -------------------------------------------------------------
    def _forward(self) -> None:
        while not self._closed.wait(_FORWARD_PERIOD_S):
            self._send_pending()

    def _send_pending(self) -> None:
        q = self._q
        n = len(q)
        if not n or self.dead is not None:
            return
        batch = [q.popleft() for _ in range(n)]
        # a backlog: the newest shape only (frames are dropped, never samples)
        shapes = [i for i, (k, _) in enumerate(batch) if k == "shape"]
        if len(shapes) > 1:
            drop = set(shapes[:-1])
            batch = [b for i, b in enumerate(batch) if i not in drop]
        self.offered += sum(1 for k, _ in batch if k == "ft")
        self._write(("batch", batch))

    def _write(self, message: Any) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        with self._lock:
            if self.dead is not None or self._pipe is None:
                return
            try:
                self._pipe.write(struct.pack("<I", len(data)) + data)
                self._pipe.flush()
            except (OSError, ValueError) as err:  # the page's process has gone
                self.dead = f"the view's server stopped ({err})"

    def close(self) -> None:
        """Send what is queued, stop the page's process, free the port (idempotent)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join(timeout=5.0)
        self._send_pending()
        with self._lock:
            pipe, self._pipe = self._pipe, None
            try:
                if pipe is not None:
                    pipe.close()  # EOF: the child stops its server and exits
            except OSError:
                pass
        try:
            self._proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


def _start_child(config: dict[str, Any]) -> tuple[subprocess.Popen, int]:
    """Start the page's process; (process, port) once it serves, else ParameterError/OSError."""
    from needlefuse.model import ParameterError

    env = dict(os.environ)
    # the child must not steal the terminal's Ctrl-C: the parent ends it (EOF on its stdin)
    proc = subprocess.Popen(
        [sys.executable, "-m", "needlefuse.cli._view_server"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, env=env,
    )
    assert proc.stdin is not None and proc.stdout is not None
    data = pickle.dumps(config, protocol=pickle.HIGHEST_PROTOCOL)
    try:
        proc.stdin.write(struct.pack("<I", len(data)) + data)
        proc.stdin.flush()
    except OSError:
        pass  # the child failed at once: its line says why
    deadline = time.monotonic() + _START_TIMEOUT_S
    line = b""
    fd = proc.stdout.fileno()
    while not line.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0:
            proc.kill()
            proc.wait()
            raise ParameterError(f"the live view's server did not start within {_START_TIMEOUT_S:g} s")
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if ready:
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            line += chunk
    text = line.decode("utf-8", "replace").strip()
    if text.startswith("ready "):
        return proc, int(text.split()[1])
    proc.wait(timeout=10.0)
    if text.startswith("error "):
        raise ParameterError(text[len("error "):])
    raise ParameterError(f"the live view's server did not start (exit {proc.returncode})")


def attach_stream_view(*, host: str, port: int, needle: Any, variant: str, planes: int,
                       template_gap_m: float | None, _replay: dict[str, Any] | None = None,
                       _refresh_hz: float = 10.0) -> StreamView:
    """Serve the live page on ``host:port`` and return the :class:`StreamView` that feeds it.

    Returns once the page is served (its URL is :attr:`StreamView.url`).

    Parameters
    ----------
    host, port : str, int
        Where to listen (port 0: a free one).
    needle : Needle
        For the coarse shape grid and the page's closed-form comparison (model3).
    variant : {"kf-us", "kf"}
    planes : {1, 2}
        2: both planes are drawn.
    template_gap_m : float or None
        A grid template this far in front of the tissue: its position is drawn.

    Raises
    ------
    ParameterError
        Bokeh is not installed (:data:`VIEW_EXTRA_HINT`), the port is in use, or
        the server could not start (one line: exit 2 on the command line).
    """
    require_bokeh()
    if port == 0:
        port = _free_port(host)
    config = {
        "host": host, "port": int(port), "needle": needle, "variant": variant, "planes": int(planes),
        "template_gap_m": template_gap_m, "replay": _replay, "refresh_hz": float(_refresh_hz),
    }
    proc, bound = _start_child(config)
    return StreamView(proc, _url(host, bound), planes=planes, length_m=needle.length_m,
                      shape_min_samples=0 if _replay is not None else STREAM_SHAPE_MIN_SAMPLES)


def _free_port(host: str) -> int:
    # the page's websocket origin must name the port, so it is chosen before the server starts
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


# -- replaying a log ---------------------------------------------------------------------------------
@dataclass
class ReplaySummary:
    """What a replay fed the page."""

    samples: int = 0
    total: int = 0
    skipped: int = 0
    detections: dict[str, int] = field(default_factory=dict)
    finished: bool = False

    def line(self, url: str) -> str:
        """The summary line printed on stderr at the end."""
        d = self.detections
        done = "the whole log" if self.finished else f"{self.samples} of {self.total} samples"
        return (
            f"view: replayed {done} ({self.samples} samples, {self.skipped} skipped); detections used "
            f"{d.get('used', 0)}, rejected {d.get('rejected', 0)}, late {d.get('late', 0)}, "
            f"invalid {d.get('invalid', 0)}; served {url}"
        )


def replay_events(trial: Any) -> list[tuple[float, int, int]]:
    """The order a live loop sees a trial in: ``(time_s, kind, index)`` sorted.

    kind 0: force/torque sample ``index`` at its time; kind 1: ultrasound
    detection ``index`` when it becomes available (``available_s``), after a
    sample of the same time; kind 2: reference tip point ``index`` at its time.
    """
    ev = [(float(t), 0, k) for k, t in enumerate(trial.ft.time_s)]
    if trial.us is not None:
        ev += [(float(a), 1, j) for j, a in enumerate(trial.us.available_s)]
    ref = trial.reference.tip if trial.reference is not None else None
    if ref is not None:
        ev += [(float(t), 2, j) for j, t in enumerate(ref.time_s)]
    ev.sort()
    return ev


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def replay_log(trial: Any, estimator: Any, view: StreamView, *, speed: float,
               stop: threading.Event, summary: ReplaySummary,
               clock: Callable[[], float] = time.monotonic) -> ReplaySummary:
    """Feed ``trial`` through ``estimator`` at real time x ``speed``, offering every record to ``view``.

    It starts once a browser has rendered the page (``view.page_opened``), so
    that the insertion is seen from its start.

    The order is :func:`replay_events`'.  A detection's status comes from the
    estimator's counters (:meth:`~needlefuse.fusion.OnlineEstimator.ultrasound_summary`):
    used or rejected by the gate when it is attached, ``late`` when it came too
    late to be fused (dropped), ``invalid`` when the estimator refused it; a
    detection that waits for the next sample gets its status after that sample.
    Returns when the log ends or ``stop`` is set.
    """
    from needlefuse.model import NeedlefuseError

    ft, us = trial.ft, trial.us
    events = replay_events(trial)
    opened = getattr(view, "page_opened", None)
    while opened is not None and not opened.is_set():  # seen from its start
        if stop.wait(0.05):
            return summary
    summary.total = len(ft)
    roll = ft.roll_rad
    fuses = bool(getattr(estimator.config, "use_ultrasound", True))
    ref = trial.reference.tip if trial.reference is not None else None
    us_counts = summary.detections
    prev = dict(estimator.ultrasound_summary()) if fuses else {}
    pending: list[dict] = []

    def settle() -> None:
        # statuses of the detections that waited, from the counters' change
        nonlocal prev
        now = estimator.ultrasound_summary()
        delta = {k: now.get(k, 0) - prev.get(k, 0) for k in ("used", "rejected", "dropped")}
        prev = dict(now)
        while pending and any(delta.values()):
            rec = pending.pop(0)
            key = "used" if delta["used"] > 0 else "rejected" if delta["rejected"] > 0 else "dropped"
            delta[key] -= 1
            rec["status"] = "late" if key == "dropped" else key
            us_counts[rec["status"]] = us_counts.get(rec["status"], 0) + 1
            view.offer("us", rec)

    t_first = events[0][0] if events else 0.0
    start = clock()
    seq = 0
    for t, kind, i in events:
        if stop.is_set():
            return summary
        due = (t - t_first) / speed
        while True:
            left = due - (clock() - start)
            if left <= 0:
                break
            if stop.wait(min(left, 0.05)):
                return summary
        if kind == 0:
            w = ft.wrench[i]
            r = float(roll[i]) if roll is not None else 0.0
            try:
                e = estimator.add_ft(float(ft.time_s[i]), float(ft.depth_m[i]), w, r)
            except NeedlefuseError as err:
                view.offer("bad", {"message": str(err)})
                continue
            summary.samples += 1
            summary.skipped += bool(e.skipped)
            view.offer("ft", {
                "time_s": e.time_s, "depth_m": e.depth_m,
                "wrench": [_f(v) for v in w.tolist()],
                "roll_rad": float(roll[i]) if roll is not None else None,
                "tip_m": _f(e.tip_m), "tip_sigma_m": _f(e.tip_sigma_m),
                "tip_x_m": _f(e.tip_x_m), "tip_x_sigma_m": _f(e.tip_x_sigma_m),
                "skipped": bool(e.skipped), "latency_ns": None, "seq": seq,
            })
            seq += 1
            if view.wants_shape():
                view.offer_shape(estimator)
            if pending:
                settle()
        elif kind == 1:
            assert us is not None
            x = None if us.deflection_x_m is None else _f(us.deflection_x_m[i])
            rec = {"time_s": float(us.time_s[i]), "z_m": float(us.z_m[i]),
                   "deflection_m": float(us.deflection_m[i]), "deflection_x_m": x, "status": "invalid"}
            sigma = None if us.sigma_m is None else float(us.sigma_m[i])
            try:
                if estimator.planes == 2:
                    estimator.add_us(rec["time_s"], rec["z_m"], rec["deflection_m"], sigma, deflection_x_m=x)
                else:
                    estimator.add_us(rec["time_s"], rec["z_m"], rec["deflection_m"], sigma)
            except NeedlefuseError:
                us_counts["invalid"] = us_counts.get("invalid", 0) + 1
                view.offer("us", rec)
                continue
            if not fuses:
                rec["status"] = "ignored"  # kf: detections are drawn, not fused
                us_counts["ignored"] = us_counts.get("ignored", 0) + 1
                view.offer("us", rec)
                continue
            pending.append(rec)
            settle()
        else:
            assert ref is not None
            x = None if ref.deflection_x_m is None else _f(ref.deflection_x_m[i])
            view.offer("ref", {"time_s": float(ref.time_s[i]), "tip_m": _f(ref.deflection_m[i]),
                               "tip_x_m": x})
    if pending:
        settle()
    for rec in pending:  # never attached (e.g. the needle never went deep enough)
        rec["status"] = "pending"
        view.offer("us", rec)
    summary.finished = True
    view.offer("end", {"samples": summary.samples})
    view.offer_shape(estimator)  # the final shape, whatever the rate limit
    return summary
