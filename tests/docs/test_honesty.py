"""benchmarks/honesty.py (the 1-sigma study of docs/fusion.md): its settings are
valid simulator inputs and its table says what it measured."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _module():
    spec = importlib.util.spec_from_file_location("honesty", ROOT / "benchmarks" / "honesty.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


hon = _module()


def test_every_setting_builds_valid_simulator_inputs_and_changes_something():
    from needlefuse.data import TISSUES, InsertionProtocol, SensorModel

    labels = set()
    for label, tissue_fn, sens, proto in hon.settings():
        assert label not in labels
        labels.add(label)
        SensorModel(**sens)            # raises on an unknown field or a bad value
        InsertionProtocol(**proto)
        changed = bool(sens or proto)
        for preset in TISSUES.values():
            changed |= tissue_fn(preset) != preset
        assert changed or label.startswith("base"), label


def test_stiffer_scales_every_layer():
    from needlefuse.data import TISSUES

    por = TISSUES["porcine-loin"]
    out = hon._stiffer(por, 1.5)
    assert [la.youngs_modulus_pa for la in out.layers] == [1.5 * la.youngs_modulus_pa for la in por.layers]


def test_render_by_hand():
    rows = [("base", {"g1": {"model3": {"mae_mm": 0.25, "coverage_1sigma": None},
                             "kf": {"mae_mm": 0.2, "coverage_1sigma": 0.99},
                             "kf-us": {"mae_mm": 0.0781, "coverage_1sigma": 0.7}},
                      "g2": {"model3": {"mae_mm": 0.3, "coverage_1sigma": None},
                             "kf": {"mae_mm": 0.21, "coverage_1sigma": 0.81},
                             "kf-us": {"mae_mm": 0.09, "coverage_1sigma": 0.61}}})]
    text = hon.render(rows)
    assert "| base | 0.25 / 0.30 | 0.20 / 0.21 | 0.99 / 0.81 | 0.078 / 0.090 | 0.70 / 0.61 |" in text
    assert "`kf` coverage 0.81-0.99; `kf-us` coverage 0.61-0.70." in text
