"""Input bounds shared by every layer: the readers, ``check``/``import``, the filters and the stream.

One value each, so that a log that passes ``needlefuse check`` is one the
filters and :class:`~needlefuse.fusion.OnlineEstimator` accept, and the other
way round (docs/log-format.md, "Detections").  SI units.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "DEPTH_TOLERANCE_M", "ROLL_MAX_ABS_RAD", "US_SIGMA_MAX_M", "US_TIME_MARGIN_S", "detection_problem",
]

#: A depth (or a detection's z) up to ``L + DEPTH_TOLERANCE_M`` counts as ``L``:
#: the float noise of a millimetre-to-metre conversion, nothing more.
DEPTH_TOLERANCE_M = 1e-12

#: The largest admissible 1-sigma of an ultrasound detection (10 mm).  A larger
#: one carries no information about a needle of at most 2 m bent by
#: millimetres, and squaring an absurd one (1e200) overflows the filter.
US_SIGMA_MAX_M = 0.01

#: The largest admissible |roll| (about 1600 turns): a needle is turned by a
#: few turns at most; a larger finite value is a unit or stamp mistake, and the
#: roll's random walk would blow the filter's sigma up.
ROLL_MAX_ABS_RAD = 1e4

#: A detection's acquisition and availability times must lie within the
#: trial's force/torque time span widened by this margin on each side (s);
#: equal to the default ``FilterConfig.us_future_horizon_s``.
US_TIME_MARGIN_S = 1.0


def _g(x: float) -> str:
    # plain numbers in messages (never a numpy repr such as np.float64(0.19))
    return f"{float(x):.9g}"


def _scaled_in(value: float, lo: float, hi: float, factor: float) -> bool:
    return lo <= value / factor <= hi


def _time_hint(t: float, lo: float, hi: float) -> str:
    """The likely cause of a time outside the force/torque span."""
    far = abs(t) > 10.0 * max(abs(lo), abs(hi), 1.0)  # not just a little late or early
    if far and _scaled_in(t, lo, hi, 1e3):
        return "a time in ms read as s?"
    if far and _scaled_in(t, lo, hi, 1e6):
        return "a time in µs read as s?"
    if abs(t) > 1e8:  # after 1973 in Unix seconds: a wall-clock stamp, not the trial's clock
        return "an epoch stamp (set the trial's time origin)?"
    return "another clock, a time in ms read as s, or an epoch stamp?"


def detection_problem(
    length_m: float,
    ft_span_s: tuple[float, float],
    time_s: ArrayLike,
    z_m: ArrayLike,
    sigma_m: ArrayLike | None = None,
    available_time_s: ArrayLike | None = None,
) -> tuple[str, int, str] | None:
    """The first inadmissible ultrasound detection of a trial, or ``None``.

    The rules of :meth:`needlefuse.fusion.OnlineEstimator.add_us`, applied to
    whole arrays (``needlefuse check`` and ``needlefuse import`` use them, so
    that a log they pass is one the filters take):

    - ``0 <= z_m <= L + DEPTH_TOLERANCE_M``;
    - ``time_s`` and ``available_time_s`` within the trial's force/torque time
      span widened by :data:`US_TIME_MARGIN_S` on each side;
    - ``sigma_m`` finite, ``> 0`` and ``<= US_SIGMA_MAX_M``.

    Non-finite values are reported too (``z_m``, times, ``sigma_m``).

    Parameters
    ----------
    length_m : float
        The needle's free length ``L`` (m).
    ft_span_s : (float, float)
        First and last force/torque sample time of the trial (s).
    time_s, z_m : array_like
        Acquisition times (s) and positions along the needle (m), shape (K,).
    sigma_m, available_time_s : array_like, optional
        1-sigma (m) and availability times (s), shape (K,).

    Returns
    -------
    (str, int, str) or None
        ``(field, index, message)``: the offending field (``"z_m"``,
        ``"time_s"``, ``"available_time_s"`` or ``"sigma_m"``), the index of its
        first bad sample, and a one-line message naming the sample, the value,
        the bound and the likely cause (e.g. ``"sample 0: z_m 187 > L = 0.19 m:
        a length in mm read as m?"``); ``None`` when every detection is admissible.

    Examples
    --------
    >>> detection_problem(0.19, (0.0, 10.0), [1.0, 2.0], [0.18, 187.0])
    ('z_m', 1, 'sample 1: z_m 187 > L = 0.19 m: a length in mm read as m?')
    >>> detection_problem(0.19, (0.0, 10.0), [1.0, 2000.0], [0.18, 0.18])[2]
    'sample 1: time_s 2000 s is outside the force/torque span [0, 10] s +- 1 s: a time in ms read as s?'
    >>> detection_problem(0.19, (0.0, 10.0), [1.0], [0.18], sigma_m=[5e-4]) is None
    True
    """
    length = float(length_m)
    t0, t1 = float(ft_span_s[0]), float(ft_span_s[1])
    lo, hi = t0 - US_TIME_MARGIN_S, t1 + US_TIME_MARGIN_S
    z = np.asarray(z_m, dtype=np.float64)
    top = length + DEPTH_TOLERANCE_M
    bad = np.flatnonzero(~((z >= 0.0) & (z <= top)))  # NaN fails too
    if bad.size:
        i = int(bad[0])
        v = float(z[i])
        if v > top:
            # a millimetre value read as metres: beyond any needle (> 1 m) and on it once scaled
            mm = v > 1.0 and _scaled_in(v, 0.0, top, 1e3)
            cause = "a length in mm read as m?" if mm else "beyond the needle's tip"
            msg = f"z_m {_g(v)} > L = {_g(length)} m: {cause}"
        elif v < 0.0:
            cause = ("z runs from the clamp tip (0) to the needle tip (L): measured from the tip, "
                     "or the wrong sign?")
            msg = f"z_m {_g(v)} < 0: {cause}"
        else:
            msg = f"z_m {_g(v)} is not a finite number"
        return "z_m", i, f"sample {i}: {msg}"
    for name, values in (("time_s", time_s), ("available_time_s", available_time_s)):
        if values is None:
            continue
        t = np.asarray(values, dtype=np.float64)
        bad = np.flatnonzero(~((t >= lo) & (t <= hi)))
        if bad.size:
            i = int(bad[0])
            v = float(t[i])
            if not math.isfinite(v):
                return name, i, f"sample {i}: {name} {_g(v)} is not a finite number"
            return name, i, (
                f"sample {i}: {name} {_g(v)} s is outside the force/torque span "
                f"[{_g(t0)}, {_g(t1)}] s +- {_g(US_TIME_MARGIN_S)} s: {_time_hint(v, lo, hi)}"
            )
    if sigma_m is not None:
        s = np.asarray(sigma_m, dtype=np.float64)
        bad = np.flatnonzero(~((s > 0.0) & (s <= US_SIGMA_MAX_M)))
        if bad.size:
            i = int(bad[0])
            v = float(s[i])
            if not math.isfinite(v) or v <= 0.0:
                return "sigma_m", i, f"sample {i}: sigma_m must be finite and > 0, got {_g(v)}"
            cause = ("a length in mm read as m?" if _scaled_in(v, 0.0, US_SIGMA_MAX_M, 1e3)
                     else "no information about the needle's shape")
            return "sigma_m", i, (
                f"sample {i}: sigma_m {_g(v)} m > {_g(US_SIGMA_MAX_M)} m (US_SIGMA_MAX_M): {cause}"
            )
    return None
