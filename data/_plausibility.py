"""Warnings about physically implausible samples in a valid log.

A log can follow the format and still hold samples that no real insertion of an
18G-class needle produces: a saturated or EMI-struck force/torque sensor, a
depth encoder that skips, a recording that paused.  Such a file is *valid*
(:func:`read_log` accepts it); :func:`plausibility_warnings` says what looks
wrong so that ``needlefuse check`` can print it.  Thresholds are documented in
``docs/log-format.md``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from needlefuse.model import Needle, world_base_loads

from ._types import ExperimentLog

__all__ = [
    "LOAD_LIMIT_FACTOR",
    "MAX_PLAUSIBLE_DEPTH_STEP_M",
    "MAX_PLAUSIBLE_FORCE_N",
    "MAX_PLAUSIBLE_MOMENT_NM",
    "MAX_PLAUSIBLE_TIME_GAP_S",
    "STEEL_MODULUS_PA",
    "STEEL_YIELD_STRESS_PA",
    "NeedleLoadLimits",
    "needle_load_limits",
    "plausibility_warnings",
    "unit_findings",
    "unit_warnings",
]

#: Yield stress assumed for the needle (Pa): above that of any needle steel
#: (full-hard 304 stainless about 1.1 GPa, 17-7 PH up to 1.6 GPa), so that the
#: bound errs on the side of no warning.
STEEL_YIELD_STRESS_PA = 2.0e9
#: Young's modulus assumed when the log gives only the flexural rigidity (Pa).
STEEL_MODULUS_PA = 200e9
#: A recording is implausible when it exceeds this many times the load that
#: yields the needle (margin for the lever arm of the sensor, geometry and
#: sensor offsets).  A unit mistake of a factor 1000 (N·mm read as N·m, mN
#: read as N) exceeds it by far: the paper's needle carries at most 0.65 N·m
#: by this rule, its insertions reach 0.02 N·m.
LOAD_LIMIT_FACTOR = 2.0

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


class NeedleLoadLimits(NamedTuple):
    """The largest plausible loads of a needle (from its yield, times :data:`LOAD_LIMIT_FACTOR`)."""

    moment_nm: float
    """``LOAD_LIMIT_FACTOR * STEEL_YIELD_STRESS_PA * W``, W the elastic section modulus (N·m)."""
    axial_force_n: float
    """``LOAD_LIMIT_FACTOR * STEEL_YIELD_STRESS_PA * A``, A the cross-section (N)."""
    section_modulus_m3: float
    area_m2: float


def needle_load_limits(needle: Needle, geometry: dict[str, float] | None = None) -> NeedleLoadLimits:
    """What the needle can carry before yielding, times :data:`LOAD_LIMIT_FACTOR`.

    A tube of outer and inner diameters ``D``, ``d`` has the section modulus
    ``W = π (D⁴ - d⁴) / (32 D)`` and the area ``A = π (D² - d²) / 4``; it
    yields in bending at ``M = σ_y W`` and in compression at ``F = σ_y A``.
    Without the geometry (only ``E I``), the needle is taken as a solid steel
    rod of the same ``E I`` (``E`` = :data:`STEEL_MODULUS_PA`): of all tubes of
    that rigidity it has the largest ``W`` and ``A``, so the bound stays an
    upper bound.

    Examples
    --------
    The paper's needle (18G, ``D`` = 1.27 mm, ``d`` = 0.838 mm):
    ``W = π (1.27⁴ - 0.838⁴) / (32 · 1.27) mm³ = 0.163 mm³``, so
    ``2 · 2 GPa · 0.163e-9 m³ = 0.65 N·m``.

    >>> from needlefuse.model import Needle
    >>> n = Needle(length_m=0.19, clamp_offset_m=0.05, flexural_rigidity_nm2=0.0207)
    >>> geo = {"youngs_modulus_pa": 200e9, "outer_diameter_m": 1.27e-3, "inner_diameter_m": 0.838e-3}
    >>> round(needle_load_limits(n, geo).moment_nm, 2)
    0.65
    """
    if geometry and all(k in geometry for k in ("outer_diameter_m", "inner_diameter_m")):
        od, idm = float(geometry["outer_diameter_m"]), float(geometry["inner_diameter_m"])
    else:
        inertia = float(needle.flexural_rigidity_nm2) / STEEL_MODULUS_PA
        od, idm = (64.0 * inertia / math.pi) ** 0.25, 0.0
    w = math.pi * (od**4 - idm**4) / (32.0 * od)
    a = math.pi * (od**2 - idm**2) / 4.0
    k = LOAD_LIMIT_FACTOR * STEEL_YIELD_STRESS_PA
    return NeedleLoadLimits(moment_nm=k * w, axial_force_n=k * a, section_modulus_m3=w, area_m2=a)


def _peak(values: NDArray) -> tuple[float, int]:
    finite = np.where(np.isfinite(values), values, -np.inf)
    i = int(np.argmax(finite))
    return float(finite[i]), i


def unit_warnings(log: ExperimentLog) -> list[str]:
    """Recordings that the needle cannot have produced: most likely a unit mistake.

    Per trial, at most one message per kind, naming the likely mistake:

    - the sensor moment ``|[Mx, My]|`` above :func:`needle_load_limits`'s
      moment: N·mm read as N·m?
    - the bending moment at the clamp ``M_b = M + c F`` (both planes, the
      wrench de-rotated by the roll) above it while the sensor moment is not:
      the forces are too large for the moments, mN read as N?
    - ``|Fz|`` above the axial limit: mN read as N?

    Parameters
    ----------
    log : ExperimentLog
        A log (read or imported).

    Returns
    -------
    list of str
        One-line messages ``"<file>: /trials/<name>/ft/wrench: <problem>"``;
        empty when the recording is plausible.

    Examples
    --------
    >>> import numpy as np
    >>> from needlefuse.data import ExperimentLog, ForceTorqueStream, Trial
    >>> from needlefuse.model import Needle
    >>> w = np.zeros((2, 6)); w[:, 1] = 0.2; w[:, 3] = -0.2 * 0.24 * 1000  # Mx in N·mm
    >>> ft = ForceTorqueStream(time_s=np.array([0.0, 1.0]), depth_m=np.zeros(2), wrench=w)
    >>> needle = Needle(length_m=0.19, clamp_offset_m=0.05, flexural_rigidity_nm2=0.0207)
    >>> log = ExperimentLog(needle=needle, trials={"t": Trial(name="t", tissue="g", ft=ft)})
    >>> print(unit_warnings(log)[0])  # doctest: +ELLIPSIS
    <memory>: /trials/t/ft/wrench: |M| up to 48 N·m ... N·mm read as N·m (units.moment = "N.mm")?
    """
    file = str(log.path) if getattr(log, "path", None) else "<memory>"
    return [f"{file}: /trials/{name}/ft/{dataset}: {problem}"
            for name, dataset, problem in unit_findings(log)]


def unit_findings(log: ExperimentLog) -> list[tuple[str, str, str]]:
    """:func:`unit_warnings` as ``(trial, dataset, problem)`` (``needlefuse import`` names the mapping)."""
    limits = needle_load_limits(log.needle, log.needle_geometry)
    m_lim, f_lim = limits.moment_nm, limits.axial_force_n
    c = float(log.needle.clamp_offset_m)
    out: list[tuple[str, str, str]] = []
    for name, trial in log.trials.items():
        ft = trial.ft
        w = np.asarray(ft.wrench, dtype=np.float64)
        if w.shape[0] == 0:
            continue
        t = np.asarray(ft.time_s, dtype=np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            sensor_m = np.hypot(w[:, 3], w[:, 4])
            fb_y, mb_y, fb_x, mb_x = world_base_loads(w, ft.roll_rad, c)
            clamp_m = np.hypot(np.asarray(mb_y), np.asarray(mb_x))
            axial = np.abs(w[:, 2])
        peak, i = _peak(sensor_m)
        yield_note = (f"above what the needle can carry before yielding ({m_lim:.3g} N·m = "
                      f"{LOAD_LIMIT_FACTOR:g} x yield moment, docs/log-format.md)")
        if peak > m_lim:
            cause = ('N·mm read as N·m (units.moment = "N.mm")?' if peak / 1000.0 <= m_lim
                     else "sensor saturation, or a unit mistake?")
            out.append((name, "wrench",
                        f"|M| up to {peak:.3g} N·m (t = {t[i]:.6g} s), {yield_note}: {cause}"))
        else:
            peak_b, j = _peak(clamp_m)
            if peak_b > m_lim:
                cause = ('forces in mN read as N (units.force = "mN")?' if c > 0
                         else "a unit mistake?")
                out.append((name, "wrench",
                            f"the bending moment at the clamp M + c F reaches {peak_b:.3g} N·m "
                            f"(t = {t[j]:.6g} s) while the sensor moment stays below {m_lim:.3g} N·m, "
                            f"{yield_note}: {cause}"))
        peak_f, k = _peak(axial)
        if peak_f > f_lim:
            cause = ('mN read as N (units.force = "mN")?' if peak_f / 1000.0 <= f_lim
                     else "sensor saturation, or a unit mistake?")
            out.append((name, "wrench",
                        f"|Fz| up to {peak_f:.3g} N (t = {t[k]:.6g} s), above what the needle can carry "
                        f"before yielding ({f_lim:.3g} N = {LOAD_LIMIT_FACTOR:g} x axial yield force): "
                        f"{cause}"))
    return out
