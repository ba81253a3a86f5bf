import math

import pytest

from needlefuse.model import Needle


def test_tube_rigidity_is_e_times_annulus_second_moment():
    od, idm, e = 1.27e-3, 0.838e-3, 200e9
    i_area = math.pi / 64 * (od**4 - idm**4)  # hand formula for a hollow circle
    n = Needle.tube(0.19, od, idm, e, clamp_offset_m=0.05275)
    assert n.flexural_rigidity_nm2 == pytest.approx(e * i_area, rel=1e-12)
    assert n.flexural_rigidity_nm2 == pytest.approx(0.0207, abs=5e-5)
    assert n.clamp_offset_m == 0.05275


def test_solid_rod():
    n = Needle.tube(0.1, 1e-3, 0.0, 100e9)
    assert n.flexural_rigidity_nm2 == pytest.approx(100e9 * math.pi * 1e-12 / 64)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        (dict(length_m=0.0, clamp_offset_m=0.0, flexural_rigidity_nm2=1.0), "length_m"),
        (dict(length_m=-1.0, clamp_offset_m=0.0, flexural_rigidity_nm2=1.0), "length_m"),
        (dict(length_m=float("nan"), clamp_offset_m=0.0, flexural_rigidity_nm2=1.0), "length_m"),
        (dict(length_m=0.2, clamp_offset_m=-0.01, flexural_rigidity_nm2=1.0), "clamp_offset_m"),
        (dict(length_m=0.2, clamp_offset_m=0.0, flexural_rigidity_nm2=0.0), "flexural_rigidity"),
        (dict(length_m=0.2, clamp_offset_m=0.0, flexural_rigidity_nm2="x"), "flexural_rigidity"),
    ],
)
def test_invalid_needle_values_raise_clear_value_errors(kwargs, word):
    with pytest.raises(ValueError, match=word):
        Needle(**kwargs)


def test_invalid_tube():
    with pytest.raises(ValueError, match="inner_diameter_m"):
        Needle.tube(0.19, 1e-3, 1e-3, 200e9)
    with pytest.raises(ValueError, match="youngs_modulus_pa"):
        Needle.tube(0.19, 1e-3, 0.5e-3, -1.0)
