"""Tuning the filter's noise parameters from a lab's own logs (``needlefuse tune``).

The default objective needs no reference data: the **predictive likelihood
of the ultrasound detections**.  Each detection is compared with what the
filter predicted for it from the data before it (for ``kf-us`` the filter's
own innovation and its variance ``S = h P h' + R``; for ``kf``, which never
fuses detections, its estimate at the detection and the variance of its
error from the error model plus ``R``).  The objective is the mean over
detections of the negative log-likelihood of ``nu`` under a Gaussian of
variance ``S`` mixed with a uniform outlier component
(:data:`OUTLIER_FRACTION` over :data:`OUTLIER_RANGE_M`), so that an outlier
detection cannot dominate the fit.  Its minimum is where the predicted spread matches the observed one:
the uncertainty the filter reports is then honest on these logs.  The
force/torque noise itself is not tuned: the filter measures it from each
log (``noise_window``).

``objective="mae"`` instead minimises the tip MAE against the logs'
reference: the optimistic choice (the figure it minimises is the one a
report would quote), useful only with a held-out test.

Parameters are optimised in ``log`` space within bounds around the
variant's defaults (:data:`TUNABLE`), by L-BFGS-B from the defaults.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from needlefuse.data import ExperimentLog, Trial
from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig
from needlefuse.model import Needle, ParameterError

__all__ = [
    "OBJECTIVES", "TUNABLE", "CrossValidation", "TuneResult", "TunedParam", "cross_validate", "trial_terms",
    "tune_logs",
]

OBJECTIVES = ("innovations", "mae")

#: The objective's outlier model: a detection is an outlier with this
#: probability, spread uniformly over this width (m).  Needle trackers lose the
#: needle for a few percent of frames and then report a point millimetres away
#: (our simulator: 3 % within 1.5-5 mm); 10 mm is the lateral field in which a
#: tracker searches.
OUTLIER_FRACTION = 0.05
OUTLIER_RANGE_M = 0.01


@dataclass(frozen=True)
class TunedParam:
    """A tuned ``FilterConfig`` field and its bounds (absolute, SI)."""

    name: str
    lower: float
    upper: float


def _around(name: str, default: float, down: float = 30.0, up: float = 30.0) -> TunedParam:
    return TunedParam(name, default / down, default * up)


def _tunable(variant: str) -> tuple[TunedParam, ...]:
    d = VARIANT_CONFIGS[variant]
    world = (
        _around("rw_tip_n_per_sqrt_m", d.rw_tip_n_per_sqrt_m),
        _around("rw_bias_fy_n_per_sqrt_s", d.rw_bias_fy_n_per_sqrt_s),
        _around("rw_bias_mx_nm_per_sqrt_s", d.rw_bias_mx_nm_per_sqrt_s),
    )
    if variant == "kf":
        # kf's estimate depends only on its two loads' random walk and the F/T
        # noise, which force/torque pins and the filter measures; what its sigma
        # misses is the fuller world it leaves out (tip load, drifting biases:
        # fusion/_errormodel.py).  Only those are tuned, so the estimate (and
        # its MAE) is exactly the default's and only the reported sigma changes.
        return world + (
            _around("prior_sigma_tip_n", d.prior_sigma_tip_n),
            _around("prior_sigma_bias_fy_n", d.prior_sigma_bias_fy_n),
            _around("prior_sigma_bias_mx_nm", d.prior_sigma_bias_mx_nm),
        )
    return (
        _around("rw_q_n_per_m_per_sqrt_m", d.rw_q_n_per_m_per_sqrt_m),
        *world,
        # >= 1 by FilterConfig's contract: how much less than white each F/T sample counts
        TunedParam("ft_noise_inflation", 1.0, 100.0),
        # the model's own shape error near the tip, added to every detection's sigma
        TunedParam("us_model_sigma_m", 1e-6, 2e-3),
    )


#: Tuned parameters per variant (``us_sigma_m`` is added when a log has
#: detections without a logged ``sigma_m``).
TUNABLE: dict[str, tuple[TunedParam, ...]] = {v: _tunable(v) for v in ("kf", "kf-us")}


def trial_terms(item: tuple[Needle, Trial], arg: tuple[str, FilterConfig, str]) -> tuple[float, int]:
    """One trial's contribution to an objective: ``(sum, count)``.

    A pure function of its inputs (it runs on worker processes or a cluster).
    """
    from needlefuse.fusion import detection_predictions

    from ._evaluation import trial_errors
    from ._variants import filter_planes, run_variant

    needle, trial = item
    variant, config, objective = arg
    if objective == "mae":
        est = run_variant(variant, needle, trial, config=config)
        errs = trial_errors(trial, est)
        if errs is None:
            return 0.0, 0
        e = np.abs(errs.error_m)
        e = e[np.isfinite(e)]
        return float(e.sum()), int(e.size)
    if trial.us is None or not len(trial.us):
        return 0.0, 0
    pred = detection_predictions(needle, trial.ft, trial.us, config=config, planes=filter_planes(trial))
    # y and (where detected) x: each coordinate one term
    r_all = np.concatenate([pred.residual_m, pred.residual_x_m])
    s_all = np.concatenate([pred.variance_m2, pred.variance_x_m2])
    ok = np.isfinite(r_all) & np.isfinite(s_all) & (s_all > 0)
    r, s = r_all[ok], s_all[ok]
    # Gaussian with a uniform outlier component (a detection that locked onto
    # something else): -log[(1 - eps) N(r; 0, s) + eps / W].  A cap on the
    # squared term instead would reward shrinking s without bound (capped
    # points cost the same however small s gets).
    gauss = math.log1p(-OUTLIER_FRACTION) - 0.5 * (np.log(2.0 * math.pi * s) + r * r / s)
    terms = -np.logaddexp(gauss, math.log(OUTLIER_FRACTION / OUTLIER_RANGE_M))
    return float(terms.sum()), int(terms.size)


@dataclass(frozen=True, eq=False)
class TuneResult:
    """What :func:`tune_logs` found.

    Attributes
    ----------
    variant, objective : str
    config, initial : FilterConfig
        Tuned and starting configurations.
    value, initial_value : float
        The objective (mean per detection, or MAE in m) at each.
    n_terms : int
        Detections (or reference samples) the objective averages over.
    params : tuple of TunedParam
    evaluations : int
        Objective evaluations (each a filter pass over every trial).
    converged : bool
    message : str
        The optimiser's.
    """

    variant: str
    objective: str
    config: FilterConfig
    initial: FilterConfig
    value: float
    initial_value: float
    n_terms: int
    params: tuple[TunedParam, ...]
    evaluations: int
    converged: bool
    message: str
    history: list[float] = field(default_factory=list)

    def changes(self) -> list[tuple[str, float, float]]:
        """``(field, before, after)`` of every tuned field."""
        return [(p.name, getattr(self.initial, p.name), getattr(self.config, p.name)) for p in self.params]


def _items(logs: Sequence[ExperimentLog]) -> list[tuple[Needle, Trial]]:
    return [(log.needle, trial) for log in logs for trial in log.trials.values()]


def tune_logs(
    logs: Sequence[ExperimentLog],
    variant: str,
    *,
    objective: str = "innovations",
    initial: FilterConfig | None = None,
    jobs: int | None = None,
    scheduler: str | None = None,
    runner: Any = None,
    max_evaluations: int = 200,
    progress: Callable[[int, float], None] | None = None,
) -> TuneResult:
    """Tune ``variant``'s noise parameters on ``logs``.

    Parameters
    ----------
    logs : sequence of ExperimentLog
    variant : {"kf", "kf-us"}
    objective : {"innovations", "mae"}
        See the module text.
    initial : FilterConfig, optional
        Start (default: the variant's defaults).
    jobs, scheduler
        Where the filter passes run (:func:`make_runner`); the result is the
        same on any of them.
    runner
        A ready :class:`Runner` (then ``jobs``/``scheduler`` are ignored).
    max_evaluations : int
        Objective evaluations allowed (a hard limit, the start included); at
        the limit the best point evaluated is returned, ``converged=False``.
    progress : callable, optional
        ``progress(evaluation, value)`` after each evaluation.

    Raises
    ------
    ParameterError
        Unknown variant or objective.
    DataError
        Logs without what the objective needs (detections, or references
        for ``mae``).
    """
    from scipy.optimize import minimize

    from needlefuse.model import DataError

    from ._parallel import make_runner

    if variant not in TUNABLE:
        raise ParameterError(f"tune: variant must be one of {', '.join(TUNABLE)}, got {variant!r}")
    if objective not in OBJECTIVES:
        raise ParameterError(f"tune: objective must be one of {', '.join(OBJECTIVES)}, got {objective!r}")
    if max_evaluations < 1:
        raise ParameterError(f"max_evaluations must be >= 1, got {max_evaluations!r}")
    start = initial or VARIANT_CONFIGS[variant]
    items = _items(logs)
    params = list(TUNABLE[variant])
    if any(t.us is not None and len(t.us) and t.us.sigma_m is None for _, t in items):
        params.append(_around("us_sigma_m", start.us_sigma_m, 30.0, 30.0))
    params_t = tuple(params)
    lo = np.log([p.lower for p in params_t])
    hi = np.log([p.upper for p in params_t])

    def config_at(theta: np.ndarray) -> FilterConfig:
        vals = np.exp(np.clip(theta, lo, hi))
        changes: dict[str, Any] = {p.name: float(v) for p, v in zip(params_t, vals)}
        if "ft_noise_inflation" in changes:
            changes["ft_noise_inflation"] = max(1.0, changes["ft_noise_inflation"])
        return dataclasses.replace(start, **changes)

    own = runner is None
    run = runner if runner is not None else make_runner(items, jobs=jobs, scheduler=scheduler)
    history: list[float] = []
    n_terms = [0]
    # each point once (L-BFGS-B starts by re-evaluating theta0), the best so far
    # kept, and a hard budget: the optimiser is stopped at max_evaluations
    # rather than finishing its finite-difference gradient
    seen: dict[bytes, float] = {}
    best: list[Any] = [math.inf, None]

    class _Budget(Exception):
        pass

    try:
        def value(theta: np.ndarray) -> float:
            key = np.asarray(theta, dtype=float).tobytes()
            if key in seen:
                return seen[key]
            if len(history) >= max_evaluations:
                raise _Budget
            parts = run.map(trial_terms, (variant, config_at(theta), objective))
            total = math.fsum(p[0] for p in parts)
            count = sum(p[1] for p in parts)
            if count == 0:
                what = "ultrasound detections" if objective == "innovations" else "reference tip samples"
                raise DataError(f"tune: no {what} in the given logs: the {objective!r} objective needs them")
            n_terms[0] = count
            v = total / count
            seen[key] = v
            history.append(v)
            if v < best[0]:
                best[:] = [v, np.array(theta, dtype=float)]
            if progress is not None:
                progress(len(history), v)
            return v

        theta0 = np.clip(np.log([getattr(start, p.name) for p in params_t]), lo, hi)
        v0 = value(theta0)
        try:
            res = minimize(
                value, theta0, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                # steps of 1 % in each log-parameter; stop at 1e-6 relative
                options={"maxfun": max_evaluations, "eps": 1e-2, "ftol": 1e-6},
            )
            x, v, converged, message = np.asarray(res.x), float(res.fun), bool(res.success), str(res.message)
            if best[0] < v:  # never report worse than a point already evaluated
                x, v = best[1], float(best[0])
        except _Budget:
            x, v, converged = best[1], float(best[0]), False
            message = f"stopped at the evaluation budget (--max-evaluations {max_evaluations})"
        # the start itself, not its exp(log(...)) round trip
        cfg = start if np.array_equal(x, theta0) else config_at(x)
    finally:
        if own:
            run.close()
    return TuneResult(
        variant=variant, objective=objective, config=cfg, initial=start, value=v, initial_value=v0,
        n_terms=n_terms[0], params=params_t, evaluations=len(history), converged=converged,
        message=message, history=history,
    )


@dataclass(frozen=True, eq=False)
class CrossValidation:
    """Leave-one-trial-out tuning per tissue (:func:`cross_validate`).

    ``trial_configs[(file, trial)][variant]`` is the configuration tuned on
    the *other* trials of that trial's tissue; pass it to
    :func:`~needlefuse.cli.evaluation.evaluate_logs` (``trial_configs=``) to
    get the pooled held-out figures.  ``folds`` lists, per held-out trial,
    the tissue, the variant, the trials tuned on and the tuning result.
    """

    trial_configs: dict[tuple[str, str], dict[str, FilterConfig]]
    folds: list[dict[str, Any]]
    skipped: list[str]


def cross_validate(
    logs: Sequence[ExperimentLog],
    variants: Sequence[str],
    *,
    names: Sequence[str] | None = None,
    objective: str = "innovations",
    jobs: int | None = None,
    scheduler: str | None = None,
    max_evaluations: int = 200,
    progress: Callable[[int, int], None] | None = None,
) -> CrossValidation:
    """Tune each of ``variants`` (``"kf"``, ``"kf-us"``) once per held-out trial, on the
    other trials of its tissue (across all ``logs``).

    ``names`` are the logs' file names as the evaluation reports them (default
    ``log.path``).  A tissue with a single trial has nothing to tune on: its
    trial keeps the defaults and is listed in ``skipped``.  ``progress(done,
    total)`` counts folds.
    """
    from ._parallel import make_runner

    names = list(names) if names is not None else [str(lg.path) for lg in logs]
    by_tissue: dict[str, list[tuple[str, ExperimentLog, Trial]]] = {}
    for name, log in zip(names, logs):
        for trial in log.trials.values():
            by_tissue.setdefault(trial.tissue, []).append((name, log, trial))
    folds_todo = [(tissue, i, v) for tissue, ts in by_tissue.items() if len(ts) > 1
                  for i in range(len(ts)) for v in variants]
    skipped = [f"{ts[0][0]}: /trials/{ts[0][2].name}: the only trial of {tissue}: evaluated with the defaults"
               for tissue, ts in by_tissue.items() if len(ts) == 1]
    trial_configs: dict[tuple[str, str], dict[str, FilterConfig]] = {}
    folds: list[dict[str, Any]] = []
    # one runner for every fold: worker start-up (and the trials' transfer) once
    all_items = [(log.needle, trial) for ts in by_tissue.values() for (_, log, trial) in ts]
    index = {id(trial): k for k, (_, trial) in enumerate(all_items)}
    runner = make_runner(all_items, jobs=jobs, scheduler=scheduler)
    try:
        for done, (tissue, held, variant) in enumerate(folds_todo, 1):
            ts = by_tissue[tissue]
            train = [t for k, t in enumerate(ts) if k != held]
            sub = _SubsetRunner(runner, [index[id(t[2])] for t in train])
            fake_logs = [_OneTrial(log.needle, trial) for (_, log, trial) in train]
            res = tune_logs(fake_logs, variant, objective=objective, runner=sub,  # type: ignore[arg-type]
                            max_evaluations=max_evaluations)
            name, _, trial = ts[held]
            trial_configs.setdefault((name, trial.name), {})[variant] = res.config
            folds.append({"tissue": tissue, "file": name, "trial": trial.name, "variant": variant,
                          "tuned_on": [f"{n}:{t.name}" for (n, _, t) in train],
                          "objective_before": res.initial_value, "objective_after": res.value,
                          "evaluations": res.evaluations})
            if progress is not None:
                progress(done, len(folds_todo))
    finally:
        runner.close()
    return CrossValidation(trial_configs, folds, skipped)


@dataclass(frozen=True)
class _OneTrial:
    """A log-like holder of one trial (what :func:`_items` reads)."""

    needle: Needle
    trial: Trial

    @property
    def trials(self) -> dict[str, Trial]:
        return {self.trial.name: self.trial}


class _SubsetRunner:
    """A runner restricted to some of another runner's items (the training trials of a fold)."""

    def __init__(self, runner: Any, keep: Sequence[int]) -> None:
        self.runner, self.keep = runner, list(keep)

    def map(self, fn: Any, arg: Any, indices: Sequence[int] | None = None) -> list[Any]:
        keep = self.keep if indices is None else [self.keep[i] for i in indices]
        return self.runner.map(fn, arg, keep)

    def close(self) -> None:
        pass
