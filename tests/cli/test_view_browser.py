"""The live view in a real browser: the distribution's headless Chromium through selenium.

``needlefuse view`` on a short simulated log: no console errors; the sample counter and
the tip shown advance during the replay and equal ``OnlineEstimator`` fed the same samples
(written out here, independently of the view) at the shown count, to the display's
rounding; the shape and its band are drawn, and the page changes between two moments
(its screenshot is docs/figures/view.png).  A ``StreamView`` driven at 1 kHz from a thread,
as the stream's control loop drives it: ``offer`` stays a deque append's cost, and the page
counts every sample offered (frames are dropped, samples never).

Skipped only outside CI when Chromium, chromedriver or selenium are missing; in CI
(``CI`` set) they must be there (.ci/run installs them).
"""

from __future__ import annotations

import collections
import io
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from _browser import headless_chromium

from needlefuse.data import InsertionProtocol, read_log, simulate_log, write_log
from needlefuse.fusion import OnlineEstimator

pytestmark = [pytest.mark.slow, pytest.mark.browser]

FIGURE = Path(__file__).resolve().parents[2] / "docs" / "figures" / "view.png"

#: The page's redraws per second in these tests: the default (10), unless the machine's browser
#: cannot keep up (NEEDLEFUSE_VIEW_TEST_HZ, e.g. 2 on a 2-core machine shared by many jobs).
REFRESH_HZ = os.environ.get("NEEDLEFUSE_VIEW_TEST_HZ", "10")

#: ~60 s of samples: at --speed 2 the replay runs ~30 s after the page shows (a browser starved
#: of CPU on a loaded machine lags the page by seconds: still several readings while it runs).
PROTOCOL = InsertionProtocol(final_depth_m=0.085, speed_m_per_s=0.00125, rest_before_s=0.2,
                             rest_after_s=0.2)

#: The element whose shadow root holds the status line (Bokeh renders each model in a shadow root).
_FIND_STATUS = """
function find(root) {
  const el = root.querySelector('#nf-samples');
  if (el) return el.getRootNode().host || document.body;
  for (const n of root.querySelectorAll('*')) {
    if (n.shadowRoot) { const f = find(n.shadowRoot); if (f) return f; }
  }
  return null;
}
return find(document);
"""

_READ_STATUS = """
const root = arguments[0].shadowRoot || arguments[0];
const n = root.querySelector('#nf-samples'), tip = root.querySelector('#nf-tip');
const ended = root.querySelector('.nf-ended');
return n ? [n.textContent, tip.textContent, ended !== null] : null;
"""


@pytest.fixture
def browser(tmp_path):
    with headless_chromium(tmp_path / "chromium-profile") as driver:
        yield driver


def status_element(driver, timeout: float = 120.0):
    """The status line's element, once the page shows it."""
    deadline = time.monotonic() + timeout
    while (el := driver.execute_script(_FIND_STATUS)) is None:
        assert time.monotonic() < deadline, "the page shows no status line"
        time.sleep(0.2)
    return el


def read_status(driver, el) -> tuple[int, str, bool] | None:
    """(samples, tip text in mm, replay ended) from the status line, read in one go."""
    got = driver.execute_script(_READ_STATUS, el)
    if not got:
        return None
    return int(got[0]), got[1], bool(got[2])


_TITLE = re.compile(r"needlefuse view · (\d+) samples · tip (\S+) mm( · ended)?$")


def read_title(driver) -> tuple[int, str, bool] | None:
    """(samples, tip text in mm, replay ended) from the page's title, updated at every redraw."""
    m = _TITLE.match(driver.title)
    return None if m is None else (int(m.group(1)), m.group(2), m.group(3) is not None)


def screenshot(driver) -> bytes:
    """A PNG of the page; chromedriver gives a busy renderer 10 s per try."""
    from selenium.common.exceptions import TimeoutException

    for _ in range(20):
        try:
            return driver.get_screenshot_as_png()
        except TimeoutException:
            continue
    raise AssertionError("no screenshot: the browser's renderer stayed busy")


def severe_console_entries(driver) -> list[dict]:
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def _image(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)


def _near(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 30) -> np.ndarray:
    return (np.abs(img - np.array(rgb)).max(axis=-1) <= tol)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def log_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("view-browser") / "held-out.h5"
    # a held-out log: a seed no other test uses
    write_log(simulate_log("gelatin-160", n_trials=1, seed=2121, protocol=PROTOCOL), path)
    return path


def _live_order_tips(needle, trial) -> list[float]:
    """The tip after every sample of OnlineEstimator fed as a live loop would: samples at their
    time, a detection when it is available, after a sample of the same time."""
    ft, us = trial.ft, trial.us
    ev = sorted([(float(t), 0, k) for k, t in enumerate(ft.time_s)]
                + [(float(a), 1, j) for j, a in enumerate(us.available_s)])
    est = OnlineEstimator(needle, "kf-us")
    tips = []
    for _, kind, i in ev:
        if kind == 0:
            tips.append(est.add_ft(ft.time_s[i], ft.depth_m[i], ft.wrench[i]).tip_m)
        else:
            est.add_us(us.time_s[i], us.z_m[i], us.deflection_m[i], us.sigma_m[i])
    return tips


def test_view_replay_in_chromium(browser, log_path):
    lg = read_log(log_path)
    trial = lg.trials["t1"]
    n_total = len(trial.ft)
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "needlefuse.cli", "view", str(log_path), "--speed", "2", "--port", str(port),
         "--refresh-hz", REFRESH_HZ],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        lines = []
        while True:
            line = proc.stderr.readline()
            assert line, f"view ended before it was ready: {lines}"
            lines.append(line)
            if line.startswith("view: ready at "):
                break
        url = line.split("ready at ")[1].split()[0]
        assert url == f"http://127.0.0.1:{port}/"
        browser.get(url)
        el = status_element(browser)
        loaded = time.monotonic()  # the page shows; the replay starts now
        readings: list[tuple[float, int, str]] = []
        shots: dict[int, bytes] = {}
        while time.monotonic() - loaded < 8.2:
            r = read_title(browser)
            if r is not None:
                readings.append((time.monotonic() - loaded, r[0], r[1]))
            for at in (3, 8):
                if at not in shots and time.monotonic() - loaded >= at:
                    shots[at] = screenshot(browser)
            time.sleep(0.1)
        # after the replay the page keeps the whole trace
        deadline = time.monotonic() + 180
        while not ((r := read_title(browser)) and r[2]):
            assert time.monotonic() < deadline, f"the replay did not end: {r}"
            if r is not None:
                readings.append((time.monotonic() - loaded, r[0], r[1]))
            time.sleep(0.3)
        final = r
        # the status line (rewritten at 2 Hz) says the same
        deadline = time.monotonic() + 60
        while (line := read_status(browser, el)) is None or not line[2]:
            assert time.monotonic() < deadline, f"the status line did not follow: {line}"
            time.sleep(0.3)
        assert line[:2] == final[:2]
        severe = severe_console_entries(browser)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert last.startswith(f"view: replayed the whole log ({n_total} samples"), last
    assert severe == [], severe

    # the counter advances while the replay runs, and the tip shown is the estimator's there
    tips = _live_order_tips(lg.needle, trial)
    counts = [n for _, n, _ in readings]
    running = [(t, n, tip) for t, n, tip in readings if 0 < n < n_total]
    # at least one reading while it ran (a CPU-starved headless renderer may lag the page by tens
    # of seconds on a loaded machine; an idle one gives a reading every ~0.1 s), and the end
    assert len(running) >= 1 and running[-1][1] < final[0], readings
    assert counts == sorted(counts)
    for _, n, shown in running + [(0.0, final[0], final[1])]:
        want = tips[n - 1] * 1e3
        assert shown != "–" and abs(float(shown) - want) <= 0.0005 + 1e-9, (n, shown, want)
    assert final[0] == n_total

    # the shape, its band and the tip trace are drawn, and the page moves
    a, b = _image(shots[3]), _image(shots[8])
    assert a.shape == b.shape
    for img in (a, b):
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # not blank
    changed = (np.abs(a - b).max(axis=-1) > 10).mean()
    assert changed > 0.005, changed
    h, w, _ = b.shape
    top = b[: int(h * 0.6)]
    left, right = top[:, : w // 2], top[:, w // 2:]
    line = (0, 158, 115)  # kf-us (#009E73, cli/_plots.py)
    band = tuple(round(255 + 0.2 * (c - 255)) for c in line)  # its 1-sigma band, alpha 0.2 on white
    for half, what in ((left, "needle shape"), (right, "tip trace")):
        assert _near(half, line, 40).sum() > 150, f"no {what} line"
        assert _near(half, band, 6).sum() > 150, f"no {what} band"
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    FIGURE.write_bytes(shots[8])


def test_stream_view_driven_at_1khz_from_a_thread(browser, log_path):
    """As the stream's control thread: add_ft, offer, a shape when wanted, 1 kHz for 12 s."""
    from needlefuse.cli._view import attach_stream_view

    lg = read_log(log_path)
    trial = lg.trials["t1"]
    view = attach_stream_view(host="127.0.0.1", port=0, needle=lg.needle, variant="kf-us", planes=2,
                              template_gap_m=None, _refresh_hz=float(REFRESH_HZ))
    try:
        browser.get(view.url)
        el = status_element(browser)
        n = 12000
        ft = trial.ft
        est = OnlineEstimator(lg.needle, "kf-us", planes=2)
        offer_ns: list[int] = []
        append_ns: list[int] = []
        shapes = [0]
        last_tip = [math.nan]
        plain: collections.deque = collections.deque()

        def control() -> None:
            t0 = time.perf_counter()
            for k in range(n):
                while time.perf_counter() < t0 + k * 1e-3:
                    pass
                e = est.add_ft(ft.time_s[k], ft.depth_m[k], ft.wrench[k])
                rec = {"time_s": e.time_s, "depth_m": e.depth_m, "wrench": ft.wrench[k].tolist(),
                       "roll_rad": 0.0, "tip_m": e.tip_m if math.isfinite(e.tip_m) else None,
                       "tip_sigma_m": e.tip_sigma_m, "tip_x_m": e.tip_x_m, "tip_x_sigma_m": e.tip_x_sigma_m,
                       "skipped": e.skipped, "latency_ns": 50_000, "seq": k}
                a = time.perf_counter_ns()
                plain.append(("ft", rec))  # the cost of a bare deque append, side by side
                b = time.perf_counter_ns()
                view.offer("ft", rec)
                c = time.perf_counter_ns()
                append_ns.append(b - a)
                offer_ns.append(c - b)
                if view.wants_shape():
                    shapes[0] += 1
                    view.offer_shape(est)
                last_tip[0] = e.tip_m

        th = threading.Thread(target=control)
        th.start()
        seen = []
        while th.is_alive():  # the page follows while the samples come
            if (r := read_title(browser)) is not None:
                seen.append(r[0])
            time.sleep(0.2)
        th.join()
        # every sample reaches the page
        deadline = time.monotonic() + 60
        while (r := read_title(browser)) is None or r[0] < n:
            assert time.monotonic() < deadline, f"the page shows {r}, {n} were offered"
            time.sleep(0.2)
        assert r[0] == n
        while (line := read_status(browser, el)) is None or line[0] < n:
            assert time.monotonic() < deadline, f"the status line shows {line}, {n} were offered"
            time.sleep(0.2)
        assert line[:2] == r[:2]
        assert abs(float(r[1]) - last_tip[0] * 1e3) <= 0.0005 + 1e-9
        assert len({c for c in seen if 0 < c < n}) >= 1, seen
        # the shape is rate limited (at most once per 200 samples, 10 a second)
        assert 1 <= shapes[0] <= n // 200 + 1
        ratio = np.median(offer_ns) / max(np.median(append_ns), 1)
        assert ratio < 20, (np.median(offer_ns), np.median(append_ns))
        assert severe_console_entries(browser) == []
    finally:
        view.close()
    with socket.socket() as s:  # the server has gone: its port is free (the browser's TIME_WAIT aside)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", int(view.url.rsplit(":", 1)[1].strip("/"))))
        s.listen()
