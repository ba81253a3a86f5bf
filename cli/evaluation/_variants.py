"""Estimator variants by their spec names (evaluation.md), behind one contract.

Every variant takes a needle and a trial and returns a :class:`TrialEstimate`
with one row per force/torque sample (NaN where the variant gives no
estimate: dropped samples, depths below the model's minimum).  Every variant
works on world-frame loads (format 1.1: the wrench de-rotated by
``ft/roll_rad``); the closed forms estimate both planes (``tip_x_m``).  A
variant that cannot estimate a trial raises
:class:`~needlefuse.model.UnidentifiableError` (a status row in ``evaluate``).  The shared
contract test (``tests/cli/test_variants_contract.py``) runs over every entry
of :data:`VARIANTS`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from numpy.typing import NDArray

from needlefuse.data import Trial
from needlefuse.fusion import (
    VARIANT_CONFIGS,
    FilterConfig,
    filter_with_predictions,
    run_filter,
)
from needlefuse.model import (
    PAPER_MODELS,
    ClosedFormEstimator,
    Needle,
    ParameterError,
    TrialEstimate,
    template_reaction,
)

from ._names import VARIANT_NAMES

__all__ = ["VARIANTS", "Variant", "get_variant", "run_judged", "run_variant", "variant_names"]


#: A judged run: the estimate and a consistency figure (or None), see :func:`run_judged`.
_Judged = tuple[TrialEstimate, NDArray | None]


@dataclass(frozen=True)
class Variant:
    """One estimator variant.

    ``run(needle, trial, config=None) -> TrialEstimate``.  ``causal`` means
    an estimate at time ``t`` uses only data available at ``t``;
    ``reports_uncertainty`` means ``tip_sigma_m`` is filled.  ``tuned_as``
    names the :data:`~needlefuse.fusion.VARIANT_CONFIGS` entry whose
    :class:`~needlefuse.fusion.FilterConfig` the variant runs with (None: it
    takes no configuration); ``run`` accepts another one as ``config``.
    ``judged`` (same arguments) returns ``(estimate, figure)``: the run with
    its consistency figure from the same pass, see :func:`run_judged` (None:
    the variant has no figure of its own to give).
    """

    name: str
    description: str
    run: Callable[..., TrialEstimate]
    reports_uncertainty: bool = False
    causal: bool = True
    uses_ultrasound: bool = False
    tuned_as: str | None = None
    judged: Callable[..., _Judged] | None = None  # see run_judged; None: the run, no figure


def _closed_form(name: str) -> Callable[[Needle, Trial], TrialEstimate]:
    model = PAPER_MODELS[name]

    def run(needle: Needle, trial: Trial, config: FilterConfig | None = None) -> TrialEstimate:
        if config is not None:
            raise ParameterError(f"{name} takes no filter configuration")
        est = ClosedFormEstimator(needle, model)
        # both planes from world-frame loads (world_base_loads inside), the
        # template step (template_reaction + apply_template) inside too; with
        # no roll and no template the y plane is bit-identical to
        # base_loads + estimate
        return est.estimate_stream(trial.ft, template_gap_m=trial.template_gap_m)

    return run


VARIANTS: dict[str, Variant] = {
    "model1": Variant(
        "model1",
        "paper Model 1: uniform load reduced to a point load at its centroid + tip load",
        _closed_form("model1"),
    ),
    "model2": Variant(
        "model2", "paper Model 2: uniform distributed load + tip load", _closed_form("model2")
    ),
    "model3": Variant(
        "model3", "paper Model 3: uniform + triangular distributed load", _closed_form("model3")
    ),
}


_Runs = tuple[Callable[..., TrialEstimate], Callable[..., _Judged]]


def _kalman(name: str, *, smooth: bool = False) -> _Runs:
    """A filter variant's ``run`` and its ``judged`` run (the estimate and, for kf with
    detections, the NIS of each detection against its prediction, from the same pass)."""
    base = "kf-us" if name.startswith("kf-us") else "kf"

    def go(needle: Needle, trial: Trial, config: FilterConfig | None, judge: bool) -> _Judged:
        cfg = config if config is not None else VARIANT_CONFIGS[base]
        if cfg.use_ultrasound != VARIANT_CONFIGS[base].use_ultrasound:
            raise ParameterError(
                f"{name}: the configuration {'fuses' if cfg.use_ultrasound else 'does not fuse'} "
                "ultrasound (use_ultrasound); it is not a configuration of this variant"
            )
        us = trial.us if cfg.use_ultrasound else None
        ft = trial.ft
        if us is None:
            # kf: force/torque only -- an unsensed template that acts cannot be
            # identified (the model's typed error and reason, as model1-3)
            template_reaction(needle, ft.depth_m, trial.template_gap_m, ft.template_force)
        # the filter takes the sensor-frame wrench, the roll and the template
        # itself (the reaction a state: measured by ft.template_force, else by
        # the hole constraint; two planes when the data need them, planar and
        # bit-identical on 1.0 logs); its tips and shapes include the template's
        # bending and the estimate carries the reaction (est.template)
        nis = None
        if judge and us is None and trial.us is not None and len(trial.us):
            # kf with detections to judge it by: the run and its consistency figure
            # from one pass of the filter and its error model (the run is bit for bit
            # run_filter's: tests/fusion/test_innovations.py)
            done, pred = filter_with_predictions(needle, ft, trial.us, config=cfg,
                                                 planes=filter_planes(trial),
                                                 template_gap_m=trial.template_gap_m)
            nis = pred.nis() if pred is not None else None  # (None only without detections)
        else:
            done = run_filter(needle, ft, us, config=cfg, smooth=smooth, planes=filter_planes(trial),
                              template_gap_m=trial.template_gap_m)
        return dataclasses.replace(done.estimate, counts=done.ft_summary()), nis

    def run(needle: Needle, trial: Trial, config: FilterConfig | None = None) -> TrialEstimate:
        return go(needle, trial, config, False)[0]

    def judged(needle: Needle, trial: Trial, config: FilterConfig | None = None) -> _Judged:
        return go(needle, trial, config, True)

    return run, judged


def _variant(name: str, description: str, runs: _Runs, **flags: Any) -> Variant:
    run, judged = runs
    return Variant(name, description, run, judged=judged, **flags)


VARIANTS.update(
    {
        "kf": _variant(
            "kf", "Kalman filter over load parameters, force/torque only (online)",
            _kalman("kf"), reports_uncertainty=True, tuned_as="kf",
        ),
        "kf-us": _variant(
            "kf-us", "the same filter with ultrasound fused in (online, latency-aware replay)",
            _kalman("kf-us"), reports_uncertainty=True, uses_ultrasound=True, tuned_as="kf-us",
        ),
        "kf-us-smoothed": _variant(
            "kf-us-smoothed", "kf-us followed by a Rauch-Tung-Striebel smoother (offline)",
            _kalman("kf-us-smoothed", smooth=True), reports_uncertainty=True, causal=False,
            uses_ultrasound=True, tuned_as="kf-us",
        ),
    }
)


# the command line validates names against the light list before importing this module
assert tuple(VARIANTS) == VARIANT_NAMES, "cli/evaluation/_names.py is out of date"


def series(est: TrialEstimate) -> tuple[NDArray, NDArray]:
    """``(time_s, depth_m)`` of a variant's estimate (every variant fills both)."""
    if est.time_s is None or est.depth_m is None:
        raise ParameterError("the estimate has no time_s/depth_m series (not a variant's output)")
    return est.time_s, est.depth_m


def filter_planes(trial: Trial) -> int | None:
    """The planes a filter variant runs on this trial: 2 for a trial with format-1.1
    content (its x references want an x estimate even without roll or x
    detections), else the filter's own choice (planar, bit-identical, for 1.0 data)."""
    return 2 if trial.is_format_1_1 else None


def run_judged(
    name: str, needle: Needle, trial: Trial, *, config: FilterConfig | None = None
) -> tuple[TrialEstimate, NDArray | None]:
    """Run variant ``name`` on ``trial`` and judge it: the estimate, and for a filter variant
    that does not fuse detections (``kf``) the NIS of each detection against its prediction
    (``needlefuse.fusion.detection_predictions``, its consistency figure) from the same pass
    of the filter; None as the figure for other variants or without detections.  The
    estimate equals :func:`run_variant`'s bit for bit."""
    v = get_variant(name)
    if v.judged is not None:
        return v.judged(needle, trial, config)
    return v.run(needle, trial, config), None


def run_variant(
    name: str, needle: Needle, trial: Trial, *, config: FilterConfig | None = None
) -> TrialEstimate:
    """Run variant ``name`` on ``trial``, with ``config`` for a filter variant (None: its default)."""
    return get_variant(name).run(needle, trial, config)


def variant_names() -> list[str]:
    """Names of every variant, in the order of :data:`VARIANTS`."""
    return list(VARIANTS)


def get_variant(name: str) -> Variant:
    """The variant called ``name``.

    Raises
    ------
    ParameterError
        For an unknown name (the message lists the known ones).

    Examples
    --------
    >>> get_variant("kf-us").uses_ultrasound
    True
    """
    try:
        return VARIANTS[name]
    except KeyError:
        raise ParameterError(
            f"unknown estimator variant {name!r}; expected one of {', '.join(VARIANTS)}"
        ) from None
