"""Format 1.1 (roll, template, x data): reading, the new rejections, writing.

The files are written with plain h5py from the spec (tests/_rotation.py), so
the reader is checked against an independent writer; the writer is checked
by reading back and by the version it declares.
"""

from __future__ import annotations

import dataclasses
import hashlib

import h5py
import numpy as np
import pytest
from _rotation import BAD_1_1, hand_trial, mutate, write_hand_log

from needlefuse.data import (
    ExperimentLog,
    LogFormatError,
    ShapeReference,
    read_log,
    write_log,
)

TRIAL = hand_trial("t1", "gel", seed=1)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return write_hand_log(tmp_path_factory.mktemp("f11") / "good.h5", [TRIAL])


def _sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def test_reads_every_1_1_object(good):
    log = read_log(good)
    assert log.format_version == "1.1"
    t = log.trials["t1"]
    np.testing.assert_array_equal(t.ft.roll_rad, TRIAL.roll_rad)
    np.testing.assert_array_equal(t.ft.wrench, TRIAL.wrench)
    np.testing.assert_array_equal(t.us.deflection_x_m, TRIAL.us["deflection_x_m"])
    assert np.isnan(t.us.deflection_x_m[0])  # NaN: only y detected, valid
    np.testing.assert_array_equal(t.reference.tip.deflection_x_m, TRIAL.ref_x_m)
    assert t.ft.template_force is None and t.template_gap_m is None
    assert not t.ft.roll_rad.flags.writeable
    assert "roll" in t.summary() and "x data" in t.summary()


def test_1_0_file_has_none_of_them():
    log = read_log("tests/pins/fixture-v1.0.h5")
    for t in log.trials.values():
        assert t.ft.roll_rad is None and t.ft.template_force is None and t.template_gap_m is None
        assert t.us.deflection_x_m is None and t.reference.tip.deflection_x_m is None
        assert not t.is_format_1_1
        assert "roll" not in t.summary() and "template" not in t.summary()


def test_template_read(good, tmp_path):
    force = np.zeros((700, 2))
    force[:, 1] = 0.01
    force[10] = np.nan  # a dropped sample
    def add(f):
        f["trials/t1"].attrs["template_gap_m"] = 0.02
        f["trials/t1/ft/template_force"] = force
        f["trials/t1/ft/template_force"].attrs["unit"] = "N"
    p = mutate(good, tmp_path / "tpl.h5", add)
    t = read_log(p).trials["t1"]
    assert t.template_gap_m == 0.02
    np.testing.assert_array_equal(t.ft.template_force, force)
    assert "template at 20 mm gap (sensed)" in t.summary()
    # a gap of exactly 0 is valid
    p0 = mutate(good, tmp_path / "gap0.h5", lambda f: f["trials/t1"].attrs.__setitem__("template_gap_m", 0))
    assert read_log(p0).trials["t1"].template_gap_m == 0.0


@pytest.mark.parametrize("case", BAD_1_1, ids=[c[0] for c in BAD_1_1])
def test_rejections(good, tmp_path, case):
    name, fn, obj, words = case
    p = mutate(good, tmp_path / f"{name}.h5", fn)
    before = _sha(p)
    with pytest.raises(LogFormatError) as err:
        read_log(p)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: {obj}: "), msg
    assert words in msg, msg
    assert _sha(p) == before  # reading never modifies the file


def test_round_trip(good, tmp_path):
    log = read_log(good)
    t = log.trials["t1"]
    z = np.array([[0.05, 0.1, np.nan], [0.05, 0.1, 0.15]])
    shape = ShapeReference(time_s=np.array([1.0, 2.0]), z_m=z, deflection_m=np.zeros((2, 3)),
                           deflection_x_m=np.where(np.isnan(z), np.nan, 1e-4))
    force = np.tile([0.01, -0.02], (len(t.ft), 1))
    force[3] = np.nan
    t = dataclasses.replace(
        t, template_gap_m=0.015,
        ft=dataclasses.replace(t.ft, template_force=force),
        reference=dataclasses.replace(t.reference, shape=shape),
    )
    out = tmp_path / "rt.h5"
    write_log(ExperimentLog(needle=log.needle, trials={"t1": t}), out)
    with h5py.File(out, "r") as f:
        assert f.attrs["format_version"] == "1.1"
        assert f["trials/t1/ft/roll_rad"].attrs["unit"] == "rad"
    back = read_log(out).trials["t1"]
    assert back.template_gap_m == 0.015
    for a, b in [
        (back.ft.roll_rad, t.ft.roll_rad), (back.ft.template_force, force),
        (back.us.deflection_x_m, t.us.deflection_x_m),
        (back.reference.tip.deflection_x_m, t.reference.tip.deflection_x_m),
        (back.reference.shape.deflection_x_m, shape.deflection_x_m),
        (back.ft.wrench, t.ft.wrench),
    ]:
        np.testing.assert_array_equal(a, b)


def test_writer_refuses_bad_1_1_content(good, tmp_path):
    log = read_log(good)
    t = log.trials["t1"]
    bad = dataclasses.replace(t, ft=dataclasses.replace(t.ft, template_force=np.zeros((len(t.ft), 2))))
    out = tmp_path / "bad.h5"
    with pytest.raises(LogFormatError, match="template_force: not written: present, but"):
        write_log(ExperimentLog(needle=log.needle, trials={"t1": bad}), out)
    assert not out.exists()


@pytest.mark.parametrize("strip", ["roll", "all"])
def test_writer_version_follows_content(good, tmp_path, strip):
    log = read_log(good)
    t = log.trials["t1"]
    t = dataclasses.replace(t, ft=dataclasses.replace(t.ft, roll_rad=None))
    if strip == "all":
        t = dataclasses.replace(
            t, us=dataclasses.replace(t.us, deflection_x_m=None),
            reference=dataclasses.replace(
                t.reference, tip=dataclasses.replace(t.reference.tip, deflection_x_m=None)),
        )
    out = tmp_path / "v.h5"
    write_log(ExperimentLog(needle=log.needle, trials={"t1": t}), out)
    names = []
    with h5py.File(out, "r") as f:
        version = f.attrs["format_version"]
        f.visit(names.append)
        gap_attr = "template_gap_m" in f["trials/t1"].attrs
    new = [n for n in names if n.endswith(("roll_rad", "template_force", "deflection_x_m"))]
    assert not gap_attr
    if strip == "all":
        assert version == "1.0" and new == []
    else:
        assert version == "1.1" and "roll_rad" not in " ".join(new)


def test_1_0_fixture_rewritten_as_1_0(tmp_path):
    """A 1.0 log goes through read + write as 1.0, with only 1.0 objects."""
    out = tmp_path / "fx.h5"
    write_log(read_log("tests/pins/fixture-v1.0.h5"), out)
    listing = {}
    for path in ("tests/pins/fixture-v1.0.h5", out):
        with h5py.File(path, "r") as f:
            names = []
            f.visit(names.append)
            listing[str(path)] = (f.attrs["format_version"], sorted(names))
    a, b = listing.values()
    assert a == b and b[0] == "1.0"


def test_plausibility_of_a_template_force(good, tmp_path):
    from needlefuse.data import plausibility_warnings

    force = np.zeros((700, 2))
    force[40:43] = [60.0, 10.0]  # |F| = 60.8 N
    force[50] = np.nan
    def add(f):
        f["trials/t1"].attrs["template_gap_m"] = 0.02
        f["trials/t1/ft/template_force"] = force
    p = mutate(good, tmp_path / "tplf.h5", add)
    warnings = plausibility_warnings(read_log(p))
    assert len(warnings) == 1
    assert warnings[0].startswith(f"{p}: /trials/t1/ft/template_force: 3 samples with |F| > 50 N")
    assert "max 60.8 N" in warnings[0]
    assert plausibility_warnings(read_log(good)) == []
