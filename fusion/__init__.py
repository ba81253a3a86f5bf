"""Kalman filtering of the load state: force/torque with ultrasound fused in.

Imports only the ``model`` layer.
"""

from ._config import VARIANT_CONFIGS, FilterConfig
from ._configio import config_from_toml, config_to_toml, read_config
from ._filter import FilterRun, filter_insertion, ft_counts, load_model_of, measure_ft_noise, run_filter
from ._innovations import DetectionPredictions, detection_predictions, filter_with_predictions
from ._online import ConcurrentUseError, Estimate, OnlineEstimator

__all__ = [
    "ConcurrentUseError",
    "DetectionPredictions",
    "Estimate",
    "OnlineEstimator",
    "VARIANT_CONFIGS",
    "FilterConfig",
    "FilterRun",
    "config_from_toml",
    "detection_predictions",
    "config_to_toml",
    "read_config",
    "filter_insertion",
    "filter_with_predictions",
    "ft_counts",
    "run_filter",
    "load_model_of",
    "measure_ft_noise",
]
