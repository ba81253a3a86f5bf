"""Regenerate the regression pins of every variant's results (run by hand, never by tests).

The pins freeze what needlefuse computed at a given commit, so that a
refactoring that should not change results is checked to 1e-9 relative.
They are *regression* pins, not correctness checks: correctness is tested
against independent references elsewhere.  Regenerate only when a change of
results is intended, and say so in the commit.

    python tests/pins/make_pins.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
STRIDE = 97  # every 97th sample: ~300 points per 26 s trial, drops and detections included


def fixture_log_path() -> Path:
    return HERE / "fixture-v1.0.h5"


def make_fixture() -> None:
    """A small committed format-1.0 log: one trial per tissue, to 70 mm."""
    from needlefuse.data import ExperimentLog, InsertionProtocol, simulate_log, write_log

    trials = {}
    needle = None
    for i, tissue in enumerate(("gelatin-160", "gelatin-194", "porcine-loin")):
        log = simulate_log(tissue, n_trials=1, seed=100 + i,
                           protocol=InsertionProtocol(final_depth_m=0.07))
        needle = log.needle
        tr = log.trials["t1"]
        import dataclasses
        trials[f"{tissue}-t1"] = dataclasses.replace(tr, name=f"{tissue}-t1")
    geom = log.needle_geometry
    write_log(ExperimentLog(needle=needle, trials=trials, needle_geometry=geom),
              fixture_log_path())


def compute(logs) -> dict[str, np.ndarray]:
    """Every variant on every trial of ``logs`` (ExperimentLog objects)."""
    from pins_api import run_variant, variant_names  # noqa: F401  (see pins_api.py)

    out: dict[str, np.ndarray] = {}
    for li, log in enumerate(logs):
        for name, trial in log.trials.items():
            for v in variant_names():
                est = run_variant(v, log.needle, trial)
                key = f"{li}/{name}/{v}"
                out[key + "/tip_m"] = est.tip_m[::STRIDE]
                out[key + "/tip_m_last"] = est.tip_m[-5:]
                out[key + "/params"] = est.params[::STRIDE]
                if est.tip_sigma_m is not None:
                    out[key + "/tip_sigma_m"] = est.tip_sigma_m[::STRIDE]
                if est.final_cov is not None:
                    out[key + "/final_cov"] = est.final_cov
    return out


def main() -> None:
    sys.path.insert(0, str(HERE))
    from needlefuse.data import read_log

    if not fixture_log_path().exists():
        make_fixture()
    fixture = compute([read_log(fixture_log_path())])
    np.savez_compressed(HERE / "pins-fixture.npz", **fixture)
    from pins_api import benchmark_logs_read

    bench = compute(benchmark_logs_read())
    np.savez_compressed(HERE / "pins-benchmark.npz", **bench)
    print(f"{len(fixture)} fixture arrays, {len(bench)} benchmark arrays")


if __name__ == "__main__":
    main()
