"""Mechanics of the needle and its tissue loads (the seed paper, Sections III-IV).

Pure numpy; imports no other needlefuse layer.
"""

from ._errors import DataError, NeedlefuseError, ParameterError, UnidentifiableError
from ._estimate import TrialEstimate
from ._estimators import (
    MIN_DEPTH_M,
    PAPER_MODELS,
    ClosedFormEstimator,
    apply_template,
    base_loads,
    paper_load_model,
    world_base_loads,
    world_wrench,
)
from ._limits import DEPTH_TOLERANCE_M, ROLL_MAX_ABS_RAD, US_SIGMA_MAX_M, US_TIME_MARGIN_S
from ._loads import LoadComponent, LoadModel, PointLoad, PolynomialLoad, point_load_response
from ._needle import Needle
from ._streams import ForceTorqueStream, UltrasoundStream
from ._template import TemplateReaction, template_position_m, template_reaction

__all__ = [
    "DEPTH_TOLERANCE_M",
    "ROLL_MAX_ABS_RAD",
    "US_SIGMA_MAX_M",
    "US_TIME_MARGIN_S",
    "MIN_DEPTH_M",
    "PAPER_MODELS",
    "ClosedFormEstimator",
    "DataError",
    "ForceTorqueStream",
    "LoadComponent",
    "LoadModel",
    "Needle",
    "NeedlefuseError",
    "ParameterError",
    "PointLoad",
    "PolynomialLoad",
    "TemplateReaction",
    "TrialEstimate",
    "UltrasoundStream",
    "UnidentifiableError",
    "apply_template",
    "base_loads",
    "paper_load_model",
    "point_load_response",
    "template_position_m",
    "template_reaction",
    "world_base_loads",
    "world_wrench",
]
