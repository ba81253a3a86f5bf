"""examples/cpp: the C++17 client builds with CMake and the system compiler and, against
``needlefuse stream`` on loopback at 1 kHz, gets every estimate back, each equal to
OnlineEstimator fed the same samples (1e-12 m; 17 significant digits both ways).

Skipped only where no C++ compiler or no cmake exists (CI installs both: .ci/run)."""

from __future__ import annotations

import math
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from needlefuse.data import ExperimentLog, InsertionProtocol, simulate_trial, write_log
from needlefuse.fusion import OnlineEstimator

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "cpp"
_COMPILER = next((c for c in ("c++", "g++", "clang++") if shutil.which(c)), None)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(_COMPILER is None or shutil.which("cmake") is None,
                       reason="no C++ compiler or cmake (CI installs them)"),
]


def build_client(build_dir: Path) -> Path:
    """The client, built with CMake (Release) in ``build_dir``."""
    subprocess.run(["cmake", "-S", str(EXAMPLE), "-B", str(build_dir), "-DCMAKE_BUILD_TYPE=Release"],
                   check=True, capture_output=True, text=True, timeout=300)
    proc = subprocess.run(["cmake", "--build", str(build_dir)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "warning" not in proc.stdout + proc.stderr  # -Wall -Wextra -Wpedantic clean
    return build_dir / "needlefuse_client"


def _example_module(name: str):
    """A Python module of examples/cpp, loaded by path (examples/ is no package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"nf_example_{name}", EXAMPLE / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def reference(needle, trial_file: Path):
    """OnlineEstimator fed the file's events in order (the same doubles the client sends)."""
    est = OnlineEstimator(needle, "kf-us")
    out = []
    for line in trial_file.read_text().splitlines():
        kind, *vals = line.split()
        v = [float(x) for x in vals]
        if kind == "ft":
            out.append(est.add_ft(v[0], v[1], v[2:8]))
        else:
            est.add_us(v[0], v[1], v[2], v[3])
    return out


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_against_stream(client: Path, log_path: Path, trial_file: Path, out_csv: Path, timeout: float = 600):
    """Start the stream on loopback, run the client, stop the stream; (client stdout, stream stderr)."""
    port_in, port_out = free_port(), free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "needlefuse.cli", "stream", "--needle", str(log_path),
         "--in", f"udp://127.0.0.1:{port_in}", "--out", f"udp://127.0.0.1:{port_out}"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = server.stderr.readline()
            if not line or "ready" in line:
                break
        proc = subprocess.run([str(client), "--trial", str(trial_file), "--server", f"127.0.0.1:{port_in}",
                               "--listen", f"127.0.0.1:{port_out}", "--out", str(out_csv)],
                              capture_output=True, text=True, timeout=timeout)
        server.terminate()
        err = server.communicate(timeout=60)[1]
    finally:
        if server.poll() is None:
            server.kill()
    return proc, err


def test_cpp_client_gets_every_estimate_equal_to_online_estimator(tmp_path):
    client = build_client(tmp_path / "build")
    trial = simulate_trial("gelatin-160", rng=np.random.default_rng(11), name="t1",
                           protocol=InsertionProtocol(final_depth_m=0.03, rest_before_s=0.2,
                                                      rest_after_s=0.2))
    from needlefuse.data import paper_needle

    needle = paper_needle()
    log_path = tmp_path / "needle.h5"
    write_log(ExperimentLog(needle=needle, trials={"t1": trial}), log_path)
    trial_file = tmp_path / "trial.txt"
    _example_module("trial_file").write_trial_file(trial, trial_file)
    out_csv = tmp_path / "estimates.csv"
    proc, server_err = run_against_stream(client, log_path, trial_file, out_csv)
    assert proc.returncode == 0, proc.stdout + proc.stderr + server_err
    # the hello: what the client talks to
    assert re.search(r"server: protocol 1, needlefuse \S+, variant kf-us, planes 1, needle L = 0.19 m",
                     proc.stdout), proc.stdout
    ref = reference(needle, trial_file)
    n_ft = len(ref)
    assert n_ft == trial.ft.time_s.size and trial.us.time_s.size > 0
    assert f"ft sent {n_ft}, estimates back {n_ft}, error replies 0" in proc.stdout
    m = re.search(r"round trip p50 ([\d.]+) us, p99 ([\d.]+) us", proc.stdout)
    assert m and 0 < float(m.group(1)) <= float(m.group(2))
    rows = out_csv.read_text().splitlines()
    assert rows[0] == "seq,time_s,depth_m,tip_m,tip_sigma_m,tip_x_m,tip_x_sigma_m,skipped"
    got = [r.split(",") for r in rows[1:]]
    assert len(got) == n_ft
    for g, e in zip(got, ref):
        t, depth, tip, sigma, tip_x = (float(v) for v in g[1:6])
        assert t == e.time_s and depth == e.depth_m
        assert abs(tip - e.tip_m) <= 1e-12 and abs(sigma - e.tip_sigma_m) <= 1e-12
        assert math.isnan(tip_x)  # planar: null, read as NaN
        assert int(g[7]) == int(e.skipped)
    assert any(int(g[7]) for g in got) == any(e.skipped for e in ref)
    last = server_err.strip().splitlines()[-1]
    n_msgs = len(trial_file.read_text().splitlines())
    hellos = int(re.search(r"\(hellos sent (\d+)\)", proc.stdout).group(1))
    assert last.startswith(f"stream: {n_msgs + hellos} messages in, {n_ft} estimates out, 0 bad"), last


def test_nf_json_reader_reads_what_the_server_writes(tmp_path):
    # the minimal reader against replies of the real bridge: nested hello, nulls, escapes
    src = tmp_path / "t.cpp"
    src.write_text(r'''
#include "nf_json.hpp"
#include <cstdio>
#include <iostream>
#include <string>
int main() {
    std::string line;
    while (std::getline(std::cin, line)) {
        nf::Flat m; std::string err;
        if (!nf::Reader(line.data(), line.size()).object(m, err)) {
            std::printf("ERR %s\n", err.c_str());
            continue;
        }
        for (auto& [k, v] : m) {
            if (v.kind == nf::Value::Number) std::printf("%s=%.17g ", k.c_str(), v.number);
            else if (v.kind == nf::Value::String) std::printf("%s='%s' ", k.c_str(), v.text.c_str());
            else if (v.kind == nf::Value::Bool)
                std::printf("%s=%s ", k.c_str(), v.boolean ? "true" : "false");
            else std::printf("%s=null ", k.c_str());
        }
        std::printf("\n");
    }
}
''')
    exe = tmp_path / "t"
    subprocess.run([_COMPILER, "-std=c++17", "-O1", "-I", str(EXAMPLE), str(src), "-o", str(exe)], check=True,
                   timeout=300)
    from needlefuse.cli._streaming import StreamBridge
    from needlefuse.data import paper_needle

    bridge = StreamBridge(OnlineEstimator(paper_needle(), "kf-us"), describe={"needlefuse": "0.1.0"})
    replies = [bridge.handle(b'{"type": "hello", "protocol": 1, "seq": 0}'),
               bridge.handle(b'{"type": "ft", "seq": 1, "time_s": 0.1, "depth_m": 0.02, '
                             b'"wrench": [0.001, 0.02, -0.3, -0.004, 0.0001, 1e-5]}'),
               bridge.handle(b'{"type": "us", "seq": 2, "time_s": 0.1, "z_m": 9, "deflection_m": 0}'),
               b'{"a": "x\\"y\\u00e9\\/", "b": [1, [2, 3]], "c": -1.5e-300}\n',
               b'{"a": 1,}\n', b'[1]\n', b'{"a": ' + b"[" * 20 + b"\n"]
    proc = subprocess.run([str(exe)], input=b"".join(replies), capture_output=True, timeout=60)
    out = proc.stdout.decode().splitlines()
    hello = dict(kv.split("=", 1) for kv in out[0].split())
    n = paper_needle()
    assert float(hello["needle.length_m"]) == n.length_m
    assert float(hello["needle.flexural_rigidity_nm2"]) == n.flexural_rigidity_nm2
    assert hello["protocol"] == "1" and hello["type"] == "'hello'" and hello["template_gap_m"] == "null"
    import json

    est = json.loads(replies[1])
    fields = dict(kv.split("=", 1) for kv in out[1].split())
    assert float(fields["tip_m"]) == est["tip_m"] and float(fields["tip_sigma_m"]) == est["tip_sigma_m"]
    assert fields["tip_x_m"] == "null" and fields["skipped"] == "false" and fields["seq"] == "1"
    assert "type='error'" in out[2] and "seq=2" in out[2]
    assert out[3] == "a='x\"y\u00e9/' b.0=1 b.1.0=2 b.1.1=3 c=%.17g " % -1.5e-300
    assert out[4].startswith("ERR") and out[5].startswith("ERR") and out[6] == "ERR nested too deeply"
