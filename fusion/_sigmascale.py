"""An honest reported sigma for ``kf-us``: a variance scale measured from the detections.

The Kalman gain depends only on the ratios of the prior, the process noise
and the measurement noise; their common size is what the reported sigma
needs and what the world decides (how much the loads and biases really wander
compared with the random walks assumed).  Each detection's innovation
``nu = y - h x`` has variance ``a·hPhᵀ + R_true`` if the filter's covariance is
``a`` times too small or large.  So, per detection (``S = hPhᵀ + R`` the
filter's own innovation variance)::

    h = hPhᵀ / S,  r = R / S,  n = nu² / S,      E[n] = a·h + b·r

and ``a`` is the least-squares solution given ``b`` (the true detection noise
as a multiple of the stated one), with ``nu0`` pseudo-detections at ``a = 1``::

    a = (nu0 + Σ h n − b Σ h r) / (nu0 + Σ h²)

(without R, ``h = 1``: the posterior-mean-like ``(nu0 + Σ NIS) / (nu0 + k)``
of a conjugate prior of ``nu0`` pseudo-detections).  ``b`` is *measured*, not
taken from the log: a stated ``sigma_m`` that is 2x too large would make
``a`` collapse (NIS then measures R, not P).  Three consecutive detections
within ``TRIPLET_SPAN_S``, read against one state, see the same needle: the
middle one minus the linear interpolation of its neighbours is pure detection
noise (second differences, as the F/T noise is measured from first
differences), so ``b = (nu0 + Σ d²/Var_stated(d)) / (nu0 + k)``.

The estimate is untouched: only the reported sigma is multiplied by
``sqrt(a)``.  Causality and ``batch == online``: a detection is folded in
only once no late detection can replay its step any more (older than
``history_s + SETTLE_S``), from the stored pre-detection state of its step;
both paths call :class:`SigmaScale` with the same numbers in the same order.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from . import _kernels as K
from . import _step as S
from ._step import LAMBDA_FLOOR, SETTLE_S, TRIPLET_MAX_ROLL_RAD, TRIPLET_SPAN_S

__all__ = ["LAMBDA_FLOOR", "SETTLE_S", "TRIPLET_MAX_ROLL_RAD", "TRIPLET_SPAN_S", "SigmaScale", "eligible",
           "row_of"]

# The constants (defined in fusion/_step.py, where the compiled scale uses them):
# SETTLE_S = 0.25: a detection is folded in once it is older than
#   ``history_s + SETTLE_S``: then no admissible late detection (at most
#   ``history_s`` late) can roll the filter back to its step.  Smaller than the
#   online buffer's 0.5 s margin, so its step is still in the buffer.
# TRIPLET_SPAN_S = 0.4: largest time span of the three detections of a noise
#   triplet (s).  Over 0.4 s the needle advances 2 mm at 5 mm/s and the
#   deflection at the imaged point is still linear in time to a few µm; at lower
#   detection rates ``b`` keeps its prior (1: the stated noise).
# TRIPLET_MAX_ROLL_RAD = 0.05: largest roll change within a noise triplet (rad).
#   The three detections are read against one state, whose error is common to
#   all three only if their rows are alike; across a bevel flip the needle-frame
#   tip load turns with the roll and the state's error no longer cancels (it read
#   as detection noise and inflated ``b`` 5-30x on flip trials, collapsing the scale).
# LAMBDA_FLOOR = 0.01: lower bound of the scale (a variance ratio): a sigma never
#   shrinks by more than 10x.


def row_of(c: K.Consts, df: NDArray, j: int) -> NDArray:
    """The y-plane measurement row of detection ``j`` (as the kernels build it)."""
    row = np.zeros(c.x0.size)
    S.det_row(c, df, j, row, K.two_flag(c.planes))
    return row


def eligible(df: NDArray, di: NDArray, j: int, first_update: int, gate: float) -> bool:
    """Whether detection row ``j`` counts: fused (attached, within the gate),
    attached after the first F/T update step ``first_update`` (in the index base
    of the rows' slots; a detection held until then was applied against that
    update's state, with its own depth), and the first fused detection of its step
    (a second one in the same step was applied after it, not against the stored
    pre-detection state).  (:func:`fusion._step.eligible`, which the online step calls.)"""
    return bool(S.eligible(df, di, j, first_update, gate))


class SigmaScale:
    """Running estimate of the variance scale ``a`` (module docstring): a view of the
    compiled scale's state (``fusion/_step.py``, ``SS_*``), which the online step
    updates in place; the batch path adds through :meth:`add` / :meth:`add_det`."""

    __slots__ = ("nu0", "state")

    def __init__(self, pseudo_detections: float) -> None:
        self.nu0 = float(pseudo_detections)
        self.state: NDArray | None = None  # allocated at the first detection (its row size)

    def _state(self, n: int) -> NDArray:
        if self.state is None:
            self.state = S.new_scale(self.nu0, n)
        return self.state

    def add(self, t: float, y: float, r: float, row: NDArray, x: NDArray, p: NDArray,
            roll_rad: float = 0.0) -> None:
        """One detection at time ``t`` with value ``y``, noise variance ``r`` and
        row ``row``, against the state ``x``, ``p`` it was applied to; ``roll_rad``
        the needle's roll at acquisition (0 in a planar filter)."""
        f = np.ascontiguousarray
        S.scale_add(self._state(len(x)), float(t), float(y), float(r), f(row, dtype=float), f(x, dtype=float),
                    f(p, dtype=float), float(roll_rad))

    def add_det(self, c: K.Consts, df: NDArray, j: int, x: NDArray, p: NDArray) -> None:
        """Detection row ``j`` of the kernels' rows against its step's state ``x, p``."""
        S.scale_add_det(c, self._state(x.size), df, j, x, p, np.zeros(x.size), K.two_flag(c.planes))

    def value(self) -> float:
        """The current scale ``a`` (multiplies the reported variance)."""
        return 1.0 if self.state is None else float(S.scale_value(self.state))

    @property
    def noise_scale(self) -> float:
        """The measured detection noise as a multiple of the stated variance (``b``)."""
        if self.state is None:
            return 1.0
        return float((self.nu0 + self.state[S.SS_B1]) / (self.nu0 + self.state[S.SS_B2]))
