"""Tip-path metrics (Table III) and t-tests (Table II), as evaluation.md defines them.

Format 1.1: the ``y`` figures are those of the world ``y`` plane (every
variant de-rotates); rows whose trials all have x references gain
``mae_x_mm`` and ``mae_3d_mm`` (mean Euclidean tip error); every row has a
``status``: ``"ok"``, or ``"unidentifiable"`` with null metrics and a
``reason`` when the variant could not estimate a trial of that tissue.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from needlefuse.data import ExperimentLog, Trial, read_log
from needlefuse.fusion import FilterConfig
from needlefuse.model import ParameterError, TrialEstimate, UnidentifiableError

from ._variants import Variant, get_variant, prediction_nis

__all__ = [
    "DEFAULT_TTEST_DEPTHS_MM",
    "EvaluationReport",
    "TrialErrors",
    "evaluate_logs",
    "first_reach",
    "reference_tip_mask",
    "result_row",
    "trial_errors",
]

#: A log to evaluate: an in-memory log, or the path of one (read where it is evaluated).
LogSource = ExperimentLog | str | os.PathLike

DEFAULT_TTEST_DEPTHS_MM = (34.5, 69.0, 103.5, 138.0)


@dataclass(frozen=True, eq=False)
class TrialErrors:
    """One trial x variant, at the reference tip samples that count.

    Attributes
    ----------
    time_s, depth_m : ndarray
        Time and inserted length at each reference tip sample.
    measured_m, estimated_m : ndarray
        Measured and estimated tip deflection there.
    sigma_m : ndarray or None
        The estimate's 1-sigma (variants that report one).
    measured_x_m, estimated_x_m : ndarray or None
        The same in the world ``x`` plane, when the reference has
        ``deflection_x_m`` and the estimate ``tip_x_m``.
    nis : ndarray or None
        Normalised innovation squared of each ultrasound detection the
        filter compared with its prediction (``kf*`` variants on trials with
        detections): about 1 on average when its noises are right.
    """

    time_s: NDArray
    depth_m: NDArray
    measured_m: NDArray
    estimated_m: NDArray
    sigma_m: NDArray | None
    measured_x_m: NDArray | None = None
    estimated_x_m: NDArray | None = None
    nis: NDArray | None = None

    @property
    def error_m(self) -> NDArray:
        """Estimated minus measured tip deflection."""
        return self.estimated_m - self.measured_m

    @property
    def has_x(self) -> bool:
        """Whether x-plane errors are available."""
        return self.measured_x_m is not None and self.estimated_x_m is not None

    @property
    def error_x_m(self) -> NDArray | None:
        """Estimated minus measured x tip deflection (None without x)."""
        if self.measured_x_m is None or self.estimated_x_m is None:
            return None
        return self.estimated_x_m - self.measured_x_m


def first_reach(depth: NDArray) -> NDArray:
    """Mask of the samples where the depth first exceeds all earlier depths.

    The kept subsequence is strictly increasing, so rests at constant depth
    and retractions do not make the depth axis ambiguous.

    Examples
    --------
    >>> first_reach(np.array([0.0, 1.0, 1.0, 0.5, 2.0]))
    array([ True,  True, False, False,  True])
    """
    depth = np.asarray(depth)
    if depth.size == 0:
        return np.zeros(0, dtype=bool)
    return np.concatenate([[True], depth[1:] > np.maximum.accumulate(depth)[:-1]])


def reference_tip_mask(trial: Trial) -> NDArray | None:
    """Mask of the reference tip samples within the force/torque time span (None: no reference tip)."""
    ref = trial.reference.tip if trial.reference is not None else None
    if ref is None:
        return None
    ft_t = trial.ft.time_s
    return (ref.time_s >= ft_t[0]) & (ref.time_s <= ft_t[-1])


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
    keep = reference_tip_mask(trial)
    if keep is None or not keep.any() or not np.isfinite(estimate.tip_m).any():
        return None
    assert trial.reference is not None and trial.reference.tip is not None
    ref = trial.reference.tip
    ft_t = trial.ft.time_s
    t = ref.time_s[keep]
    sigma = None
    if estimate.tip_sigma_m is not None:
        sigma = _interp_valid(t, ft_t, estimate.tip_sigma_m)
    meas_x = est_x = None
    if ref.deflection_x_m is not None and estimate.tip_x_m is not None:
        meas_x = ref.deflection_x_m[keep]
        est_x = _interp_valid(t, ft_t, estimate.tip_x_m)
    return TrialErrors(
        time_s=t,
        depth_m=np.interp(t, ft_t, trial.ft.depth_m),
        measured_m=ref.deflection_m[keep],
        estimated_m=_interp_valid(t, ft_t, estimate.tip_m),
        sigma_m=sigma,
        measured_x_m=meas_x,
        estimated_x_m=est_x,
        nis=_detection_nis(estimate),
    )


def _detection_nis(estimate: TrialEstimate) -> NDArray | None:
    """The NIS of the detections the filter compared with its prediction (None: none)."""
    nis = estimate.us_nis
    if nis is None:
        return None
    nis = nis[np.isfinite(nis)]
    return nis if nis.size else None


def _at_depth(errs: TrialErrors, depth_m: float) -> tuple[float, float] | None:
    """Measured and estimated tip at ``depth_m`` (None if never reached).

    Interpolation uses the samples where the depth first reaches each value
    (a strictly increasing subsequence), so rests at constant depth and any
    retraction do not make the depth axis ambiguous.
    """
    d = errs.depth_m
    if d.size == 0:
        return None
    first = first_reach(d)
    d, meas, est = d[first], errs.measured_m[first], errs.estimated_m[first]
    if depth_m < d[0] or depth_m > d[-1]:
        return None
    return float(np.interp(depth_m, d, meas)), float(np.interp(depth_m, d, est))


@dataclass
class EvaluationReport:
    """What ``evaluate`` prints; :meth:`to_json` is the spec's JSON report.

    Attributes
    ----------
    results : list of dict
        Table III rows, one per tissue x variant.
    ttests : list of dict
        Table II rows, one per tissue x variant x depth.
    timing : dict
        Per variant: ``us_per_sample``, ``total_s``, ``n_samples``.
    files : list of str
        The evaluated logs, in input order.
    warnings : list of str
        One line per problem: a skipped trial (naming file and trial), an
        ultrasound variant on a log without ultrasound, a t-test depth no trial
        reaches, a tissue with too few trials for a t-test.
    provenance : dict
        ``needlefuse_version``; ``files``, one ``{"path", "sha256"}`` per input
        (``sha256`` is None for an in-memory log without a file); for the
        built-in benchmark the command adds ``benchmark`` (simulator version,
        seed).
    """

    results: list[dict[str, Any]] = field(default_factory=list)
    ttests: list[dict[str, Any]] = field(default_factory=list)
    timing: dict[str, dict[str, Any]] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_json(self, *, timing: bool = True) -> dict[str, Any]:
        """The JSON report (``report: needlefuse-evaluation``, version 1; docs/evaluation.md).

        ``timing=False`` leaves out the timing block, the only part that
        changes from run to run: the report is then byte-stable.
        """
        doc: dict[str, Any] = {
            "report": "needlefuse-evaluation",
            "version": 1,
            "provenance": self.provenance,
            "files": self.files,
            "results": self.results,
            "ttests": self.ttests,
        }
        if timing:
            doc["timing"] = self.timing
        doc["warnings"] = self.warnings
        return doc


def _metrics(errors: Sequence[TrialErrors]) -> dict[str, Any]:
    e = np.concatenate([x.error_m for x in errors]) * 1e3
    out = {
        "n_trials": len(errors),
        "n_samples": int(e.size),
        "mae_mm": float(np.mean(np.abs(e))),
        "rmse_mm": float(np.sqrt(np.mean(e**2))),
        "max_abs_mm": float(np.max(np.abs(e))),
    }
    if errors and errors[0].sigma_m is not None:
        s = np.concatenate([x.sigma_m for x in errors if x.sigma_m is not None]) * 1e3
        out["coverage_1sigma"] = float(np.mean(np.abs(e) <= s))
    if errors and all(x.has_x for x in errors):
        ex = np.concatenate([x.error_x_m for x in errors]) * 1e3
        out["mae_x_mm"] = float(np.mean(np.abs(ex)))
        out["mae_3d_mm"] = float(np.mean(np.hypot(ex, e)))
    nis = [x.nis for x in errors if x.nis is not None]
    if nis:
        # the consistency figure: detections pooled like the errors
        pooled = np.concatenate(nis)
        out["nis_mean"] = float(np.mean(pooled))
        out["n_detections"] = int(pooled.size)
    return out


#: The metric keys of an ``ok`` row that an ``unidentifiable`` row carries as null.
_METRIC_KEYS = ("n_samples", "mae_mm", "rmse_mm", "max_abs_mm")


def result_row(
    tissue: str,
    model: str,
    errors: Sequence[TrialErrors] = (),
    *,
    unidentifiable: str = "",
    n_trials: int | None = None,
    reports_uncertainty: bool = False,
    has_x: bool = False,
) -> dict[str, Any]:
    """One Table III row: the pooled metrics and ``status: "ok"``, or, when
    ``unidentifiable`` gives a reason, ``status: "unidentifiable"``, null
    metrics and that one-line ``reason``."""
    row: dict[str, Any] = {"tissue": tissue, "model": model}
    if unidentifiable:
        row["n_trials"] = n_trials if n_trials is not None else len(errors)
        row.update({k: None for k in _METRIC_KEYS})
        if reports_uncertainty:
            row["coverage_1sigma"] = None
        if has_x:
            row["mae_x_mm"] = None
            row["mae_3d_mm"] = None
        row["status"] = "unidentifiable"
        row["reason"] = " ".join(unidentifiable.split())
        return row
    row.update(_metrics(errors))
    row["status"] = "ok"
    return row


def _ttests(
    tissue: str, model: str, errors: Sequence[TrialErrors], depths_mm: Sequence[float]
) -> list[dict[str, Any]]:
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


@dataclass(frozen=True)
class _Row:
    """One trial x variant as a worker returns it (picklable)."""

    tissue: str
    trial: str
    model: str
    errors: TrialErrors | None
    seconds: float
    n_samples: int
    reason: str  # why there are no errors ("" when there are)
    note: str  # what the safeguards did
    unidentifiable: str = ""  # the variant's reason, when it could not estimate the trial
    x_missing: bool = False  # the trial has x references but the variant gave no x estimate
    has_x_ref: bool = False  # the trial has reference/tip/deflection_x_m


def _safeguard_note(est: TrialEstimate) -> str:
    """What a filter's safeguards did to this trial's F/T samples ("" if nothing)."""
    c = est.counts or {}
    parts = [
        f"{c[k]} F/T sample{'s' if c[k] != 1 else ''} {what}"
        for k, what in (
            ("rejected", "rejected by the innovation gate"),
            ("implausible", "beyond the plausibility bound (not used)"),
            ("reset", "where the state stopped being finite (restarted from the prior)"),
        )
        if c.get(k)
    ]
    return "; ".join(parts)


def _skip_reason(trial: Trial) -> str:
    """Why a trial gives no errors, most basic cause first."""
    if not trial.ft.valid.any():
        return "no usable force/torque sample (every wrench row is NaN)"
    keep = reference_tip_mask(trial)
    if keep is None:
        return "no reference tip"
    if not keep.any():
        return "no reference tip samples within the force/torque time span"
    return "no valid estimate"


def _has_ultrasound(log: ExperimentLog) -> bool:
    return any(t.us is not None and len(t.us) > 0 for t in log.trials.values())


def _run_log(
    source: LogSource,
    models: Sequence[str],
    configs: Mapping[str, FilterConfig] | None = None,
    trial_configs: Mapping[tuple[str, str], Mapping[str, FilterConfig]] | None = None,
) -> tuple[list[_Row], bool]:
    """Every variant on every trial of one log.

    Returns rows of ``(tissue, trial name, variant, TrialErrors | None,
    seconds, n_samples, skip reason)`` and whether the log has ultrasound
    detections.  A path is read here, so a worker process reads its own log."""
    log = source if isinstance(source, ExperimentLog) else read_log(source)
    variants = [get_variant(m) for m in models]
    rows = []
    for trial in log.trials.values():
        ref_tip = trial.reference.tip if trial.reference is not None else None
        has_x_ref = ref_tip is not None and ref_tip.deflection_x_m is not None
        for v in variants:
            cfg = _config_for(v, _name(source), trial.name, configs, trial_configs)
            t0 = time.perf_counter()
            try:
                est = v.run(log.needle, trial, cfg)
            except UnidentifiableError as err:
                rows.append(_Row(trial.tissue, trial.name, v.name, None,
                                 time.perf_counter() - t0, len(trial.ft), "unidentifiable", "",
                                 unidentifiable=str(err) or "not identifiable from this trial's data",
                                 has_x_ref=has_x_ref))
                continue
            seconds = time.perf_counter() - t0
            nis = prediction_nis(v.name, log.needle, trial, config=cfg)  # kf: outside the timing
            if nis is not None:
                est = dataclasses.replace(est, us_nis=nis)
            errs = trial_errors(trial, est)
            reason = "" if errs is not None else _skip_reason(trial)
            rows.append(_Row(trial.tissue, trial.name, v.name, errs, seconds, len(trial.ft), reason,
                             _safeguard_note(est), x_missing=has_x_ref and est.tip_x_m is None,
                             has_x_ref=has_x_ref))
    return rows, _has_ultrasound(log)


def _config_for(
    v: Variant,
    file: str,
    trial: str,
    configs: Mapping[str, FilterConfig] | None,
    trial_configs: Mapping[tuple[str, str], Mapping[str, FilterConfig]] | None,
) -> FilterConfig | None:
    """The configuration variant ``v`` runs with on this trial (None: its default)."""
    if v.tuned_as is None:
        return None
    if trial_configs is not None:
        per = trial_configs.get((file, trial))
        if per is not None and v.tuned_as in per:
            return per[v.tuned_as]
    return (configs or {}).get(v.tuned_as)


def _name(source: LogSource) -> str:
    return str(source.path) if isinstance(source, ExperimentLog) else os.fspath(source)


def _sha256(source: LogSource) -> str | None:
    path = source.path if isinstance(source, ExperimentLog) else source
    if path is None or not os.path.isfile(path):
        return None
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _version() -> str:
    from needlefuse import __version__

    return __version__


def _depth_warnings(
    report: EvaluationReport, per: dict[tuple[str, str], list[TrialErrors]], depths_mm: Sequence[float]
) -> None:
    """Warn about t-test depths no trial reaches and tissues with one trial."""
    if not per:
        return
    deepest_mm = max(float(np.max(e.depth_m)) * 1e3 for errs in per.values() for e in errs if e.depth_m.size)
    for d_mm in depths_mm:
        rows = [r for r in report.ttests if r["depth_mm"] == float(d_mm)]
        if rows and all(r["n_trials"] == 0 for r in rows):
            report.warnings.append(
                f"t-test depth {d_mm:g} mm is outside every trial's depth range "
                f"(deepest {deepest_mm:.1f} mm): no t-test there"
            )
    if not depths_mm:
        return
    seen = set()
    for (tissue, _model), errs in per.items():
        if tissue not in seen and len(errs) == 1:
            report.warnings.append(
                f"{tissue}: only 1 trial: no t-test (a two-sample t-test needs at least 2 trials per tissue)"
            )
        seen.add(tissue)


def evaluate_logs(
    logs: Iterable[LogSource],
    models: Sequence[str],
    *,
    depths_mm: Sequence[float] = DEFAULT_TTEST_DEPTHS_MM,
    progress: Callable[[int, int], None] | None = None,
    jobs: int = 1,
    configs: Mapping[str, FilterConfig] | None = None,
    trial_configs: Mapping[tuple[str, str], Mapping[str, FilterConfig]] | None = None,
) -> EvaluationReport:
    """Run every variant on every trial and pool the errors per tissue.

    Parameters
    ----------
    logs : iterable of ExperimentLog or path
        Logs, or paths of logs (read with ``read_log`` where they are
        evaluated: with ``jobs > 1`` each worker process reads its own file,
        so only the path travels to it).
    models : sequence of str
        Variant names, e.g. ``["model1", "model2", "model3"]``.
    depths_mm : sequence of float
        T-test depths (Table II).
    progress : callable, optional
        Called as ``progress(done, total)`` as files complete.
    jobs : int
        Worker processes (files in parallel); results are identical to
        serial, since pooling happens here in file order.
    configs : mapping, optional
        :class:`~needlefuse.fusion.FilterConfig` by ``Variant.tuned_as``
        (``"kf"``, ``"kf-us"``: ``evaluate --config``); others keep defaults.
    trial_configs : mapping, optional
        Per ``(file name, trial name)``: such a mapping for that trial only
        (cross-validation: each trial with the configuration tuned without it).

    Returns
    -------
    EvaluationReport

    Raises
    ------
    ParameterError
        An unknown variant name or ``jobs < 1``.
    needlefuse.data.LogFormatError
        A path that is not a valid log.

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
    sources = list(logs)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ParameterError(f"jobs must be an integer >= 1, got {jobs!r}")
    names = [_name(s) for s in sources]
    report = EvaluationReport(files=names)
    report.provenance = {
        "needlefuse_version": _version(),
        "files": [{"path": n, "sha256": _sha256(s)} for n, s in zip(names, sources)],
    }
    per_file: list[tuple[list[_Row], bool]] = [([], True) for _ in sources]
    if jobs == 1 or len(sources) == 1:
        for i, src in enumerate(sources):
            per_file[i] = _run_log(src, models, configs, trial_configs)
            if progress is not None:
                progress(i + 1, len(sources))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=min(jobs, len(sources))) as pool:
            # a path travels as a path (the worker reads the file); only an
            # in-memory log without a file has to be pickled
            futures = {
                pool.submit(_run_log, src, list(models), configs, trial_configs): i
                for i, src in enumerate(sources)
            }
            for done, fut in enumerate(as_completed(futures), 1):
                per_file[futures[fut]] = fut.result()
                if progress is not None:
                    progress(done, len(sources))
    per: dict[tuple[str, str], list[TrialErrors]] = {}
    unident: dict[tuple[str, str], str] = {}
    n_trials: dict[str, set[tuple[str, str]]] = {}
    x_missing: dict[str, list[str]] = {}
    x_ref: dict[str, bool] = {}  # per tissue: every trial has x references
    tissues: list[str] = []
    seconds = {m: 0.0 for m in models}
    samples = {m: 0 for m in models}
    us_models = [m for m in models if get_variant(m).uses_ultrasound]
    for name, (rows, has_us) in zip(names, per_file):
        if us_models and not has_us:
            report.warnings.append(
                f"{name}: no ultrasound detections: {', '.join(us_models)} "
                "ran on force/torque only (the same as kf)"
            )
        for row in rows:
            tissue, trial_name, model, errs = row.tissue, row.trial, row.model, row.errors
            sec, n, reason, note = row.seconds, row.n_samples, row.reason, row.note
            if tissue not in tissues:
                tissues.append(tissue)
            n_trials.setdefault(tissue, set()).add((name, trial_name))
            x_ref[tissue] = x_ref.get(tissue, True) and row.has_x_ref
            if row.unidentifiable:
                unident.setdefault((tissue, model), row.unidentifiable)
                report.warnings.append(
                    f"{name}: /trials/{trial_name}: {model}: unidentifiable: "
                    + " ".join(row.unidentifiable.split())
                )
                seconds[model] += sec
                samples[model] += n
                continue
            if row.x_missing and model not in x_missing.setdefault(name, []):
                x_missing[name].append(model)
            if note:
                report.warnings.append(f"{name}: /trials/{trial_name}: {model}: {note}")
            seconds[model] += sec
            samples[model] += n
            if errs is None:
                # a problem of the trial once; a variant without an estimate per variant
                if reason == "no valid estimate":
                    report.warnings.append(f"{name}: /trials/{trial_name}: {model}: {reason}; skipped")
                elif model == models[0]:
                    report.warnings.append(f"{name}: /trials/{trial_name}: {reason}; skipped")
            else:
                per.setdefault((tissue, model), []).append(errs)
    for name, missing in x_missing.items():
        report.warnings.append(
            f"{name}: has x references (reference/tip/deflection_x_m), but "
            f"{', '.join(missing)} gave no x-plane estimate: no mae_x_mm/mae_3d_mm for "
            f"{'it' if len(missing) == 1 else 'them'}"
        )
    for tissue in tissues:
        for m in models:
            errors = per.get((tissue, m))
            if (tissue, m) in unident:
                v = get_variant(m)
                report.results.append(result_row(
                    tissue, m, unidentifiable=unident[(tissue, m)],
                    n_trials=len(n_trials.get(tissue, ())),
                    reports_uncertainty=v.reports_uncertainty,
                    has_x=x_ref.get(tissue, False),
                ))
                continue
            if not errors:
                continue
            report.results.append(result_row(tissue, m, errors))
            report.ttests.extend(_ttests(tissue, m, errors, depths_mm))
    _depth_warnings(report, per, depths_mm)
    for m in models:
        n = samples[m]
        report.timing[m] = {
            "us_per_sample": seconds[m] / n * 1e6 if n else None,
            "total_s": seconds[m],
            "n_samples": n,
        }
    return report
