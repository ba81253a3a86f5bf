"""Mechanics of the needle and its tissue loads (the seed paper, Sections III-IV).

Pure numpy; imports no other needlefuse layer.
"""

from ._errors import NeedlefuseError, UnidentifiableError
from ._estimators import (
    MIN_DEPTH_M,
    PAPER_MODELS,
    ClosedFormEstimate,
    ClosedFormEstimator,
    base_loads,
    paper_load_model,
)
from ._loads import LoadComponent, LoadModel, PointLoad, PolynomialLoad
from ._needle import Needle

__all__ = [
    "MIN_DEPTH_M",
    "PAPER_MODELS",
    "ClosedFormEstimate",
    "ClosedFormEstimator",
    "LoadComponent",
    "LoadModel",
    "Needle",
    "NeedlefuseError",
    "PointLoad",
    "PolynomialLoad",
    "UnidentifiableError",
    "base_loads",
    "paper_load_model",
]
