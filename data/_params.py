"""Range checks of the simulator's parameters, with one-line messages.

Every bad value raises :class:`needlefuse.model.ParameterError` (a
``ValueError``) naming the parameter, the allowed range and the value, so that
the command line can report it as a usage error in one line.
"""

from __future__ import annotations

import math

from needlefuse.model import ParameterError

__all__ = ["check_range"]


def check_range(
    name: str,
    value: float,
    low: float = -math.inf,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
    unit: str = "",
    why: str = "",
) -> float:
    """Return ``float(value)`` if it is a number in the interval, else raise.

    Parameters
    ----------
    name : str
        The parameter's name as the caller spells it (e.g. ``"final_depth_m"``).
    value : float
    low, high : float
        The bounds; infinite bounds are always open.
    low_open, high_open : bool
        Exclude the bound itself.
    unit : str
        Appended to the interval in the message (e.g. ``"m"``).
    why : str
        A short reason appended in parentheses (e.g. where a bound comes from).

    Raises
    ------
    ParameterError
        For a non-number, NaN or a value outside the interval.

    Examples
    --------
    >>> check_range("speed_m_per_s", 0.005, 0.0, low_open=True)
    0.005
    >>> check_range("speed_m_per_s", -1.0, 0.0, low_open=True, unit="m/s")
    Traceback (most recent call last):
    ...
    needlefuse.model._errors.ParameterError: speed_m_per_s must be in (0, inf) m/s, got -1.0
    """
    left = "(" if low_open or math.isinf(low) else "["
    right = ")" if high_open or math.isinf(high) else "]"
    interval = f"{left}{low:g}, {high:g}{right}" + (f" {unit}" if unit else "")
    message = f"{name} must be in {interval}, got {value!r}" + (f" ({why})" if why else "")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ParameterError(message) from None
    below = v <= low if low_open else v < low
    above = v >= high if high_open else v > high
    if math.isnan(v) or below or above:
        raise ParameterError(message)
    return v
