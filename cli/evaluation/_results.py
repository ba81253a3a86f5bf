"""The estimates file written by ``needlefuse estimate`` (HDF5, documented in docs/cli.md).

Layout (all SI, unit in the name and in a ``unit`` attribute)::

    /                      attrs: format = "needlefuse-estimates", format_version = "1.0",
                                  model, model_description, needlefuse_version
    /trials/trial-<kkk>    one group per trial, trial-000, trial-001, ... in input order
                           (names sort as they were written);
                           attrs: file, trial (the trial's name in its log), tissue,
                                  parameter_names, parameter_units
        time_s      (N,)   force/torque sample times
        depth_m     (N,)   inserted length
        tip_m       (N,)   estimated tip deflection (NaN: no estimate)
        tip_sigma_m (N,)   its 1-sigma (only for variants that report one)
        params      (N, k) load magnitudes, columns as parameter_names
        tip_x_m     (N,)   estimated tip deflection in the world x plane (for a
                           trial with format-1.1 content, by variants that estimate
                           it: the closed forms and the two-plane kf*; tip_m is
                           then world y)
        tip_x_sigma_m (N,) its 1-sigma (only when the variant reports one)
        params_x    (N, k) x-plane load magnitudes (when the variant gives them)
        template_position_m (N,)   (a trial with a grid template, format 1.1) z_g =
                           L - b - gap of the template hole, NaN where it no longer
                           acts (z_g <= 0); attrs template_gap_m
        template_force (N, 2) the template reaction [Fx, Fy] on the needle in the
                           world frame, N, as used by the estimate; attrs
                           source = "measured" (ft/template_force)
        final_shape/       attrs: time_s, depth_m (the last sample with an estimate),
                           template_position_m (z_g there, NaN: not acting; only
                           with a template)
            z_m          (P,)  positions along the needle, 0..L
            deflection_m (P,)  estimated shape (world y; with the template's bending)
            deflection_x_m (P,) estimated x shape (when params_x is given)

A trial the variant cannot estimate (a template without ``ft/template_force``
for a force/torque-only variant) has attrs ``status = "unidentifiable"`` and
``reason``, and only ``time_s`` and ``depth_m``; estimated trials of a log
with format-1.1 content have ``status = "ok"`` (1.0 logs: no status attribute,
the file of before).

Every dataset is chunked and compressed (gzip) with a Fletcher-32 checksum,
so h5py reports a corrupted chunk instead of returning wrong numbers.

The file is built in memory and written with plain file I/O: HDF5 itself
never writes to disk, so a full or failing disk is one
:class:`~needlefuse.data._atomic.OutputError` (an ``OSError``), never a
crash of the HDF5 library (which segfaults at exit after a failed close).
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from needlefuse import __version__
from needlefuse.data import ExperimentLog, Trial, atomic_output
from needlefuse.model import TrialEstimate, UnidentifiableError

from ._variants import Variant, series

__all__ = ["FORMAT", "SHAPE_POINTS", "trial_group_name", "write_results"]

FORMAT = "needlefuse-estimates"
SHAPE_POINTS = 96
#: Dataset storage: chunked, gzip-compressed, Fletcher-32 checksummed.
STORAGE: dict[str, Any] = {"chunks": True, "compression": "gzip", "compression_opts": 4, "fletcher32": True}


def trial_group_name(k: int) -> str:
    """The group name of the k-th trial: ``trial-000``, ... (names sort in input order).

    Examples
    --------
    >>> trial_group_name(7)
    'trial-007'
    """
    return f"trial-{k:03d}"


def _dataset(group: h5py.Group, name: str, data: Any, unit: str) -> h5py.Dataset:
    arr = np.asarray(data, dtype=float)
    ds = group.create_dataset(name, data=arr, **(STORAGE if arr.size else {}))
    ds.attrs["unit"] = unit
    return ds


def write_results(
    path: Path,
    variant: Variant,
    runs: Sequence[tuple[ExperimentLog, Trial, TrialEstimate | UnidentifiableError]],
) -> None:
    """Write the estimates file atomically (:func:`needlefuse.data.atomic_output`).

    Parameters
    ----------
    path : Path
        The results file (replaced only once complete).
    variant : Variant
        The variant that made the estimates.
    runs : sequence of (ExperimentLog, Trial, TrialEstimate or UnidentifiableError)
        One entry per trial, in output order; an UnidentifiableError (what
        the variant raised) gives an ``unidentifiable`` trial group.
    """
    image = _results_image(variant, runs)
    with atomic_output(Path(path)) as tmp, open(tmp, "wb") as out:
        out.write(image)


def _results_image(
    variant: Variant,
    runs: Sequence[tuple[ExperimentLog, Trial, TrialEstimate | UnidentifiableError]],
) -> bytes:
    """The bytes of the results file, built in memory (HDF5 never touches the disk)."""
    buffer = io.BytesIO()
    with h5py.File(buffer, "w") as f:
        f.attrs["format"] = FORMAT
        f.attrs["format_version"] = "1.0"
        f.attrs["model"] = variant.name
        f.attrs["model_description"] = variant.description
        f.attrs["needlefuse_version"] = __version__
        trials = f.create_group("trials")
        for k, (log, trial, est) in enumerate(runs):
            g = trials.create_group(trial_group_name(k))
            g.attrs["file"] = str(log.path)
            g.attrs["trial"] = trial.name
            g.attrs["tissue"] = trial.tissue
            if isinstance(est, UnidentifiableError):
                g.attrs["status"] = "unidentifiable"
                g.attrs["reason"] = " ".join(str(est).split())
                _dataset(g, "time_s", trial.ft.time_s, "s")
                _dataset(g, "depth_m", trial.ft.depth_m, "m")
                continue
            if trial.is_format_1_1:
                g.attrs["status"] = "ok"
            time_s, depth_m = series(est)
            g.attrs["parameter_names"] = list(est.load_model.parameter_names)
            g.attrs["parameter_units"] = list(est.load_model.parameter_units)
            _dataset(g, "time_s", time_s, "s")
            _dataset(g, "depth_m", depth_m, "m")
            _dataset(g, "tip_m", est.tip_m, "m")
            if est.tip_sigma_m is not None:
                _dataset(g, "tip_sigma_m", est.tip_sigma_m, "m")
            _dataset(g, "params", est.params, ", ".join(est.load_model.parameter_units))
            # the x plane only for format-1.1 content (a 1.0 log: today's file)
            with_x = trial.is_format_1_1
            if with_x and est.tip_x_m is not None:
                _dataset(g, "tip_x_m", est.tip_x_m, "m")
            if with_x and est.tip_x_sigma_m is not None:
                _dataset(g, "tip_x_sigma_m", est.tip_x_sigma_m, "m")
            if with_x and est.params_x is not None:
                _dataset(g, "params_x", est.params_x, ", ".join(est.load_model.parameter_units))
            tpl = est.template
            if tpl is not None:
                ds = _dataset(g, "template_position_m", tpl.position_m, "m")
                ds.attrs["template_gap_m"] = tpl.gap_m
                ds = _dataset(g, "template_force", tpl.force_n, "N")
                # the closed forms use the reading; the filters estimate it (a state)
                measured = trial.ft.template_force is not None and np.array_equal(
                    tpl.force_n, trial.ft.template_force, equal_nan=True)
                ds.attrs["source"] = "measured" if measured else "estimated"
            last = est.last_valid
            shape = g.create_group("final_shape")
            z = np.linspace(0.0, log.needle.length_m, SHAPE_POINTS)
            _dataset(shape, "z_m", z, "m")
            if last is None:
                _dataset(shape, "deflection_m", np.full(z.shape, np.nan), "m")
                if with_x and est.params_x is not None:
                    _dataset(shape, "deflection_x_m", np.full(z.shape, np.nan), "m")
                shape.attrs["time_s"] = np.nan
                shape.attrs["depth_m"] = np.nan
            else:
                _dataset(shape, "deflection_m", est.shape_at(log.needle, last, z), "m")
                if with_x and est.params_x is not None:
                    _dataset(shape, "deflection_x_m", est.shape_at(log.needle, last, z, plane="x"), "m")
                shape.attrs["time_s"] = float(time_s[last])
                shape.attrs["depth_m"] = float(depth_m[last])
            if tpl is not None:
                shape.attrs["template_position_m"] = (
                    np.nan if last is None else float(tpl.position_m[last]))
    return buffer.getvalue()
