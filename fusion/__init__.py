"""Kalman filtering of the load state: force/torque with ultrasound fused in.

Imports only the ``model`` layer.
"""

from ._config import VARIANT_CONFIGS, FilterConfig
from ._filter import filter_insertion, load_model_of, measure_ft_noise
from ._online import Estimate, OnlineEstimator

__all__ = [
    "Estimate",
    "OnlineEstimator",
    "VARIANT_CONFIGS",
    "FilterConfig",
    "filter_insertion",
    "load_model_of",
    "measure_ft_noise",
]
