"""Issues 20 and 22, ``needlefuse import`` and ``check``: CSV as labs write it, strict cells,
mapping spellings, unit mistakes, memory, outputs that are not regular files.

Each recording is written by hand (plain text, the csv module), each expected value
derived by hand (e.g. ``1,5`` with decimal commas is 1.5; 18 N·m on the paper's needle
is ~28 times its yield moment, 0.65 N·m = 2 * 2 GPa * W, W = pi (D^4 - d^4) / (32 D)).
"""

from __future__ import annotations

import math
import os
import re
import stat
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from needlefuse.cli import app
from needlefuse.data import ImportMappingError, import_mapping, import_to_file, read_log
from needlefuse.data._atomic import NotAFileError, atomic_output
from needlefuse.data._import_sources import CsvSource, SourceError
from needlefuse.data._plausibility import needle_load_limits, unit_warnings

HEAD = """format = "needlefuse-import"
version = 1
[needle]
length_m = 0.19
clamp_offset_m = 0.05
outer_diameter_m = 1.27e-3
inner_diameter_m = 0.838e-3
youngs_modulus_pa = 200e9
"""
L, C = 0.19, 0.05


def _trial(ft: str = "ft.csv", extra_ft: str = "", us: str = "") -> str:
    return HEAD + f"""
[[trial]]
name = "t1"
tissue = "gelatin"
  [trial.ft]
  source = "{ft}"
  time = "t"
  depth = "b"
  wrench = ["fx", "fy", "fz", "mx", "my", "mz"]
{extra_ft}
{us}
"""


def _ft_rows(n: int = 20, *, p_n: float = 0.2, moment_scale: float = 1.0, force_scale: float = 1.0):
    """A tip force P (N) on the needle: Fy = P, Mx = -P (L + c); t in s, depth in m."""
    rows = []
    for i in range(n):
        t = 0.01 * i
        b = 0.01 + 0.001 * i
        p = p_n * (i + 1) / n
        rows.append([t, b, 0.0, p * force_scale, -1.0 * force_scale, -p * (L + C) * moment_scale, 0.0, 0.0])
    return rows


def _write_ft(path: Path, rows, *, delimiter: str = ",", decimal: str = ".", units: str | None = None):
    head = ["t", "b", "fx", "fy", "fz", "mx", "my", "mz"]
    lines = [delimiter.join(head)]
    if units is not None:
        lines.append(units)
    for r in rows:
        cells = [repr(float(v)) for v in r]
        if decimal == ",":
            cells = [c.replace(".", ",") for c in cells]
        lines.append(delimiter.join(cells))
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return tmp_path


def _fails(mapping: Path, out: Path, *fragments: str) -> str:
    with pytest.raises(ImportMappingError) as info:
        import_to_file(mapping, out)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(mapping)), msg
    for f in fragments:
        assert f in msg, msg
    assert not out.exists()
    return msg


# -- 5. CSV grammar -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cell", ["1_0e-2", "١٢", "1.\u0665", "１.0", "0x10", "1d5", "1,5", "--1", "1e", "inf0"],
)
def test_non_decimal_cell_is_refused(folder: Path, cell: str) -> None:
    # float() takes "1_0e-2" (0.1), "١٢" (12) and "１.0" (1.0): a strict grammar does not
    rows = _ft_rows()
    _write_ft(folder / "ft.csv", rows)
    text = (folder / "ft.csv").read_text().splitlines()
    parts = text[4].split(",")
    parts[2] = f'"{cell}"' if "," in cell else cell
    text[4] = ",".join(parts)
    (folder / "ft.csv").write_text("\n".join(text) + "\n", encoding="utf-8")
    (folder / "m.toml").write_text(_trial())
    _fails(folder / "m.toml", folder / "out.h5", "ft.wrench", "column 'fx', line 5 of ft.csv",
           "non-numeric cell")


def test_nan_and_blank_cells_are_nan_as_before(folder: Path) -> None:
    rows = _ft_rows()
    _write_ft(folder / "ft.csv", rows)
    text = (folder / "ft.csv").read_text().splitlines()
    text[3] = ",".join(text[3].split(",")[:2] + ["nan", " NaN ", "", '""', "nan", "NAN"])
    (folder / "ft.csv").write_text("\n".join(text) + "\n")
    (folder / "m.toml").write_text(_trial())
    log = import_mapping(folder / "m.toml")
    w = log.trials["t1"].ft.wrench
    assert np.isnan(w[2]).all() and np.isfinite(np.delete(w, 2, axis=0)).all()
    assert w[3, 1] == rows[3][3]  # bit for bit: repr round-trips


def _cell_accepted(folder: Path, cell: str) -> bool:
    path = folder / "one.csv"
    path.write_text(f"x,y\n1,{cell}\n", encoding="utf-8")
    try:
        CsvSource(path, columns=["y"]).column("y")
    except SourceError:
        return False
    return True


#: The grammar as docs/import.md states it, written independently of the reader.
_NUM = r'\s*([+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity))?\s*'
_DOC_GRAMMAR = re.compile(f'{_NUM}|"{_NUM}"', re.IGNORECASE | re.ASCII)


def test_cell_grammar_matches_the_documented_one(folder: Path) -> None:
    rng = np.random.default_rng(2022)
    alphabet = list("0123456789") * 3 + list(".+-eE_ x,") + ["nan", "inf", "١", "１", "\u00a0", "d"]
    cases = ["1", "-1.5", "+.5", "5.", "1e5", "1E-05", ".e1", "e1", "1.2.3", "nan", "-inf", "Infinity",
             "infinit", "1 2", "", " ", "1_000", "١", "０", "1\u00a0"]
    for _ in range(250):
        cases.append("".join(rng.choice(alphabet, size=int(rng.integers(1, 6)))))
    for cell in cases:
        if "," in cell or '"' in cell:
            continue
        expected = _DOC_GRAMMAR.fullmatch(cell) is not None and not any(
            ch.isspace() and ch not in " \t" for ch in cell)
        assert _cell_accepted(folder, cell) == expected, repr(cell)


def test_text_columns_not_named_are_not_parsed(folder: Path) -> None:
    rows = _ft_rows()
    lines = ["t,b,fx,fy,fz,mx,my,mz,note"] + [",".join(repr(float(v)) for v in r) + ",start ok"
                                                for r in rows]
    (folder / "ft.csv").write_text("\n".join(lines) + "\n")
    (folder / "m.toml").write_text(_trial())
    assert import_mapping(folder / "m.toml").trials["t1"].ft.time_s.size == len(rows)


# -- 5. CSV as labs write it (issue 22) ---------------------------------------------------------


def test_units_row_is_skipped_when_declared(folder: Path) -> None:
    rows = _ft_rows()
    _write_ft(folder / "ft.csv", rows, units="s,m,N,N,N,N.m,N.m,N.m")
    (folder / "m.toml").write_text(_trial())
    _fails(folder / "m.toml", folder / "out.h5", "line 2 of ft.csv", "non-numeric cell 's'",
           "units_row = true")
    (folder / "m.toml").write_text(_trial(extra_ft="  units_row = true"))
    log = import_mapping(folder / "m.toml")
    assert log.trials["t1"].ft.time_s[1] == 0.01


@pytest.mark.parametrize("delimiter", [";", "\t"])
def test_semicolon_and_tab_files_are_detected(folder: Path, delimiter: str) -> None:
    rows = _ft_rows()
    _write_ft(folder / "ft.csv", rows, delimiter=delimiter)
    (folder / "m.toml").write_text(_trial())
    log = import_mapping(folder / "m.toml")
    assert log.trials["t1"].ft.wrench[5, 1] == rows[5][3]


def test_wrong_explicit_delimiter_names_the_option(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows(), delimiter=";")
    (folder / "m.toml").write_text(_trial(extra_ft='  delimiter = ","'))
    _fails(folder / "m.toml", folder / "out.h5", "column 't' not in ft.csv", "delimiter = ';'")


def test_decimal_comma(folder: Path) -> None:
    rows = _ft_rows()
    _write_ft(folder / "ft.csv", rows, delimiter=";", decimal=",")
    (folder / "m.toml").write_text(_trial())
    # without decimal = ",": refused with the hint
    _fails(folder / "m.toml", folder / "out.h5", "non-numeric cell", 'decimal = ","')
    (folder / "m.toml").write_text(_trial(extra_ft='  decimal = ","'))
    log = import_mapping(folder / "m.toml")
    assert log.trials["t1"].ft.depth_m[3] == rows[3][1]  # '0,013000000000000001': bit for bit
    # a thousands separator is not read as a decimal point
    text = (folder / "ft.csv").read_text().splitlines()
    cells = text[2].split(";")
    cells[1] = "1.000,5"
    text[2] = ";".join(cells)
    (folder / "ft.csv").write_text("\n".join(text) + "\n")
    _fails(folder / "m.toml", folder / "out.h5", "column 'b', line 3 of ft.csv", "'.'")


def test_decimal_comma_needs_another_delimiter(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows())
    (folder / "m.toml").write_text(_trial(extra_ft='  decimal = ","\n  delimiter = ","'))
    _fails(folder / "m.toml", folder / "out.h5", "ft.decimal", "delimiter")


def test_errors_name_the_csv_as_the_mapping_writes_it(folder: Path) -> None:
    (folder / "rig" / "day1").mkdir(parents=True)
    _write_ft(folder / "rig" / "day1" / "ft.csv", _ft_rows())
    (folder / "m.toml").write_text(_trial(ft="rig/day1/ft.csv").replace('depth = "b"', 'depth = "depth"'))
    _fails(folder / "m.toml", folder / "out.h5", "column 'depth' not in rig/day1/ft.csv")


# -- 6. mapping spellings -----------------------------------------------------------------------


def test_toml_nested_5000_deep_is_one_line(folder: Path) -> None:
    (folder / "m.toml").write_text(HEAD + "x = " + "[" * 5000 + "]" * 5000 + "\n")
    _fails(folder / "m.toml", folder / "out.h5", "nested too deeply")


@pytest.mark.parametrize("value", ["true", "1.0", '"1"'])
def test_version_must_be_the_integer_1(folder: Path, value: str) -> None:
    _write_ft(folder / "ft.csv", _ft_rows())
    (folder / "m.toml").write_text(_trial().replace("version = 1", f"version = {value}"))
    _fails(folder / "m.toml", folder / "out.h5", "version", "integer 1")


# -- 3. ultrasound in the wrong unit ------------------------------------------------------------


def test_detections_in_mm_without_the_unit_are_refused(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows())
    (folder / "us.csv").write_text("t,z,y\n0.05,187,0.1\n0.1,187,0.2\n")
    us = '  [trial.us]\n  source = "us.csv"\n  time = "t"\n  z = "z"\n  deflection = "y"'
    (folder / "m.toml").write_text(_trial(us=us))
    _fails(folder / "m.toml", folder / "out.h5", "trial 't1'", "us.z_m", "sample 0",
           "z_m 187 > L = 0.19 m: a length in mm read as m?")
    # the fix: declare the unit
    (folder / "m.toml").write_text(_trial(us=us + '\n  units = { length = "mm" }'))
    log = import_to_file(folder / "m.toml", folder / "out.h5")
    assert log.trials["t1"].us.z_m[0] == 0.187


# -- 4. moments and forces in the wrong unit ----------------------------------------------------


def test_needle_load_limits_by_hand() -> None:
    from needlefuse.model import Needle

    d, di = 1.27e-3, 0.838e-3
    w = math.pi * (d**4 - di**4) / (32 * d)
    a = math.pi * (d**2 - di**2) / 4
    n = Needle(length_m=L, clamp_offset_m=C, flexural_rigidity_nm2=0.0207)
    lim = needle_load_limits(n, {"outer_diameter_m": d, "inner_diameter_m": di, "youngs_modulus_pa": 2e11})
    assert lim.moment_nm == pytest.approx(2 * 2e9 * w) and lim.axial_force_n == pytest.approx(2 * 2e9 * a)
    # only EI: a solid rod of the same EI (steel) has a larger W, so the bound stays an upper bound
    solid = needle_load_limits(n)
    assert solid.moment_nm > lim.moment_nm


def test_moments_in_n_mm_declared_as_n_m_warn_or_refuse(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows(moment_scale=1000.0))
    (folder / "m.toml").write_text(_trial())
    seen: list[str] = []
    import_to_file(folder / "m.toml", folder / "out.h5", warn=seen.append)
    assert len(seen) == 1 and "N·mm read as N·m" in seen[0] and "trial 't1': ft.wrench" in seen[0], seen
    os.unlink(folder / "out.h5")
    with pytest.raises(ImportMappingError, match="--strict"):
        import_to_file(folder / "m.toml", folder / "out.h5", strict=True)
    assert not (folder / "out.h5").exists()
    # the right unit: no warning
    (folder / "m.toml").write_text(_trial(extra_ft='  units = { moment = "N.mm" }'))
    seen.clear()
    import_to_file(folder / "m.toml", folder / "out.h5", warn=seen.append)
    assert seen == []


def test_forces_in_mn_declared_as_n_warn(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows(p_n=0.3, force_scale=1000.0))
    (folder / "m.toml").write_text(_trial())
    seen: list[str] = []
    import_to_file(folder / "m.toml", folder / "out.h5", warn=seen.append)
    assert any("mN read as N" in s for s in seen), seen


def test_simulated_insertions_are_plausible(simulated_log) -> None:
    for tissue in ("gelatin-160", "gelatin-194", "porcine-loin"):
        assert unit_warnings(simulated_log(tissue, 1, 2)) == []


# -- 5. memory, 9. outputs, CLI ----------------------------------------------------------------


def test_memory_error_in_the_csv_reader_names_the_csv(folder: Path, monkeypatch) -> None:
    _write_ft(folder / "ft.csv", _ft_rows())
    (folder / "m.toml").write_text(_trial())

    def boom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(CsvSource, "_values", boom)
    _fails(folder / "m.toml", folder / "out.h5", "ft.csv: input too large")


def test_cli_memory_error_is_one_line_exit_3(folder: Path, monkeypatch) -> None:
    import needlefuse.data as data

    _write_ft(folder / "ft.csv", _ft_rows())
    (folder / "m.toml").write_text(_trial())

    def boom(*a, **k):
        raise MemoryError

    monkeypatch.setattr(data, "import_to_file", boom)
    res = CliRunner().invoke(app, ["import", str(folder / "m.toml"), "--out", str(folder / "o.h5")])
    assert res.exit_code == 3 and res.stderr.count("\n") == 1, res.output
    assert "input too large" in res.stderr and "m.toml" in res.stderr
    monkeypatch.setattr(data, "read_log", boom)
    (folder / "x.h5").write_bytes(b"")  # check names a missing file before it reads anything
    res = CliRunner().invoke(app, ["check", str(folder / "x.h5")])
    assert res.exit_code == 3 and "x.h5: input too large" in res.stderr, res.output


def test_force_onto_a_fifo_is_exit_2_and_leaves_it(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows())
    (folder / "m.toml").write_text(_trial())
    fifo = folder / "out.h5"
    os.mkfifo(fifo)
    res = CliRunner().invoke(app, ["import", str(folder / "m.toml"), "--out", str(fifo), "--force"])
    assert res.exit_code == 2, res.output
    assert res.stderr.count("\n") == 1 and "not a regular file" in res.stderr
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)
    assert sorted(p.name for p in folder.iterdir()) == ["ft.csv", "m.toml", "out.h5"]


def test_atomic_output_never_replaces_a_fifo_or_a_link_to_one(folder: Path) -> None:
    fifo = folder / "fifo"
    os.mkfifo(fifo)
    link = folder / "link"
    os.symlink(fifo, link)
    for target in (fifo, link):
        with pytest.raises(NotAFileError), atomic_output(target) as tmp:
            tmp.write_text("x")
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and os.path.islink(link)
    assert sorted(p.name for p in folder.iterdir()) == ["fifo", "link"]
    # a regular file is still replaced
    reg = folder / "reg"
    reg.write_text("old")
    with atomic_output(reg) as tmp:
        tmp.write_text("new")
    assert reg.read_text() == "new"


def test_import_help_holds_a_mapping_that_imports(folder: Path) -> None:
    res = CliRunner().invoke(app, ["import", "--help"], terminal_width=120)
    assert res.exit_code == 0
    lines = res.stdout.splitlines()
    start = next(i for i, s in enumerate(lines) if 'format = "needlefuse-import"' in s)
    end = next(i for i in range(start, len(lines)) if not lines[i].strip())
    toml = "\n".join(s.strip() for s in lines[start:end])
    # the recordings the example names: ft in ms, mm, N, N·mm; detections in ms, mm
    rows = _ft_rows()
    head = "t,b,fx,fy,fz,mx,my,mz"
    body = [",".join(repr(v) for v in (r[0] * 1e3, r[1] * 1e3, *r[2:5], *(x * 1e3 for x in r[5:])))
            for r in rows]
    (folder / "t1_ft.csv").write_text("\n".join([head, *body]) + "\n")
    (folder / "t1_us.csv").write_text("t,z,y\n50,180,0.1\n100,181,0.2\n")
    (folder / "m.toml").write_text(toml + "\n")
    res = CliRunner().invoke(app, ["import", str(folder / "m.toml"), "--out", str(folder / "o.h5")])
    assert res.exit_code == 0, res.output
    log = read_log(folder / "o.h5")
    assert log.trials["t1"].ft.depth_m[1] == pytest.approx(0.011)
    assert log.trials["t1"].us.z_m[0] == pytest.approx(0.18)


def test_check_warns_of_moments_in_the_wrong_unit(folder: Path) -> None:
    _write_ft(folder / "ft.csv", _ft_rows(moment_scale=1000.0))
    (folder / "m.toml").write_text(_trial())
    import_to_file(folder / "m.toml", folder / "out.h5")
    res = CliRunner().invoke(app, ["check", str(folder / "out.h5")])
    assert res.exit_code == 0
    assert "N·mm read as N·m" in res.stderr


# -- 8. every read error of an input is exit 3, and nothing blocks -----------------------------


def test_fifo_or_device_as_a_recording_or_mapping_is_one_line(folder: Path) -> None:
    os.mkfifo(folder / "ft.csv")  # open() of a FIFO would block for ever
    (folder / "m.toml").write_text(_trial())
    _fails(folder / "m.toml", folder / "out.h5", "ft.source", "not a regular file")
    os.unlink(folder / "ft.csv")
    os.symlink("/proc/self/mem", folder / "ft.csv")  # reading it fails (EIO)
    _fails(folder / "m.toml", folder / "out.h5", "ft.source")
    os.mkfifo(folder / "fifo.toml")
    _fails(folder / "fifo.toml", folder / "out.h5", "not a regular file")
    res = CliRunner().invoke(app, ["import", str(folder / "fifo.toml"), "--out", str(folder / "o.h5")])
    assert res.exit_code == 3 and res.stderr.count("\n") == 1, res.output


# -- 1. a MATLAB v7.3 recording (HDF5) must hold its data too -----------------------------------


def _mat73(path: Path, make) -> None:
    import h5py

    with h5py.File(path, "w", userblock_size=512) as h5:
        make(h5)
    text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Dec 14 09:00:00 2026 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write((text.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM").ljust(512, b"\x00"))


@pytest.mark.parametrize("kind", ["external-link", "external-storage"])
def test_mat73_data_from_outside_is_refused(folder: Path, kind: str) -> None:
    import h5py

    rows = np.array(_ft_rows())

    def make(h5):
        for j, key in enumerate(["t", "b", "fx", "fy", "fz", "mx", "my"]):
            h5.create_dataset(key, data=rows[:, j][None, :]).attrs["MATLAB_class"] = np.bytes_("double")
        if kind == "external-link":
            with h5py.File(folder / "other.h5", "w") as o:
                o["mz"] = rows[:, 7][None, :]
            h5["mz"] = h5py.ExternalLink(str(folder / "other.h5"), "/mz")
        else:
            (folder / "raw.bin").write_bytes(np.ascontiguousarray(rows[:, 7]).tobytes())
            ds = h5.create_dataset("mz", shape=(1, rows.shape[0]), dtype="<f8",
                                   external=[(str(folder / "raw.bin"), 0, h5py.h5f.UNLIMITED)])
            ds.attrs["MATLAB_class"] = np.bytes_("double")

    _mat73(folder / "rec.mat", make)
    (folder / "m.toml").write_text(_trial(ft="rec.mat"))
    _fails(folder / "m.toml", folder / "out.h5", "ft.wrench", "variable 'mz'", "hold its data itself")


# -- 5. the vectorised reader reads what the csv module reads -----------------------------------


def _csv_module_columns(path: Path) -> list[list[float]]:
    """The reader before issue 20 (csv module, float() per cell, trailing blank rows dropped)."""
    import csv

    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(fh))
    while rows and not any(c.strip() for c in rows[-1]):
        rows.pop()
    body = rows[1:]
    return [[float(r[j]) if r[j].strip() else math.nan for r in body] for j in range(len(rows[0]))]


_EDGE_FILES = [
    b"t,x\r\n1,2\r\n3,4\r\n", b"\xef\xbb\xbft,x\n1,2\n", b"t,x\n", b"t,x\n1,2\n\n\n  \n",
    b"t,x\n1,2\n3,4", b'"t","x"\n1,2\n', b"t\n1\n2\n", b"t\n1\n \n2\n", b"t,x\n1,2\n,\n , \n",
    b"t,x\n1,\n", b"t,x\n1,2\n,\n3,4\n", b't,x\n"1.5", 2 \n-1e-3,+.5\nnan,NaN\n',
    b"t,x\n" + b"".join(b"%d,%r\n" % (i, i * 0.1) for i in range(3000)),
]


@pytest.mark.parametrize("data", _EDGE_FILES)
def test_vectorised_reader_agrees_with_the_csv_module(folder: Path, data: bytes) -> None:
    path = folder / "f.csv"
    path.write_bytes(data)
    expected = _csv_module_columns(path)
    src = CsvSource(path)
    got = [src.column(h).tolist() for h in src.header]
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(e))


def test_chunks_split_lines_anywhere(folder: Path, monkeypatch) -> None:
    # chunks of a few bytes: every line boundary case of the chunked reader
    import needlefuse.data._import_sources as sources

    monkeypatch.setattr(sources, "_CHUNK_BYTES", 7)
    path = folder / "f.csv"
    path.write_bytes(b"t,x\n" + b"".join(b"%d,%r\n" % (i, i * 0.37) for i in range(200)) + b"1,\n")
    src = CsvSource(path)
    np.testing.assert_array_equal(src.column("x"), np.asarray(_csv_module_columns(path)[1]))


@pytest.mark.parametrize(("data", "line"), [
    (b"t,x\n1,2\n\n3,4\n", 3), (b"t,x\r\n1,2\r\n\r\n3,4\r\n", 3), (b"t,x\n\n1,2\n", 2),
    (b"t,x\r\n\r\n1,2\r\n", 2), (b"t,x\n1,2\n3,4\n\n5,6\n", 4),
])
def test_a_blank_line_inside_the_data_is_refused_when_every_column_is_read(folder: Path, data: bytes,
                                                                           line: int) -> None:
    # reading every column takes the fast structure check (delimiter count + blank lines only)
    path = folder / "f.csv"
    path.write_bytes(data)
    with pytest.raises(SourceError, match=rf"f\.csv line {line}: 0 cells, the header has 2 .*a blank line"):
        CsvSource(path, columns=["t", "x"])


def test_the_blank_line_scan_agrees_with_splitlines() -> None:
    # a second implementation: Python's own line splitting, on random lines of 1 , \r \n
    from needlefuse.data._import_sources import _count_byte, _has_blank_line

    rng = np.random.default_rng(20)
    for _ in range(3000):
        data = bytes(rng.choice([ord("1"), ord(","), 13, 10], size=int(rng.integers(0, 12)),
                                p=[0.35, 0.15, 0.15, 0.35]))
        lines = data.split(b"\n")
        if data.endswith(b"\n"):
            lines.pop()  # nothing after the last line break is no line
        whole = data.endswith(b"\n")
        # a line of nothing: empty, or only a \r before its \n (only lines that end with one)
        expected = any(ln in (b"", b"\r") and (i < len(lines) - 1 or whole) for i, ln in enumerate(lines))
        buf = np.frombuffer(data, dtype=np.uint8)
        assert _has_blank_line(buf) is expected, data
        assert _count_byte(data, 10) == data.count(b"\n") and _count_byte(buf, 44) == data.count(b",")
