"""The live page's process: a Bokeh server fed by pickled batches on stdin.

Started by :func:`needlefuse.cli._view.attach_stream_view` as
``python -m needlefuse.cli._view_server``.  Protocol (all frames a 4-byte
little-endian length, then a pickle):

* first frame: the configuration (host, port, needle, variant, planes,
  template gap);
* then ``("batch", [(kind, record), ...])`` frames, in the order offered;
* EOF on stdin: stop the server and exit.

On stdout exactly one line: ``ready PORT`` once the server listens, or
``error MESSAGE`` (e.g. the port is in use).  The Bokeh server runs in a
background thread with its own tornado IOLoop; the main thread reads stdin
into a :class:`Hub`, which each browser session reads from in its periodic
callback (40 ms, 25 Hz), streaming what is new into its
``ColumnDataSource`` objects with ``rollover``.  The closed-form model3
comparison is computed here, from the wrench, off the estimating process.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import math
import pickle
import signal
import struct
import sys
import threading
import time
from collections import deque
from typing import Any

import numpy as np

#: Display points of the time series: at most one per this many seconds of sample time
#: (every sample still counts in the status line).
DISPLAY_STEP_S = 0.02

#: Points kept per series (the page's rollover): 20 min at 50 points/s.
ROLLOVER = 60_000

#: The page's redraw period (ms): 10 Hz by default (``view --refresh-hz``).  Each redraw
#: re-renders the four panels in the browser (software canvas without a GPU): faster gains
#: nothing the eye sees and costs a slow machine's browser its responsiveness.
UPDATE_MS = 100

#: Latencies kept for the status line's percentiles (the most recent ones).
_LATENCIES_KEPT = 5000

#: Roll steps below this are still (rad), as cli/evaluation's roll_changes.
_ROLL_STILL_RAD = 1e-4

#: Detection status -> (marker, colour) on the page.
DETECTION_STYLES = {
    "used": ("circle", "#009E73"),
    "rejected": ("x", "#D55E00"),
    "late": ("triangle", "#7F7F7F"),
    "invalid": ("square_x", "#CC79A7"),
    "pending": ("diamond", "#7F7F7F"),
    "ignored": ("circle", "#BBBBBB"),
}

#: Width of each of the four panels (px): the page fits a 1400 px wide window.
PANEL_W = 680

#: The detections' legend entries.
DETECTION_LEGEND = {
    "used": "detection used", "rejected": "detection rejected (gate)", "late": "detection late (dropped)",
    "invalid": "detection invalid", "pending": "detection pending", "ignored": "detection (not fused: kf)",
}

#: Time-series columns (display units: s, mm, N, N·mm).
SERIES = ("t", "tip", "lo", "hi", "tipx", "lox", "hix", "m3", "m3x",
          "fx", "fy", "fz", "mx", "my", "mz")
DETECTIONS = ("t", "y", "x", "z", "status")
REFERENCE = ("t", "y", "x")


def _nan(x: Any) -> float:
    return math.nan if x is None else float(x)


def _row_depth(rec: dict) -> float:
    try:
        return float(rec["depth_m"])
    except (KeyError, TypeError, ValueError):
        return math.nan


def _row_wrench(rec: dict) -> list[float]:
    try:
        w = [_nan(v) for v in rec["wrench"]]
    except (KeyError, TypeError, ValueError):
        return [math.nan] * 6
    return w if len(w) == 6 else [math.nan] * 6


class _Columns:
    """Append-only columns with a head trimmed at ``cap`` rows; rows have global indices."""

    def __init__(self, names: tuple[str, ...], cap: int) -> None:
        self.names = names
        self.cols: dict[str, list] = {n: [] for n in names}
        self.base = 0  # global index of row 0
        self.cap = cap

    @property
    def end(self) -> int:
        return self.base + len(self.cols[self.names[0]])

    def append(self, row: dict[str, Any]) -> None:
        for n in self.names:
            self.cols[n].append(row[n])

    def trim(self) -> None:
        extra = len(self.cols[self.names[0]]) - self.cap
        if extra > self.cap // 10:  # in chunks: not a list shift per row
            for n in self.names:
                del self.cols[n][:extra]
            self.base += extra

    def since(self, start: int) -> tuple[int, dict[str, Any]]:
        """Rows from global index ``start`` (or the oldest kept): (first index, columns)."""
        first = max(start, self.base)
        k = first - self.base
        out = {}
        for n in self.names:
            v = self.cols[n][k:]
            out[n] = v if n == "status" else np.asarray(v, dtype=float)
        return first, out


class Hub:
    """Everything the page shows, filled from the batches, read by the sessions (under ``lock``)."""

    def __init__(self, config: dict[str, Any]) -> None:
        from needlefuse.model import ClosedFormEstimator

        self.lock = threading.Lock()
        self.needle = config["needle"]
        self.variant = config["variant"]
        self.planes = int(config["planes"])
        self.gap = config.get("template_gap_m")
        self.replay = config.get("replay")
        self.update_ms = max(10, round(1000.0 / float(config.get("refresh_hz") or 1000.0 / UPDATE_MS)))
        # the status line is rewritten at 2 Hz (at most at every update)
        self.status_every = max(1, round(500 / self.update_ms))
        self.series = _Columns(SERIES, ROLLOVER)
        self.detections = _Columns(DETECTIONS, ROLLOVER)
        self.reference = _Columns(REFERENCE, ROLLOVER)
        self.flips = _Columns(("t",), ROLLOVER)
        self.shape: dict[str, Any] | None = None
        self.shape_version = 0
        self.n_ft = 0
        self.n_skipped = 0
        self.n_bad = 0
        self.last_bad = ""
        self.det_counts: dict[str, int] = {}
        self.latencies: deque = deque(maxlen=_LATENCIES_KEPT)
        self.arrivals: deque = deque()  # (wall time, samples) for the rate
        self.last: dict[str, Any] | None = None
        self.depth_m = 0.0
        self.roll_rad: float | None = None
        self.ended = False
        self.version = 0  # bumped on every batch: sessions redraw the status when it moves
        self._last_display_t = -math.inf
        # roll changes (bevel flips): a run of moving steps, its start and roll
        self._roll_prev: float | None = None
        self._run: tuple[float, float] | None = None  # (start time, start roll)
        self._still = 0
        self._run_end = 0.0
        from .evaluation import FLIP_MIN_RAD

        self._flip_min_rad = FLIP_MIN_RAD
        try:
            self._model3: Any = ClosedFormEstimator(self.needle, "model3")
        except Exception:  # noqa: BLE001 - no comparison then
            self._model3 = None
        self.model3_note = ""

    # -- filling --------------------------------------------------------------------------------
    def add_batch(self, batch: list[tuple[str, dict]]) -> None:
        fts = [r for k, r in batch if k == "ft"]
        m3 = self._model3_tips(fts)
        j = 0
        now = time.monotonic()
        with self.lock:
            for kind, rec in batch:
                try:
                    if kind == "ft":
                        j += 1
                        self._ft(rec, m3[0][j - 1], m3[1][j - 1])
                    elif kind == "us":
                        self._us(rec)
                    elif kind == "shape":
                        self._shape(rec)
                    elif kind == "ref":
                        self.reference.append({"t": rec["time_s"], "y": _nan(rec.get("tip_m")) * 1e3,
                                               "x": _nan(rec.get("tip_x_m")) * 1e3})
                    elif kind == "bad":
                        self.n_bad += 1
                        self.last_bad = str(rec.get("message", ""))[:200]
                    elif kind == "end":
                        self.ended = True
                except (KeyError, TypeError, ValueError, IndexError):
                    self.n_bad += 1  # a record the page cannot use: counted, never fatal
            if fts:
                self.arrivals.append((now, len(fts)))
            while self.arrivals and self.arrivals[0][0] < now - 2.0:
                self.arrivals.popleft()
            for c in (self.series, self.detections, self.reference, self.flips):
                c.trim()
            self.version += 1

    def _model3_tips(self, fts: list[dict]) -> tuple[list[float], list[float]]:
        """model3's tip (y, x) per sample, mm, from the wrench (NaN where it has none)."""
        n = len(fts)
        nan = [math.nan] * n
        if not n or self._model3 is None:
            return nan, nan
        from needlefuse.model import UnidentifiableError

        try:
            depth = np.array([_row_depth(r) for r in fts], dtype=float)
            wrench = np.array([_row_wrench(r) for r in fts], dtype=float)
            rolls = [r.get("roll_rad") for r in fts]
            roll = None if all(v is None for v in rolls) else np.array([_nan(v) for v in rolls])
            e = self._model3.estimate_wrench(depth, wrench, None, roll, template_gap_m=self.gap)
            tx = e.tip_x_m if e.tip_x_m is not None else np.full(n, math.nan)
            return (e.tip_m * 1e3).tolist(), (np.asarray(tx) * 1e3).tolist()
        except UnidentifiableError as err:  # an unsensed template: no closed form at all
            self.model3_note = " ".join(str(err).split())[:160]
            self._model3 = None
        except (TypeError, ValueError, AttributeError):  # unreadable records: none for this batch
            pass
        return nan, nan

    def _ft(self, rec: dict, m3: float, m3x: float) -> None:
        # the fields first: a record the page cannot read is counted bad, not as a sample
        t = float(rec["time_s"])
        depth = float(rec["depth_m"])
        w = [_nan(v) for v in rec["wrench"]]
        if len(w) != 6:
            raise ValueError("wrench")
        roll = rec.get("roll_rad")
        lat = rec.get("latency_ns")
        self.n_ft += 1
        self.n_skipped += bool(rec.get("skipped"))
        if lat is not None:
            self.latencies.append(float(lat))
        self.depth_m = depth
        self.roll_rad = None if roll is None else float(roll)
        self._flip(t, self.roll_rad)
        self.last = rec
        if t - self._last_display_t < DISPLAY_STEP_S:
            return
        self._last_display_t = t
        tip, s = _nan(rec.get("tip_m")), _nan(rec.get("tip_sigma_m"))
        tx, sx = _nan(rec.get("tip_x_m")), _nan(rec.get("tip_x_sigma_m"))
        self.series.append({
            "t": t, "tip": tip * 1e3, "lo": (tip - s) * 1e3, "hi": (tip + s) * 1e3,
            "tipx": tx * 1e3, "lox": (tx - sx) * 1e3, "hix": (tx + sx) * 1e3, "m3": m3, "m3x": m3x,
            "fx": w[0], "fy": w[1], "fz": w[2], "mx": w[3] * 1e3, "my": w[4] * 1e3, "mz": w[5] * 1e3,
        })

    def _flip(self, t: float, roll: float | None) -> None:
        # as cli/evaluation's roll_changes, online: a run of moving steps (up to 2 still
        # steps inside it) whose net change is at least FLIP_MIN_RAD is a flip, marked at its start
        if roll is None or not math.isfinite(roll):
            return
        prev, self._roll_prev = self._roll_prev, roll
        if prev is None:
            return
        if abs(roll - prev) > _ROLL_STILL_RAD:
            if self._run is None:
                self._run = (t, prev)
            self._still = 0
            self._run_end = roll
            return
        if self._run is not None:
            self._still += 1
            if self._still > 2:
                start_t, start_roll = self._run
                self._run = None
                if abs(self._run_end - start_roll) >= self._flip_min_rad:
                    self.flips.append({"t": start_t})

    def _us(self, rec: dict) -> None:
        status = str(rec.get("status", "invalid"))
        self.det_counts[status] = self.det_counts.get(status, 0) + 1
        self.detections.append({"t": float(rec["time_s"]), "y": _nan(rec.get("deflection_m")) * 1e3,
                                "x": _nan(rec.get("deflection_x_m")) * 1e3,
                                "z": _nan(rec.get("z_m")) * 1e3, "status": status})

    def _shape(self, rec: dict) -> None:
        z = np.asarray(rec["z_m"], dtype=float) * 1e3
        uy, sy = np.asarray(rec["u_y_m"]) * 1e3, np.asarray(rec["sigma_y_m"]) * 1e3
        shape = {"z": z, "y": uy, "lo": uy - sy, "hi": uy + sy}
        if rec.get("u_x_m") is not None:
            ux, sx = np.asarray(rec["u_x_m"]) * 1e3, np.asarray(rec["sigma_x_m"]) * 1e3
            shape.update(x=ux, lox=ux - sx, hix=ux + sx)
        else:
            nan = np.full(z.shape, np.nan)
            shape.update(x=nan, lox=nan, hix=nan)
        template = None
        tpl = rec.get("template_nm")
        if self.gap is not None:
            z_g = self.needle.length_m - self.depth_m - self.gap
            if z_g > 0:
                r = (tpl[0] / z_g, tpl[1] / z_g) if tpl is not None else None
                template = (z_g, r)
        self.shape = {"data": shape, "depth_m": self.depth_m, "template": template}
        self.shape_version += 1

    # -- reading (sessions, under the lock) ---------------------------------------------------------
    def rate_hz(self) -> float:
        a = self.arrivals
        if len(a) < 2:
            return math.nan
        span = a[-1][0] - a[0][0]
        return sum(n for _, n in list(a)[1:]) / span if span > 0 else math.nan

    def status(self) -> dict[str, Any]:
        last = self.last or {}
        lat = np.asarray(self.latencies, dtype=float)
        d = self.det_counts
        return {
            "samples": self.n_ft,
            "tip_mm": None if last.get("tip_m") is None else last["tip_m"] * 1e3,
            "tip_x_mm": None if last.get("tip_x_m") is None else last["tip_x_m"] * 1e3,
            "sigma_mm": None if last.get("tip_sigma_m") is None else last["tip_sigma_m"] * 1e3,
            "time_s": last.get("time_s"), "depth_mm": self.depth_m * 1e3,
            "rate_hz": self.rate_hz(),
            "p50_us": float(np.percentile(lat, 50)) / 1e3 if lat.size else None,
            "p99_us": float(np.percentile(lat, 99)) / 1e3 if lat.size else None,
            "skipped": self.n_skipped, "bad": self.n_bad, "last_bad": self.last_bad,
            "used": d.get("used", 0), "rejected": d.get("rejected", 0), "late": d.get("late", 0),
            "invalid": d.get("invalid", 0), "ended": self.ended, "model3_note": self.model3_note,
        }


def title_text(s: dict[str, Any]) -> str:
    """The page's title: ``needlefuse view · N samples · tip X.XXX mm`` (tests read it)."""
    tip = "–" if s["tip_mm"] is None or not math.isfinite(s["tip_mm"]) else f"{s['tip_mm']:.3f}"
    return f"needlefuse view · {s['samples']} samples · tip {tip} mm" + (" · ended" if s["ended"] else "")


def status_html(s: dict[str, Any], *, replay: bool, variant: str) -> str:
    """The status line: stable ids/classes for the sample count and the tip (tests read them)."""
    def num(v: Any, fmt: str) -> str:
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, fmt)

    tip = num(s["tip_mm"], ".3f")
    parts = [
        f'<b>{variant}</b>',
        f'<span class="nf-samples" id="nf-samples" data-value="{s["samples"]}">{s["samples"]}</span> samples',
        f'tip <span class="nf-tip" id="nf-tip" data-value="{tip}">{tip}</span> mm'
        + (f" ± {num(s['sigma_mm'], '.3f')}" if s["sigma_mm"] is not None else ""),
    ]
    if s["tip_x_mm"] is not None:
        parts.append(f'x <span class="nf-tip-x">{num(s["tip_x_mm"], ".3f")}</span> mm')
    parts += [
        f'depth {num(s["depth_mm"], ".1f")} mm',
        f'<span class="nf-rate">{num(s["rate_hz"], ".0f")}</span> samples/s',
    ]
    if replay:
        parts.append("latency – (replay)")
    else:
        parts.append(f'latency p50 {num(s["p50_us"], ".0f")} µs, p99 '
                     f'<span class="nf-p99">{num(s["p99_us"], ".0f")}</span> µs')
    parts += [
        f'skipped <span class="nf-skipped">{s["skipped"]}</span>',
        f'bad <span class="nf-bad">{s["bad"]}</span>',
        f'detections used <span class="nf-used">{s["used"]}</span>, rejected '
        f'<span class="nf-rejected">{s["rejected"]}</span>, late {s["late"]}, invalid {s["invalid"]}',
    ]
    if s["ended"]:
        parts.append('<span class="nf-ended">replay finished: the whole trace is kept</span>')
    if s["model3_note"]:
        parts.append(f"model3: none ({_escape(s['model3_note'])})")
    if s["bad"] and s["last_bad"]:
        parts.append(f"last bad: {_escape(s['last_bad'])}")
    return '<div class="nf-status" style="font-family: sans-serif; font-size: 14px">' + \
        " · ".join(parts) + "</div>"


def _escape(text: str) -> str:
    import html

    return html.escape(text, quote=True)


def _dash(style: Any) -> list[int] | str:
    """A matplotlib dash pattern (points, scaled by the line width) as Bokeh's pixels."""
    if style.dashes is None:
        return "solid"
    return [max(1, round(d * style.linewidth)) for d in style.dashes]


def make_document(doc: Any, hub: Hub) -> None:
    """Build one session's page and its periodic update."""
    from bokeh.events import DocumentReady
    from bokeh.layouts import column, row
    from bokeh.models import CDSView, ColumnDataSource, GroupFilter
    from bokeh.models.annotations import BoxAnnotation, Label, Span
    from bokeh.models.ranges import Range1d
    from bokeh.models.widgets.markups import Div
    from bokeh.plotting import figure
    from bokeh.transform import factor_cmap, factor_mark

    from ._plots import VARIANT_STYLES, variant_label

    st = VARIANT_STYLES.get(hub.variant, VARIANT_STYLES["kf-us"])
    m3st = VARIANT_STYLES["model3"]
    refst = VARIANT_STYLES["reference"]
    L_mm = hub.needle.length_m * 1e3
    two = hub.planes == 2
    label = variant_label(hub.variant)

    src = ColumnDataSource({n: [] for n in SERIES})
    det = ColumnDataSource({n: [] for n in DETECTIONS})
    ref = ColumnDataSource({n: [] for n in REFERENCE})
    flips = ColumnDataSource({"t": []})
    shape_cols = ("z", "y", "lo", "hi", "x", "lox", "hix")
    shape = ColumnDataSource({n: [] for n in shape_cols})
    recent = ColumnDataSource({n: [] for n in DETECTIONS})

    tools = "pan,wheel_zoom,box_zoom,reset,save"
    # -- the needle's shape --------------------------------------------------------------------
    fs = figure(title="Needle shape (estimate ± 1σ)", x_axis_label="position along the needle z [mm]",
                y_axis_label="deflection [mm]", height=420, width=PANEL_W,
                x_range=Range1d(start=0.0, end=L_mm), tools=tools, name="shape")
    tissue = BoxAnnotation(left=L_mm, right=L_mm, fill_color="#F2E3C6", fill_alpha=0.55, level="underlay")
    fs.add_layout(tissue)
    fs.varea(x="z", y1="lo", y2="hi", source=shape, fill_color=st.color, fill_alpha=0.2,
             legend_label=f"{label} ± 1σ (y)", name="shape-band")
    fs.line(x="z", y="y", source=shape, line_color=st.color, line_width=2.2, line_dash=_dash(st),
            legend_label=f"{label} (y)", name="shape-line")
    if two:
        fs.varea(x="z", y1="lox", y2="hix", source=shape, fill_color=st.color, fill_alpha=0.1,
                 hatch_pattern="/", hatch_alpha=0.25, hatch_color=st.color, legend_label="± 1σ (x)")
        fs.line(x="z", y="x", source=shape, line_color=st.color, line_width=1.6, line_dash=[6, 3],
                line_alpha=0.8, legend_label=f"{label} (x)")
    statuses = list(DETECTION_STYLES)
    markers = factor_mark("status", [DETECTION_STYLES[s][0] for s in statuses], statuses)
    colors = factor_cmap("status", [DETECTION_STYLES[s][1] for s in statuses], statuses)
    fs.scatter(x="z", y="y", source=recent, marker=markers, color=colors, size=9, line_width=2,
               fill_alpha=0.6, legend_label="detections (last 1 s)")
    template_line = Span(location=0.0, dimension="height", line_color="#B2182B", line_width=1.4,
                         line_dash=[6, 2, 2, 2], visible=False)
    template_label = Label(x=0.0, y=10, y_units="screen", text="", text_color="#B2182B",
                           text_font_size="11px", visible=False)
    fs.add_layout(template_line)
    fs.add_layout(template_label)
    fs.legend.location = "top_left"
    fs.legend.label_text_font_size = "10px"

    # -- tip deflection over time ----------------------------------------------------------------
    ft_ = figure(title="Tip deflection", x_axis_label="time [s]", y_axis_label="tip deflection [mm]",
                 height=420, width=PANEL_W, tools=tools, name="tip")
    ft_.varea(x="t", y1="lo", y2="hi", source=src, fill_color=st.color, fill_alpha=0.2,
              legend_label=f"{label} ± 1σ", name="tip-band")
    ft_.line(x="t", y="tip", source=src, line_color=st.color, line_width=2.0, line_dash=_dash(st),
             legend_label=label, name="tip-line")
    if two:
        ft_.line(x="t", y="tipx", source=src, line_color=st.color, line_width=1.4, line_dash=[6, 3],
                 line_alpha=0.8, legend_label=f"{label} (x)")
    ft_.line(x="t", y="m3", source=src, line_color=m3st.color, line_width=1.4, line_dash=_dash(m3st),
             legend_label=variant_label("model3"))
    ft_.line(x="t", y="y", source=ref, line_color=refst.color, line_width=1.6,
             legend_label="reference")
    # one renderer per status, each with a fixed legend entry: a legend grouped by the data
    # ("legend_field") is rebuilt, and the page laid out again, whenever detections arrive
    shown = ("ignored", "invalid") if hub.variant == "kf" else ("used", "rejected", "late", "invalid")
    for name in shown:
        marker, color = DETECTION_STYLES[name]
        only = CDSView(filter=GroupFilter(column_name="status", group=name))
        ft_.scatter(x="t", y="y", source=det, view=only, marker=marker, color=color, size=5,
                    line_width=1.2, fill_alpha=0.35, line_alpha=0.8, legend_label=DETECTION_LEGEND[name])
    # -- force/torque channels ----------------------------------------------------------------------
    ff = figure(title="Forces (sensor frame)", x_axis_label="time [s]", y_axis_label="force [N]",
                height=240, width=PANEL_W, tools=tools, x_range=ft_.x_range, name="forces")
    fm = figure(title="Moments (sensor frame)", x_axis_label="time [s]", y_axis_label="moment [N·mm]",
                height=240, width=PANEL_W, tools=tools, x_range=ft_.x_range, name="moments")
    channel = (("#332288", "solid"), ("#AA4499", "dashed"), ("#888888", "dotted"))
    for fig, names in ((ff, ("fx", "fy", "fz")), (fm, ("mx", "my", "mz"))):
        for n, (c, dash) in zip(names, channel):
            fig.line(x="t", y=n, source=src, line_color=c, line_dash=dash, line_width=1.3,
                     legend_label=n.upper())
        fig.legend.orientation = "horizontal"
        fig.legend.location = "top_left"
        fig.legend.label_text_font_size = "10px"
    for fig in (ft_, ff, fm):
        # bevel flips (format 1.1 roll): a band at their start
        fig.vspan(x="t", source=flips, line_color="#6A3D9A", line_width=1.1, line_dash=[2, 2],
                  line_alpha=0.8)
    ft_.legend.location = "top_left"
    ft_.legend.label_text_font_size = "10px"

    # fixed sizes everywhere: a new status text does not make the browser lay the page out again
    status = Div(text=status_html(hub.status(), replay=hub.replay is not None, variant=label),
                 css_classes=["nf-status"], width=2 * PANEL_W, height=44, name="status")
    doc.add_root(column(status, row(fs, ft_), row(ff, fm)))
    doc.title = "needlefuse view"

    cursor = {"series": 0, "det": 0, "ref": 0, "flips": 0, "shape": -1, "version": -1, "ticks": -1,
              "status_version": -1}

    def push(cds: Any, cols: _Columns, key: str) -> None:
        start = cursor[key]
        if cols.end <= start:
            return
        first, data = cols.since(start)
        if first > start or start == 0:
            cds.data = data  # first draw, or rows were trimmed past us: the whole kept trace
        else:
            cds.stream(data, rollover=ROLLOVER)
        cursor[key] = cols.end

    def update() -> None:
        # one message to the browser per redraw, not one per changed property
        doc.hold("combine")
        try:
            _update()
        finally:
            doc.unhold()

    def _write_status(s: dict[str, Any], version: int) -> None:
        cursor["status_version"] = version
        text = status_html(s, replay=hub.replay is not None, variant=label)
        if text != status.text:
            status.text = text

    def _update() -> None:
        with hub.lock:
            if hub.version == cursor["version"]:
                if cursor["status_version"] != hub.version:  # the newest state, once things rest
                    _write_status(hub.status(), hub.version)
                return
            cursor["version"] = hub.version
            push(src, hub.series, "series")
            push(det, hub.detections, "det")
            push(ref, hub.reference, "ref")
            push(flips, hub.flips, "flips")
            s = hub.status()
            sh = hub.shape if hub.shape_version != cursor["shape"] else None
            cursor["shape"] = hub.shape_version
            if sh is not None:
                t_now = (hub.last or {}).get("time_s", 0.0)
                _, dets = hub.detections.since(hub.detections.end - 40)
        # the count and the tip in the page's title at every update (no layout: cheap); the
        # status line, whose new text makes the browser lay the whole page out again, at 2 Hz
        doc.title = title_text(s)
        cursor["ticks"] += 1
        if cursor["ticks"] % hub.status_every == 0 or s["ended"]:
            _write_status(s, cursor["version"])
        if sh is not None:
            shape.data = dict(sh["data"])
            tissue.left = L_mm - sh["depth_m"] * 1e3
            tpl = sh["template"]
            if tpl is None:
                template_line.visible = template_label.visible = False
            else:
                z_g, r = tpl
                template_line.location = template_label.x = z_g * 1e3
                text = "template"
                if r is not None:
                    text += f" R = {r[1]:+.3f} N (y), {r[0]:+.3f} N (x)"
                template_label.text = text
                template_line.visible = template_label.visible = True
            keep = dets["t"] >= (t_now or 0.0) - 1.0
            recent.data = {n: (np.asarray(v)[keep] if n != "status" else [x for x, k in zip(v, keep) if k])
                           for n, v in dets.items()}

    update()
    doc.add_periodic_callback(update, hub.update_ms)
    # a replay starts once a browser has rendered the page: the insertion is seen from its start
    doc.on_event(DocumentReady, lambda event: _say("session"))


def _read_frame(stream: Any) -> Any:
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack("<I", head)
    data = stream.read(n)
    if len(data) < n:
        return None
    return pickle.loads(data)


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def main() -> int:
    """Run the page's process (see the module docstring)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends us, with EOF
    for name in ("bokeh", "tornado"):
        logging.getLogger(name).setLevel(logging.ERROR)
    stdin = sys.stdin.buffer
    config = _read_frame(stdin)
    if config is None:
        return 1
    try:
        from bokeh.application import Application
        from bokeh.application.handlers.function import FunctionHandler
        from bokeh.server.server import Server
        from tornado.ioloop import IOLoop
    except ImportError:
        from ._view import VIEW_EXTRA_HINT

        _say(f"error {VIEW_EXTRA_HINT}")
        return 2
    hub = Hub(config)
    host, port = config["host"], int(config["port"])
    started = threading.Event()
    state: dict[str, Any] = {}

    def run_server() -> None:
        asyncio.set_event_loop(asyncio.new_event_loop())
        loop = IOLoop.current()
        state["loop"] = loop
        shown = f"[{host}]" if ":" in host else host
        origins = [f"{shown}:{port}", f"localhost:{port}", f"127.0.0.1:{port}"]
        if host in ("0.0.0.0", "::", ""):
            origins = ["*"]  # any interface: any name the page is reached by
        try:
            server = Server({"/": Application(FunctionHandler(lambda doc: make_document(doc, hub)))},
                            io_loop=loop, address=host, port=port, allow_websocket_origin=origins,
                            num_procs=1)
            server.start()
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                state["error"] = f"{host}:{port}: the port is in use (choose another with --port)"
            else:
                state["error"] = f"{host}:{port}: cannot serve the view ({err.strerror or err})"
            started.set()
            return
        state["server"] = server
        started.set()
        loop.start()
        server.stop()

    thread = threading.Thread(target=run_server, name="needlefuse-view-server", daemon=True)
    thread.start()
    started.wait()
    if "error" in state:
        _say(f"error {state['error']}")
        return 2
    _say(f"ready {state['server'].port}")
    while True:
        try:
            frame = _read_frame(stdin)
        except (OSError, pickle.UnpicklingError, EOFError):
            frame = None
        if frame is None:
            break
        if isinstance(frame, tuple) and frame and frame[0] == "batch":
            hub.add_batch(frame[1])
    loop = state["loop"]
    loop.add_callback(loop.stop)
    thread.join(timeout=5.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
