"""Input bounds shared by every layer: the readers, ``check``/``import``, the filters and the stream.

One value each, so that a log that passes ``needlefuse check`` is one the
filters and :class:`~needlefuse.fusion.OnlineEstimator` accept, and the other
way round (docs/log-format.md, "Bounds").  SI units.
"""

from __future__ import annotations

__all__ = ["DEPTH_TOLERANCE_M", "ROLL_MAX_ABS_RAD", "US_SIGMA_MAX_M", "US_TIME_MARGIN_S"]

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
