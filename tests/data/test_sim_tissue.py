"""Tests of the simulated tissue presets and realisations (needlefuse.data._sim_tissue).

Every expected value comes from an independent source: textbook beam
formulas, an independent BVP solve, a direct quadrature of the spring loads,
or the log format's conventions -- never from numbers printed by the code.
"""

from __future__ import annotations

import numpy as np
import pytest

from needlefuse.data._sim_beam import paper_needle
from needlefuse.data._sim_insertion import simulate_log, simulate_trial
from needlefuse.data._sim_tissue import TISSUES, TissuePreset, resolve_tissue
from needlefuse.model import ParameterError


def _rng(i: int = 0) -> np.random.Generator:
    return np.random.default_rng(1000 + i)


def test_tissue_names_and_unknown_tissue():
    assert list(TISSUES) == ["gelatin-160", "gelatin-194", "porcine-loin"]
    with pytest.raises(ValueError, match="gelatin-160.*gelatin-194.*porcine-loin"):
        simulate_log("liver")
    with pytest.raises(ValueError, match="known tissues"):
        simulate_trial("agar", rng=_rng(), name="t1")
    assert TISSUES["gelatin-160"].pre_insertion_m == pytest.approx(0.010)
    assert TISSUES["porcine-loin"].pre_insertion_m == pytest.approx(0.015)


def test_porcine_is_layered_and_gelatin_homogeneous():
    rng = _rng(11)
    por = TISSUES["porcine-loin"].realize(rng)
    s = np.linspace(0, 0.14, 1401)
    e = por.youngs_modulus_pa(s)
    assert len(por.boundaries_m) >= 3
    first = por.boundaries_m[0]
    gel_layer = e[s < first - 2e-3]
    deep = e[s > por.boundaries_m[2] + 2e-3]
    assert abs(gel_layer.mean() - 40e3) < 0.15 * 40e3
    assert np.std(gel_layer) / gel_layer.mean() < 0.08
    assert np.std(deep) / deep.mean() > 0.08           # muscle is inhomogeneous
    # a stiffness jump at the fascia interface
    near = e[(s > first - 1e-3) & (s < first + 4e-3)]
    assert near.max() > 1.5 * gel_layer.mean()
    # layer depths differ between trial locations
    other = TISSUES["porcine-loin"].realize(_rng(12))
    assert other.boundaries_m[0] != pytest.approx(por.boundaries_m[0], abs=1e-4)
    for name, e0 in (("gelatin-160", 45e3), ("gelatin-194", 60e3)):
        gel = TISSUES[name].realize(rng).youngs_modulus_pa(s)
        assert abs(gel.mean() - e0) < 0.1 * e0
        assert 0.002 < np.std(gel) / gel.mean() < 0.1
    # spring stiffness from the modulus: Vesic (1961) for a beam on an elastic solid,
    # k = 0.65 (E_s B^4 / EI)^(1/12) E_s / (1 - nu^2), for the 18G needle in gelatin (nu 0.45-0.5)
    needle = paper_needle()
    ratio = 0.65 * (45e3 * 1.27e-3**4 / needle.flexural_rigidity_nm2) ** (1 / 12)
    lo, hi = ratio / (1 - 0.45**2), ratio / (1 - 0.5**2)
    assert 0.29 < lo < hi < 0.33
    # version 3 uses k = 2 E, the stiff end of the 1.5-3 E quoted for Winkler
    # springs (docs/simulator.md): between Vesic's value and that bound
    for name in TISSUES:
        assert 0.9 * lo <= TISSUES[name].stiffness_ratio <= 3.0


def test_unknown_tissue_is_a_parameter_error_listing_the_names():
    for call in (lambda: resolve_tissue("liver"), lambda: resolve_tissue(None),
                 lambda: simulate_log("liver"), lambda: simulate_trial("agar", rng=_rng(), name="t1")):
        with pytest.raises(ParameterError, match="unknown tissue .*gelatin-160, gelatin-194, porcine-loin"):
            call()
    assert resolve_tissue("porcine-loin") is TISSUES["porcine-loin"]
    assert resolve_tissue(TISSUES["gelatin-194"]) is TISSUES["gelatin-194"]


def test_a_preset_without_layers_is_a_parameter_error():
    with pytest.raises(ParameterError, match="layers"):
        TissuePreset(name="empty", layers=())
