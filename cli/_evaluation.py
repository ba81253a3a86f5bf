"""Tip-path metrics (Table III) and t-tests (Table II), as evaluation.md defines them."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from needlefuse.data import ExperimentLog, Trial

from ._variants import TrialEstimate, get_variant

__all__ = [
    "DEFAULT_TTEST_DEPTHS_MM",
    "EvaluationReport",
    "TrialErrors",
    "evaluate_logs",
    "trial_errors",
]

DEFAULT_TTEST_DEPTHS_MM = (34.5, 69.0, 103.5, 138.0)


@dataclass(frozen=True, eq=False)
class TrialErrors:
    """One trial x variant, at the reference tip samples that count."""

    time_s: NDArray
    depth_m: NDArray
    measured_m: NDArray
    estimated_m: NDArray
    sigma_m: NDArray | None

    @property
    def error_m(self) -> NDArray:
        return self.estimated_m - self.measured_m


def _interp_valid(t: NDArray, t_series: NDArray, y: NDArray) -> NDArray:
    ok = np.isfinite(y)
    if not ok.any():
        return np.full(t.shape, np.nan)
    return np.interp(t, t_series[ok], y[ok])


def trial_errors(trial: Trial, estimate: TrialEstimate) -> TrialErrors | None:
    """Errors at the reference tip times within the ft time span (steps 2-4).

    The estimate at ``t_j`` is the linear interpolation in time of the
    estimate series over its valid (non-NaN) samples.  Returns None when the
    trial has no reference tip samples in range or no valid estimate.
    """
    ref = trial.reference.tip if trial.reference is not None else None
    if ref is None:
        return None
    ft_t = trial.ft.time_s
    keep = (ref.time_s >= ft_t[0]) & (ref.time_s <= ft_t[-1])
    if not keep.any() or not np.isfinite(estimate.tip_m).any():
        return None
    t = ref.time_s[keep]
    sigma = None
    if estimate.tip_sigma_m is not None:
        sigma = _interp_valid(t, ft_t, estimate.tip_sigma_m)
    return TrialErrors(
        time_s=t,
        depth_m=np.interp(t, ft_t, trial.ft.depth_m),
        measured_m=ref.deflection_m[keep],
        estimated_m=_interp_valid(t, ft_t, estimate.tip_m),
        sigma_m=sigma,
    )


def _at_depth(errs: TrialErrors, depth_m: float) -> tuple[float, float] | None:
    """Measured and estimated tip at ``depth_m`` (None if never reached).

    Interpolation uses the samples where the depth first reaches each value
    (a strictly increasing subsequence), so rests at constant depth and any
    retraction do not make the depth axis ambiguous.
    """
    d = errs.depth_m
    if d.size == 0:
        return None
    first = np.concatenate([[True], d[1:] > np.maximum.accumulate(d)[:-1]])
    d, meas, est = d[first], errs.measured_m[first], errs.estimated_m[first]
    if depth_m < d[0] or depth_m > d[-1]:
        return None
    return float(np.interp(depth_m, d, meas)), float(np.interp(depth_m, d, est))


@dataclass
class EvaluationReport:
    """What ``evaluate`` prints; :meth:`to_json` is the spec's JSON report."""

    results: list[dict] = field(default_factory=list)
    ttests: list[dict] = field(default_factory=list)
    timing: dict[str, dict] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "report": "needlefuse-evaluation",
            "version": 1,
            "files": self.files,
            "results": self.results,
            "ttests": self.ttests,
            "timing": self.timing,
            "warnings": self.warnings,
        }


def _metrics(errors: Sequence[TrialErrors]) -> dict:
    e = np.concatenate([x.error_m for x in errors]) * 1e3
    out = {
        "n_trials": len(errors),
        "n_samples": int(e.size),
        "mae_mm": float(np.mean(np.abs(e))),
        "rmse_mm": float(np.sqrt(np.mean(e**2))),
        "max_abs_mm": float(np.max(np.abs(e))),
    }
    if errors and errors[0].sigma_m is not None:
        s = np.concatenate([x.sigma_m for x in errors]) * 1e3
        out["coverage_1sigma"] = float(np.mean(np.abs(e) <= s))
    return out


def _ttests(tissue: str, model: str, errors: Sequence[TrialErrors], depths_mm) -> list[dict]:
    rows = []
    for d_mm in depths_mm:
        pairs = [p for p in (_at_depth(x, d_mm / 1e3) for x in errors) if p is not None]
        meas = np.array([p[0] for p in pairs])
        est = np.array([p[1] for p in pairs])
        p_value = None
        if len(pairs) >= 2:
            res = stats.ttest_ind(meas, est, equal_var=True)
            p_value = float(res.pvalue) if math.isfinite(res.pvalue) else None
        rows.append(
            {
                "tissue": tissue,
                "model": model,
                "depth_mm": float(d_mm),
                "n_trials": len(pairs),
                "p_value": p_value,
                "reject": bool(p_value is not None and p_value < 0.05),
                "measured_mean_mm": float(meas.mean() * 1e3) if pairs else None,
                "estimated_mean_mm": float(est.mean() * 1e3) if pairs else None,
            }
        )
    return rows


def evaluate_logs(
    logs: Iterable[ExperimentLog],
    models: Sequence[str],
    *,
    depths_mm: Sequence[float] = DEFAULT_TTEST_DEPTHS_MM,
    progress: Callable[[int, int], None] | None = None,
) -> EvaluationReport:
    """Run every variant on every trial and pool the errors per tissue.

    Parameters
    ----------
    logs : ExperimentLog objects (already validated by ``read_log``).
    models : variant names, e.g. ``["model1", "model2", "model3"]``.
    depths_mm : t-test depths (Table II).
    progress : called as ``progress(done, total)`` after each trial x variant.
    """
    variants = [get_variant(m) for m in models]
    logs = list(logs)
    report = EvaluationReport(files=[str(lg.path) for lg in logs])
    per: dict[tuple[str, str], list[TrialErrors]] = {}
    tissues: list[str] = []
    seconds = {v.name: 0.0 for v in variants}
    samples = {v.name: 0 for v in variants}
    total = sum(len(lg.trials) for lg in logs) * len(variants)
    done = 0
    for lg in logs:
        for trial in lg.trials.values():
            if trial.tissue not in tissues:
                tissues.append(trial.tissue)
            for v in variants:
                t0 = time.perf_counter()
                est = v.run(lg.needle, trial)
                seconds[v.name] += time.perf_counter() - t0
                samples[v.name] += len(trial.ft)
                errs = trial_errors(trial, est)
                if errs is None:
                    if v is variants[0]:
                        report.warnings.append(
                            f"{lg.path}: /trials/{trial.name}: no reference tip samples "
                            "within the force/torque time span (or no estimate); skipped"
                        )
                else:
                    per.setdefault((trial.tissue, v.name), []).append(errs)
                done += 1
                if progress is not None:
                    progress(done, total)
    for tissue in tissues:
        for v in variants:
            errors = per.get((tissue, v.name))
            if not errors:
                continue
            report.results.append({"tissue": tissue, "model": v.name, **_metrics(errors)})
            report.ttests.extend(_ttests(tissue, v.name, errors, depths_mm))
    for v in variants:
        n = samples[v.name]
        report.timing[v.name] = {
            "us_per_sample": seconds[v.name] / n * 1e6 if n else None,
            "total_s": seconds[v.name],
            "n_samples": n,
        }
    return report
