"""``needlefuse stream --view``: the live page attached to a stream (through ``serve(tap=...)``).

Every estimate on stdout equals ``OnlineEstimator`` fed the same messages (none lost), and the
page, open in headless Chromium, counts every force/torque sample the stream handled.
Runs once the stream has its ``tap`` (the stream's --view); skipped only while
``serve()`` has no ``tap`` parameter.
"""

from __future__ import annotations

import inspect
import json
import math
import re
import subprocess
import sys
import threading
import time

import pytest
from _browser import headless_chromium

from needlefuse.cli._streaming import serve
from needlefuse.data import InsertionProtocol, simulate_log, write_log
from needlefuse.fusion import OnlineEstimator

pytestmark = [
    pytest.mark.slow,
    pytest.mark.browser,
    pytest.mark.skipif("tap" not in inspect.signature(serve).parameters,
                       reason="the stream has no --view yet (serve() takes no tap)"),
]

_TITLE = re.compile(r"needlefuse view · (\d+) samples · tip (\S+) mm")


@pytest.fixture
def browser(tmp_path):
    with headless_chromium(tmp_path / "profile") as driver:
        yield driver


def _messages(trial) -> list[dict]:
    ft, us = trial.ft, trial.us
    ev = sorted([(float(t), 0, k) for k, t in enumerate(ft.time_s)]
                + [(float(a), 1, j) for j, a in enumerate(us.available_s)])
    out = []
    for _, kind, i in ev:
        if kind == 0:
            out.append({"type": "ft", "time_s": float(ft.time_s[i]), "depth_m": float(ft.depth_m[i]),
                        "wrench": [None if math.isnan(v) else float(v) for v in ft.wrench[i]]})
        else:
            out.append({"type": "us", "time_s": float(us.time_s[i]), "z_m": float(us.z_m[i]),
                        "deflection_m": float(us.deflection_m[i]), "sigma_m": float(us.sigma_m[i])})
    return out


def test_stream_view_counts_every_sample_and_changes_no_estimate(browser, tmp_path):
    log = simulate_log("gelatin-160", n_trials=1, seed=2122,
                       protocol=InsertionProtocol(final_depth_m=0.03, rest_before_s=0.2, rest_after_s=0.2))
    path = tmp_path / "needle.h5"
    write_log(log, path)
    msgs = _messages(log.trials["t1"])
    n_ft = sum(m["type"] == "ft" for m in msgs)
    with socket_port() as port:
        pass
    proc = subprocess.Popen(
        [sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(path), "--view",
         "--view-port", str(port)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        url, seen = None, []
        while True:
            line = proc.stderr.readline()
            assert line, f"stream ended before it was ready: {seen}"
            seen.append(line)
            if url is None and (m := re.search(r"(http://\S+)", line)):
                url = m.group(1).rstrip(".,;)")
            if line.startswith("stream:") and "ready" in line and url is not None:
                break
        assert url.startswith(f"http://127.0.0.1:{port}")
        browser.get(url)
        # the replies are read while the messages go in: a full stdout pipe would block the stream
        out_lines: list[str] = []
        reader = threading.Thread(target=lambda: out_lines.extend(proc.stdout), daemon=True)
        reader.start()
        for m in msgs:
            proc.stdin.write(json.dumps(m) + "\n")
        proc.stdin.flush()
        deadline = time.monotonic() + 180
        while True:
            got = _TITLE.match(browser.title)
            if got and int(got.group(1)) == n_ft:
                break
            assert time.monotonic() < deadline, f"the page shows {browser.title!r}, {n_ft} were sent"
            time.sleep(0.3)
        severe = [e for e in browser.get_log("browser") if e.get("level") == "SEVERE"]
        proc.stdin.close()
        err = proc.stderr.read()
        proc.wait(timeout=60)
        reader.join(timeout=60)
        out = "".join(out_lines)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert severe == []
    # one reply per message (protocol 1): the estimates are the ft messages' replies
    replies = [r for x in out.splitlines() if x.strip() and (r := json.loads(x))["type"] == "estimate"]
    est = OnlineEstimator(log.needle, "kf-us")  # as `stream` on a 1.0 log: planar, like the library
    want = []
    for m in msgs:
        if m["type"] == "ft":
            w = [math.nan if v is None else v for v in m["wrench"]]
            want.append(est.add_ft(m["time_s"], m["depth_m"], w))
        else:
            est.add_us(m["time_s"], m["z_m"], m["deflection_m"], m["sigma_m"])
    assert len(replies) == len(want) == n_ft  # none lost
    for r, w in zip(replies, want):
        assert r["time_s"] == w.time_s
        assert (r["tip_m"] is None and math.isnan(w.tip_m)) or abs(r["tip_m"] - w.tip_m) <= 1e-12
    # the page's tip is the last estimate's
    assert abs(float(got.group(2)) - want[-1].tip_m * 1e3) <= 0.0005 + 1e-9


class socket_port:
    """A free TCP port on loopback (``with socket_port() as port``)."""

    def __enter__(self) -> int:
        import socket

        self._s = socket.socket()
        self._s.bind(("127.0.0.1", 0))
        return self._s.getsockname()[1]

    def __exit__(self, *exc) -> None:
        self._s.close()
