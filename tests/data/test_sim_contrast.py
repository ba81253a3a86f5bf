"""The second preset family, unlike the paper (CONTRAST_TISSUES; issue 14)."""

from __future__ import annotations

import numpy as np
import pytest

from needlefuse.data import (
    CONTRAST_TISSUES,
    TISSUES,
    InsertionProtocol,
    SensorModel,
    paper_needle,
    simulate_benchmark,
    simulate_log,
    simulate_trial,
)
from needlefuse.data._sim_tissue import resolve_tissue, tissue_seed_index
from needlefuse.model import ParameterError

TINY = InsertionProtocol(final_depth_m=0.03, rest_before_s=0.1, rest_after_s=0.1)


def test_the_contrast_family_is_named_and_kept_out_of_the_benchmark():
    assert list(CONTRAST_TISSUES) == ["stiff-phantom", "layered-phantom"]
    assert not set(CONTRAST_TISSUES) & set(TISSUES)
    assert list(TISSUES) == ["gelatin-160", "gelatin-194", "porcine-loin"]
    assert list(simulate_benchmark(n_trials=1, protocol=TINY)) == list(TISSUES)
    for name, preset in CONTRAST_TISSUES.items():
        assert resolve_tissue(name) is preset and preset.name == name
    with pytest.raises(ParameterError, match="layered-phantom"):
        resolve_tissue("jelly")


def test_seeding_keeps_the_benchmark_draws_and_separates_the_contrast_family():
    # simulate_log's documented seeding, rebuilt by hand: trial i uses child i of
    # SeedSequence([seed, index]); index 0-2 for TISSUES, 100 + position otherwise
    assert [tissue_seed_index(n) for n in TISSUES] == [0, 1, 2]
    assert [tissue_seed_index(n) for n in CONTRAST_TISSUES] == [100, 101]
    for name, index in (("gelatin-194", 1), ("layered-phantom", 101)):
        log = simulate_log(name, n_trials=1, seed=5, protocol=TINY)
        child = np.random.SeedSequence([5, index]).spawn(1)[0]
        by_hand = simulate_trial(resolve_tissue(name), rng=np.random.default_rng(child), name="t1",
                                 protocol=TINY)
        np.testing.assert_array_equal(log.trials["t1"].ft.wrench, by_hand.ft.wrench)


def test_stiff_phantom_has_a_real_bevel_tip_force():
    # F_bevel = c_bevel E(b): 4e-6 m^2 x 120 kPa = 0.48 N (the paper: F_t below ~0.5 N)
    _, truth = simulate_trial("stiff-phantom", rng=np.random.default_rng(3), name="x",
                              protocol=InsertionProtocol(final_depth_m=0.06),
                              sensors=SensorModel.noiseless(), return_truth=True)
    b = truth.grid_depth_m[-1]
    e_tip = float(truth.tissue.youngs_modulus_pa(b))
    assert 0.8 * 120e3 < e_tip < 1.2 * 120e3
    assert truth.grid_bevel_force_n[-1] == pytest.approx(truth.tissue.bevel_force_per_pa * e_tip)
    assert 0.3 < truth.grid_bevel_force_n[-1] < 0.7


def test_layered_phantom_alternates_soft_and_stiff_slabs():
    tissue = CONTRAST_TISSUES["layered-phantom"].realize(np.random.default_rng(4))
    # the middle of each slab, from the realised boundaries
    edges = (0.0, *tissue.boundaries_m, tissue.boundaries_m[-1] + 0.03)
    mids = [0.5 * (a + b) for a, b in zip(edges[:-1], edges[1:])]
    e = tissue.youngs_modulus_pa(mids)
    nominal = [layer.youngs_modulus_pa for layer in CONTRAST_TISSUES["layered-phantom"].layers]
    np.testing.assert_allclose(e, nominal, rtol=0.3)
    assert e[1] > 3 * e[0] and e[1] > 3 * e[2] and e[3] > 3 * e[2]


@pytest.mark.parametrize("tissue", list(CONTRAST_TISSUES))
def test_without_noise_model3_loses_to_model2_in_the_contrast_family(tissue):
    """The point of the family: a tip force / layering breaks Model 3's assumptions.

    Noise-free truth, model errors at the final depth against the simulator's
    own tip (no evaluation code involved).
    """
    from needlefuse.model import ClosedFormEstimator

    trial, truth = simulate_trial(tissue, rng=np.random.default_rng(7), name="t1",
                                  sensors=SensorModel.noiseless(include_us=False, include_reference=False),
                                  return_truth=True)
    needle = paper_needle()
    b, tip = truth.depth_m[-1], truth.tip_deflection_m[-1]
    err = {}
    for k in ("model2", "model3"):
        est = ClosedFormEstimator(needle, k).estimate([b], [truth.base_force_n[-1]],
                                                      [truth.base_moment_nm[-1]])
        err[k] = abs(float(est.tip_m[0]) - tip)
    assert err["model3"] > 1.5 * err["model2"]
    assert 5e-3 < tip < 15e-3
