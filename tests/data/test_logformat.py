"""Tests of the log reader/writer against log-format-v1.md.

The valid file is written with raw h5py (not with ``write_log``), so the reader
is checked against the format, not against the project's own writer.
"""

from __future__ import annotations

import os
import shutil
import stat
from pathlib import Path

import h5py
import numpy as np
import pytest

from needlefuse.data._logformat import read_log, write_log
from needlefuse.data._types import ExperimentLog, LogFormatError
from needlefuse.model import Needle

L = 0.19
C = 0.05275
E = 200e9
OD = 1.27e-3
ID = 0.838e-3
N1 = 12
DROPPED_ROW = 5


def _ft(g: h5py.Group, n: int, *, dropped: int | None = None) -> None:
    ft = g.create_group("ft")
    t = 0.01 * np.arange(n)
    ft.create_dataset("time_s", data=t).attrs["unit"] = "s"
    ft.create_dataset("depth_m", data=np.linspace(0.0, 0.1, n))
    w = np.zeros((n, 6))
    w[:, 1] = np.linspace(0.0, 0.5, n)
    w[:, 3] = -w[:, 1] * (L + C)
    if dropped is not None:
        w[dropped] = np.nan
    ft.create_dataset("wrench", data=w)


def _make_valid(path: Path) -> None:
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = "1.0"
        ng = f.create_group("needle")
        ng.attrs["length_m"] = L
        ng.attrs["clamp_offset_m"] = C
        ng.attrs["youngs_modulus_pa"] = E
        ng.attrs["outer_diameter_m"] = OD
        ng.attrs["inner_diameter_m"] = ID
        trials = f.create_group("trials")

        t1 = trials.create_group("t1")
        t1.attrs["tissue"] = np.bytes_(b"gelatin")  # fixed-length bytes on purpose
        t1.attrs["description"] = "first insertion"
        _ft(t1, N1, dropped=DROPPED_ROW)
        us = t1.create_group("us")
        k = 4
        ut = np.array([0.0, 0.03, 0.06, 0.09])
        us.create_dataset("time_s", data=ut)
        us.create_dataset("z_m", data=np.full(k, 0.15))
        us.create_dataset("deflection_m", data=np.array([0.0, 1e-4, 2e-4, 3e-4]))
        us.create_dataset("sigma_m", data=np.full(k, 5e-5))
        us.create_dataset("available_time_s", data=ut + 0.02)
        ref = t1.create_group("reference")
        ref.attrs["source"] = "camera"
        tip = ref.create_group("tip")
        tip.create_dataset("time_s", data=np.array([0.0, 0.05, 0.1]))
        tip.create_dataset("deflection_m", data=np.array([0.0, 2e-4, 4e-4]))
        shape = ref.create_group("shape")
        shape.create_dataset("time_s", data=np.array([0.02, 0.08]))
        z = np.array([[0.0, 0.05, 0.1, np.nan], [0.0, 0.05, 0.1, 0.15]])
        d = np.array([[0.0, 1e-5, 4e-5, np.nan], [0.0, 2e-5, 8e-5, 1.8e-4]])
        shape.create_dataset("z_m", data=z)
        shape.create_dataset("deflection_m", data=d)
        # unknown extra objects are ignored (forward compatibility)
        t1.create_group("future_stuff").create_dataset("x", data=[1, 2, 3])
        t1.attrs["operator"] = "someone"

        t2 = trials.create_group("t2")
        t2.attrs["tissue"] = "porcine"
        _ft(t2, 3)
        t2["ft/time_s"][...] = np.array([1.0, 1.5, 2.0])


@pytest.fixture(scope="session")
def _valid_master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("master") / "valid.h5"
    _make_valid(path)
    return path


@pytest.fixture
def valid(tmp_path: Path, _valid_master: Path) -> Path:
    """A fresh copy of the valid log."""
    path = tmp_path / "log.h5"
    shutil.copyfile(_valid_master, path)
    return path


# ---------------------------------------------------------------------------
# the valid file
# ---------------------------------------------------------------------------


def test_valid_file_reads(valid: Path) -> None:
    log = read_log(valid)
    assert isinstance(log, ExperimentLog)
    assert log.path == str(valid)
    assert log.format_version == "1.0"
    assert list(log.trials) == ["t1", "t2"]

    ei = Needle.tube_rigidity(OD, ID, E)
    assert log.needle.length_m == L
    assert log.needle.clamp_offset_m == C
    assert log.needle.flexural_rigidity_nm2 == pytest.approx(ei, rel=1e-12)
    assert log.needle_geometry == {
        "youngs_modulus_pa": E,
        "outer_diameter_m": OD,
        "inner_diameter_m": ID,
    }

    t1 = log.trials["t1"]
    assert t1.name == "t1"
    assert t1.tissue == "gelatin" and type(t1.tissue) is str
    assert t1.description == "first insertion"
    assert len(t1.ft) == N1
    assert t1.ft.wrench.shape == (N1, 6)
    np.testing.assert_array_equal(t1.ft.time_s, 0.01 * np.arange(N1))
    np.testing.assert_array_equal(t1.ft.depth_m, np.linspace(0.0, 0.1, N1))
    assert t1.us is not None and len(t1.us) == 4
    np.testing.assert_array_equal(t1.us.available_s, t1.us.time_s + 0.02)
    assert t1.us.sigma_m is not None
    assert t1.reference is not None and t1.reference.source == "camera"
    assert t1.reference.tip is not None and t1.reference.tip.time_s.shape == (3,)
    shape = t1.reference.shape
    assert shape is not None and shape.z_m.shape == (2, 4) == shape.deflection_m.shape
    assert np.isnan(shape.z_m[0, 3]) and np.isnan(shape.deflection_m[0, 3])

    t2 = log.trials["t2"]
    assert t2.tissue == "porcine" and t2.description == ""
    assert t2.us is None and t2.reference is None
    np.testing.assert_array_equal(t2.ft.time_s, [1.0, 1.5, 2.0])

    arrays = [
        t1.ft.time_s, t1.ft.depth_m, t1.ft.wrench, t1.us.time_s, t1.us.z_m,
        t1.us.deflection_m, t1.us.sigma_m, t1.us.available_time_s,
        t1.reference.tip.time_s, t1.reference.tip.deflection_m,
        shape.time_s, shape.z_m, shape.deflection_m,
    ]
    for a in arrays:
        assert a.dtype == np.float64
        assert not a.flags.writeable
        with pytest.raises(ValueError):
            a[0] = 1.0


def test_dropped_samples_are_valid_and_masked(valid: Path) -> None:
    ft = read_log(valid).trials["t1"].ft
    expected = np.ones(N1, dtype=bool)
    expected[DROPPED_ROW] = False
    np.testing.assert_array_equal(ft.valid, expected)
    assert np.isnan(ft.wrench[DROPPED_ROW]).all()


def test_rigidity_alone_and_int_dtype_and_numeric_version(valid: Path) -> None:
    with h5py.File(valid, "r+") as f:
        for a in ("youngs_modulus_pa", "outer_diameter_m", "inner_diameter_m"):
            del f["needle"].attrs[a]
        f["needle"].attrs["flexural_rigidity_nm2"] = 0.0207
        f.attrs["format_version"] = 1.0
        f.attrs["format"] = np.bytes_(b"needlefuse-log")
        del f["trials/t2/ft/time_s"]
        f["trials/t2/ft"].create_dataset("time_s", data=np.array([1, 2, 3], dtype=np.int32))
    log = read_log(valid)
    assert log.needle.flexural_rigidity_nm2 == 0.0207
    assert log.needle_geometry is None
    assert log.format_version == "1.0"
    assert log.trials["t2"].ft.time_s.dtype == np.float64


def test_minor_version_and_rigidity_within_one_percent(valid: Path) -> None:
    with h5py.File(valid, "r+") as f:
        f.attrs["format_version"] = "1.3"
        f["needle"].attrs["flexural_rigidity_nm2"] = Needle.tube_rigidity(OD, ID, E) * 1.009
    log = read_log(valid)
    assert log.format_version == "1.3"


def test_empty_us_stream_is_valid(valid: Path) -> None:
    with h5py.File(valid, "r+") as f:
        del f["trials/t1/us"]
        us = f["trials/t1"].create_group("us")
        for name in ("time_s", "z_m", "deflection_m"):
            us.create_dataset(name, data=np.zeros(0))
    us = read_log(valid).trials["t1"].us
    assert us is not None and len(us) == 0


@pytest.mark.parametrize(
    "unit",
    [
        "N, N·m", "N,N*m", "N; N m", "N and N·m", "[N, N, N, N·m, N·m, N·m]",
        "n, nm", "newton, newton metre", "SI",
    ],
)
def test_wrench_unit_spellings_accepted(valid: Path, unit: str) -> None:
    with h5py.File(valid, "r+") as f:
        f["trials/t1/ft/wrench"].attrs["unit"] = unit
        f["trials/t1/ft/depth_m"].attrs["unit"] = "metres"
        f["trials/t1/us/time_s"].attrs["unit"] = "sec"
    read_log(valid)


@pytest.mark.parametrize("unit", ["m", "Meter", "metre", "M", "SI"])
def test_depth_unit_spellings_accepted(valid: Path, unit: str) -> None:
    with h5py.File(valid, "r+") as f:
        f["trials/t1/ft/depth_m"].attrs["unit"] = unit
    read_log(valid)


# ---------------------------------------------------------------------------
# reading never modifies the file, and works read-only
# ---------------------------------------------------------------------------


def test_reading_does_not_modify(valid: Path) -> None:
    before = valid.read_bytes()
    mtime = valid.stat().st_mtime_ns
    read_log(valid)
    read_log(str(valid))
    assert valid.read_bytes() == before
    assert valid.stat().st_mtime_ns == mtime


def test_read_only_file_and_directory(valid: Path) -> None:
    before = valid.read_bytes()
    directory = valid.parent
    os.chmod(valid, 0o444)
    os.chmod(directory, 0o555)
    try:
        mtime = valid.stat().st_mtime_ns
        log = read_log(valid)
        assert list(log.trials) == ["t1", "t2"]
        assert valid.read_bytes() == before
        assert valid.stat().st_mtime_ns == mtime
    finally:
        os.chmod(directory, 0o755)
        os.chmod(valid, 0o644)


# ---------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------


def _assert_same(a: ExperimentLog, b: ExperimentLog) -> None:
    assert a.needle == b.needle
    assert a.needle_geometry == b.needle_geometry
    assert list(a.trials) == list(b.trials)
    for name, ta in a.trials.items():
        tb = b.trials[name]
        assert (ta.name, ta.tissue, ta.description) == (tb.name, tb.tissue, tb.description)
        for x, y in [
            (ta.ft.time_s, tb.ft.time_s),
            (ta.ft.depth_m, tb.ft.depth_m),
            (ta.ft.wrench, tb.ft.wrench),
        ]:
            np.testing.assert_array_equal(x, y)
        assert (ta.us is None) == (tb.us is None)
        if ta.us is not None:
            for field in ("time_s", "z_m", "deflection_m", "sigma_m", "available_time_s"):
                np.testing.assert_array_equal(getattr(ta.us, field), getattr(tb.us, field))
        assert (ta.reference is None) == (tb.reference is None)
        if ta.reference is not None:
            assert ta.reference.source == tb.reference.source
            np.testing.assert_array_equal(ta.reference.tip.time_s, tb.reference.tip.time_s)
            np.testing.assert_array_equal(
                ta.reference.tip.deflection_m, tb.reference.tip.deflection_m
            )
            for field in ("time_s", "z_m", "deflection_m"):
                np.testing.assert_array_equal(
                    getattr(ta.reference.shape, field), getattr(tb.reference.shape, field)
                )


def test_round_trip(valid: Path, tmp_path: Path) -> None:
    original = read_log(valid)
    out = tmp_path / "out.h5"
    write_log(original, out)
    again = read_log(out)
    _assert_same(original, again)
    with h5py.File(out, "r") as f:
        assert f.attrs["format"] == "needlefuse-log"
        assert f.attrs["format_version"] == "1.0"
        assert isinstance(f.attrs["format_version"], str)
        assert f["needle"].attrs["flexural_rigidity_nm2"] == pytest.approx(
            original.needle.flexural_rigidity_nm2
        )
        assert f["trials/t1/reference"].attrs["source"] == "camera"
    # writing the re-read log again gives the same content
    out2 = tmp_path / "out2.h5"
    write_log(again, out2)
    _assert_same(again, read_log(out2))
    assert not list(tmp_path.glob("*.tmp"))


def test_write_is_atomic(valid: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import needlefuse.data._logformat as lf

    log = read_log(valid)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    target = out_dir / "target.h5"
    target.write_bytes(b"previous content")

    calls = {"n": 0}
    real = lf._write_array

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("disk on fire")
        return real(*args, **kwargs)

    monkeypatch.setattr(lf, "_write_array", failing)
    with pytest.raises(RuntimeError, match="disk on fire"):
        write_log(log, target)
    assert target.read_bytes() == b"previous content"
    assert sorted(p.name for p in out_dir.iterdir()) == ["target.h5"]

    # a failure at the final rename also leaves nothing behind
    monkeypatch.setattr(lf, "_write_array", real)

    def bad_replace(src, dst):
        raise OSError("rename failed")

    monkeypatch.setattr(lf.os, "replace", bad_replace)
    with pytest.raises(OSError, match="rename failed"):
        write_log(log, target)
    assert target.read_bytes() == b"previous content"
    assert sorted(p.name for p in out_dir.iterdir()) == ["target.h5"]

    monkeypatch.undo()
    write_log(log, target)
    _assert_same(log, read_log(target))
    assert sorted(p.name for p in out_dir.iterdir()) == ["target.h5"]


def test_write_refuses_invalid_content(valid: Path, tmp_path: Path) -> None:
    import dataclasses

    log = read_log(valid)
    t1 = log.trials["t1"]
    bad_ft = dataclasses.replace(t1.ft, time_s=t1.ft.time_s[::-1].copy())
    bad = dataclasses.replace(log, trials={"t1": dataclasses.replace(t1, ft=bad_ft)})
    target = tmp_path / "bad.h5"
    with pytest.raises(LogFormatError, match="/trials/t1/ft/time_s") as info:
        write_log(bad, target)
    assert str(target) in str(info.value)
    assert not target.exists()
    assert not list(tmp_path.glob("*.tmp"))


def test_write_needs_existing_directory(valid: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        write_log(read_log(valid), tmp_path / "nope" / "x.h5")


# ---------------------------------------------------------------------------
# rejections
# ---------------------------------------------------------------------------


def _set(obj: str, attr: str, value):
    def mutate(f: h5py.File) -> None:
        f[obj].attrs[attr] = value

    return mutate


def _del_attr(obj: str, attr: str):
    def mutate(f: h5py.File) -> None:
        del f[obj].attrs[attr]

    return mutate


def _del(obj: str):
    def mutate(f: h5py.File) -> None:
        del f[obj]

    return mutate


def _replace(obj: str, data, unit: str | None = None):
    def mutate(f: h5py.File) -> None:
        del f[obj]
        ds = f.create_dataset(obj, data=data)
        if unit is not None:
            ds.attrs["unit"] = unit

    return mutate


def _edit(obj: str, index, value):
    def mutate(f: h5py.File) -> None:
        a = f[obj][()]
        a[index] = value
        f[obj][...] = a

    return mutate


def _all(*mutations):
    def mutate(f: h5py.File) -> None:
        for m in mutations:
            m(f)

    return mutate


def _no_rigidity(f: h5py.File) -> None:
    for a in ("youngs_modulus_pa", "outer_diameter_m", "inner_diameter_m"):
        del f["needle"].attrs[a]


def _empty_trials(f: h5py.File) -> None:
    del f["trials"]
    f.create_group("trials")


FT = "/trials/t1/ft"
US = "/trials/t1/us"
REF = "/trials/t1/reference"
WRONG_EI = Needle.tube_rigidity(OD, ID, E) * 1.05

REJECTIONS = [
    # (id, mutation, object, problem fragment)
    ("missing-format", _del_attr("/", "format"), "/", "missing attribute 'format'"),
    ("wrong-format", _set("/", "format", "other-log"), "/", "not 'needlefuse-log'"),
    ("missing-version", _del_attr("/", "format_version"), "/", "missing attribute 'format_version'"),
    ("version-2", _set("/", "format_version", "2.0"), "/", "major version must be 1"),
    ("version-garbage", _set("/", "format_version", "one"), "/", "malformed format_version"),
    ("missing-needle", _del("/needle"), "/needle", "missing required group"),
    ("missing-length", _del_attr("/needle", "length_m"), "/needle", "missing attribute 'length_m'"),
    ("zero-length", _set("/needle", "length_m", 0.0), "/needle", "'length_m' must be > 0"),
    ("negative-length", _set("/needle", "length_m", -0.1), "/needle", "'length_m' must be > 0"),
    ("nan-length", _set("/needle", "length_m", np.nan), "/needle", "'length_m' is not finite"),
    ("string-length", _set("/needle", "length_m", "0.19"), "/needle", "not a real scalar"),
    ("missing-offset", _del_attr("/needle", "clamp_offset_m"), "/needle",
     "missing attribute 'clamp_offset_m'"),
    ("negative-offset", _set("/needle", "clamp_offset_m", -0.01), "/needle",
     "'clamp_offset_m' must be >= 0"),
    ("missing-rigidity", _no_rigidity, "/needle", "missing rigidity"),
    ("partial-geometry", _del_attr("/needle", "inner_diameter_m"), "/needle",
     "missing attribute 'inner_diameter_m'"),
    ("zero-rigidity", _all(_no_rigidity, _set("/needle", "flexural_rigidity_nm2", 0.0)),
     "/needle", "'flexural_rigidity_nm2' must be > 0"),
    ("id-ge-od", _set("/needle", "inner_diameter_m", OD), "/needle", "must be smaller than"),
    ("inconsistent-rigidity", _set("/needle", "flexural_rigidity_nm2", WRONG_EI), "/needle",
     "inconsistent rigidity"),
    ("missing-trials", _del("/trials"), "/trials", "missing required group"),
    ("no-trials", _empty_trials, "/trials", "no trials"),
    ("missing-tissue", _del_attr("/trials/t2", "tissue"), "/trials/t2",
     "missing attribute 'tissue'"),
    ("empty-tissue", _set("/trials/t2", "tissue", ""), "/trials/t2", "'tissue' is empty"),
    ("numeric-tissue", _set("/trials/t2", "tissue", 3), "/trials/t2", "'tissue' is not a string"),
    ("missing-ft", _del(FT), FT, "missing required group"),
    ("missing-time", _del(FT + "/time_s"), FT + "/time_s", "missing required dataset"),
    ("missing-depth", _del(FT + "/depth_m"), FT + "/depth_m", "missing required dataset"),
    ("missing-wrench", _del(FT + "/wrench"), FT + "/wrench", "missing required dataset"),
    ("wrench-5-columns", _replace(FT + "/wrench", np.zeros((N1, 5))), FT + "/wrench",
     "expected shape (N, 6), got (12, 5)"),
    ("wrench-1d", _replace(FT + "/wrench", np.zeros(N1)), FT + "/wrench",
     "expected shape (N, 6), got (12,)"),
    ("time-2d", _replace(FT + "/time_s", np.zeros((N1, 1))), FT + "/time_s",
     "expected shape (N,), got (12, 1)"),
    ("time-strings", _replace(FT + "/time_s", np.array([b"a"] * N1)), FT + "/time_s",
     "not numeric"),
    ("ft-group-is-dataset", _replace(FT, np.zeros(3)), FT, "expected a group"),
    ("empty-ft", _all(*(_replace(FT + "/" + n, np.zeros(s)) for n, s in
                        [("time_s", 0), ("depth_m", 0), ("wrench", (0, 6))])),
     FT + "/time_s", "no samples"),
    ("depth-length-mismatch", _replace(FT + "/depth_m", np.zeros(10)), FT + "/depth_m",
     "length 10 disagrees with time_s (12)"),
    ("wrench-length-mismatch", _replace(FT + "/wrench", np.zeros((13, 6))), FT + "/wrench",
     "length 13 disagrees with time_s (12)"),
    ("time-nan", _edit(FT + "/time_s", 3, np.nan), FT + "/time_s", "non-finite value nan at index 3"),
    ("time-inf", _edit(FT + "/time_s", 11, np.inf), FT + "/time_s", "non-finite"),
    ("depth-nan", _edit(FT + "/depth_m", 2, np.nan), FT + "/depth_m", "non-finite"),
    ("wrench-partly-nan", _edit(FT + "/wrench", (7, 2), np.nan), FT + "/wrench",
     "row 7 is partly non-finite"),
    ("wrench-partly-inf", _edit(FT + "/wrench", (8, 0), -np.inf), FT + "/wrench",
     "row 8 is partly non-finite"),
    ("wrench-row-all-inf", _edit(FT + "/wrench", 9, np.inf), FT + "/wrench",
     "row 9 is non-finite but not all NaN"),
    ("time-decreasing", _edit(FT + "/time_s", 4, 0.0), FT + "/time_s",
     "not strictly increasing (index 4"),
    ("time-equal", _edit(FT + "/time_s", 4, 0.03), FT + "/time_s",
     "not strictly increasing (index 4"),
    ("depth-above-length", _edit(FT + "/depth_m", 6, L + 1e-6), FT + "/depth_m",
     "outside [0, L]"),
    ("depth-negative", _edit(FT + "/depth_m", 0, -1e-6), FT + "/depth_m", "outside [0, L]"),
    ("us-missing-z", _del(US + "/z_m"), US + "/z_m", "missing required dataset"),
    ("us-time-equal", _edit(US + "/time_s", 2, 0.03), US + "/time_s", "not strictly increasing"),
    ("us-time-decreasing", _edit(US + "/time_s", 3, 0.0), US + "/time_s",
     "not strictly increasing"),
    ("us-deflection-nan", _edit(US + "/deflection_m", 1, np.nan), US + "/deflection_m",
     "non-finite"),
    ("us-z-inf", _edit(US + "/z_m", 1, np.inf), US + "/z_m", "non-finite"),
    ("us-length-mismatch", _replace(US + "/z_m", np.zeros(3)), US + "/z_m",
     "length 3 disagrees with time_s (4)"),
    ("us-sigma-zero", _edit(US + "/sigma_m", 0, 0.0), US + "/sigma_m", "is not > 0"),
    ("us-available-early", _edit(US + "/available_time_s", 2, 0.05), US + "/available_time_s",
     "before time_s"),
    ("tip-deflection-nan", _edit(REF + "/tip/deflection_m", 1, np.nan),
     REF + "/tip/deflection_m", "non-finite"),
    ("tip-time-inf", _edit(REF + "/tip/time_s", 2, np.inf), REF + "/tip/time_s", "non-finite"),
    ("tip-missing-deflection", _del(REF + "/tip/deflection_m"), REF + "/tip/deflection_m",
     "missing required dataset"),
    ("shape-inf", _edit(REF + "/shape/deflection_m", (1, 2), np.inf),
     REF + "/shape/deflection_m", "non-finite value inf at index (1, 2)"),
    ("shape-z-minus-inf", _edit(REF + "/shape/z_m", (0, 3), -np.inf), REF + "/shape/z_m",
     "non-finite"),
    ("shape-mismatch", _replace(REF + "/shape/deflection_m", np.zeros((2, 3))),
     REF + "/shape/deflection_m", "disagrees with z_m"),
    ("shape-time-not-increasing", _edit(REF + "/shape/time_s", 1, 0.02), REF + "/shape/time_s",
     "not strictly increasing"),
    ("shape-1d", _replace(REF + "/shape/z_m", np.zeros(2)), REF + "/shape/z_m",
     "expected shape (S, P), got (2,)"),
    ("unit-mm-depth", _set(FT + "/depth_m", "unit", "mm"), FT + "/depth_m", "unit 'mm' is not 'm'"),
    ("unit-ms-time", _set(FT + "/time_s", "unit", "ms"), FT + "/time_s", "unit 'ms' is not 's'"),
    ("unit-deg", _set(US + "/deflection_m", "unit", "deg"), US + "/deflection_m",
     "unit 'deg' is not 'm'"),
    ("unit-wrench-mN", _set(FT + "/wrench", "unit", "mN, N·m"), FT + "/wrench", "unit 'mN, N·m'"),
    ("unit-wrench-Nmm", _set(FT + "/wrench", "unit", "N, N·mm"), FT + "/wrench", "is not 'N, N·m'"),
    ("unit-wrench-N-only", _set(FT + "/wrench", "unit", "N"), FT + "/wrench", "is not 'N, N·m'"),
]


def _assert_rejected(path: Path, obj: str, fragment: str) -> LogFormatError:
    before = path.read_bytes()
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    err = info.value
    msg = str(err)
    assert "\n" not in msg
    assert str(path) in msg
    assert err.file == str(path)
    if obj:
        assert err.object == obj
        assert f"{path}: {obj}: " in msg
    assert fragment in err.problem, msg
    assert path.read_bytes() == before
    return err


@pytest.mark.parametrize(
    ("mutate", "obj", "fragment"),
    [pytest.param(m, o, p, id=i) for i, m, o, p in REJECTIONS],
)
def test_rejection(valid: Path, mutate, obj: str, fragment: str) -> None:
    with h5py.File(valid, "r+") as f:
        mutate(f)
    _assert_rejected(valid, obj, fragment)


def test_not_hdf5_text_file(tmp_path: Path) -> None:
    path = tmp_path / "notes.h5"
    path.write_text("this is not HDF5\n" * 100)
    err = _assert_rejected(path, "", "not an HDF5 file")
    assert str(err) == f"{path}: not an HDF5 file"


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.h5"
    path.write_bytes(b"")
    _assert_rejected(path, "", "not an HDF5 file (empty)")


def test_truncated_file(valid: Path) -> None:
    data = valid.read_bytes()
    valid.write_bytes(data[: len(data) // 2])
    _assert_rejected(valid, "", "truncated")


@pytest.mark.parametrize("fraction", [0.1, 0.3, 0.6, 0.8, 0.95, 0.99])
def test_truncated_at_any_point(valid: Path, fraction: float) -> None:
    data = valid.read_bytes()
    valid.write_bytes(data[: int(len(data) * fraction)])
    before = valid.read_bytes()
    with pytest.raises(LogFormatError) as info:
        read_log(valid)
    assert "\n" not in str(info.value) and str(valid) in str(info.value)
    assert valid.read_bytes() == before


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.h5"
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    assert str(info.value) == f"{path}: no such file"


def test_directory(tmp_path: Path) -> None:
    with pytest.raises(LogFormatError, match="is a directory"):
        read_log(tmp_path)


def test_error_is_a_value_error(valid: Path) -> None:
    with h5py.File(valid, "r+") as f:
        del f["needle"]
    with pytest.raises(ValueError):
        read_log(valid)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")
def test_unreadable_file(valid: Path) -> None:
    os.chmod(valid, 0)
    try:
        with pytest.raises(LogFormatError):
            read_log(valid)
    finally:
        os.chmod(valid, stat.S_IRUSR | stat.S_IWUSR)


def test_external_raw_storage_is_refused(valid: Path, tmp_path: Path) -> None:
    # Issue 20: raw data in an external file is outside the log (and outside its
    # SHA-256): refused whether that file exists or not, before any of it is read
    # (this used to read the external bytes, or zeros from a 16-byte file).
    raw = tmp_path / "raw.bin"
    raw.write_bytes(np.zeros(N1).tobytes())
    with h5py.File(valid, "r+") as f:
        del f[FT + "/depth_m"]
        f[FT].create_dataset(
            "depth_m", shape=(N1,), dtype="<f8", external=[(str(raw), 0, N1 * 8)]
        )
    err = _assert_rejected(valid, FT + "/depth_m", "external file")
    assert "self-contained" in str(err) and "\n" not in str(err)
    raw.unlink()
    _assert_rejected(valid, FT + "/depth_m", "external file")


def test_dangling_link_is_missing(valid: Path) -> None:
    with h5py.File(valid, "r+") as f:
        del f[FT + "/wrench"]
        f[FT]["wrench"] = h5py.SoftLink("/nowhere")
    _assert_rejected(valid, FT + "/wrench", "missing required dataset")


def test_written_file_mode_follows_umask(valid: Path, tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        target = tmp_path / "mode.h5"
        write_log(read_log(valid), target)
        assert stat.S_IMODE(target.stat().st_mode) == 0o644
    finally:
        os.umask(old)


@pytest.mark.parametrize("name", ["", "a/b", ".", ".."])
def test_write_refuses_a_trial_name_that_is_not_a_group_name(valid: Path, tmp_path: Path, name: str) -> None:
    import dataclasses

    from needlefuse.model import DataError

    log = read_log(valid)
    bad = dataclasses.replace(log, trials={name: log.trials["t1"]})
    target = tmp_path / "bad.h5"
    with pytest.raises(DataError) as info:
        write_log(bad, target)
    assert isinstance(info.value, LogFormatError) and isinstance(info.value, ValueError)
    assert str(info.value).startswith(f"{target}: /trials: not written: invalid trial name {name!r}")
    assert not target.exists()
    assert not list(tmp_path.glob("*.tmp"))
