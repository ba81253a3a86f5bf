"""Load density on and off the inserted part (issue 24, gap 6).

Mutation testing found that ``PolynomialLoad.density`` could return 1 instead
of 0 on the part of the needle outside the tissue unnoticed: the existing test
sampled only the loaded part.  The expected values are the paper's eq. 1,
``q_d(z) = sum_i q_i (<z - a> / b)**i`` with ``a = L - b``, by hand.
"""

import numpy as np
import pytest

from needlefuse.model import LoadComponent, LoadModel, Needle, PointLoad, PolynomialLoad, point_load_response

NEEDLE = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
L = NEEDLE.length_m


def test_density_is_zero_outside_the_tissue_and_eq1_inside():
    b = 0.08  # inserted length; the tissue starts at a = L - b = 0.11 m
    a = L - b
    q0, q1, q2 = 3.0, -5.0, 7.0
    model = LoadModel.polynomial(2)
    z_out = np.array([0.0, 0.03, 0.1, a - 1e-6])  # clamp side of the entry point
    z_in = np.array([a + 0.02, a + 0.05, L])  # <z - a> / b = 0.25, 0.625, 1
    got = model.load_density([q0, q1, q2], NEEDLE, b, np.concatenate([z_out, z_in]))
    r = (z_in - a) / b
    expected_in = q0 + q1 * r + q2 * r**2  # eq. 1 by hand
    np.testing.assert_array_equal(got[: z_out.size], 0.0)
    np.testing.assert_allclose(got[z_out.size:], expected_in, rtol=1e-12)
    # r = 0.25 -> 3 - 1.25 + 0.4375; at the tip (r = 1) the sum of the magnitudes
    assert got[z_out.size] == pytest.approx(2.1875, rel=1e-12)
    assert got[-1] == pytest.approx(q0 + q1 + q2, rel=1e-12)


@pytest.mark.parametrize("power", [0, 1, 3])
def test_each_component_is_zero_off_the_tissue_per_depth(power):
    """One unit component, several depths at once (broadcast): 0 before the
    entry point, ``(<z - a>/b)**i`` after it; a needle not inserted carries none."""
    comp = PolynomialLoad(power)
    depths = np.array([0.0, 0.05, 0.15])
    z = np.array([0.02, 0.1, 0.17, L])
    got = comp.density(L, depths[:, None], z[None, :])
    for row, b in zip(got, depths):
        a = L - b
        expected = [((zz - a) / b) ** power if b > 0 and zz > a else 0.0 for zz in z]
        np.testing.assert_allclose(row, expected, rtol=1e-12, atol=0.0)
    # a point load has no density anywhere
    assert not PointLoad("tip").density(L, depths[:, None], z[None, :]).any()


# -- survivors of the seeded sample (docs/testing.md) ---------------------------------------


class _PointAt(LoadComponent):
    """A user's component: a point load at a fixed position, only response and base
    written (the base class supplies density and tip_response)."""

    name, unit = "at_n", "N"

    def __init__(self, position_m):
        self.position_m = position_m

    def response(self, quantity, length_m, depth_m, z_m):
        p = np.broadcast_to(self.position_m, np.broadcast_shapes(np.shape(depth_m), np.shape(z_m)))
        return point_load_response(quantity, p, z_m)

    def base(self, length_m, depth_m):
        p = np.full(np.shape(depth_m), self.position_m)
        return np.ones_like(p), -p


def test_a_custom_component_gets_its_tip_response_from_the_base_class():
    """LoadComponent.tip_response defaults to the deflection at z = L: for a point
    load P at p, P p^2 (3L - p) / (6 EI) (textbook cantilever)."""
    pos = 0.12
    model = LoadModel((_PointAt(pos), PolynomialLoad(0)))
    g = model.tip_map(NEEDLE, np.array([0.05, 0.1]))
    ei = NEEDLE.flexural_rigidity_nm2
    np.testing.assert_allclose(g[:, 0], pos**2 * (3 * L - pos) / (6 * ei), rtol=1e-12)
    assert not model.load_density([1.0, 0.0], NEEDLE, 0.1, [0.05, 0.15]).any()  # no density


def test_parameter_names_units_and_description_of_the_paper_models():
    """The names say the units (the log/CSV columns use them); describe() names the loads."""
    m1 = LoadModel((PointLoad("centroid"), PointLoad("tip")))
    assert m1.parameter_names == ("centroid_n", "tip_n")
    assert m1.parameter_units == ("N", "N")
    assert m1.describe() == "point load at centroid + tip load"
    m = LoadModel.polynomial(3, tip_load=True)
    assert m.parameter_names == ("q0_n_per_m", "q1_n_per_m", "q2_n_per_m", "q3_n_per_m", "tip_n")
    assert m.parameter_units == ("N/m",) * 4 + ("N",)
    assert m.describe() == "uniform + triangular + parabolic + order-3 + tip load"


# -- the survivors of the fresh sample (seed 2412, after the merge; docs/testing.md) ------------


def test_an_unknown_quantity_is_refused_not_none():
    """point_load_response with a quantity it does not know raises (it returned None unnoticed)."""
    with pytest.raises(ValueError, match="unknown quantity 'curvature'"):
        point_load_response("curvature", np.array([0.1]), np.array([0.05]))  # type: ignore[arg-type]


@pytest.mark.parametrize("power", [1.5, -1, -2.0])
def test_a_polynomial_power_must_be_a_whole_number_at_least_0(power):
    with pytest.raises(ValueError, match="integer >= 0"):
        PolynomialLoad(power=power)


def test_a_load_model_holds_its_components_as_a_tuple():
    """Given a list, the (frozen) model keeps an immutable tuple: a later change to the list
    cannot change the model, and the model stays hashable."""
    comps = [PolynomialLoad(power=0), PolynomialLoad(power=1)]
    model = LoadModel(components=comps)
    comps.append(PolynomialLoad(power=2))
    assert isinstance(model.components, tuple) and len(model.components) == 2
    assert hash(model) == hash(LoadModel(components=tuple(comps[:2])))


class _Lenient(_PointAt):
    """A user's component that answers every quantity (here: the deflection's formula)."""

    def response(self, quantity, length_m, depth_m, z_m):
        return super().response("deflection", length_m, depth_m, z_m)


def test_the_model_refuses_an_unknown_quantity_whatever_its_components_do():
    """(Seed 4242.) LoadModel.field_map checks the quantity itself: a user's component need not."""
    model = LoadModel((_Lenient(0.1),))
    assert model.field_map("deflection", NEEDLE, np.array([0.1]), np.array([0.15])).shape == (1, 1, 1)
    with pytest.raises(ValueError, match="unknown quantity 'curvature'"):
        model.field_map("curvature", NEEDLE, np.array([0.1]), np.array([0.15]))  # type: ignore[arg-type]
