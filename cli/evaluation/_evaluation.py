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
from needlefuse.model import DataError, ParameterError, TrialEstimate, UnidentifiableError

from ._variants import Variant, get_variant, run_judged

__all__ = [
    "DEFAULT_TTEST_DEPTHS_MM",
    "DEFAULT_TTEST_FRACTIONS",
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

#: The paper's t-test depths, mm: 1/4, 1/2, 3/4 and all of its 138 mm final depth.  Give them
#: explicitly (``depths_mm=``, ``--depths``) to test there whatever the data.
DEFAULT_TTEST_DEPTHS_MM = (34.5, 69.0, 103.5, 138.0)
#: The default t-test depths, as fractions of each tissue's common final depth (the deepest
#: depth every one of its trials reaches): the paper's 34.5-138 mm of 138 mm, for any log.
DEFAULT_TTEST_FRACTIONS = (0.25, 0.5, 0.75, 1.0)

#: A t-test depth may lie this far beyond the deepest sample (a final depth rounded to 0.1 mm
#: is then still reached): far below any depth encoder's resolution.
_DEPTH_MATCH_M = 1e-9
#: Two trials hold the same data when their force/torque samples agree to this fraction of
#: each channel's range (a log and its re-import agree to ~1e-9; two recordings differ at the
#: sensor noise, ~1e-3).
_SAME_DATA_RTOL = 1e-6
#: Rows of the force/torque stream compared for duplicates (evenly spaced, first and last kept).
_FINGERPRINT_ROWS = 512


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
    if depth_m < d[0] - _DEPTH_MATCH_M or depth_m > d[-1] + _DEPTH_MATCH_M:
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
    held_out : dict or None
        Set by cross-validation (``evaluate --cv``): ``{"scheme", "variants"}``;
        the rows of those variants carry ``held_out: true`` (each trial was
        evaluated with a configuration tuned without it).
    duplicates : int
        Trials left out because they hold the same data as an earlier trial
        (the same log passed twice, or a log and its re-import).
    """

    results: list[dict[str, Any]] = field(default_factory=list)
    ttests: list[dict[str, Any]] = field(default_factory=list)
    timing: dict[str, dict[str, Any]] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    provenance: dict[str, Any] = field(default_factory=dict)
    held_out: dict[str, Any] | None = None
    duplicates: int = 0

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
        }
        if self.held_out is not None:
            doc["held_out"] = self.held_out
        doc |= {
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


def common_final_depth_mm(errors: Iterable[TrialErrors]) -> float | None:
    """The deepest depth every trial reaches, mm, rounded to 0.1 mm (None: no depth).

    Rounded to the nearest 0.1 mm when that is still reached (to within 1 nm),
    else down: a t-test there has every trial.
    """
    deepest = [float(np.max(e.depth_m)) for e in errors if e.depth_m.size]
    if not deepest:
        return None
    common_m = min(deepest)
    mm = round(common_m * 1e3, 1)
    if mm / 1e3 > common_m + _DEPTH_MATCH_M:
        mm = math.floor(common_m * 1e4) / 10
    return mm


def _ttests(
    tissue: str, model: str, errors: Sequence[TrialErrors], depths_mm: Sequence[float],
    final_depth_mm: float | None = None,
) -> list[dict[str, Any]]:
    """Table II rows at ``depths_mm``; ``final_depth_mm`` given: the depths are
    :data:`DEFAULT_TTEST_FRACTIONS` of it, and each row says so."""
    rows = []
    for k, d_mm in enumerate(depths_mm):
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
        if final_depth_mm is not None:
            rows[-1]["depth_fraction"] = DEFAULT_TTEST_FRACTIONS[k]
            rows[-1]["final_depth_mm"] = final_depth_mm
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
    tuned: bool = False  # the variant ran with a given configuration (not its default)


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


def _fingerprint(trial: Trial) -> NDArray:
    """Up to :data:`_FINGERPRINT_ROWS` evenly spaced force/torque rows: time, depth, wrench."""
    ft = trial.ft
    n = len(ft.time_s)
    idx = np.unique(np.linspace(0, max(n - 1, 0), min(n, _FINGERPRINT_ROWS)).astype(np.int64))
    if n == 0:
        return np.zeros((0, 8))
    return np.column_stack([ft.time_s[idx], ft.depth_m[idx], np.asarray(ft.wrench)[idx]]).astype(float)


def same_data(a: NDArray, b: NDArray) -> bool:
    """Whether two fingerprints hold the same samples (to :data:`_SAME_DATA_RTOL` of each channel's range).

    Examples
    --------
    >>> a = np.array([[0.0, 1.0], [1.0, 2.0]])
    >>> same_data(a, a + 1e-9), same_data(a, a + 1e-3)
    (True, False)
    """
    if a.shape != b.shape:
        return False
    if a.size == 0:
        return True
    with np.errstate(invalid="ignore"):
        span = np.nanmax(np.abs(np.concatenate([a, b])), axis=0)
    tol = _SAME_DATA_RTOL * np.where(np.isfinite(span), span, 0.0) + 1e-300
    close = np.abs(a - b) <= tol
    both_nan = np.isnan(a) & np.isnan(b)
    return bool(np.all(close | both_nan))


def _run_log(
    source: LogSource,
    models: Sequence[str],
    configs: Mapping[str, FilterConfig] | None = None,
    trial_configs: Mapping[tuple[str, str], Mapping[str, FilterConfig]] | None = None,
) -> tuple[list[_Row], bool, dict[str, tuple[int, NDArray]]]:
    """Every variant on every trial of one log.

    Returns rows of ``(tissue, trial name, variant, TrialErrors | None,
    seconds, n_samples, skip reason)``, whether the log has ultrasound
    detections and each trial's data fingerprint (to find duplicates).  A
    path is read here, so a worker process reads its own log."""
    log = source if isinstance(source, ExperimentLog) else read_log(source)
    variants = [get_variant(m) for m in models]
    rows = []
    prints = {}
    for trial in log.trials.values():
        prints[trial.name] = (len(trial.ft.time_s), _fingerprint(trial))
        ref_tip = trial.reference.tip if trial.reference is not None else None
        has_x_ref = ref_tip is not None and ref_tip.deflection_x_m is not None
        for v in variants:
            cfg = _config_for(v, _name(source), trial.name, configs, trial_configs)
            t0 = time.perf_counter()
            try:
                est, nis = run_judged(v.name, log.needle, trial, config=cfg)  # kf: its NIS (timed)
            except UnidentifiableError as err:
                rows.append(_Row(trial.tissue, trial.name, v.name, None,
                                 time.perf_counter() - t0, len(trial.ft), "unidentifiable", "",
                                 unidentifiable=str(err) or "not identifiable from this trial's data",
                                 has_x_ref=has_x_ref))
                continue
            seconds = time.perf_counter() - t0
            if nis is not None:
                est = dataclasses.replace(est, us_nis=nis)
            errs = trial_errors(trial, est)
            reason = "" if errs is not None else _skip_reason(trial)
            rows.append(_Row(trial.tissue, trial.name, v.name, errs, seconds, len(trial.ft), reason,
                             _safeguard_note(est), x_missing=has_x_ref and est.tip_x_m is None,
                             has_x_ref=has_x_ref, tuned=cfg is not None))
    return rows, _has_ultrasound(log), prints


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
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
    except OSError as err:  # e.g. a link to /proc/self/mem: bad input, not a crash
        raise DataError(f"{os.fspath(path)}: cannot read ({err.strerror or err})") from None
    return h.hexdigest()


def _version() -> str:
    from needlefuse import __version__

    return __version__


def _depth_warnings(
    report: EvaluationReport, per: dict[tuple[str, str], list[TrialErrors]],
    depths_mm: Sequence[float] | None,
) -> None:
    """Warn about t-test depths no trial reaches and tissues with one trial
    (``depths_mm`` None: the default fractions, reached by every trial)."""
    if not per:
        return
    deepest_mm = max(float(np.max(e.depth_m)) * 1e3 for errs in per.values() for e in errs if e.depth_m.size)
    for d_mm in depths_mm or ():
        rows = [r for r in report.ttests if r["depth_mm"] == float(d_mm)]
        if rows and all(r["n_trials"] == 0 for r in rows):
            report.warnings.append(
                f"t-test depth {d_mm:g} mm is outside every trial's depth range "
                f"(deepest {deepest_mm:.1f} mm): no t-test there"
            )
    if depths_mm is not None and not depths_mm:
        return
    seen = set()
    for (tissue, _model), errs in per.items():
        if tissue not in seen and len(errs) == 1:
            report.warnings.append(
                f"{tissue}: only 1 trial: no t-test (a two-sample t-test needs at least 2 trials per tissue)"
            )
        seen.add(tissue)


def _duplicates(
    report: EvaluationReport, names: Sequence[str], prints: Sequence[Mapping[str, tuple[int, NDArray]]]
) -> set[tuple[int, str]]:
    """Trials whose data an earlier trial already holds, as ``(input index, trial name)``.

    Each is warned about once and left out of every figure (the t-tests would
    otherwise count one insertion as several)."""
    kept: dict[int, list[tuple[tuple[int, str], NDArray]]] = {}  # by number of samples
    found: set[tuple[int, str]] = set()
    for i, by_trial in enumerate(prints):
        for trial, (n, fp) in by_trial.items():
            same = next((first for first, other in kept.get(n, []) if same_data(fp, other)), None)
            if same is None:
                kept.setdefault(n, []).append(((i, trial), fp))
                continue
            found.add((i, trial))
            report.warnings.append(
                f"{names[i]}: /trials/{trial}: the same data as {names[same[0]]}: /trials/{same[1]} "
                "(the same log twice, or a log and its re-import?): counted once"
            )
    report.duplicates = len(found)
    return found


def evaluate_logs(
    logs: Iterable[LogSource],
    models: Sequence[str],
    *,
    depths_mm: Sequence[float] | None = None,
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
    depths_mm : sequence of float, optional
        T-test depths in mm (Table II).  None (the default): the paper's
        fractions :data:`DEFAULT_TTEST_FRACTIONS` of each tissue's common
        final depth (:func:`common_final_depth_mm`); its rows then carry
        ``depth_fraction`` and ``final_depth_mm``.  ``()``: no t-tests.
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
        Trials holding the same data as an earlier one (the same log twice,
        or a log and its re-import: compared by their samples, not by file)
        are counted once, with a warning.  Rows of variants that report a
        sigma say where it comes from: ``sigma: "default bound"`` for ``kf``
        with its default noises (a conservative bound), ``"default"`` for the
        ``kf-us`` variants with theirs (scaled from the detections'
        innovations), ``"tuned"`` with a given configuration for every trial.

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
    per_file: list[tuple[list[_Row], bool, dict[str, tuple[int, NDArray]]]] = [
        ([], True, {}) for _ in sources
    ]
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
    duplicate = _duplicates(report, names, [prints for _, _, prints in per_file])
    tuned: dict[tuple[str, str], list[bool]] = {}
    for i, (name, (rows, has_us, _)) in enumerate(zip(names, per_file)):
        if us_models and not has_us:
            report.warnings.append(
                f"{name}: no ultrasound detections: {', '.join(us_models)} "
                "ran on force/torque only (the same as kf)"
            )
        for row in rows:
            if (i, row.trial) in duplicate:  # counted once: with its first occurrence
                continue
            tissue, trial_name, model, errs = row.tissue, row.trial, row.model, row.errors
            sec, n, reason, note = row.seconds, row.n_samples, row.reason, row.note
            tuned.setdefault((tissue, model), []).append(row.tuned)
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
        final_mm = None
        if depths_mm is None:  # the paper's fractions of the depth every trial of the tissue reaches
            final_mm = common_final_depth_mm(e for m in models for e in per.get((tissue, m), ()))
        tissue_depths = (() if final_mm is None else tuple(f * final_mm for f in DEFAULT_TTEST_FRACTIONS)) \
            if depths_mm is None else depths_mm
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
            result = result_row(tissue, m, errors)
            v = get_variant(m)
            if v.reports_uncertainty:
                # kf's default sigma is a conservative bound (coverage ~0.99 on the simulator:
                # its error model's tip load and bias drift are wide); the kf-us variants
                # scale theirs from their detections' innovations
                ran_tuned = tuned.get((tissue, m), [])
                default = "default" if v.uses_ultrasound else "default bound"
                result["sigma"] = ("tuned" if ran_tuned and all(ran_tuned)
                                   else "partly tuned" if any(ran_tuned) else default)
            report.results.append(result)
            report.ttests.extend(_ttests(tissue, m, errors, tissue_depths, final_mm))
    _depth_warnings(report, per, depths_mm)
    for m in models:
        n = samples[m]
        report.timing[m] = {
            "us_per_sample": seconds[m] / n * 1e6 if n else None,
            "total_s": seconds[m],
            "n_samples": n,
        }
    return report
