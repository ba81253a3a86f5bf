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

import math

import numpy as np
from numpy.typing import NDArray

from . import _kernels as K

__all__ = ["LAMBDA_FLOOR", "SETTLE_S", "TRIPLET_MAX_ROLL_RAD", "TRIPLET_SPAN_S", "SigmaScale", "eligible",
           "row_of"]

#: A detection is folded in once it is older than ``history_s + SETTLE_S``:
#: then no admissible late detection (at most ``history_s`` late) can roll the
#: filter back to its step.  Smaller than the online buffer's 0.5 s margin, so
#: its step is still in the buffer.
SETTLE_S = 0.25

#: Largest time span of the three detections of a noise triplet (s).  Over
#: 0.4 s the needle advances 2 mm at 5 mm/s and the deflection at the imaged
#: point is still linear in time to a few µm; at lower detection rates ``b``
#: keeps its prior (1: the stated noise).
TRIPLET_SPAN_S = 0.4

#: Largest roll change within a noise triplet (rad).  The three detections are
#: read against one state, whose error is common to all three only if their
#: rows are alike; across a bevel flip the needle-frame tip load turns with the
#: roll and the state's error no longer cancels (it read as detection noise and
#: inflated ``b`` 5-30x on flip trials, collapsing the scale).
TRIPLET_MAX_ROLL_RAD = 0.05

#: Lower bound of the scale (a variance ratio): a sigma never shrinks by more than 10x.
LAMBDA_FLOOR = 0.01


def row_of(c: K.Consts, df: NDArray, j: int) -> NDArray:
    """The y-plane measurement row of detection ``j`` (as the kernels build it)."""
    row = np.zeros(c.x0.size)
    if c.planes == 2:
        # a grid template (Consts.template_gap_m >= 0): its hole's z_g as K._zg
        b = df[j, K.D_DEPTH_M]
        zg = max((c.length_m - b) - c.template_gap_m, 0.0) if c.template_gap_m >= 0.0 else 0.0
        K.shape_row2(df[j, K.D_Z_M], b, df[j, K.D_ROLL_RAD], c.length_m,
                     c.ei_nm2, c.cols, K.PLANE_Y, row, zg)
    else:
        K.shape_row(df[j, K.D_Z_M], df[j, K.D_DEPTH_M], c.length_m, c.ei_nm2,
                    c.cols[0], c.cols[1], row)
    return row


def eligible(df: NDArray, di: NDArray, j: int, first_update: int, gate: float) -> bool:
    """Whether detection row ``j`` counts: fused (attached, within the gate),
    attached after the first F/T update step ``first_update`` (in the index
    base of the rows' slots; a detection held until then was applied against
    that update's state, with its own depth), and the first fused detection of
    its step (a second one in the same step was applied after it, not against
    the stored pre-detection state)."""
    if di[j, K.I_STATE] != K.DET_ATTACHED:
        return False
    if gate > 0.0 and not (df[j, K.D_NIS] <= gate):
        return False
    slot = di[j, K.I_SLOT]
    if slot - 1 <= first_update:
        return False
    i = j - 1
    while i >= 0 and di[i, K.I_SLOT] == slot:
        if di[i, K.I_STATE] == K.DET_ATTACHED:
            return False
        i -= 1
    return True


class SigmaScale:
    """Running estimate of the variance scale ``a`` (module docstring)."""

    __slots__ = ("nu0", "a1", "a2", "a3", "b1", "b2", "chain")

    def __init__(self, pseudo_detections: float) -> None:
        self.nu0 = float(pseudo_detections)
        self.a1 = self.a2 = self.a3 = 0.0
        self.b1 = self.b2 = 0.0
        # the last two counted detections: (time, y, row, R, roll)
        self.chain: list[tuple[float, float, NDArray, float, float]] = []

    def add(self, t: float, y: float, r: float, row: NDArray, x: NDArray, p: NDArray,
            roll_rad: float = 0.0) -> None:
        """One detection at time ``t`` with value ``y``, noise variance ``r`` and
        row ``row``, against the state ``x``, ``p`` it was applied to; ``roll_rad``
        the needle's roll at acquisition (0 in a planar filter)."""
        hph = float(row @ (p @ row))
        innov = y - float(row @ x)
        s = hph + r
        if not (math.isfinite(s) and s > 0.0 and math.isfinite(innov)):
            # an absurd detection (the filters bound sigma by US_SIGMA_MAX_M) or a
            # state without a finite variance: inf / inf would make the scale NaN
            # for the rest of the run; it tells nothing about the scale: left out
            return
        h = hph / s
        self.a1 += h * (innov * innov / s)
        self.a2 += h * (r / s)
        self.a3 += h * h
        chain = self.chain
        if (len(chain) == 2 and t - chain[0][0] <= TRIPLET_SPAN_S
                and abs(roll_rad - chain[0][4]) <= TRIPLET_MAX_ROLL_RAD
                and abs(roll_rad - chain[1][4]) <= TRIPLET_MAX_ROLL_RAD):
            (t0, y0, row0, r0, _), (t1, y1, row1, r1, _) = chain
            # all three against one state: the model's prediction removes the
            # trend, its error is (nearly) common to all three and cancels
            e0 = y0 - float(row0 @ x)
            e1 = y1 - float(row1 @ x)
            e2 = innov
            w = (t1 - t0) / (t - t0)
            d = e1 - ((1.0 - w) * e0 + w * e2)
            self.b1 += d * d / (r1 + (1.0 - w) ** 2 * r0 + w * w * r)
            self.b2 += 1.0
        self.chain = [chain[-1], (t, y, row, r, roll_rad)] if chain else [(t, y, row, r, roll_rad)]

    def value(self) -> float:
        """The current scale ``a`` (multiplies the reported variance)."""
        nu0 = self.nu0
        b = (nu0 + self.b1) / (nu0 + self.b2)
        a = (nu0 + self.a1 - b * self.a2) / (nu0 + self.a3)
        return max(a, LAMBDA_FLOOR)

    @property
    def noise_scale(self) -> float:
        """The measured detection noise as a multiple of the stated variance (``b``)."""
        return (self.nu0 + self.b1) / (self.nu0 + self.b2)
