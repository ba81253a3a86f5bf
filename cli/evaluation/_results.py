"""The estimates file written by ``needlefuse estimate`` (HDF5, documented in docs/cli.md).

Layout (all SI, unit in the name and in a ``unit`` attribute)::

    /                      attrs: format = "needlefuse-estimates", format_version = "1.0",
                                  model, model_description, needlefuse_version
    /trials/<k>            one group per trial, k = 0, 1, ... in input order;
                           attrs: file, trial, tissue, parameter_names, parameter_units
        time_s      (N,)   force/torque sample times
        depth_m     (N,)   inserted length
        tip_m       (N,)   estimated tip deflection (NaN: no estimate)
        tip_sigma_m (N,)   its 1-sigma (only for variants that report one)
        params      (N, k) load magnitudes, columns as parameter_names
        final_shape/       attrs: time_s, depth_m (the last sample with an estimate)
            z_m          (P,)  positions along the needle, 0..L
            deflection_m (P,)  estimated shape
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from needlefuse.data import ExperimentLog, Trial, atomic_output
from needlefuse.model import TrialEstimate

from ._variants import Variant, series

__all__ = ["FORMAT", "write_results", "SHAPE_POINTS"]

FORMAT = "needlefuse-estimates"
SHAPE_POINTS = 96


def _version() -> str:
    try:
        return version("needlefuse")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "unknown"


def _dataset(group: h5py.Group, name: str, data: Any, unit: str) -> None:
    ds = group.create_dataset(name, data=np.asarray(data, dtype=float))
    ds.attrs["unit"] = unit


def write_results(
    path: Path,
    variant: Variant,
    runs: Sequence[tuple[ExperimentLog, Trial, TrialEstimate]],
) -> None:
    """Write the estimates file atomically (:func:`needlefuse.data.atomic_output`).

    Parameters
    ----------
    path : Path
        The results file (replaced only once complete).
    variant : Variant
        The variant that made the estimates.
    runs : sequence of (ExperimentLog, Trial, TrialEstimate)
        One entry per trial, in output order.
    """
    with atomic_output(Path(path)) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = "1.0"
        f.attrs["model"] = variant.name
        f.attrs["model_description"] = variant.description
        f.attrs["needlefuse_version"] = _version()
        trials = f.create_group("trials")
        for k, (log, trial, est) in enumerate(runs):
            time_s, depth_m = series(est)
            g = trials.create_group(str(k))
            g.attrs["file"] = str(log.path)
            g.attrs["trial"] = trial.name
            g.attrs["tissue"] = trial.tissue
            g.attrs["parameter_names"] = list(est.load_model.parameter_names)
            g.attrs["parameter_units"] = list(est.load_model.parameter_units)
            _dataset(g, "time_s", time_s, "s")
            _dataset(g, "depth_m", depth_m, "m")
            _dataset(g, "tip_m", est.tip_m, "m")
            if est.tip_sigma_m is not None:
                _dataset(g, "tip_sigma_m", est.tip_sigma_m, "m")
            ds = g.create_dataset("params", data=np.asarray(est.params, dtype=float))
            ds.attrs["unit"] = ", ".join(est.load_model.parameter_units)
            last = est.last_valid
            shape = g.create_group("final_shape")
            z = np.linspace(0.0, log.needle.length_m, SHAPE_POINTS)
            _dataset(shape, "z_m", z, "m")
            if last is None:
                _dataset(shape, "deflection_m", np.full(z.shape, np.nan), "m")
                shape.attrs["time_s"] = np.nan
                shape.attrs["depth_m"] = np.nan
            else:
                _dataset(shape, "deflection_m", est.shape_at(log.needle, last, z), "m")
                shape.attrs["time_s"] = float(time_s[last])
                shape.attrs["depth_m"] = float(depth_m[last])
