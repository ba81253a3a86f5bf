"""The evaluation library behind the ``needlefuse`` commands (no typer, no rich).

* estimator variants by their spec names: :data:`VARIANTS`, :func:`get_variant`;
* tip-path metrics and t-tests (Tables II-III): :func:`evaluate_logs`;
* load-shape identification (Table I): :func:`identify_logs`;
* the estimates file of ``needlefuse estimate``: :func:`write_results`;
* the built-in synthetic benchmark, cached: :func:`benchmark_logs`
  (:func:`benchmark_provenance` says how it was made);
* the numbers behind the figures (Figs. 7-8): :func:`tip_path`, :func:`final_shape`.

Examples
--------
>>> from needlefuse.cli.evaluation import VARIANTS, evaluate_logs
>>> list(VARIANTS)
['model1', 'model2', 'model3', 'kf', 'kf-us', 'kf-us-smoothed']
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ._benchmark import (
        BENCHMARK_SEED,
        BENCHMARK_TRIALS,
        benchmark_cached,
        benchmark_dir,
        benchmark_logs,
        benchmark_provenance,
        cache_root,
    )
    from ._evaluation import (
        DEFAULT_TTEST_DEPTHS_MM,
        EvaluationReport,
        LogSource,
        TrialErrors,
        evaluate_logs,
        first_reach,
        reference_tip_mask,
        trial_errors,
    )
    from ._identify import IdentificationReport, identify_logs
    from ._plotdata import (
        DEPTH_STEP_M,
        FLIP_MIN_RAD,
        FinalShape,
        PlotRun,
        RollChange,
        TipPath,
        depth_grid,
        final_shape,
        has_x_plane,
        on_depth_grid,
        roll_changes,
        tip_path,
        variant_order,
    )
    from ._results import write_results
    from ._variants import VARIANTS, Variant, get_variant, variant_names

#: Where each public name lives: imported on first access (``needlefuse evaluate --models bad``
#: is rejected before numpy, scipy or numba load)
_WHERE = {
    "BENCHMARK_SEED": "._benchmark",
    "BENCHMARK_TRIALS": "._benchmark",
    "benchmark_cached": "._benchmark",
    "benchmark_dir": "._benchmark",
    "benchmark_logs": "._benchmark",
    "benchmark_provenance": "._benchmark",
    "cache_root": "._benchmark",
    "DEFAULT_TTEST_DEPTHS_MM": "._evaluation",
    "EvaluationReport": "._evaluation",
    "LogSource": "._evaluation",
    "TrialErrors": "._evaluation",
    "evaluate_logs": "._evaluation",
    "first_reach": "._evaluation",
    "reference_tip_mask": "._evaluation",
    "trial_errors": "._evaluation",
    "IdentificationReport": "._identify",
    "identify_logs": "._identify",
    "DEPTH_STEP_M": "._plotdata",
    "FLIP_MIN_RAD": "._plotdata",
    "FinalShape": "._plotdata",
    "PlotRun": "._plotdata",
    "RollChange": "._plotdata",
    "TipPath": "._plotdata",
    "depth_grid": "._plotdata",
    "final_shape": "._plotdata",
    "has_x_plane": "._plotdata",
    "on_depth_grid": "._plotdata",
    "roll_changes": "._plotdata",
    "tip_path": "._plotdata",
    "variant_order": "._plotdata",
    "write_results": "._results",
    "VARIANTS": "._variants",
    "Variant": "._variants",
    "get_variant": "._variants",
    "variant_names": "._variants",
}

__all__ = [
    "BENCHMARK_SEED",
    "BENCHMARK_TRIALS",
    "DEFAULT_TTEST_DEPTHS_MM",
    "DEPTH_STEP_M",
    "EvaluationReport",
    "FLIP_MIN_RAD",
    "FinalShape",
    "IdentificationReport",
    "LogSource",
    "PlotRun",
    "RollChange",
    "TipPath",
    "TrialErrors",
    "VARIANTS",
    "Variant",
    "benchmark_cached",
    "benchmark_dir",
    "benchmark_logs",
    "benchmark_provenance",
    "cache_root",
    "depth_grid",
    "evaluate_logs",
    "final_shape",
    "first_reach",
    "get_variant",
    "has_x_plane",
    "identify_logs",
    "on_depth_grid",
    "reference_tip_mask",
    "roll_changes",
    "tip_path",
    "trial_errors",
    "variant_names",
    "variant_order",
    "write_results",
]


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value  # next access: a plain lookup
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
