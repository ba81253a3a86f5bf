"""Issue 20 (hostile input, round 2), data layer: each test fails on the code before its fix.

The logs are written with plain h5py from the spec (docs/log-format.md), so the
reader is checked against the format, not against ``write_log``.  Expected
messages are the hand-derived causes (e.g. 187 m on a 0.19 m needle is a
length in mm read as metres), not copied from the code under test.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from needlefuse.data import LogFormatError, read_log
from needlefuse.model import DEPTH_TOLERANCE_M, US_SIGMA_MAX_M, US_TIME_MARGIN_S
from needlefuse.model._limits import detection_problem

L = 0.19
N = 11  # ft samples 0 .. 1 s
T_END = 1.0
TR = "/trials/t1"


def _write(path: Path, *, version: str = "1.0") -> None:
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = version
        ng = f.create_group("needle")
        ng.attrs["length_m"] = L
        ng.attrs["clamp_offset_m"] = 0.05
        ng.attrs["flexural_rigidity_nm2"] = 0.02
        g = f.create_group("trials/t1")
        g.attrs["tissue"] = "gelatin"
        t = np.linspace(0.0, T_END, N)
        g["ft/time_s"] = t
        g["ft/depth_m"] = np.linspace(0.0, 0.05, N)
        w = np.zeros((N, 6))
        w[:, 1] = 0.1
        w[:, 3] = -0.1 * (L + 0.05)
        g["ft/wrench"] = w
        ut = np.array([0.2, 0.5, 0.8])
        g["us/time_s"] = ut
        g["us/z_m"] = np.array([0.17, 0.175, 0.18])
        g["us/deflection_m"] = np.array([1e-4, 2e-4, 3e-4])
        g["us/sigma_m"] = np.full(3, 2e-4)
        g["us/available_time_s"] = ut + 0.1


@pytest.fixture(scope="module")
def _master(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("hostile") / "master.h5"
    _write(path)
    read_log(path)  # the unmutated file is valid
    return path


@pytest.fixture
def log(tmp_path: Path, _master: Path) -> Path:
    path = tmp_path / "log.h5"
    shutil.copyfile(_master, path)
    return path


def _rejected(path: Path, obj: str, *fragments: str) -> str:
    before = path.read_bytes()
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{path}: {obj}: "), msg
    for fragment in fragments:
        assert fragment in msg, msg
    assert "np.float64" not in msg  # plain numbers
    assert path.read_bytes() == before  # never a modified input
    return msg


def _replace(path: Path, name: str, values: np.ndarray) -> None:
    with h5py.File(path, "r+") as f:
        if name in f:
            del f[name]
        f[name] = values


# -- 1. data from outside the file -------------------------------------------------------------


def test_external_link_to_a_real_file_is_refused_not_followed(log: Path, tmp_path: Path) -> None:
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as o:
        o["w"] = np.ones((N, 6))  # a valid wrench: following the link would read it
    with h5py.File(log, "r+") as f:
        del f[f"{TR}/ft/wrench"]
        f[f"{TR}/ft/wrench"] = h5py.ExternalLink(str(other), "/w")
    _rejected(log, f"{TR}/ft/wrench", "external link", "other.h5", "self-contained")


def test_external_link_anywhere_is_refused(log: Path) -> None:
    # even where the reader would not look: the file is not self-contained
    with h5py.File(log, "r+") as f:
        f[f"{TR}/extras"] = h5py.ExternalLink("nowhere.h5", "/x")
    _rejected(log, f"{TR}/extras", "external link")


def test_optional_object_as_external_link_is_not_absent(log: Path, tmp_path: Path) -> None:
    # before: a dangling external link counted as "absent", and a live one was followed
    with h5py.File(log, "r+") as f:
        del f[f"{TR}/us"]
        f[f"{TR}/us"] = h5py.ExternalLink("gone.h5", "/us")
    _rejected(log, f"{TR}/us", "external link")


@pytest.mark.parametrize("source_exists", [False, True])
def test_virtual_dataset_is_refused(log: Path, tmp_path: Path, source_exists: bool) -> None:
    src = tmp_path / "src.h5"
    if source_exists:
        with h5py.File(src, "w") as s:
            s["w"] = np.full((N, 6), 0.5)
    layout = h5py.VirtualLayout(shape=(N, 6), dtype="f8")
    layout[:] = h5py.VirtualSource(str(src), "/w", shape=(N, 6))
    with h5py.File(log, "r+") as f:
        del f[f"{TR}/ft/wrench"]
        f.create_virtual_dataset(f"{TR}/ft/wrench", layout, fillvalue=0.0)
    _rejected(log, f"{TR}/ft/wrench", "virtual dataset", "self-contained")


def test_external_raw_storage_of_16_bytes_is_refused(log: Path, tmp_path: Path) -> None:
    # the case: read as zeros, check ok, model3 MAE 1.716 mm instead of 0.157
    raw = tmp_path / "raw.bin"
    raw.write_bytes(bytes(16))
    with h5py.File(log, "r+") as f:
        del f[f"{TR}/ft/wrench"]
        f.create_dataset(f"{TR}/ft/wrench", shape=(N, 6), dtype="f8",
                         external=[(str(raw), 0, h5py.h5f.UNLIMITED)])
    _rejected(log, f"{TR}/ft/wrench", "external file", "raw.bin")


def test_soft_link_inside_the_file_is_still_read(log: Path) -> None:
    with h5py.File(log, "r+") as f:
        f[f"{TR}/alias"] = h5py.SoftLink(f"{TR}/ft")
    assert read_log(log).trials["t1"].ft.time_s.shape == (N,)


# -- 2. format 1.1 objects in a 1.0 file --------------------------------------------------------


@pytest.mark.parametrize(
    ("obj", "make"),
    [
        (f"{TR}/ft/roll_rad", lambda f: f.create_dataset(f"{TR}/ft/roll_rad", data=np.full(N, np.pi))),
        (f"{TR}/us/deflection_x_m", lambda f: f.create_dataset(f"{TR}/us/deflection_x_m", data=np.zeros(3))),
        (TR, lambda f: f[TR].attrs.__setitem__("template_gap_m", 0.01)),
    ],
)
def test_1_1_object_in_a_1_0_file_is_refused(log: Path, obj: str, make) -> None:
    with h5py.File(log, "r+") as f:
        make(f)
    _rejected(log, obj, "format_version 1.0", 'set format_version to "1.1"')
    # the fix the message names works
    with h5py.File(log, "r+") as f:
        f.attrs["format_version"] = "1.1"
    assert read_log(log).format_version == "1.1"


def test_1_0_file_without_1_1_objects_is_read_as_before(log: Path) -> None:
    got = read_log(log)
    assert got.format_version == "1.0" and got.trials["t1"].ft.roll_rad is None


# -- 3. ultrasound in the wrong unit or clock ---------------------------------------------------


@pytest.mark.parametrize(
    ("name", "values", "fragments"),
    [
        ("z_m", np.array([0.17, 0.5, 0.18]), ["sample 1", "z_m 0.5 > L = 0.19 m"]),
        ("z_m", np.array([-0.1, 0.175, 0.18]), ["sample 0", "z_m -0.1 < 0"]),
        ("z_m", np.array([170.0, 175.0, 187.0]), ["sample 0", "z_m 170 > L = 0.19 m",
                                                   "a length in mm read as m?"]),
        ("time_s", np.array([200.0, 500.0, 800.0]), ["sample 0", "time_s 200 s",
                                                      "a time in ms read as s?"]),
        ("available_time_s", 1.7e9 + np.array([0.3, 0.6, 0.9]), ["sample 0", "epoch stamp"]),
        ("sigma_m", np.array([2e-4, 0.2, 2e-4]), ["sample 1", "sigma_m 0.2 m > 0.01 m",
                                                    "a length in mm read as m?"]),
        ("sigma_m", np.array([2e-4, 1e200, 2e-4]), ["sample 1", "sigma_m 1e+200 m"]),
    ],
)
def test_inadmissible_detection_is_refused(log: Path, name: str, values: np.ndarray,
                                           fragments: list[str]) -> None:
    if name == "time_s":  # keep availability >= acquisition
        _replace(log, f"{TR}/us/available_time_s", values + 0.1)
    _replace(log, f"{TR}/us/{name}", values)
    _rejected(log, f"{TR}/us/{name}", *fragments)


def test_detection_bounds_are_the_shared_ones(log: Path) -> None:
    # exactly at the bounds is admissible: z = L + tolerance, times at the span +- margin,
    # sigma = US_SIGMA_MAX_M, zero latency (available == acquisition)
    ut = np.array([-US_TIME_MARGIN_S, 0.5, T_END + US_TIME_MARGIN_S])
    _replace(log, f"{TR}/us/time_s", ut)
    _replace(log, f"{TR}/us/available_time_s", ut)
    _replace(log, f"{TR}/us/z_m", np.array([0.0, 0.1, L + DEPTH_TOLERANCE_M]))
    _replace(log, f"{TR}/us/sigma_m", np.full(3, US_SIGMA_MAX_M))
    us = read_log(log).trials["t1"].us
    assert us is not None and us.z_m[-1] == L + DEPTH_TOLERANCE_M
    # and a hair beyond each is not
    _replace(log, f"{TR}/us/z_m", np.array([0.0, 0.1, L + 3 * DEPTH_TOLERANCE_M]))
    _rejected(log, f"{TR}/us/z_m", "sample 2")


def test_detection_problem_vectorised_matches_a_loop() -> None:
    # a second implementation: the add_us rules one detection at a time
    rng = np.random.default_rng(7)
    for _ in range(200):
        k = int(rng.integers(1, 6))
        t = rng.choice([0.5, -2.0, 3.0, 1e9, np.nan], size=k, p=[0.8, 0.05, 0.05, 0.05, 0.05])
        z = rng.choice([0.1, 0.19, 0.5, -0.1, np.nan], size=k, p=[0.8, 0.05, 0.05, 0.05, 0.05])
        s = rng.choice([1e-4, 0.01, 0.02, 0.0, np.inf], size=k, p=[0.8, 0.05, 0.05, 0.05, 0.05])
        got = detection_problem(L, (0.0, 1.0), t, z, sigma_m=s, available_time_s=t)
        expected = None
        for field, ok in (
            ("z_m", [0.0 <= v <= L + DEPTH_TOLERANCE_M for v in z]),
            ("time_s", [-1.0 <= v <= 2.0 for v in t]),
            ("available_time_s", [-1.0 <= v <= 2.0 for v in t]),
            ("sigma_m", [0.0 < v <= US_SIGMA_MAX_M for v in s]),
        ):
            if not all(ok):
                expected = (field, ok.index(False))
                break
        assert (got[:2] if got else None) == expected, (t, z, s, got)


# -- 6. spellings -------------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["١.٠", "1.٠", "１.0"])
def test_format_version_in_non_ascii_digits_is_refused(log: Path, text: str) -> None:
    with h5py.File(log, "r+") as f:
        f.attrs["format_version"] = text
    _rejected(log, "/", "malformed format_version", "ASCII")


def test_trial_name_in_invalid_utf8_is_one_clear_line(log: Path) -> None:
    with h5py.File(log, "r+") as f:
        g = f["trials"]
        g[b"tr\xff"] = g["t1"]
        del g["t1"]
    msg = _rejected(log, "/trials", "not valid UTF-8")
    assert "encode" not in msg


# -- roll ---------------------------------------------------------------------------------------


def test_absurd_finite_roll_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "roll.h5"
    _write(path, version="1.1")
    roll = np.zeros(N)
    roll[3] = 1e300
    _replace(path, f"{TR}/ft/roll_rad", roll)
    _rejected(path, f"{TR}/ft/roll_rad", "index 3", "1e+300")


# -- 7. one depth tolerance ---------------------------------------------------------------------


def test_depth_tolerance_is_the_model_one(log: Path) -> None:
    d = np.linspace(0.0, L + DEPTH_TOLERANCE_M, N)
    _replace(log, f"{TR}/ft/depth_m", d)
    assert read_log(log).trials["t1"].ft.depth_m[-1] == L + DEPTH_TOLERANCE_M
    d[-1] = L + 3 * DEPTH_TOLERANCE_M
    _replace(log, f"{TR}/ft/depth_m", d)
    _rejected(log, f"{TR}/ft/depth_m", f"index {N - 1}", "outside [0, L] = [0, 0.19]")


# -- 8. read errors are LogFormatErrors ---------------------------------------------------------


def test_unreadable_special_files_are_log_format_errors(tmp_path: Path) -> None:
    link = tmp_path / "mem.h5"
    os.symlink("/proc/self/mem", link)
    with pytest.raises(LogFormatError):
        read_log(link)
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    with pytest.raises(LogFormatError):
        read_log(fifo)


# -- check: one line, exit 3 ------------------------------------------------------------------


@pytest.mark.parametrize("z", [0.5, -0.1])
def test_check_refuses_a_detection_off_the_needle(log: Path, z: float) -> None:
    from typer.testing import CliRunner

    from needlefuse.cli import app

    _replace(log, f"{TR}/us/z_m", np.array([0.17, z, 0.18]))
    res = CliRunner().invoke(app, ["check", str(log)])
    assert res.exit_code == 3, res.output
    assert res.stderr.count("\n") == 1 and f"{log}: {TR}/us/z_m: sample 1: z_m {z:g}" in res.stderr
