"""The benchmark cache: its folder (platformdirs, env override) and the lock around building it."""

import multiprocessing
import os
from pathlib import Path

import pytest

from needlefuse.cli.evaluation import _benchmark as bm


def test_cache_root_env_override_then_platformdirs(monkeypatch, tmp_path):
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "nf"))
    assert bm.cache_root() == tmp_path / "nf"
    monkeypatch.delenv("NEEDLEFUSE_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert bm.cache_root() == tmp_path / "xdg" / "needlefuse"
    assert bm.benchmark_dir().parent == tmp_path / "xdg" / "needlefuse"


def _fake_simulate(seed, progress=None):
    """Stands in for the simulator: records the call, takes a while, returns tiny logs."""
    import time

    from needlefuse.data import InsertionProtocol, simulate_log

    marker = Path(os.environ["NF_TEST_MARKERS"])
    with open(marker, "a") as f:
        f.write(f"{os.getpid()}\n")
    time.sleep(1.0)
    proto = InsertionProtocol(final_depth_m=0.02, rest_before_s=0.0, rest_after_s=0.0)
    return {t: simulate_log(t, n_trials=1, seed=seed, protocol=proto) for t in bm.TISSUES}


def _build(queue):
    bm.simulate_benchmark = _fake_simulate
    queue.put([str(p) for p in bm.benchmark_logs()])


@pytest.mark.slow
def test_two_processes_build_once(monkeypatch, tmp_path):
    monkeypatch.setenv("NEEDLEFUSE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("NF_TEST_MARKERS", str(tmp_path / "calls"))
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_build, args=(queue,)) for _ in range(2)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=240) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert results[0] == results[1]
    assert all(Path(p).is_file() for p in results[0])
    calls = (tmp_path / "calls").read_text().split()
    assert len(calls) == 1, "both processes simulated"
    assert not list((tmp_path / "cache").rglob("*.tmp"))
