"""Warnings about physically implausible samples in a valid log.

A log can follow the format and still hold samples that no real insertion of an
18G-class needle produces: a saturated or EMI-struck force/torque sensor, a
depth encoder that skips, a recording that paused.  Such a file is *valid*
(:func:`read_log` accepts it); :func:`plausibility_warnings` says what looks
wrong so that ``needlefuse check`` can print it.  Thresholds are documented in
``docs/log-format.md``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ._types import ExperimentLog

__all__ = [
    "MAX_PLAUSIBLE_DEPTH_STEP_M",
    "MAX_PLAUSIBLE_FORCE_N",
    "MAX_PLAUSIBLE_MOMENT_NM",
    "MAX_PLAUSIBLE_TIME_GAP_S",
    "plausibility_warnings",
]

#: Largest plausible magnitude of the base force ``|[Fx, Fy, Fz]|`` (N).
MAX_PLAUSIBLE_FORCE_N = 50.0
#: Largest plausible magnitude of the base moment ``|[Mx, My, Mz]|`` (N·m).
MAX_PLAUSIBLE_MOMENT_NM = 5.0
#: Largest plausible change of depth between consecutive F/T samples (m).
MAX_PLAUSIBLE_DEPTH_STEP_M = 5e-3
#: Largest plausible gap between consecutive F/T samples (s).
MAX_PLAUSIBLE_TIME_GAP_S = 1.0


def _first_and_count(mask: NDArray) -> tuple[int, int]:
    idx = np.flatnonzero(mask)
    return int(idx[0]), int(idx.size)


def _samples(n: int) -> str:
    return f"{n} sample{'s' if n != 1 else ''}"


def plausibility_warnings(log: ExperimentLog) -> list[str]:
    """Physically implausible force/torque samples, one message per trial and kind.

    Checked on every F/T sample that is not dropped (all-NaN rows are skipped):

    - ``|F| > 50 N``: force magnitude ``|[Fx, Fy, Fz]|``;
    - ``|M| > 5 N·m``: moment magnitude ``|[Mx, My, Mz]|``;
    - ``|F| > 50 N`` of a sensed template force ``|[Fx, Fy]|`` (format 1.1);
    - a depth change of more than 5 mm between consecutive samples;
    - a gap of more than 1 s between consecutive samples.

    Parameters
    ----------
    log : ExperimentLog
        A log as returned by :func:`needlefuse.data.read_log`.

    Returns
    -------
    list of str
        One-line messages ``"<file>: /trials/<name>/ft/<dataset>: <problem>"``
        (the file is ``<memory>`` for a log that was not read from a file),
        naming the count, the first offending sample and the extreme value; an
        empty list when nothing looks wrong.

    Examples
    --------
    >>> from needlefuse.data import InsertionProtocol, simulate_log
    >>> log = simulate_log("gelatin-160", n_trials=1,
    ...                    protocol=InsertionProtocol(final_depth_m=0.03))
    >>> plausibility_warnings(log)
    []
    """
    file = str(log.path) if getattr(log, "path", None) else "<memory>"
    out: list[str] = []
    for name, trial in log.trials.items():
        ft = trial.ft
        base = f"{file}: /trials/{name}/ft"
        t = np.asarray(ft.time_s, dtype=np.float64)
        w = np.asarray(ft.wrench, dtype=np.float64)
        valid = np.isfinite(w).all(axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            force = np.where(valid, np.hypot(np.hypot(w[:, 0], w[:, 1]), w[:, 2]), 0.0)
            moment = np.where(valid, np.hypot(np.hypot(w[:, 3], w[:, 4]), w[:, 5]), 0.0)
        for values, limit, unit, what in (
            (force, MAX_PLAUSIBLE_FORCE_N, "N", "|F|"),
            (moment, MAX_PLAUSIBLE_MOMENT_NM, "N·m", "|M|"),
        ):
            mask = values > limit
            if mask.any():
                i, n = _first_and_count(mask)
                out.append(
                    f"{base}/wrench: {_samples(n)} with {what} > {limit:g} {unit} "
                    f"(first at t = {t[i]:.6g} s, max {float(values.max()):.3g} {unit}); "
                    f"sensor saturation or interference?"
                )
        if ft.template_force is not None:
            tf = np.asarray(ft.template_force, dtype=np.float64)
            ok = np.isfinite(tf).all(axis=1)
            with np.errstate(over="ignore", invalid="ignore"):
                mag = np.where(ok, np.hypot(tf[:, 0], tf[:, 1]), 0.0)
            mask = mag > MAX_PLAUSIBLE_FORCE_N
            if mask.any():
                i, n = _first_and_count(mask)
                out.append(
                    f"{base}/template_force: {_samples(n)} with |F| > {MAX_PLAUSIBLE_FORCE_N:g} N "
                    f"(first at t = {t[i]:.6g} s, max {float(mag.max()):.3g} N); "
                    f"sensor saturation or interference?"
                )
        if t.size > 1:
            with np.errstate(over="ignore", invalid="ignore"):
                step = np.abs(np.diff(np.asarray(ft.depth_m, dtype=np.float64)))
                gap = np.diff(t)
            mask = step > MAX_PLAUSIBLE_DEPTH_STEP_M
            if mask.any():
                i, n = _first_and_count(mask)
                out.append(
                    f"{base}/depth_m: {n} depth jump{'s' if n != 1 else ''} > "
                    f"{MAX_PLAUSIBLE_DEPTH_STEP_M * 1e3:g} mm between consecutive samples "
                    f"(first at t = {t[i + 1]:.6g} s, max {float(step.max()) * 1e3:.3g} mm)"
                )
            mask = gap > MAX_PLAUSIBLE_TIME_GAP_S
            if mask.any():
                i, n = _first_and_count(mask)
                out.append(
                    f"{base}/time_s: {n} gap{'s' if n != 1 else ''} > "
                    f"{MAX_PLAUSIBLE_TIME_GAP_S:g} s between consecutive samples "
                    f"(first at t = {t[i]:.6g} s, max {float(gap.max()):.3g} s)"
                )
    return out
