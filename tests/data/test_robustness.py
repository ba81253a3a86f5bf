"""Regression tests of issue 9 (files): each is built from the reproduction.

The log is written by ``write_log`` from a small simulated trial, as in the
reports: hangs, corrupt optional objects, huge declared datasets, checksums,
absurd needles, numeric versions and implausible samples.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from needlefuse.data import (
    ExperimentLog,
    ForceTorqueStream,
    InsertionProtocol,
    LogFormatError,
    Trial,
    plausibility_warnings,
    read_log,
    simulate_log,
    write_log,
)
from needlefuse.data._heapguard import suspicious_heaps

TRIAL = "/trials/t1"


@pytest.fixture(scope="session")
def _small_master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    log = simulate_log("gelatin-160", n_trials=1, protocol=InsertionProtocol(final_depth_m=0.03))
    name = next(iter(log.trials))
    trial = log.trials[name]
    log = ExperimentLog(
        needle=log.needle, trials={"t1": Trial(
            name="t1", tissue=trial.tissue, ft=trial.ft, us=trial.us,
            reference=trial.reference, description=trial.description,
        )},
        needle_geometry=log.needle_geometry,
    )
    path = tmp_path_factory.mktemp("small") / "small.h5"
    write_log(log, path)
    return path


@pytest.fixture
def small(tmp_path: Path, _small_master: Path) -> Path:
    path = tmp_path / "log.h5"
    shutil.copyfile(_small_master, path)
    return path


def _rejected(path: Path, obj: str | None, fragment: str) -> LogFormatError:
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    err = info.value
    assert "\n" not in str(err) and str(err).startswith(f"{path}: ")
    if obj is not None:
        assert err.object == obj, str(err)
    assert fragment in err.problem, str(err)
    return err


def _gcol(path: Path) -> int:
    offset = path.read_bytes().find(b"GCOL")
    assert offset >= 0
    return offset


def _zero(path: Path, start: int, n: int) -> None:
    data = bytearray(path.read_bytes())
    data[start: start + n] = bytes(n)
    path.write_bytes(bytes(data))


# ---------------------------------------------------------------------------
# 1. the hang
# ---------------------------------------------------------------------------

_READ_IN_CHILD = """
import sys
from needlefuse.data import LogFormatError, read_log
try:
    read_log(sys.argv[1])
    print("accepted")
except LogFormatError as err:
    print("LogFormatError", err)
"""


@pytest.mark.slow
@pytest.mark.parametrize("where", [16, 0], ids=["heap-objects", "heap-header"])
def test_zeroed_global_heap_ends_in_log_format_error(small: Path, where: int) -> None:
    # 1 KiB of zeros inside the collection that holds the root 'format' string:
    # HDF5 spun forever (holding the GIL) reading that attribute.
    _zero(small, _gcol(small) + where, 1024)
    start = time.monotonic()
    try:
        done = subprocess.run(
            [sys.executable, "-c", _READ_IN_CHILD, str(small)],
            capture_output=True, text=True, timeout=60,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("read_log hangs on a zero-filled global heap")
    assert time.monotonic() - start < 30
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("LogFormatError"), done.stdout
    assert done.stdout.count("\n") == 1


def test_zeroed_heap_is_found_without_a_probe(small: Path) -> None:
    assert suspicious_heaps(small) == []
    _zero(small, _gcol(small) + 16, 1024)
    assert suspicious_heaps(small) == [_gcol(small)]


def test_heap_lookalike_in_data_is_a_false_alarm_only(small: Path) -> None:
    # The bytes of a "collection" whose walk would not terminate, stored as
    # ordinary (contiguous, uncompressed) data: the probe clears the file.
    fake = b"GCOL\x01\x00\x00\x00" + (4096).to_bytes(8, "little") + bytes(8192)
    with h5py.File(small, "r+") as f:
        f[TRIAL].create_dataset("extra", data=np.frombuffer(fake, dtype=np.uint8))
    assert suspicious_heaps(small)
    log = read_log(small)
    assert "t1" in log.trials


# ---------------------------------------------------------------------------
# 2. corrupt optional objects are errors, not absent
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["reference", "us", "us/sigma_m", "us/available_time_s", "reference/shape"]
)
def test_corrupt_optional_object_header_is_an_error(small: Path, name: str) -> None:
    obj = f"{TRIAL}/{name}"
    with h5py.File(small, "r") as f:
        addr = h5py.h5o.get_info(f[obj].id).addr
    _zero(small, addr, 16)
    _rejected(small, obj, "unreadable object")


def test_dangling_soft_link_to_optional_group_is_absent(small: Path) -> None:
    with h5py.File(small, "r+") as f:
        del f[TRIAL + "/us"]
        f[TRIAL]["us"] = h5py.SoftLink("/nowhere")
    assert read_log(small).trials["t1"].us is None


# ---------------------------------------------------------------------------
# 3. huge declared datasets
# ---------------------------------------------------------------------------


def _declare_ft(path: Path, n: int, *, chunked: bool = True) -> None:
    with h5py.File(path, "r+") as f:
        ft = f[TRIAL + "/ft"]
        for name, shape in (("time_s", (n,)), ("depth_m", (n,)), ("wrench", (n, 6))):
            del ft[name]
            if chunked:
                chunks = (1024,) + shape[1:]
                ft.create_dataset(name, shape=shape, dtype="<f8", chunks=chunks)
            else:
                ft.create_dataset(name, shape=shape, dtype="<f8")


@pytest.mark.parametrize(
    ("n", "fragment"),
    [(10**9, "more than the limit of 1e+08"), (2**40, "more than the limit"),
     (5 * 10**7, "sparse or incomplete")],
)
def test_huge_sparse_declared_ft_is_rejected_from_metadata(
    small: Path, n: int, fragment: str
) -> None:
    _declare_ft(small, n)
    start = time.monotonic()
    _rejected(small, TRIAL + "/ft/time_s", fragment)
    assert time.monotonic() - start < 5


def test_time_s_declaring_2_to_59_rows_is_rejected(small: Path) -> None:
    with h5py.File(small, "r+") as f:
        ft = f[TRIAL + "/ft"]
        del ft["time_s"]
        ft.create_dataset("time_s", shape=(2**59,), dtype="<f8", chunks=(4096,))
    _rejected(small, TRIAL + "/ft/time_s", "more than the limit")


def test_unallocated_contiguous_ft_is_rejected(small: Path) -> None:
    _declare_ft(small, 5 * 10**7, chunked=False)
    _rejected(small, TRIAL + "/ft/time_s", "stores no data")


def test_lengths_are_compared_before_any_data_is_read(small: Path) -> None:
    with h5py.File(small, "r+") as f:
        ft = f[TRIAL + "/ft"]
        del ft["wrench"]
        ft.create_dataset("wrench", shape=(9 * 10**7, 6), dtype="<f8", chunks=(4096, 6))
    start = time.monotonic()
    _rejected(small, TRIAL + "/ft/wrench", "disagrees with time_s")
    assert time.monotonic() - start < 5


# ---------------------------------------------------------------------------
# 4. checksummed filters
# ---------------------------------------------------------------------------


def test_write_log_uses_gzip_and_fletcher32(small: Path) -> None:
    seen = []
    with h5py.File(small, "r") as f:
        def visit(name: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset) and obj.size:
                seen.append(name)
                assert obj.compression == "gzip", name
                assert obj.fletcher32, name
        f.visititems(visit)
    assert "trials/t1/ft/wrench" in seen and len(seen) >= 8


def test_checksummed_log_reads_back_identical(small: Path, tmp_path: Path) -> None:
    log = read_log(small)
    again = tmp_path / "again.h5"
    write_log(log, again)
    a, b = log.trials["t1"], read_log(again).trials["t1"]
    for x, y in ((a.ft.time_s, b.ft.time_s), (a.ft.wrench, b.ft.wrench),
                 (a.ft.depth_m, b.ft.depth_m), (a.us.z_m, b.us.z_m),
                 (a.reference.shape.z_m, b.reference.shape.z_m)):
        assert x.tobytes() == y.tobytes()


def test_flipped_byte_in_a_checksummed_chunk_is_detected(small: Path) -> None:
    with h5py.File(small, "r") as f:
        ds = f[TRIAL + "/ft/wrench"]
        info = ds.id.get_chunk_info(0)
    data = bytearray(small.read_bytes())
    data[info.byte_offset + info.size // 2] ^= 0x55
    small.write_bytes(bytes(data))
    _rejected(small, TRIAL + "/ft/wrench", "unreadable")


# ---------------------------------------------------------------------------
# 5. absurd needles
# ---------------------------------------------------------------------------


def _needle_attrs(path: Path, **attrs: float) -> None:
    with h5py.File(path, "r+") as f:
        g = f["needle"]
        if "flexural_rigidity_nm2" in attrs:
            for a in ("youngs_modulus_pa", "outer_diameter_m", "inner_diameter_m"):
                if a in g.attrs:
                    del g.attrs[a]
        for k, v in attrs.items():
            g.attrs[k] = v


@pytest.mark.parametrize(
    ("attrs", "name"),
    [
        ({"length_m": 1e300}, "length_m"),
        ({"length_m": 1e-4}, "length_m"),
        ({"length_m": 3.0}, "length_m"),
        ({"flexural_rigidity_nm2": 1e-300}, "flexural_rigidity_nm2"),
        ({"flexural_rigidity_nm2": 100.0}, "flexural_rigidity_nm2"),
        ({"clamp_offset_m": 2.0}, "clamp_offset_m"),
        ({"youngs_modulus_pa": 1e30, "outer_diameter_m": 1.27e-3}, "youngs_modulus_pa"),
    ],
)
def test_physically_absurd_needle_is_rejected(small: Path, attrs: dict, name: str) -> None:
    _needle_attrs(small, **attrs)
    err = _rejected(small, "/needle", "outside the physically sensible range")
    assert name in err.problem


def test_needle_at_the_range_ends_is_accepted(small: Path) -> None:
    _needle_attrs(small, flexural_rigidity_nm2=10.0, clamp_offset_m=1.0)
    assert read_log(small).needle.flexural_rigidity_nm2 == 10.0


# ---------------------------------------------------------------------------
# 6. numeric format_version
# ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "version"),
    [(1, "1.0"), (np.int64(1), "1.0"), (1.0, "1.0"), (np.float32(1.0), "1.0"),
     (1.1, "1.1"), (np.float32(1.1), "1.1"), ("1.0", "1.0"), (" 1.3 ", "1.3")],
)
def test_numeric_format_version_is_read_as_that_version(
    small: Path, value: object, version: str
) -> None:
    with h5py.File(small, "r+") as f:
        f.attrs["format_version"] = value
    assert read_log(small).format_version == version


@pytest.mark.parametrize(
    ("value", "fragment"),
    [(2, "unsupported numeric format_version 2"), (1.7, "unsupported numeric"),
     (-1, "unsupported numeric"), (np.nan, "unsupported numeric"),
     ("2.0", "major version must be 1"), ("-1", "malformed"), (True, "not a string")],
)
def test_other_format_versions_are_rejected(small: Path, value: object, fragment: str) -> None:
    with h5py.File(small, "r+") as f:
        f.attrs["format_version"] = value
    _rejected(small, "/", fragment)


# ---------------------------------------------------------------------------
# 7. implausible samples
# ---------------------------------------------------------------------------


def _with_ft(log: ExperimentLog, **arrays: np.ndarray) -> ExperimentLog:
    tr = log.trials["t1"]
    ft = ForceTorqueStream(
        time_s=arrays.get("time_s", tr.ft.time_s),
        depth_m=arrays.get("depth_m", tr.ft.depth_m),
        wrench=arrays.get("wrench", tr.ft.wrench),
    )
    trial = Trial(name="t1", tissue=tr.tissue, ft=ft, us=tr.us, reference=tr.reference)
    return ExperimentLog(needle=log.needle, trials={"t1": trial}, path=log.path)


def test_clean_log_is_plausible(small: Path) -> None:
    assert plausibility_warnings(read_log(small)) == []


def test_force_spike_and_moment_spike_warn_once_each(small: Path) -> None:
    log = read_log(small)
    w = np.array(log.trials["t1"].ft.wrench)
    w[100, 1], w[100, 3] = 1000.0, -1000.0
    w[200, 1] = 60.0
    out = plausibility_warnings(_with_ft(log, wrench=w))
    assert len(out) == 2
    force, moment = out
    assert force.startswith(f"{small}: /trials/t1/ft/wrench: 2 samples with |F| > 50 N")
    assert "max 1e+03 N" in force
    assert moment.startswith(f"{small}: /trials/t1/ft/wrench: 1 sample with |M| > 5 N·m")
    assert all("\n" not in m for m in out)


def test_dropped_rows_are_not_implausible(small: Path) -> None:
    log = read_log(small)
    w = np.array(log.trials["t1"].ft.wrench)
    w[10:20] = np.nan
    assert plausibility_warnings(_with_ft(log, wrench=w)) == []


def test_depth_jump_and_time_gap_warn(small: Path) -> None:
    log = read_log(small)
    ft = log.trials["t1"].ft
    depth = np.array(ft.depth_m)
    depth[300:] = np.minimum(depth[300:] + 0.006, log.needle.length_m)
    t = np.array(ft.time_s)
    t[500:] += 2.5
    out = plausibility_warnings(_with_ft(log, depth_m=depth, time_s=t))
    assert len(out) == 2
    assert out[0].startswith(f"{small}: /trials/t1/ft/depth_m: 1 depth jump > 5 mm")
    assert out[1].startswith(f"{small}: /trials/t1/ft/time_s: 1 gap > 1 s")
    assert "max 2.5" in out[1]


def test_plausibility_of_an_in_memory_log_names_memory(small: Path) -> None:
    log = read_log(small)
    w = np.array(log.trials["t1"].ft.wrench)
    w[5, 0] = -80.0
    mem = _with_ft(log, wrench=w)
    mem = ExperimentLog(needle=mem.needle, trials=mem.trials)
    (msg,) = plausibility_warnings(mem)
    assert msg.startswith("<memory>: /trials/t1/ft/wrench: ")
