"""The C++ client of examples/cpp against ``needlefuse stream`` on UDP loopback at 1 kHz.

Target (issue 23): over 20 s of a simulated insertion, every estimate back, each equal to
``OnlineEstimator`` fed the same samples (1e-12 m), the client's measured round-trip p99
<= 1 ms.  Prints the client's figures (round trip: its send to its receive of the reply), the
server's summary line (receive to estimate sent) and the verdict.

``--fifo P`` runs the server and the client under ``chrt -f P`` (SCHED_FIFO, as a lab's control
loop would run; root or CAP_SYS_NICE): on a shared machine the default scheduler's waits for a
core dominate the tail, not needlefuse.

Needs cmake and a C++17 compiler.
Run: ``python benchmarks/bench_cpp_client.py [--duration 20] [--fifo 10]``
"""

from __future__ import annotations

import argparse
import platform
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from needlefuse.data import ExperimentLog, InsertionProtocol, paper_needle, simulate_trial, write_log
from needlefuse.fusion import OnlineEstimator

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "cpp"


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _example_module(name: str):
    """A Python module of examples/cpp, loaded by path (examples/ is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"nf_example_{name}", EXAMPLE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(duration_s: float = 20.0, fifo: int = 0) -> dict:
    rt = ["chrt", "-f", str(fifo)] if fifo else []
    tmp = Path(tempfile.mkdtemp(prefix="bench-cpp-"))
    subprocess.run(["cmake", "-S", str(EXAMPLE), "-B", str(tmp / "build"), "-DCMAKE_BUILD_TYPE=Release"],
                   check=True, capture_output=True)
    subprocess.run(["cmake", "--build", str(tmp / "build")], check=True, capture_output=True)
    protocol = InsertionProtocol(final_depth_m=0.14, speed_m_per_s=0.13 / max(duration_s - 1.0, 1.0))
    trial = simulate_trial("gelatin-160", rng=np.random.default_rng(12), name="t1", protocol=protocol)
    needle = paper_needle()
    write_log(ExperimentLog(needle=needle, trials={"t1": trial}), tmp / "needle.h5")
    lines = _example_module("trial_file").trial_lines(trial)
    (tmp / "trial.txt").write_text("\n".join(lines) + "\n")
    port_in, port_out = _free_port(), _free_port()
    server = subprocess.Popen(
        [*rt, sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(tmp / "needle.h5"),
         "--in", f"udp://127.0.0.1:{port_in}", "--out", f"udp://127.0.0.1:{port_out}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    while "ready" not in (line := server.stderr.readline()):
        if not line:
            raise SystemExit(f"stream did not start (exit {server.wait()})")
    t0 = time.perf_counter()
    client = subprocess.run([*rt, str(tmp / "build" / "needlefuse_client"), "--trial", str(tmp / "trial.txt"),
                             "--server", f"127.0.0.1:{port_in}", "--listen", f"127.0.0.1:{port_out}",
                             "--out", str(tmp / "estimates.csv")], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    server.terminate()
    summary = server.communicate(timeout=60)[1].strip().splitlines()[-1]
    # the reference: OnlineEstimator fed the same doubles in the same order
    est = OnlineEstimator(needle, "kf-us")
    ref = []
    for line in lines:
        kind, *vals = line.split()
        v = [float(x) for x in vals]
        if kind == "ft":
            ref.append(est.add_ft(v[0], v[1], v[2:8]))
        else:
            est.add_us(v[0], v[1], v[2], v[3])
    rows = [r.split(",") for r in (tmp / "estimates.csv").read_text().splitlines()[1:]]
    mismatched = sum(1 for r, e in zip(rows, ref)
                     if float(r[1]) != e.time_s or abs(float(r[3]) - e.tip_m) > 1e-12
                     or abs(float(r[4]) - e.tip_sigma_m) > 1e-12)
    m = re.search(r"round trip p50 ([\d.]+) us, p99 ([\d.]+) us, max ([\d.]+) us; send late p99 ([\d.]+)",
                  client.stdout)
    s = re.search(r"p50 (\d+) us, p99 (\d+) us", summary)
    return {
        "duration_s": round(len(ref) / 1000.0, 3),
        "ft_sent": len(ref), "messages_sent": len(lines), "estimates_back": len(rows),
        "estimates_off_by_more_than_1e-12_m": mismatched + (len(ref) - len(rows)),
        "client_rtt_p50_us": float(m.group(1)) if m else None,
        "client_rtt_p99_us": float(m.group(2)) if m else None,
        "client_rtt_max_us": float(m.group(3)) if m else None,
        "client_send_late_p99_us": float(m.group(4)) if m else None,
        "server_p50_us": int(s.group(1)) if s else None, "server_p99_us": int(s.group(2)) if s else None,
        "client_exit": client.returncode, "client_wall_s": round(wall, 1),
        "client_stdout": client.stdout.strip().replace("\n", " | "),
        "server_summary": summary, "scheduling": f"SCHED_FIFO {fifo}" if fifo else "default",
        "python": platform.python_version(), "machine": platform.machine(),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of 1 kHz F/T (default 20)")
    ap.add_argument("--fifo", type=int, default=0, metavar="P", help="run both under chrt -f P")
    args = ap.parse_args()
    res = main(args.duration, args.fifo)
    for key, value in res.items():
        print(f"{key:>36}: {value}")
    ok = (res["estimates_back"] == res["ft_sent"] and res["estimates_off_by_more_than_1e-12_m"] == 0
          and res["client_rtt_p99_us"] is not None and res["client_rtt_p99_us"] <= 1000)
    print("target (every estimate back, equal to OnlineEstimator, client p99 <= 1 ms):",
          "met" if ok else "NOT met")
