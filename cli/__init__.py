"""The ``needlefuse`` command line and the evaluation library behind it."""

from ._app import EXIT_CODES, app, main
from ._evaluation import EvaluationReport, evaluate_logs, trial_errors
from ._identify import IdentificationReport, identify_logs
from ._variants import VARIANTS, TrialEstimate, Variant, get_variant

__all__ = [
    "EXIT_CODES",
    "EvaluationReport",
    "IdentificationReport",
    "TrialEstimate",
    "VARIANTS",
    "Variant",
    "app",
    "evaluate_logs",
    "get_variant",
    "identify_logs",
    "main",
    "trial_errors",
]
