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
           z_m_data=None, clamp_m: float = C, geometry: tuple[float, float, float] | None = None,
           sparse_deflection: bool = False) -> Path:
    """A small valid format 1.0 log; keywords change one thing."""
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "needlefuse-log"
        f.attrs["format_version"] = "1.0"
        ng = f.create_group("needle")
        ng.attrs["length_m"] = L
        ng.attrs["clamp_offset_m"] = clamp_m
        if geometry is None:
            ng.attrs["flexural_rigidity_nm2"] = 0.0207
        else:  # the tube instead: Young's modulus, outer and inner diameter
            for name, v in zip(("youngs_modulus_pa", "outer_diameter_m", "inner_diameter_m"), geometry):
                ng.attrs[name] = v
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
        if sparse_deflection:
            # chunked, chunk 0 never written: it reads as the fill value 0.0
            ds = us.create_dataset("deflection_m", shape=(US_T.size,), chunks=(1,), dtype="f8", fillvalue=0.0)
            ds[1:] = [1e-4, 2e-4, 3e-4]
        else:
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


# -- survivors of the seeded sample (docs/testing.md) ---------------------------------------


def test_a_clamp_offset_of_zero_is_valid_and_a_negative_one_is_not(tmp_path):
    """docs/log-format.md: ``clamp_offset_m`` >= 0 (the sensor centre at the clamp tip)."""
    log = read_log(_write(tmp_path / "c0.h5", clamp_m=0.0))
    assert log.needle.clamp_offset_m == 0.0
    err = _refused(_write(tmp_path / "cneg.h5", clamp_m=-1e-9), "/needle")
    assert "'clamp_offset_m' must be >= 0" in err.problem


def test_an_hdf5_file_that_will_not_open_is_refused_with_the_reason(tmp_path):
    """The HDF5 signature is there but the superblock is not readable (its version
    byte, right after the 8-byte signature, made 9): one line that says so."""
    path = _write(tmp_path / "sb.h5")
    raw = bytearray(path.read_bytes())
    assert raw[:8] == b"\x89HDF\r\n\x1a\n" and raw[8] in (0, 1, 2, 3)
    raw[8] = 9
    path.write_bytes(bytes(raw))
    err = _refused(path, "")
    assert err.problem.startswith("cannot open as HDF5 (corrupt?): "), err.problem
    assert "superblock version" in err.problem


def test_a_small_chunked_dataset_with_an_unwritten_chunk_reads_its_fill_value(tmp_path):
    """docs/log-format.md refuses sparse chunked datasets only above 2^20 values
    (what could not be held in memory); a small one reads as HDF5 gives it."""
    path = _write(tmp_path / "sparse.h5", sparse_deflection=True)
    with h5py.File(path, "r") as f:
        assert f["trials/t1/us/deflection_m"].id.get_num_chunks() == 3  # of 4
    log = read_log(path)
    np.testing.assert_array_equal(log.trials["t1"].us.deflection_m, [0.0, 1e-4, 2e-4, 3e-4])


@pytest.mark.parametrize(
    ("geometry", "fragment"),
    [((0.0, 1.27e-3, 0.838e-3), "'youngs_modulus_pa' must be > 0"),
     ((-200e9, 1.27e-3, 0.838e-3), "'youngs_modulus_pa' must be > 0"),
     ((200e9, 0.0, 0.0), "'outer_diameter_m' must be > 0"),
     ((200e9, 1.27e-3, -1e-4), "'inner_diameter_m' must be >= 0")],
    ids=["E-zero", "E-negative", "OD-zero", "ID-negative"],
)
def test_a_tube_geometry_that_is_not_positive_is_refused_by_name(tmp_path, geometry, fragment):
    """(The sign check, not only the physical range: the message says what is wrong.)"""
    err = _refused(_write(tmp_path / "g.h5", geometry=geometry), "/needle")
    assert fragment in err.problem, err.problem


def test_a_valid_tube_geometry_gives_the_rigidity_e_times_i(tmp_path):
    e, od, idm = 200e9, 1.27e-3, 0.838e-3
    log = read_log(_write(tmp_path / "tube.h5", geometry=(e, od, idm)))
    i_m4 = np.pi / 64 * (od**4 - idm**4)  # second moment of area of a tube
    assert log.needle.flexural_rigidity_nm2 == pytest.approx(e * i_m4, rel=1e-12)


# -- survivors of the fresh sample (seed 2412, docs/testing.md) ------------------------------


@pytest.mark.parametrize("inner_m", [1.27e-3, 1.5e-3], ids=["ID-equals-OD", "ID-above-OD"])
def test_an_inner_diameter_not_below_the_outer_is_the_format_s_message(tmp_path, inner_m):
    """docs/log-format.md: ``inner_diameter_m < outer_diameter_m``.  The reader says so
    itself; the model's own check (a ValueError) would reach the user as "unreadable
    (truncated or corrupt?)", which sends them looking for a broken file."""
    err = _refused(_write(tmp_path / "id.h5", geometry=(200e9, 1.27e-3, inner_m)), "/needle")
    assert err.problem.startswith("attribute 'inner_diameter_m' ("), err.problem
    assert "must be smaller than 'outer_diameter_m'" in err.problem
    assert "corrupt" not in err.problem


def test_a_failure_without_a_message_is_named_by_its_type(tmp_path, monkeypatch):
    """An OS error can come without text (``OSError()``): the one line still says what
    happened (its type), never ends in an empty reason."""
    import needlefuse.data._logformat as lf

    def no_text(path):
        raise OSError()

    monkeypatch.setattr(lf, "suspicious_heaps", no_text)
    err = _refused(_write(tmp_path / "q.h5"), "")
    assert err.problem == "cannot read: OSError", err.problem


def _wrench_unit(path: Path, unit: str) -> Path:
    with h5py.File(path, "r+") as f:
        f["trials/t1/ft/wrench"].attrs["unit"] = unit
    return path


@pytest.mark.parametrize("unit", ["[N, N·m]", "(N; N m)", "N and N·m"])
def test_a_wrench_unit_in_brackets_or_without_is_read(tmp_path, unit):
    """docs/log-format.md: ``N, N·m``, ``N; N m``, ``N and N·m`` or in brackets."""
    log = read_log(_wrench_unit(_write(tmp_path / "u.h5"), unit))
    assert log.trials["t1"].ft.wrench.shape == (12, 6)


@pytest.mark.parametrize("unit", ["mN, N·m]", "kN, N·m)", "[mN, N·m]"])
def test_a_wrench_unit_is_unbracketed_only_when_both_brackets_are_there(tmp_path, unit):
    """Only a pair of brackets is stripped: a closing one alone leaves the text as it is,
    so a milli- or kilonewton force is never read as newtons (the values are never rescaled)."""
    err = _refused(_wrench_unit(_write(tmp_path / "u.h5"), unit), "/trials/t1/ft/wrench")
    assert f"unit '{unit}'" in err.problem, err.problem


def _tissue(path: Path, value: object) -> Path:
    with h5py.File(path, "r+") as f:
        f["trials/t1"].attrs["tissue"] = value
    return path


def test_a_text_attribute_of_several_strings_is_not_a_string(tmp_path):
    """(Seed 3141.) An array of two strings is not one string: not its first element."""
    err = _refused(_tissue(_write(tmp_path / "a.h5"), np.array([b"gelatin", b"agar"])), "/trials/t1")
    assert err.problem == "attribute 'tissue' is not a string", err.problem
    # one string in an array of one is that string
    log = read_log(_tissue(_write(tmp_path / "b.h5"), np.array([b"agar"])))
    assert log.trials["t1"].tissue == "agar"


def test_an_inconsistent_rigidity_says_how_far_off_it_is(tmp_path):
    """(Seed 3141.) E·I of the tube, by hand, against a stated rigidity 10 % above it: the
    message gives the difference relative to the stated value, 100·|EI − R|/R = 9.09 %."""
    e, od, idm = 200e9, 1.27e-3, 0.838e-3
    ei = e * np.pi / 64 * (od**4 - idm**4)
    path = _write(tmp_path / "r.h5", geometry=(e, od, idm))
    with h5py.File(path, "r+") as f:
        f["needle"].attrs["flexural_rigidity_nm2"] = 1.1 * ei
    err = _refused(path, "/needle")
    assert err.problem.startswith("inconsistent rigidity"), err.problem
    assert "(9.09 % off, limit 1 %)" in err.problem, err.problem


# -- survivors of a third fresh sample (seed 4242) ---------------------------------------------


def test_a_dataset_stored_outside_the_file_is_refused_also_where_the_reader_does_not_look(tmp_path):
    """docs/log-format.md: a log is self-contained, every dataset of it, not only those read
    (the report's SHA-256 covers this file only).  An extra dataset whose values live in a raw
    file next to it is refused by name."""
    raw = tmp_path / "values.bin"
    raw.write_bytes(np.arange(4, dtype="<f8").tobytes())
    path = _write(tmp_path / "x.h5")
    with h5py.File(path, "r+") as f:
        f.create_dataset("trials/t1/extras", shape=(4,), dtype="<f8", external=[(str(raw), 0, 32)])
    err = _refused(path, "/trials/t1/extras")
    assert "external file" in err.problem and "self-contained" in err.problem, err.problem


def _with_shape_x(path: Path, version: str) -> Path:
    """A shape reference (S = 3 frames, P = 2 points) with its x plane, written with data."""
    with h5py.File(path, "r+") as f:
        f.attrs["format_version"] = version
        sg = f.create_group("trials/t1/reference/shape")
        sg.create_dataset("time_s", data=np.array([0.0, 0.05, 0.1]))
        sg.create_dataset("z_m", data=np.tile([0.15, 0.17], (3, 1)))
        sg.create_dataset("deflection_m", data=np.zeros((3, 2)))
        sg.create_dataset("deflection_x_m", data=np.full((3, 2), 1e-4))
    return path


def test_a_shape_reference_s_x_plane_needs_format_1_1(tmp_path):
    """``reference/shape/deflection_x_m`` is a format-1.1 object (docs/log-format.md): refused in a
    file that says 1.0, with the fix named; read in a 1.1 file."""
    obj = "/trials/t1/reference/shape/deflection_x_m"
    err = _refused(_with_shape_x(_write(tmp_path / "a.h5"), "1.0"), obj)
    assert "format_version 1.0" in err.problem and 'set format_version to "1.1"' in err.problem
    log = read_log(_with_shape_x(_write(tmp_path / "b.h5"), "1.1"))
    np.testing.assert_array_equal(log.trials["t1"].reference.shape.deflection_x_m, np.full((3, 2), 1e-4))


def test_data_past_a_consistent_end_of_file_is_refused_naming_the_dataset(tmp_path):
    """A file cut short whose superblock was made to agree (its end-of-file address patched):
    the library opens it, the wrench's data lies partly beyond the end.  Refused, naming the
    dataset.  (Seed 5151's survivor [18], the reader's own "beyond the end of the file"
    check removed, gives the same refusal: HDF5 1.14 already refuses the dataset when it is
    opened, so the check is a second line for other library builds; docs/testing.md.)"""
    import struct

    path = _write(tmp_path / "cut.h5")
    name = "trials/t1/ft/wrench"
    with h5py.File(path, "r+") as f:  # rewritten last: its data is the file's last bytes
        old = f[name]  # held open while the new one is made: its space is not reused
        data, attrs = old[()], dict(old.attrs)
        del f[name]
        d = f.create_dataset(name, data=data)
        d.attrs.update(attrs)
        del old
    size = path.stat().st_size
    with h5py.File(path, "r") as f:
        assert f[name].id.get_offset() + data.nbytes == size
    with open(path, "r+b") as fh:
        assert fh.read(9)[8] == 0  # superblock version 0: the end-of-file address at byte 40
        fh.truncate(size - 100)
        fh.seek(40)
        fh.write(struct.pack("<Q", size - 100))
    err = _refused(path, "/" + name)
    assert "corrupt" in err.problem, err.problem
