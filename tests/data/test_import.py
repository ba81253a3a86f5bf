"""``needlefuse import``: a simulated log exported by independent writers (the csv module,
scipy.io.savemat, h5py with MATLAB's 512-byte header, rosbags' writer) and imported back
through mapping files must evaluate exactly as the original; every malformed mapping or
recording is one error naming the mapping file, the trial and the key."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from needlefuse.data import ImportMappingError, import_mapping, import_to_file, read_log

NEEDLE_TOML = """
format = "needlefuse-import"
version = 1
[needle]
length_m = 0.19
clamp_offset_m = 0.05275
outer_diameter_m = 1.27e-3
inner_diameter_m = 0.838e-3
youngs_modulus_pa = 200e9
"""


@pytest.fixture(scope="module")
def log(simulated_log):
    return simulated_log("gelatin-160", 2, 1)


def _g(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


def _write_csv(path: Path, header: list[str], columns: list[np.ndarray]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for row in zip(*columns):
            w.writerow([_g(v) for v in row])


# -- exporters (independent of needlefuse's importer) ------------------------------------------
def export_csv(log, folder: Path) -> Path:
    """Non-SI units: ms, mm, mN, N.mm; a shape row per snapshot, NaN padding as empty cells."""
    parts = [NEEDLE_TOML]
    for name, tr in log.trials.items():
        ft, us, ref = tr.ft, tr.us, tr.reference
        w = ft.wrench
        _write_csv(folder / f"{name}_ft.csv", ["t", "pos", "fx", "fy", "fz", "mx", "my", "mz"],
                   [ft.time_s * 1e3, ft.depth_m * 1e3, *(w[:, j] * 1e3 for j in range(6))])
        _write_csv(folder / f"{name}_us.csv", ["t", "z", "y", "s", "t_avail"],
                   [us.time_s * 1e3, us.z_m * 1e3, us.deflection_m * 1e3, us.sigma_m * 1e3,
                    us.available_time_s * 1e3])
        _write_csv(folder / f"{name}_tip.csv", ["t", "y"], [ref.tip.time_s * 1e3, ref.tip.deflection_m * 1e3])
        p = ref.shape.z_m.shape[1]
        head = ["t", *(f"z{j}" for j in range(p)), *(f"y{j}" for j in range(p))]
        _write_csv(folder / f"{name}_shape.csv", head,
                   [ref.shape.time_s * 1e3, *(ref.shape.z_m[:, j] * 1e3 for j in range(p)),
                    *(ref.shape.deflection_m[:, j] * 1e3 for j in range(p))])
        zs = ", ".join(f'"z{j}"' for j in range(p))
        ys = ", ".join(f'"y{j}"' for j in range(p))
        parts.append(f"""
[[trial]]
name = "{name}"
tissue = "{tr.tissue}"
  [trial.ft]
  source = "{name}_ft.csv"
  time = "t"
  depth = "pos"
  wrench = ["fx", "fy", "fz", "mx", "my", "mz"]
  units = {{ time = "ms", depth = "mm", force = "mN", moment = "N.mm" }}
  [trial.us]
  source = "{name}_us.csv"
  time = "t"
  z = "z"
  deflection = "y"
  sigma = "s"
  available_time = "t_avail"
  units = {{ time = "ms", length = "mm" }}
  [trial.reference]
  label = "{ref.source}"
  [trial.reference.tip]
  source = "{name}_tip.csv"
  time = "t"
  deflection = "y"
  units = {{ time = "ms", length = "mm" }}
  [trial.reference.shape]
  source = "{name}_shape.csv"
  time = "t"
  z = [{zs}]
  deflection = [{ys}]
  units = {{ time = "ms", length = "mm" }}
""")
    mapping = folder / "csv.toml"
    mapping.write_text("".join(parts))
    return mapping


def _mat_vars(log) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, tr in log.trials.items():
        out[f"{name}_t"] = tr.ft.time_s[None, :]  # a row vector
        out[f"{name}_b"] = tr.ft.depth_m[:, None]  # a column vector
        out[f"{name}_W"] = tr.ft.wrench  # N x 6
        us = tr.us
        out[f"{name}_US"] = np.column_stack(
            [us.time_s, us.z_m, us.deflection_m, us.sigma_m, us.available_time_s])
        out[f"{name}_tip"] = np.column_stack([tr.reference.tip.time_s, tr.reference.tip.deflection_m])
        out[f"{name}_shape_t"] = tr.reference.shape.time_s
        out[f"{name}_shape_z"] = tr.reference.shape.z_m
        out[f"{name}_shape_y"] = tr.reference.shape.deflection_m
    return out


def _mat_mapping(log, source: str) -> str:
    parts = [NEEDLE_TOML]
    for name, tr in log.trials.items():
        parts.append(f"""
[[trial]]
name = "{name}"
tissue = "{tr.tissue}"
  [trial.ft]
  source = "{source}"
  time = "{name}_t"
  depth = "{name}_b"
  wrench = "{name}_W"
  [trial.us]
  source = "{source}"
  time = "{name}_US[:, 0]"
  z = "{name}_US[:, 1]"
  deflection = "{name}_US[:, 2]"
  sigma = "{name}_US[:, 3]"
  available_time = "{name}_US[:, 4]"
  [trial.reference]
  label = "{tr.reference.source}"
  [trial.reference.tip]
  source = "{source}"
  time = "{name}_tip[:, 0]"
  deflection = "{name}_tip[:, 1]"
  [trial.reference.shape]
  source = "{source}"
  time = "{name}_shape_t"
  z = "{name}_shape_z"
  deflection = "{name}_shape_y"
""")
    return "".join(parts)


def export_mat5(log, folder: Path) -> Path:
    import scipy.io

    scipy.io.savemat(folder / "rec5.mat", _mat_vars(log))
    mapping = folder / "mat5.toml"
    mapping.write_text(_mat_mapping(log, "rec5.mat"))
    return mapping


def write_mat73(path: Path, variables: dict[str, np.ndarray]) -> None:
    """A MATLAB v7.3-like file: HDF5 behind a 512-byte userblock holding MATLAB's header,
    arrays stored column-major (HDF5 shape reversed), as MATLAB writes them."""
    import h5py

    with h5py.File(path, "w", userblock_size=512) as h5:
        for key, value in variables.items():
            arr = np.atleast_2d(np.asarray(value, dtype=np.float64))
            if np.asarray(value).ndim == 1:
                arr = arr.T  # MATLAB keeps vectors 2-D: N x 1
            ds = h5.create_dataset(key, data=arr.T)
            ds.attrs["MATLAB_class"] = np.bytes_("double")
    text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Dec 14 09:00:00 2026 HDF5 schema 1.00 ."
    header = text.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM"
    with open(path, "r+b") as fh:
        fh.write(header.ljust(512, b"\x00"))


def export_mat73(log, folder: Path) -> Path:
    write_mat73(folder / "rec73.mat", _mat_vars(log))
    mapping = folder / "mat73.toml"
    mapping.write_text(_mat_mapping(log, "rec73.mat"))
    return mapping


def _ns(t: np.ndarray) -> list[int]:
    return [round(float(x) * 1e9) for x in t]


def export_ros2(log, folder: Path, epoch_ns: int = 0, storage: str = "mcap") -> Path:
    """One ROS 2 bag per trial: WrenchStamped /ft, Float64 /depth (timed by record times),
    PointStamped /us (x = sigma, y = deflection, z = position; record time = availability),
    PointStamped /tip; the shape snapshots in a CSV next to it (bags carry no shape)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    Wrench = ts.types["geometry_msgs/msg/Wrench"]
    WrenchStamped = ts.types["geometry_msgs/msg/WrenchStamped"]
    Vector3 = ts.types["geometry_msgs/msg/Vector3"]
    Float64 = ts.types["std_msgs/msg/Float64"]
    Point = ts.types["geometry_msgs/msg/Point"]
    PointStamped = ts.types["geometry_msgs/msg/PointStamped"]

    def header(ns: int):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="ft")

    parts = [NEEDLE_TOML]
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    for name, tr in log.trials.items():
        bag = folder / f"{name}_bag"
        with Writer(bag, version=9, storage_plugin=plugin) as wr:
            c_ft = wr.add_connection("/ft", WrenchStamped.__msgtype__, typestore=ts)
            c_b = wr.add_connection("/depth", Float64.__msgtype__, typestore=ts)
            c_us = wr.add_connection("/us", PointStamped.__msgtype__, typestore=ts)
            c_tip = wr.add_connection("/tip", PointStamped.__msgtype__, typestore=ts)
            for ns, b, w in zip(_ns(tr.ft.time_s), tr.ft.depth_m, tr.ft.wrench):
                ns += epoch_ns
                msg = WrenchStamped(header=header(ns), wrench=Wrench(
                    force=Vector3(x=w[0], y=w[1], z=w[2]), torque=Vector3(x=w[3], y=w[4], z=w[5])))
                wr.write(c_ft, ns, ts.serialize_cdr(msg, WrenchStamped.__msgtype__))
                wr.write(c_b, ns, ts.serialize_cdr(Float64(data=float(b)), Float64.__msgtype__))
            us = tr.us
            for ns, ans, z, y, s in zip(_ns(us.time_s), _ns(us.available_time_s), us.z_m, us.deflection_m,
                                        us.sigma_m):
                msg = PointStamped(header=header(ns + epoch_ns), point=Point(x=s, y=y, z=z))
                wr.write(c_us, ans + epoch_ns, ts.serialize_cdr(msg, PointStamped.__msgtype__))
            for ns, y in zip(_ns(tr.reference.tip.time_s), tr.reference.tip.deflection_m):
                msg = PointStamped(header=header(ns + epoch_ns), point=Point(x=0.0, y=y, z=0.19))
                wr.write(c_tip, ns + epoch_ns, ts.serialize_cdr(msg, PointStamped.__msgtype__))
        sh = tr.reference.shape
        p = sh.z_m.shape[1]
        head = ["t", *(f"z{j}" for j in range(p)), *(f"y{j}" for j in range(p))]
        _write_csv(folder / f"{name}_shape.csv", head,
                   [sh.time_s, *(sh.z_m[:, j] for j in range(p)), *(sh.deflection_m[:, j] for j in range(p))])
        zs = ", ".join(f'"z{j}"' for j in range(p))
        ys = ", ".join(f'"y{j}"' for j in range(p))
        parts.append(f"""
[[trial]]
name = "{name}"
tissue = "{tr.tissue}"
  [trial.ft]
  source = "{name}_bag"
  time = "/ft"
  depth = "/depth"
  wrench = "/ft"
  [trial.us]
  source = "{name}_bag"
  time = "/us"
  z = "/us:point.z"
  deflection = "/us:point.y"
  sigma = "/us:point.x"
  available_time = "/us"
  [trial.reference]
  label = "{tr.reference.source}"
  [trial.reference.tip]
  source = "{name}_bag"
  time = "/tip"
  deflection = "/tip:point.y"
  [trial.reference.shape]
  source = "{name}_shape.csv"
  time = "t"
  z = [{zs}]
  deflection = [{ys}]
""")
    mapping = folder / "ros2.toml"
    mapping.write_text("".join(parts))
    return mapping


# -- round trips ------------------------------------------------------------------------------
def _evaluate(logs):
    from needlefuse.cli.evaluation import evaluate_logs

    return evaluate_logs(logs, ["model1", "model2", "model3", "kf", "kf-us"], depths_mm=[20.0, 40.0])


def _numbers(report) -> list[tuple[str, float]]:
    out = []
    for row in report.results:
        for k, v in row.items():
            if isinstance(v, float):
                out.append((f"{row['tissue']}/{row['model']}/{k}", v))
    return out


def ns_quantized(log):
    """``log`` as a ROS recorder holds it: every time on the integer-nanosecond grid (t = ns / 1e9)."""
    from dataclasses import replace

    def q(t):
        return np.array([round(float(x) * 1e9) for x in t], dtype=np.int64) / 1e9

    trials = {}
    for name, tr in log.trials.items():
        ref = tr.reference
        trials[name] = replace(
            tr, ft=replace(tr.ft, time_s=q(tr.ft.time_s)),
            us=replace(tr.us, time_s=q(tr.us.time_s), available_time_s=q(tr.us.available_time_s)),
            reference=replace(ref, tip=replace(ref.tip, time_s=q(ref.tip.time_s))),
        )
    return replace(log, trials=trials)


@pytest.fixture(scope="module")
def original_report(log):
    return _evaluate([log])


@pytest.fixture(scope="module")
def quantized_report(log):
    return _evaluate([ns_quantized(log)])


@pytest.mark.slow
@pytest.mark.parametrize("exporter", [export_csv, export_mat5, export_mat73, export_ros2])
def test_round_trip_evaluates_as_the_original(log, original_report, quantized_report, exporter, tmp_path):
    """CSV and MAT files hold the original times; a bag holds them on its nanosecond grid,
    so the bag's import is compared with the original log with its times on that grid
    (the shape snapshots come from a CSV there and keep their times)."""
    mapping = exporter(log, tmp_path)
    out = tmp_path / "imported.h5"
    import_to_file(mapping, out)
    back = read_log(out)
    # bags stamp in integer nanoseconds: times come back rounded to 1 ns
    t_atol = 0.5e-9 + 1e-15 if exporter is export_ros2 else 1e-12
    assert list(back.trials) == list(log.trials)
    assert back.needle.flexural_rigidity_nm2 == pytest.approx(log.needle.flexural_rigidity_nm2, rel=1e-15)
    for name, tr in log.trials.items():
        b = back.trials[name]
        assert b.tissue == tr.tissue
        np.testing.assert_allclose(b.ft.time_s, tr.ft.time_s, rtol=0, atol=t_atol)
        np.testing.assert_allclose(b.ft.depth_m, tr.ft.depth_m, rtol=1e-15, atol=0)
        np.testing.assert_allclose(b.ft.wrench, tr.ft.wrench, rtol=1e-15, atol=0)
        assert np.array_equal(np.isnan(b.ft.wrench), np.isnan(tr.ft.wrench))  # dropped rows stay dropped
        np.testing.assert_allclose(b.us.available_time_s, tr.us.available_time_s, rtol=0, atol=t_atol)
        np.testing.assert_allclose(b.us.sigma_m, tr.us.sigma_m, rtol=1e-15)
        np.testing.assert_allclose(b.reference.shape.z_m, tr.reference.shape.z_m, rtol=1e-15)
        assert np.array_equal(np.isnan(b.reference.shape.z_m), np.isnan(tr.reference.shape.z_m))
    got = dict(_numbers(_evaluate([back])))
    want = dict(_numbers(quantized_report if exporter is export_ros2 else original_report))
    assert got.keys() == want.keys() and len(want) > 10
    for key, v in want.items():
        if key.endswith("_mm"):
            assert abs(got[key] - v) <= 1e-9, key
        else:
            assert got[key] == pytest.approx(v, rel=1e-9, abs=1e-12), key


def test_ros1_bag_and_epoch_stamps(tmp_path):
    """ROS 1 bag, epoch-nanosecond stamps: the trial origin (first wrench stamp) is subtracted
    in integers; depth from a slower topic is interpolated at the wrench stamps."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    epoch = 1_765_700_000_123_456_789
    bag = tmp_path / "rec.bag"
    with Writer(bag) as wr:
        c_ft = wr.add_connection("/ft", "geometry_msgs/msg/WrenchStamped", typestore=ts)
        c_b = wr.add_connection("/depth", "std_msgs/msg/Float64", typestore=ts)
        for k in range(0, 101):  # depth at 100 Hz: 0.0 .. 0.1 m over 1 s (1 mm per 10 ms)
            raw = ts.serialize_ros1(T["std_msgs/msg/Float64"](data=k * 1e-3), "std_msgs/msg/Float64")
            wr.write(c_b, epoch + k * 10_000_000 - 1, raw)
        for k in range(1000):
            ns = epoch + k * 1_000_000
            msg = T["geometry_msgs/msg/WrenchStamped"](
                header=T["std_msgs/msg/Header"](seq=k, stamp=T["builtin_interfaces/msg/Time"](
                    sec=ns // 10**9, nanosec=ns % 10**9), frame_id="ft"),
                wrench=T["geometry_msgs/msg/Wrench"](
                    force=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.01 * k, z=0.0),
                    torque=T["geometry_msgs/msg/Vector3"](x=-1e-3 * k, y=0.0, z=0.0)))
            wr.write(c_ft, ns, ts.serialize_ros1(msg, "geometry_msgs/msg/WrenchStamped"))
    mapping = tmp_path / "m.toml"
    mapping.write_text(NEEDLE_TOML + """
[[trial]]
name = "r1"
tissue = "x"
  [trial.ft]
  source = "rec.bag"
  time = "/ft"
  depth = "/depth"
  wrench = "/ft"
  units = { force = "mN", moment = "N.mm" }
""")
    lg = import_mapping(mapping)
    ft = lg.trials["r1"].ft
    k = np.arange(1000)
    assert np.array_equal(ft.time_s, k * 1_000_000 / 1e9)  # exact: integer origin first
    # the depth topic is recorded 1 ns before each 10 ms: b = (t + 1 ns) / 10 ms * 1 mm, hand-computed
    np.testing.assert_allclose(ft.depth_m, (k * 1_000_000 + 1) / 10_000_000 * 1e-3, rtol=1e-12, atol=1e-18)
    assert np.array_equal(ft.wrench[:, 1], 0.01 * k / 1000)
    assert np.array_equal(ft.wrench[:, 3], -1e-3 * k / 1000)


def test_units_are_exact(tmp_path):
    _write_csv(tmp_path / "a.csv", ["t", "b", "fx", "fy", "fz", "mx", "my", "mz"],
               [np.array([1.0, 2.0]), np.array([3.0, 7.0]), *(np.array([1.0, 3.0]),) * 3,
                *(np.array([-3.0, 1.0]),) * 3])
    for units, dt, db, df, dm in [
        ('{ time = "us", depth = "mm", force = "mN", moment = "mN.m" }', 1e6, 1e3, 1e3, 1e3),
        ('{ time = "s", depth = "m", force = "N", moment = "N.m" }', 1, 1, 1, 1),
    ]:
        (tmp_path / "m.toml").write_text(NEEDLE_TOML + f"""
[[trial]]
name = "a"
tissue = "x"
  [trial.ft]
  source = "a.csv"
  time = "t"
  depth = "b"
  wrench = ["fx", "fy", "fz", "mx", "my", "mz"]
  units = {units}
""")
        ft = import_mapping(tmp_path / "m.toml").trials["a"].ft
        assert ft.time_s.tolist() == [1.0 / dt, 2.0 / dt]
        assert ft.depth_m.tolist() == [3.0 / db, 7.0 / db]
        assert ft.wrench[:, 0].tolist() == [1.0 / df, 3.0 / df]
        assert ft.wrench[:, 4].tolist() == [-3.0 / dm, 1.0 / dm]


# -- errors -----------------------------------------------------------------------------------
GOOD_FT = """
[[trial]]
name = "a"
tissue = "x"
  [trial.ft]
  source = "a.csv"
  time = "t"
  depth = "b"
  wrench = ["fx", "fy", "fz", "mx", "my", "mz"]
"""


@pytest.fixture
def small(tmp_path):
    t = np.arange(5) * 1e-3
    _write_csv(tmp_path / "a.csv", ["t", "b", "fx", "fy", "fz", "mx", "my", "mz", "txt"],
               [t, t * 10, *(np.zeros(5),) * 6, np.zeros(5)])
    return tmp_path


def _fails(folder: Path, text: str, *needles: str) -> str:
    mapping = folder / "m.toml"
    mapping.write_text(text)
    with pytest.raises(ImportMappingError) as info:
        import_to_file(mapping, folder / "out.h5")
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(mapping)), msg
    for n in needles:
        assert n in msg, msg
    assert not (folder / "out.h5").exists()
    return msg


def test_good_small_mapping_imports(small):
    (small / "m.toml").write_text(NEEDLE_TOML + GOOD_FT)
    lg = import_to_file(small / "m.toml", small / "out.h5")
    assert read_log(small / "out.h5").trials["a"].ft.depth_m.tolist() == lg.trials["a"].ft.depth_m.tolist()


@pytest.mark.parametrize("edit, needles", [
    (lambda s: s.replace('depth = "b"', 'depth = "nope"'),
     ["trial 'a'", "ft.depth", "'nope'", "not in a.csv"]),
    (lambda s: s + '  units = { time = "min" }\n',
     ["trial 'a'", "ft.units.time", "unknown unit 'min'"]),
    (lambda s: s + '  units = { speed = "m" }\n', ["ft.units.speed", "unknown unit key"]),
    (lambda s: s.replace('  depth = "b"\n', ''), ["trial 'a'", "ft.depth", "missing"]),
    (lambda s: s.replace('"a.csv"', '"gone.csv"'), ["trial 'a'", "ft.source", "no such file"]),
    (lambda s: s.replace('tissue = "x"\n', ''), ["trial 'a'", "tissue", "missing"]),
    (lambda s: s.replace('wrench = ["fx", "fy", "fz", "mx", "my", "mz"]', 'wrench = ["fx", "fy"]'),
     ["ft.wrench", "needs 6 names"]),
    (lambda s: s + '  colour = "red"\n', ["ft.colour", "unknown key"]),
    (lambda s: s.replace('depth = "b"', 'depth = "fx"') + '[[trial]]\nname = "a"\n',
     ["trial 'a'", "name", "duplicate"]),
])
def test_mapping_errors(small, edit, needles):
    _fails(small, NEEDLE_TOML + edit(GOOD_FT), *needles)


def test_file_level_errors(small):
    _fails(small, NEEDLE_TOML.replace('"needlefuse-import"', '"other"') + GOOD_FT, "format")
    _fails(small, NEEDLE_TOML.replace("length_m = 0.19\n", "") + GOOD_FT, "needle.length_m", "missing")
    _fails(small, NEEDLE_TOML.replace("youngs_modulus_pa = 200e9\n", "") + GOOD_FT,
           "needle.youngs_modulus_pa")
    _fails(small, NEEDLE_TOML + GOOD_FT + "[[trial\n", "not valid TOML")
    _fails(small, NEEDLE_TOML, "trial", "missing")


def test_non_numeric_cell_names_column_and_line(small):
    text = (small / "a.csv").read_text().splitlines()
    cells = text[3].split(",")
    cells[1] = "abc"
    text[3] = ",".join(cells)
    (small / "a.csv").write_text("\n".join(text) + "\n")
    _fails(small, NEEDLE_TOML + GOOD_FT, "trial 'a'", "ft.depth", "column 'b'", "line 4", "'abc'")


def test_ragged_lengths(small):
    # a ragged CSV row
    (small / "e.csv").write_text("t,z,y\n0,0.18,0\n0.001,0.18\n")
    _fails(small, NEEDLE_TOML + GOOD_FT + """
  [trial.us]
  source = "e.csv"
  time = "t"
  z = "z"
  deflection = "y"
""", "trial 'a'", "us.source", "e.csv line 3", "ragged")
    # MAT: variables of different lengths in one stream
    import scipy.io

    scipy.io.savemat(small / "r.mat", {"t": np.arange(5) * 1e-3, "b": np.zeros(4), "W": np.zeros((5, 6))})
    _fails(small, NEEDLE_TOML + GOOD_FT.replace('"a.csv"', '"r.mat"').replace(
        'wrench = ["fx", "fy", "fz", "mx", "my", "mz"]', 'wrench = "W"'),
        "trial 'a'", "ft.depth", "4 samples", "ragged")


def test_log_format_rejection_names_trial_and_object(small):
    # time going backwards in the recording: the log format's rule, reported against the mapping
    _write_csv(small / "a.csv", ["t", "b", "fx", "fy", "fz", "mx", "my", "mz"],
               [np.array([0.0, 2e-3, 1e-3]), np.zeros(3), *(np.zeros(3),) * 6])
    _fails(small, NEEDLE_TOML + GOOD_FT, "trial 'a'", "ft.time_s", "increasing")


def test_mat_errors(small):
    import scipy.io

    scipy.io.savemat(small / "r.mat", {"t": np.arange(5) * 1e-3, "b": np.zeros(5), "W": np.zeros((5, 6)),
                                       "name": "text"})
    m = GOOD_FT.replace('"a.csv"', '"r.mat"')
    six = 'wrench = ["fx", "fy", "fz", "mx", "my", "mz"]'
    _fails(small, NEEDLE_TOML + m.replace(six, 'wrench = "W[:, 9]"'), "ft.wrench")
    _fails(small, NEEDLE_TOML + m.replace('depth = "b"', 'depth = "W"').replace(
        'wrench = ["fx", "fy", "fz", "mx", "my", "mz"]', 'wrench = "W"'), "ft.depth", "matrix", "W[:, 0]")
    _fails(small, NEEDLE_TOML + m.replace('depth = "b"', 'depth = "name"'), "ft.depth", "not a numeric")
    _fails(small, NEEDLE_TOML + m.replace('depth = "b"', 'depth = "zz"'), "ft.depth", "'zz' not in r.mat")


def test_bag_errors(tmp_path, log):
    one = type(log)(needle=log.needle, trials={"t1": log.trials["t1"]})
    export_ros2(one, tmp_path, storage="sqlite3")
    text = (tmp_path / "ros2.toml").read_text()
    _fails(tmp_path, text.replace('depth = "/depth"', 'depth = "/nope"'),
           "trial 't1'", "ft.depth", "topic '/nope' not in the bag")
    _fails(tmp_path, text.replace('wrench = "/ft"', 'wrench = "/depth"'),
           "trial 't1'", "ft.wrench", "std_msgs/msg/Float64", "not a geometry_msgs/msg/WrenchStamped")
    _fails(tmp_path, text.replace('deflection = "/us:point.y"', 'deflection = "/us:point.q"'),
           "trial 't1'", "us.deflection", "no field 'point.q'")
    _fails(tmp_path, text.replace('deflection = "/tip:point.y"', 'deflection = "/us:point.y"'),
           "trial 't1'", "reference.tip.deflection", "not extrapolated")


def test_output_not_written_on_error_and_existing_file_kept(small):
    (small / "out.h5").write_bytes(b"keep")
    mapping = small / "m.toml"
    mapping.write_text(NEEDLE_TOML + GOOD_FT.replace('depth = "b"', 'depth = "nope"'))
    with pytest.raises(ImportMappingError):
        import_to_file(mapping, small / "out.h5")
    assert (small / "out.h5").read_bytes() == b"keep"


def test_cli_import(small):
    from typer.testing import CliRunner

    from needlefuse.cli._app import app

    runner = CliRunner()
    (small / "m.toml").write_text(NEEDLE_TOML + GOOD_FT)
    out = small / "o.h5"
    r = runner.invoke(app, ["import", str(small / "m.toml"), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert read_log(out).trials["a"].ft.time_s.size == 5
    r = runner.invoke(app, ["import", str(small / "m.toml"), "--out", str(out)])
    assert r.exit_code == 2 and "--force" in r.output
    r = runner.invoke(app, ["import", str(small / "m.toml"), "--out", str(out), "--force"])
    assert r.exit_code == 0, r.output
    (small / "m.toml").write_text(NEEDLE_TOML + GOOD_FT.replace('"b"', '"nope"'))
    r = runner.invoke(app, ["import", str(small / "m.toml"), "--out", str(small / "new.h5")])
    assert r.exit_code == 3
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "m.toml: trial 'a': ft.depth" in lines[0]
    assert not (small / "new.h5").exists()


def test_roll_and_x_deflection_are_format_1_1(small):
    """roll in degrees (x pi/180) and deflection_x: imported when the 1.1 types have them,
    else one error naming the key (never silently dropped)."""
    import dataclasses

    from needlefuse.data import ForceTorqueStream, UltrasoundStream

    _write_csv(small / "r.csv", ["t", "b", "fx", "fy", "fz", "mx", "my", "mz", "theta"],
               [np.arange(3) * 1e-3, np.full(3, 0.02), *(np.zeros(3),) * 6, np.array([0.0, 90.0, 180.0])])
    _write_csv(small / "u.csv", ["t", "z", "y", "x"], [np.array([0.0, 1e-3]), np.full(2, 0.185),
                                                        np.zeros(2), np.array([1.0, -2.0])])
    text = NEEDLE_TOML + GOOD_FT.replace('"a.csv"', '"r.csv"') + """  roll = "theta"
  units = { roll = "deg" }
  [trial.us]
  source = "u.csv"
  time = "t"
  z = "z"
  deflection = "y"
  deflection_x = "x"
  units = { length = "mm" }
"""
    has_roll = "roll_rad" in {f.name for f in dataclasses.fields(ForceTorqueStream)}
    has_x = "deflection_x_m" in {f.name for f in dataclasses.fields(UltrasoundStream)}
    if not has_roll:
        _fails(small, text, "trial 'a'", "ft", "roll_rad", "format 1.1")
        return
    (small / "m.toml").write_text(text)
    lg = import_mapping(small / "m.toml")
    assert lg.format_version == "1.1"
    np.testing.assert_allclose(lg.trials["a"].ft.roll_rad, [0.0, math.pi / 2, math.pi], rtol=2e-16, atol=0)
    if has_x:
        assert lg.trials["a"].us.deflection_x_m.tolist() == [1e-3, -2e-3]
    import_to_file(small / "m.toml", small / "out.h5")
    back = read_log(small / "out.h5")
    assert back.format_version == "1.1"
    assert back.trials["a"].ft.roll_rad.tolist() == lg.trials["a"].ft.roll_rad.tolist()


def test_time_origin_applies_to_every_stream_alike(small):
    _write_csv(small / "a.csv", ["t", "b", "fx", "fy", "fz", "mx", "my", "mz"],
               [np.array([10.5, 10.75, 11.0]), np.full(3, 0.02), *(np.zeros(3),) * 6])
    _write_csv(small / "u.csv", ["t", "z", "y"], [np.array([10.625]), np.array([0.185]), np.array([0.0])])
    us = """
  [trial.us]
  source = "u.csv"
  time = "t"
  z = "z"
  deflection = "y"
"""
    for origin, want_ft, want_us in [("", [10.5, 10.75, 11.0], [10.625]),
                                     ('time_origin = "ft"\n', [0.0, 0.25, 0.5], [0.125]),
                                     ("time_origin = 10.0\n", [0.5, 0.75, 1.0], [0.625])]:
        text = NEEDLE_TOML + GOOD_FT.replace('tissue = "x"\n', 'tissue = "x"\n' + origin) + us
        (small / "m.toml").write_text(text)
        tr = import_mapping(small / "m.toml").trials["a"]
        assert tr.ft.time_s.tolist() == want_ft and tr.us.time_s.tolist() == want_us, origin
    _fails(small, NEEDLE_TOML + GOOD_FT.replace('tissue = "x"\n', 'tissue = "x"\ntime_origin = "first"\n'),
           "trial 'a'", "time_origin")
