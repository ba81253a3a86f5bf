"""Reader behaviours that mutation testing found untested (issue 24, gaps 4, 5 and 7).

* zero-latency detections (``available_time_s == time_s``) are valid
  (docs/log-format.md: ``>= time_s``), one earlier is not;
* a dataset with an empty dataspace (``h5py.Empty``) is refused with one
  clear line (exit 3 from ``needlefuse check``), not a ``TypeError``;
* the reference's ``source`` attribute: default ``"unknown"``, surrounding
  whitespace stripped;
* the shape reference's limit of 10^8 values (S·P, docs/log-format.md).

The valid log is built here (h5py directly), the expected values come from
the format spec, not from the reader.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import LogFormatError, read_log

L, C = 0.19, 0.05275
US_T = np.array([0.0, 0.03, 0.06, 0.09])
#: docs/log-format.md, "Limits": S·P at most 10^8 values
SHAPE_LIMIT = 10**8


def _write(path: Path, *, available=None, source: object = "camera", shape=None,
           z_m_data=None) -> Path:
    """A small valid format 1.0 log; keywords change one thing."""
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = "1.0"
        ng = f.create_group("needle")
        ng.attrs["length_m"] = L
        ng.attrs["clamp_offset_m"] = C
        ng.attrs["flexural_rigidity_nm2"] = 0.0207
        tr = f.create_group("trials/t1")
        tr.attrs["tissue"] = "gelatin"
        n = 12
        ft = tr.create_group("ft")
        ft.create_dataset("time_s", data=0.01 * np.arange(n))
        ft.create_dataset("depth_m", data=np.linspace(0.0, 0.1, n))
        w = np.zeros((n, 6))
        w[:, 1] = np.linspace(0.0, 0.5, n)
        w[:, 3] = -w[:, 1] * (L + C)
        ft.create_dataset("wrench", data=w)
        us = tr.create_group("us")
        us.create_dataset("time_s", data=US_T)
        if z_m_data is None:
            us.create_dataset("z_m", data=np.full(US_T.size, 0.15))
        else:
            us.create_dataset("z_m", data=z_m_data)
        us.create_dataset("deflection_m", data=np.array([0.0, 1e-4, 2e-4, 3e-4]))
        if available is not None:
            us.create_dataset("available_time_s", data=available)
        ref = tr.create_group("reference")
        if source is not None:
            ref.attrs["source"] = source
        tip = ref.create_group("tip")
        tip.create_dataset("time_s", data=np.array([0.0, 0.05, 0.1]))
        tip.create_dataset("deflection_m", data=np.array([0.0, 2e-4, 4e-4]))
        if shape is not None:
            s, p = shape
            sg = ref.create_group("shape")
            sg.create_dataset("time_s", data=0.01 * np.arange(s))
            # declared only (no data written: HDF5 allocates contiguous storage late)
            sg.create_dataset("z_m", shape=(s, p), dtype="f8")
            sg.create_dataset("deflection_m", shape=(s, p), dtype="f8")
    return path


def _refused(path: Path, obj: str) -> LogFormatError:
    before = path.read_bytes()
    with pytest.raises(LogFormatError) as info:
        read_log(path)
    err = info.value
    assert err.object == obj, str(err)
    assert "\n" not in str(err)
    assert path.read_bytes() == before
    return err


# -- gap 4: zero latency --------------------------------------------------------------------


def test_zero_latency_detections_are_valid(tmp_path):
    log = read_log(_write(tmp_path / "z.h5", available=US_T.copy()))
    np.testing.assert_array_equal(log.trials["t1"].us.available_time_s, US_T)


def test_one_detection_available_before_its_acquisition_is_refused(tmp_path):
    avail = US_T.copy()
    avail[2] = np.nextafter(US_T[2], -np.inf)  # the smallest step before
    err = _refused(_write(tmp_path / "e.h5", available=avail), "/trials/t1/us/available_time_s")
    assert "index 2" in err.problem and "before time_s" in err.problem


# -- gap 5: an empty dataspace ---------------------------------------------------------------


def test_an_empty_dataspace_is_refused_by_name_not_a_type_error(tmp_path):
    path = _write(tmp_path / "empty.h5", z_m_data=h5py.Empty("f8"))
    with h5py.File(path, "r") as f:
        assert f["trials/t1/us/z_m"].shape is None  # what h5py gives for a null dataspace
    err = _refused(path, "/trials/t1/us/z_m")
    # the format's message ("expected shape (N,), got ..."), not a translated TypeError
    assert err.problem.startswith("expected shape (N,)"), err.problem
    assert "empty dataspace" in err.problem
    assert "NoneType" not in err.problem


def test_check_exits_3_with_one_line_on_an_empty_dataspace(tmp_path):
    path = _write(tmp_path / "empty.h5", z_m_data=h5py.Empty("f8"))
    res = CliRunner().invoke(app, ["check", str(path)])
    assert res.exit_code == 3, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert str(path) in lines[0] and "/trials/t1/us/z_m" in lines[0] and "empty dataspace" in lines[0]
    assert "Traceback" not in res.output


# -- gap 7: the reference's source -----------------------------------------------------------


@pytest.mark.parametrize(
    ("attr", "expected"),
    [(None, "unknown"), ("  camera \n", "camera"), ("   ", "unknown"),
     (np.bytes_(b"ultrasound "), "ultrasound")],
    ids=["missing", "padded", "blank", "bytes"],
)
def test_reference_source_default_and_stripping(tmp_path, attr, expected):
    log = read_log(_write(tmp_path / "s.h5", source=attr))
    assert log.trials["t1"].reference.source == expected


def test_reference_source_that_is_not_a_string_is_refused(tmp_path):
    err = _refused(_write(tmp_path / "n.h5", source=3.0), "/trials/t1/reference")
    assert "'source'" in err.problem and "not a string" in err.problem


# -- gap 7: the shape limit ------------------------------------------------------------------


def test_a_shape_reference_of_more_than_1e8_values_is_refused_before_reading(tmp_path):
    s, p = 1000, SHAPE_LIMIT // 1000 + 1  # S·P = 10^8 + 1000, S far below its own limit
    err = _refused(_write(tmp_path / "big.h5", shape=(s, p)), "/trials/t1/reference/shape/z_m")
    assert f"declares {s * p} values" in err.problem and "limit" in err.problem


def test_a_shape_reference_of_exactly_1e8_values_is_within_the_limit(tmp_path):
    # at the limit the declared size is allowed: the file is refused for what it
    # really lacks (no data stored), not for the limit
    path = _write(tmp_path / "edge.h5", shape=(1000, SHAPE_LIMIT // 1000))
    err = _refused(path, "/trials/t1/reference/shape/z_m")
    assert "limit" not in err.problem and "stores no data" in err.problem
