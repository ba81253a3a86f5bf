"""Is the reported 1-sigma honest in worlds other than the defaults'? (docs/fusion.md)

Usage (from the repository root; about 80 s on this 2-core machine)::

    python benchmarks/honesty.py            # markdown table on stdout
    python benchmarks/honesty.py --trials 2 # quicker, noisier

Perturbs the simulator's physics (``TissuePreset``), sensors (``SensorModel``)
and protocol (``InsertionProtocol``) one setting at a time, simulates
``--trials`` insertions per benchmark tissue (seed 4242, not the benchmark's)
with a noise-free camera, so that the reference is the simulation's truth
and coverage measures the estimator, not the camera, and reports per tissue
``model3``'s MAE and ``kf`` / ``kf-us``'s MAE and 1-sigma coverage (honest:
about 0.68).  The last two rows are the contrast family (``CONTRAST_TISSUES``).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable, Sequence

import numpy as np

SEED = 4242
MODELS = ("model3", "kf", "kf-us")


def _stiffer(preset, factor: float):
    layers = tuple(dataclasses.replace(layer, youngs_modulus_pa=layer.youngs_modulus_pa * factor)
                   for layer in preset.layers)
    return dataclasses.replace(preset, layers=layers)


def settings() -> list[tuple[str, Callable, dict, dict]]:
    """(label, tissue transform, SensorModel overrides, InsertionProtocol overrides)."""
    from needlefuse.data import SensorModel

    base = SensorModel()
    same = lambda p: p  # noqa: E731
    return [
        ("base (version 3 defaults)", same, {}, {}),
        ("tissue stiffness +50 %", lambda p: _stiffer(p, 1.5), {}, {}),
        ("tissue stiffness −50 %", lambda p: _stiffer(p, 0.5), {}, {}),
        ("bevel tip force +50 %", lambda p: dataclasses.replace(
            p, bevel_force_per_pa=p.bevel_force_per_pa * 1.5), {}, {}),
        ("bevel tip force −50 %", lambda p: dataclasses.replace(
            p, bevel_force_per_pa=p.bevel_force_per_pa * 0.5), {}, {}),
        ("bevel cut angle +50 %", lambda p: dataclasses.replace(
            p, bevel_cut_angle_rad=p.bevel_cut_angle_rad * 1.5), {}, {}),
        ("soft foundation, short closure (k = 0.3 E, 20 mm)", lambda p: dataclasses.replace(
            p, stiffness_ratio=0.3, closure_length_m=0.02), {}, {}),
        ("F/T noise ×3", same, {"ft_noise_force_n": 3 * base.ft_noise_force_n,
                                 "ft_noise_moment_nm": 3 * base.ft_noise_moment_nm}, {}),
        ("F/T drift ×3", same, {"ft_drift_force_n": 3 * base.ft_drift_force_n,
                                 "ft_drift_moment_nm": 3 * base.ft_drift_moment_nm}, {}),
        ("US noise 0.4 mm", same, {"us_sigma_m": 0.4e-3}, {}),
        ("US at 2 Hz", same, {"us_rate_hz": 2.0}, {}),
        ("US outliers 10 %", same, {"us_outlier_fraction": 0.10}, {}),
        ("speed ×2 (10 mm/s)", same, {}, {"speed_m_per_s": 0.010}),
        ("speed ÷2", same, {}, {"speed_m_per_s": 0.0025}),
        ("rests 4 s before and after", same, {}, {"rest_before_s": 4.0, "rest_after_s": 4.0}),
        ("final depth 80 mm", same, {}, {"final_depth_m": 0.080}),
        ("F/T noise ×3 + drift ×3 + US 0.4 mm", same, {
            "ft_noise_force_n": 3 * base.ft_noise_force_n, "ft_noise_moment_nm": 3 * base.ft_noise_moment_nm,
            "ft_drift_force_n": 3 * base.ft_drift_force_n, "ft_drift_moment_nm": 3 * base.ft_drift_moment_nm,
            "us_sigma_m": 0.4e-3}, {}),
    ]


def _log(preset, n_trials: int, index: int, sensors, protocol):
    from needlefuse.data import ExperimentLog, paper_needle, simulate_trial

    children = np.random.SeedSequence([SEED, index]).spawn(n_trials)
    trials = {f"t{i + 1}": simulate_trial(preset, rng=np.random.default_rng(c), name=f"t{i + 1}",
                                           sensors=sensors, protocol=protocol)
              for i, c in enumerate(children)}
    return ExperimentLog(needle=paper_needle(), trials=trials)


def study(n_trials: int = 3) -> list[tuple[str, dict[str, dict[str, dict]]]]:
    """Rows ``(label, {tissue: {model: report row}})``."""
    from needlefuse.cli.evaluation import evaluate_logs
    from needlefuse.data import CONTRAST_TISSUES, TISSUES, InsertionProtocol, SensorModel

    out = []
    exact = {"camera_sigma_m": 0.0}
    for label, tissue_fn, sens, proto in settings():
        sensors = SensorModel(**exact, **sens)
        protocol = InsertionProtocol(**proto)
        logs = [_log(tissue_fn(p), n_trials, i, sensors, protocol) for i, p in enumerate(TISSUES.values())]
        out.append((label, _rows(evaluate_logs(logs, list(MODELS)))))
        print(f"  {label}", file=sys.stderr, flush=True)
    logs = [_log(p, n_trials, 100 + i, SensorModel(**exact), InsertionProtocol())
            for i, p in enumerate(CONTRAST_TISSUES.values())]
    out.append(("contrast family: stiff-phantom / layered-phantom", _rows(evaluate_logs(logs, list(MODELS)))))
    return out


def _rows(report) -> dict[str, dict[str, dict]]:
    rows: dict[str, dict[str, dict]] = {}
    for r in report.results:
        rows.setdefault(r["tissue"], {})[r["model"]] = r
    return rows


def render(rows: Sequence[tuple[str, dict]]) -> str:
    def cell(per: dict, model: str, key: str, fmt: str) -> str:
        return " / ".join(format(per[t][model][key], fmt) for t in per)

    lines = ["| setting | model3 MAE | `kf` MAE | `kf` cov | `kf-us` MAE | `kf-us` cov |",
             "|---|---|---|---|---|---|"]
    for label, per in rows:
        lines.append(f"| {label} | {cell(per, 'model3', 'mae_mm', '.2f')} "
                     f"| {cell(per, 'kf', 'mae_mm', '.2f')} | {cell(per, 'kf', 'coverage_1sigma', '.2f')} "
                     f"| {cell(per, 'kf-us', 'mae_mm', '.3f')} "
                     f"| {cell(per, 'kf-us', 'coverage_1sigma', '.2f')} |")
    kf = [per[t]["kf"]["coverage_1sigma"] for _, per in rows for t in per]
    kfus = [per[t]["kf-us"]["coverage_1sigma"] for _, per in rows for t in per]
    lines += ["", f"`kf` coverage {min(kf):.2f}-{max(kf):.2f}; "
              f"`kf-us` coverage {min(kfus):.2f}-{max(kfus):.2f}."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="insertions per tissue and setting")
    args = ap.parse_args(argv)
    sys.stdout.write(render(study(args.trials)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
