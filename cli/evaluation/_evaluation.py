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


def _run_log(log: ExperimentLog, models: Sequence[str]) -> list[tuple]:
    """Every variant on every trial of one log: rows of
    ``(tissue, trial name, variant, TrialErrors | None, seconds, n_samples)``."""
    variants = [get_variant(m) for m in models]
    rows = []
    for trial in log.trials.values():
        for v in variants:
            t0 = time.perf_counter()
            est = v.run(log.needle, trial)
            seconds = time.perf_counter() - t0
            rows.append((trial.tissue, trial.name, v.name, trial_errors(trial, est), seconds, len(trial.ft)))
    return rows


def evaluate_logs(
    logs: Iterable[ExperimentLog],
    models: Sequence[str],
    *,
    depths_mm: Sequence[float] = DEFAULT_TTEST_DEPTHS_MM,
    progress: Callable[[int, int], None] | None = None,
    jobs: int = 1,
) -> EvaluationReport:
    """Run every variant on every trial and pool the errors per tissue.

    Parameters
    ----------
    logs : ExperimentLog objects (already validated by ``read_log``).
    models : variant names, e.g. ``["model1", "model2", "model3"]``.
    depths_mm : t-test depths (Table II).
    progress : called as ``progress(done, total)`` as files complete.
    jobs : worker processes (files in parallel); results are identical to
        serial, since pooling happens here in file order.

    Examples
    --------
    >>> from needlefuse.data import InsertionProtocol, simulate_log
    >>> log = simulate_log("gelatin-160", n_trials=2, seed=1,
    ...                    protocol=InsertionProtocol(final_depth_m=0.04))
    >>> report = evaluate_logs([log], ["model2", "model3"])
    >>> [(r["model"], r["n_trials"]) for r in report.results]
    [('model2', 2), ('model3', 2)]
    """
    for m in models:
        get_variant(m)  # unknown names fail before any work
    logs = list(logs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs!r}")
    report = EvaluationReport(files=[str(lg.path) for lg in logs])
    per_file: list[list[tuple]] = [[] for _ in logs]
    if jobs == 1 or len(logs) == 1:
        for i, lg in enumerate(logs):
            per_file[i] = _run_log(lg, models)
            if progress is not None:
                progress(i + 1, len(logs))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(jobs, len(logs))) as pool:
            futures = {pool.submit(_run_log, lg, list(models)): i for i, lg in enumerate(logs)}
            for done, fut in enumerate(as_completed(futures), 1):
                per_file[futures[fut]] = fut.result()
                if progress is not None:
                    progress(done, len(logs))
    per: dict[tuple[str, str], list[TrialErrors]] = {}
    tissues: list[str] = []
    seconds = {m: 0.0 for m in models}
    samples = {m: 0 for m in models}
    for lg, rows in zip(logs, per_file):
        for tissue, trial_name, model, errs, sec, n in rows:
            if tissue not in tissues:
                tissues.append(tissue)
            seconds[model] += sec
            samples[model] += n
            if errs is None:
                if model == models[0]:
                    report.warnings.append(
                        f"{lg.path}: /trials/{trial_name}: no reference tip samples "
                        "within the force/torque time span (or no estimate); skipped"
                    )
            else:
                per.setdefault((tissue, model), []).append(errs)
    for tissue in tissues:
        for m in models:
            errors = per.get((tissue, m))
            if not errors:
                continue
            report.results.append({"tissue": tissue, "model": m, **_metrics(errors)})
            report.ttests.extend(_ttests(tissue, m, errors, depths_mm))
    for m in models:
        n = samples[m]
        report.timing[m] = {
            "us_per_sample": seconds[m] / n * 1e6 if n else None,
            "total_s": seconds[m],
            "n_samples": n,
        }
    return report
