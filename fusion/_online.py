"""The online estimator: one call per force/torque sample, detections when they arrive."""

from __future__ import annotations

import functools
import math
import numbers
import threading
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlefuse.model import (
    DEPTH_TOLERANCE_M,
    ROLL_MAX_ABS_RAD,
    US_SIGMA_MAX_M,
    DataError,
    Needle,
    NeedlefuseError,
    ParameterError,
)

from . import _errormodel as E
from . import _kernels as K
from . import _step as S
from ._config import VARIANT_CONFIGS, FilterConfig
from ._filter import (
    consts_of,
    error_model_of,
    ft_counts,
    load_model_of,
    new_counts,
    shape_rows2,
    sigma_scaled,
)

__all__ = ["ConcurrentUseError", "Estimate", "OnlineEstimator"]

#: Samples kept before the oldest step a late detection can reach (s): fusion/_step.py.
_TRIM_MARGIN_S = S.TRIM_MARGIN_S


_F64 = np.dtype(np.float64)
#: the views a trim swaps with their spare ones (``name + "_b"``; fusion/_step.swap_trim)
_SWAPPED = frozenset(n + b for n in ("sf", "flags", "pre_x", "pre_p") for b in ("", "_b"))


def _exclusive(method):
    """``method`` under the estimator's non-blocking lock (the threading contract)."""

    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        if not self._lock.acquire(False):
            raise self._busy()
        try:
            return method(self, *args, **kwargs)
        finally:
            self._lock.release()

    return guarded


class ConcurrentUseError(NeedlefuseError, RuntimeError):
    """An :class:`OnlineEstimator` was called while another call on it was still running
    (from another thread): the estimator is one thread's at a time."""


def _real(name: str, value: object) -> float:
    """``value`` as a float if it is a real number (not a string, not a bool), else DataError."""
    # the common cases first (float, numpy float64: a float subclass), without the
    # ABC check, which costs ~1 µs a call inside a 1 kHz loop
    if isinstance(value, float):
        return float(value)
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise DataError(f"{name} must be a real number, got {_show(value)}")
    try:
        return float(value)
    except OverflowError:
        # an int beyond the float range (10**400): bad data, not a crash
        raise DataError(f"{name} is out of the floating-point range, got {_show(value)}") from None


def _show(value: object) -> str:
    """A value for a message: numbers as plain numbers (not ``np.float64(...)``), others by repr."""
    if isinstance(value, (float, np.floating)):
        return repr(float(value))
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        text = str(int(value))
        return text if len(text) <= 40 else f"{text[:12]}...({len(text)} digits)"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _depth(name: str, value: float, length_m: float) -> float:
    """A depth or a detection's z within ``[0, L]``; up to ``L + DEPTH_TOLERANCE_M`` counts as
    ``L`` (as the log readers accept it), else DataError."""
    if 0.0 <= value <= length_m:
        return value
    if length_m < value <= length_m + DEPTH_TOLERANCE_M:
        return length_m
    raise DataError(f"{name} must be within [0, L] = [0, {length_m!r}], got {value!r}")


def _wrench(wrench: object) -> list[float]:
    """The six wrench components as floats, or DataError (a string is not six numbers)."""
    if type(wrench) is np.ndarray and wrench.dtype is _F64 and wrench.size == 6:
        # the common case (a row of a log's wrench array), fast: a 1-D row gives six
        # floats (a 2-D array of 6 entries gives lists: the checks below refuse it)
        row = wrench.tolist()
        if type(row[0]) is float:
            return row
    if isinstance(wrench, np.ndarray):
        if wrench.ndim != 1 or wrench.dtype.kind not in "fiu":
            raise DataError(
                f"wrench must be 6 real numbers, got an array of shape {wrench.shape}, dtype {wrench.dtype}"
            )
        if wrench.shape[0] != 6:
            raise DataError(f"wrench must have 6 components, got {wrench.shape[0]}")
        return [float(v) for v in wrench.tolist()]
    if isinstance(wrench, (str, bytes)) or not isinstance(wrench, Sequence):
        raise DataError(f"wrench must be a sequence of 6 real numbers, got {type(wrench).__name__}")
    if len(wrench) != 6:
        raise DataError(f"wrench must have 6 components, got {len(wrench)}")
    return [_real("wrench component", v) for v in wrench]


def _template_pair(force: object) -> tuple[float, float]:
    """``[R_x, R_y]`` as two floats (NaN allowed: a dropped reading, both or none), or DataError."""
    if isinstance(force, (str, bytes)) or not isinstance(force, (Sequence, np.ndarray)) or len(force) != 2:
        raise DataError(f"template_force must be two real numbers [R_x, R_y], got {force!r}")
    rx, ry = _real("template_force component", force[0]), _real("template_force component", force[1])
    if math.isinf(rx) or math.isinf(ry) or (math.isnan(rx) != math.isnan(ry)):
        raise DataError(f"template_force must be finite, or all NaN (a dropped reading), got {force!r}")
    return rx, ry


class Estimate(NamedTuple):
    """The estimate right after one force/torque sample.

    ``skipped`` is True when the sample gives no estimate: a non-finite wrench
    (the state is untouched, the values are the current state's), or a state
    that stopped being finite at this sample and was restarted from the prior
    (the values are the prior's; counted as ``reset`` in
    :meth:`OnlineEstimator.ft_summary`).  A sample the force/torque gate
    rejected is not skipped: its estimate is the prediction.

    ``tip_m`` / ``tip_sigma_m`` are the y plane's; ``tip_x_m`` /
    ``tip_x_sigma_m`` the x plane's (an estimator built with ``planes=2``;
    NaN otherwise).
    """

    time_s: float
    depth_m: float
    tip_m: float
    tip_sigma_m: float
    skipped: bool
    tip_x_m: float = math.nan
    tip_x_sigma_m: float = math.nan


_tuple_new = tuple.__new__
_NO_X = (math.nan, math.nan)
#: The argument types taken as floats at once (np.float64 is a float subclass, but
#: ``type(x) is float`` is False for it: the rows of a log's arrays).
_FLOATS = frozenset((float, np.float64))


def _check_ft_call(est: OnlineEstimator, time_s: object, depth_m: object, wrench: object, roll_rad: object,
                   template_force: object) -> tuple:
    """The checked inputs of :meth:`OnlineEstimator.add_ft` (DataError / ParameterError
    before anything changes): ``(t, b, wrench, roll, tpl_x, tpl_y, sensed)``."""
    t = float(time_s) if type(time_s) in _FLOATS else _real("time_s", time_s)
    if not (est._last_t < t < math.inf):
        if not math.isfinite(t):
            raise DataError(f"time_s must be finite, got {t!r}")
        raise DataError(f"time_s must increase: {t!r} is not after the previous sample ({est._last_t!r})")
    b = float(depth_m) if type(depth_m) in _FLOATS else _real("depth_m", depth_m)
    if not 0.0 <= b <= est._length:
        b = _depth("depth_m", b, est._length)
    w = _wrench(wrench)
    roll = float(roll_rad) if type(roll_rad) in _FLOATS else _real("roll_rad", roll_rad)
    if roll != 0.0:
        if est.planes != 2:
            raise ParameterError(
                "a non-zero roll_rad needs both planes: construct the estimator with planes=2"
            )
        if abs(roll) > ROLL_MAX_ABS_RAD and math.isfinite(roll):  # (NaN, inf: a dropped roll)
            raise DataError(f"roll_rad must be within +-{ROLL_MAX_ABS_RAD!r} rad (a few turns), got {roll!r}")
    if template_force is None:
        return t, b, w, roll, math.nan, math.nan, False
    if est.template_gap_m is None:
        raise ParameterError("template_force needs an estimator built with template_gap_m")
    tpl_x, tpl_y = _template_pair(template_force)
    return t, b, w, roll, tpl_x, tpl_y, True


def _check_us_call(est: OnlineEstimator, time_s: object, z_m: object, deflection_m: object, sigma_m: object,
                   deflection_x_m: object) -> tuple[float, float, float, float, float]:
    """The checked inputs of :meth:`OnlineEstimator.add_us`: ``(t, z, y, sigma, x)``."""
    t = _real("time_s", time_s)
    z = _real("z_m", z_m)
    y = _real("deflection_m", deflection_m)
    if not (math.isfinite(t) and math.isfinite(y)):
        raise DataError(f"detection time and deflection must be finite, got {t!r}, {y!r}")
    z = _depth("z_m", z, est._length)
    ux = math.nan if deflection_x_m is None else _real("deflection_x_m", deflection_x_m)
    if math.isinf(ux):
        raise DataError(f"deflection_x_m must be finite or NaN, got {ux!r}")
    if math.isfinite(ux) and est.planes != 2:
        raise ParameterError("an x detection needs both planes: construct the estimator with planes=2")
    sig = est.config.us_sigma_m if sigma_m is None else _real("sigma_m", sigma_m)
    if not (math.isfinite(sig) and 0.0 < sig <= US_SIGMA_MAX_M):
        raise DataError(f"sigma_m must be finite, > 0 and <= US_SIGMA_MAX_M = {US_SIGMA_MAX_M!r} m, "
                        f"got {sig!r}")
    horizon = est.config.us_future_horizon_s
    if est.n_samples and t > est._last_t + horizon:
        # a wrong clock (an epoch time?): it would wait for ever
        raise DataError(
            f"detection time {t!r} s is more than us_future_horizon_s = {horizon!r} s after "
            f"the newest force/torque sample ({est._last_t!r} s)"
        )
    return t, z, y, sig, ux


class _Detections:
    """The estimator's detection rows (``K.D_*`` / ``K.I_*`` columns, sorted by acquisition
    time, spare capacity), the sample buffer's slot ranges (``K.Dets.slots``, kept up
    to date row by row by ``_step.online_arrival``: no rebuild per detection) and the
    totals of rows that have left the history."""

    def __init__(self, gate: float, grow) -> None:
        # f, i (capacity rows), slots, count: views of the estimator's arena (set by it)
        self.f = self.i = self.slots = self.count = np.zeros((0, 0))
        self.m = 0
        self.gate = gate
        self.grow = grow  # makes room for twice the rows (a new arena)
        self.dropped_on_arrival = 0
        # what left the history with its samples (the summaries are since the start):
        # F/T outcomes, detections used, rejected, dropped (fusion/_step.py: T_*)
        self.forgotten = np.zeros(S.N_T, dtype=np.int64)

    def view(self) -> K.Dets:
        return K.Dets(self.f[: self.m], self.i[: self.m], self.slots, self.count)

    def reslot(self) -> None:
        """Rebuild the slot ranges (after the buffer grew)."""
        S.reslot(self.i[: self.m], self.slots)

    def summary(self) -> dict[str, int]:
        totals = self.forgotten.copy()
        for j in range(self.m):
            S.count_det(self.f, self.i, j, self.gate, totals)
        state = self.i[: self.m, K.I_STATE]
        return {
            "used": int(totals[S.T_US_USED]),
            "rejected": int(totals[S.T_US_REJECTED]),
            "dropped": self.dropped_on_arrival + int(totals[S.T_US_DROPPED]),
            "pending": int(np.sum((state == K.DET_PENDING) | (state == K.DET_HELD))),
        }


class _Buffers:
    """The online estimator's buffers: the batch path's groups (fusion/_kernels.py) over
    the recent history, the packer, the error model and the variance scale, all views
    of one arena (fusion/_step.py), grown and trimmed here."""

    needle: Needle
    config: FilterConfig
    planes: int
    template_gap_m: float | None

    def _build(self, cfg: FilterConfig) -> None:
        """The compiled step's state: the batch path's groups (fusion/_kernels.py) as
        buffers of the recent history, the packer, the error model, the variance scale,
        all views of one arena (fusion/_step.py)."""
        gap = self.template_gap_m
        self._consts = consts_of(self.needle, cfg, self.planes, gap)
        self._n_state = n = self._consts.x0.size
        self._len = 0  # samples in the buffer
        self._base = 0  # global index of buffer slot 0
        self._dets = _Detections(cfg.gate_chi2, lambda: self._arena(self._cap, 2 * self._dets.f.shape[0]))
        self._last_t = -math.inf
        # kf: the reported sigma is that of the error in the fuller world model
        self._err = error_model_of(self.needle, cfg, self.planes, gap)
        self._two = K.two_flag(self.planes)
        self._cap = 0
        # room for twice the kept window at 1 kHz (history_s + the margin) and a quarter
        # more, so that a trim never grows the buffer at that rate (growing, a new arena,
        # costs milliseconds); a faster sensor grows it once or twice at the start
        cap = 4096
        while cap < 2.5e3 * (cfg.history_s + _TRIM_MARGIN_S):
            cap *= 2
        self._arena(cap, 64)
        v = self._views
        v["x"][:], v["p"][:] = self._consts.x0, self._consts.p0
        v["count"][:] = new_counts()
        v["pk"][:], v["nb"][:] = S.new_packer(cfg, gap is not None)
        # kf-us: the reported variance times the scale measured from the detections
        v["ss"][:] = S.new_scale(cfg.sigma_scale_pseudo_detections, n, cfg.history_s + S.SETTLE_S)
        v["oi"][S.OI_FIRST] = -1
        v["oi"][S.OI_SCALE] = int(sigma_scaled(cfg))
        em, est = self._err if self._err is not None else (None, None)
        self._trim = K.bound(S.trim, *self._a[:4], 1, 2, 0.0, self._dets.forgotten)
        self._swap_trim = K.bound(S.swap_trim, *self._a[:4], 1, 0.0, self._dets.forgotten)
        self._arrive = K.bound(S.online_arrival, *self._a[:4], self._two, 0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._step = K.bound(S.online_step, *self._a[:4], self._two, em, est, 0, 0.0, 0.0, *([0.0] * 6),
                             0.0, 0.0, 0.0, False)
        self._rebind()

    def _arena(self, cap: int, mcap: int) -> None:
        """(Re)build the arena for ``cap`` samples and ``mcap`` detection rows, keeping
        what the old one held (its leading rows), and the groups as its views."""
        c = self._consts
        scratch = (6, self._n_state) if self.planes == 1 else (12, max(self._n_state, 4))
        win = max(int(self.config.noise_window), 1)
        *self._a, v = S.arena(self._n_state, cap, mcap, win, scratch, S.SS_CHAIN + 2 * (4 + self._n_state))
        old = getattr(self, "_views", None)
        if old is not None:
            for name, arr in old.items():
                if self._half and name in _SWAPPED:
                    # the spare buffers are live: into the new arena's live ones
                    name = name[:-2] if name.endswith("_b") else name + "_b"
                v[name][: arr.shape[0]] = arr  # the leading rows (buffers grow, never shrink)
        else:
            v["cs"][:] = (c.length_m, c.ei_nm2, c.clamp_m, c.gate_chi2, c.history_s, c.ft_gate_chi2,
                          c.ft_gate_max_run_s, c.template_gap_m)
            v["qdiag"][:], v["x0"][:], v["p0"][:], v["cols"][:] = c.qdiag, c.x0, c.p0, c.cols
            v["planes"][0] = c.planes
        self._views = v
        self._c = c._replace(cols=v["cols"], qdiag=v["qdiag"], x0=v["x0"], p0=v["p0"])
        # the sample buffers' groups: live, and the spare ones (swapped in by a trim)
        self._halves = tuple(
            (K.Samples(v["sf" + b], v["flags" + b]),
             K.Work(v["x"], v["p"], v["pre_x" + b], v["pre_p" + b], v["scratch"])) for b in ("", "_b"))
        self._half = 0
        self._s, self._w = self._halves[0]
        # outputs of the newest sample are read from its slot; no posteriors stored
        self._o = K.Out(v["ox"], v["otip"], v["op"], False)
        self._pk, self._nb, self._ss, self._oi, self._count = v["pk"], v["nb"], v["ss"], v["oi"], v["count"]
        dets = self._dets
        dets.f, dets.i, dets.slots, dets.count = v["df"], v["di"], v["slots"], v["count"]
        self._cap = cap
        # an eighth before the buffer is full, the rows to keep start moving (_step.start_move;
        # later, fewer add_ft calls move rows: the kept window is the same)
        self._oi[S.OI_CP_AT] = cap - cap // 8
        dets.reslot()
        if hasattr(self, "_step"):
            self._rebind()
        else:
            self._d = dets.view()

    def _rebind(self) -> None:
        """After the detection rows or the arena changed: the kernels' view of the rows,
        and the step with its fixed arguments bound (a call passes only the sample's numbers)."""
        self._d = self._dets.view()
        self._a[3][S.L_M] = self._dets.m
        em, est = self._err if self._err is not None else (None, None)
        self._call = functools.partial(self._step, *self._a[:4], self._two, em, est)

    def _droppable(self) -> int:
        """The leading samples no admissible late detection can reach any more."""
        keep_from_t = self._last_t - self.config.history_s - _TRIM_MARGIN_S
        return int(np.searchsorted(self._s.f[: self._len, K.S_TIME_S], keep_from_t, side="left")) - 1

    def _make_room(self) -> None:
        """The buffer is full: the samples no admissible late detection can reach go.  The
        rows to keep were moved to the spare buffers a few per :meth:`add_ft` from an
        eighth before (fusion/_step.precopy), which are swapped in now
        (fusion/_step.swap_trim): no call moves the whole kept window (~0.2 ms).  Without
        such a move, one compiled pass moves them (fusion/_step.trim); a buffer still
        three quarters full grows."""
        # (as few Python steps as can be: each costs microseconds on this rare, cold path)
        oi, dets = self._oi, self._dets
        drop = int(oi[S.OI_CP_SRC])
        if drop > 0:
            dets.m = int(self._swap_trim(*self._a[:4], self._len, dets.gate, dets.forgotten))
            self._half ^= 1
            self._s, self._w = self._halves[self._half]
            self._len -= drop
            self._base += drop
        else:
            drop = self._droppable()
            if drop > 0:
                m_before = dets.m
                dets.m = int(self._trim(*self._a[:4], drop, self._len, dets.gate, dets.forgotten))
                self._len -= drop
                self._base += drop
                oi[S.OI_BASE] = self._base
                # the forgotten rows are the oldest, folded in already (older than the settle time)
                oi[S.OI_FOLD] = max(int(oi[S.OI_FOLD]) - (m_before - dets.m), 0)
        if self._len >= self._cap * 3 // 4:
            self._arena(self._cap * 2, self._dets.f.shape[0])  # (rebinds)
        else:
            self._d = dets.view()


class OnlineEstimator(_Buffers):
    """Causal, latency-aware Kalman filter over the needle's load parameters.

    Feed every force/torque sample with :meth:`add_ft` (it returns the
    current estimate) and every ultrasound detection with :meth:`add_us` as
    soon as it arrives, stamped with its *acquisition* time.  A late
    detection is applied at its acquisition time (with the depth the needle
    had then) and the force/torque samples since are replayed: exact for a
    linear filter.  Detections more than ``config.history_s`` late are
    dropped; outliers are rejected by an innovation gate.

    One :meth:`add_ft` is one compiled call (``fusion/_step.py``: the same
    packing as the batch path, the event kernel, the error model, the
    variance scale), after the checks in Python; it returns a new
    :class:`Estimate` (a small named tuple).

    A call that raises (a :class:`~needlefuse.model.NeedlefuseError`: bad
    data, a parameter the estimator was not built for) changes nothing: every
    input is checked before the first change of the state, so the estimates
    after a refused call are bit for bit those without it.

    Threads: an estimator is used by one thread at a time (a control loop).
    A call made while another call on the same estimator is still running
    (from another thread) raises :class:`ConcurrentUseError` at once and
    changes nothing; it never waits and never corrupts the state.  Calls from
    different threads one after the other are fine.

    Parameters
    ----------
    needle : Needle
    variant : {"kf-us", "kf"}
        ``"kf"`` ignores detections.
    config : FilterConfig, optional
        Overrides the variant's tuning.
    warm_up : bool
        Run :meth:`warm_up` now (default), so that the first :meth:`add_ft`
        of a control loop is as fast as the rest.
    planes : {1, 2}
        1 (default): today's planar filter of the y plane (format 1.0: no
        roll, no x detections; a non-zero roll or a finite x detection is
        refused).  2: both planes, the wrench in the sensor frame turned by
        the roll given to :meth:`add_ft`, detections with x.
    template_gap_m : float, optional
        A grid template this far in front of the tissue entry point
        (format 1.1 ``template_gap_m``; needs ``planes=2``): its reaction per
        plane joins the state, measured by the ``template_force`` given to
        :meth:`add_ft`, or, without one, by the hole constraint ``u(z_g) = 0``
        (as :func:`~needlefuse.fusion.run_filter`; docs/fusion.md).

    Examples
    --------
    >>> from needlefuse.model import DataError, Needle, ParameterError
    >>> from needlefuse.fusion import OnlineEstimator
    >>> needle = Needle(length_m=0.19, flexural_rigidity_nm2=0.0207, clamp_offset_m=0.05275)
    >>> est = OnlineEstimator(needle, variant="kf-us")
    >>> P = 0.05                                   # a tip force, N
    >>> wrench = [0.0, P, 0.0, -P * (0.19 + 0.05275), 0.0, 0.0]
    >>> for k in range(500):
    ...     e = est.add_ft(k * 1e-3, 0.05, wrench)
    >>> est.add_us(0.45, 0.185, P * 0.185**2 * (3 * 0.19 - 0.185) / (6 * 0.0207))
    >>> e = est.add_ft(0.5, 0.05, wrench)
    >>> round(e.tip_m * 1e3, 1), e.tip_sigma_m < 0.5e-3   # P L^3 / 3EI = 5.5 mm
    (5.5, True)
    >>> z, sigma = est.deflection([0.0, 0.095, 0.19])
    >>> z.shape, sigma.shape
    ((3,), (3,))
    """

    def __init__(
        self,
        needle: Needle,
        variant: str = "kf-us",
        *,
        config: FilterConfig | None = None,
        warm_up: bool = True,
        planes: int = 1,
        template_gap_m: float | None = None,
    ) -> None:
        if planes not in (1, 2) or isinstance(planes, bool):
            raise ParameterError(f"planes must be 1 or 2, got {planes!r}")
        self.planes = int(planes)
        self.template_gap_m = _checked_gap(template_gap_m, self.planes)
        if variant not in VARIANT_CONFIGS:
            raise ParameterError(
                f"unknown online variant {variant!r}; expected one of {', '.join(VARIANT_CONFIGS)}"
            )
        self.needle = needle
        self._length = float(needle.length_m)
        self._lock = threading.Lock()  # the threading contract (class docstring): one call at a time
        self.variant = variant
        self.config = cfg = config or VARIANT_CONFIGS[variant]
        if variant == "kf" and cfg.use_ultrasound:
            self.config = cfg = cfg.with_(use_ultrasound=False)
        self.load_model = load_model_of(cfg)
        self._build(cfg)
        if warm_up:
            self.warm_up()

    def warm_up(self) -> None:
        """Run every code path once on a throwaway copy, so the first real call is fast.

        The constructor calls it (``warm_up=False`` to skip).  The compiled
        kernels load from numba's cache at construction, but their first
        calls, the F/T noise measurement after ``noise_window`` samples
        (numpy's medians) and a late detection's replay still cost
        milliseconds once: a 1 kHz control loop must not see that stall.
        This estimator's state is untouched.
        """
        dummy = OnlineEstimator(
            self.needle, self.variant, config=self.config, warm_up=False, planes=self.planes,
            template_gap_m=self.template_gap_m,
        )
        b = 0.5 * self.needle.length_m
        wrench = [0.0, 0.01, 0.0, -0.002, 0.0, 0.0]
        n = max(self.config.noise_window, 16) + 8
        roll = 0.1 if self.planes == 2 else 0.0
        for k in range(n):
            dummy.add_ft(k * 1e-3, b, wrench, roll)
        x = 0.0 if self.planes == 2 else None
        dummy.add_us((n - 5) * 1e-3, self.needle.length_m, 0.0, deflection_x_m=x)  # late: a replay
        dummy.add_us(n * 1e-3, self.needle.length_m, 0.0)  # ahead: pending
        dummy.add_ft(n * 1e-3 + 1e-3, b, wrench)
        dummy.add_ft(n * 1e-3 + 2e-3, b, [math.nan] * 6)
        dummy.add_ft(n * 1e-3 + 3e-3, b, [0.0, 1.0, 0.0, -1.0, 0.0, 0.0])  # a glitch: gated
        dummy.deflection([0.0, self.needle.length_m], planes="both" if self.planes == 2 else "y")
        dummy.ultrasound_summary()
        dummy.ft_summary()

    # -- public API ---------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        """Force/torque samples seen so far."""
        return self._base + self._len

    @property
    def state(self) -> NDArray:
        """Current state mean (loads, then biases); a copy."""
        return self._w.x.copy()

    @property
    def covariance(self) -> NDArray:
        """Current state covariance; a copy."""
        return self._w.p.copy()

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.config.state_names(self.planes, self.template_gap_m is not None)

    def add_ft(
        self, time_s: float, depth_m: float, wrench: ArrayLike, roll_rad: float = 0.0,
        template_force: ArrayLike | None = None,
    ) -> Estimate:
        """Process one force/torque sample; returns the estimate after it.

        Parameters
        ----------
        time_s : float
            Sample time; must increase strictly from call to call.
        depth_m : float
            Inserted length, within ``[0, L]``.
        wrench : sequence of 6 floats
            ``[Fx, Fy, Fz, Mx, My, Mz]`` as in the log format (the sensor
            frame, which turns with the needle).  A non-finite wrench is
            skipped: the state is untouched and the estimate flagged.
        roll_rad : float
            The needle's roll (rad, format 1.1 ``ft/roll_rad``); non-zero only
            with ``planes=2``.
        template_force : pair of floats, optional
            With ``template_gap_m``: the measured template force ``[R_x, R_y]``
            on the needle (N, world frame, format 1.1 ``ft/template_force``);
            NaN: a dropped reading (no template row this sample); None: no
            sensorised template, the hole constraint instead.
        """
        # (one method, not a locked wrapper around a second: a call level is ~3% of it)
        if not self._lock.acquire(False):
            raise self._busy()
        try:
            # Transactional: everything that can raise is checked before the first change.
            # The common call of a control loop (floats, a float64 wrench row, no roll, no
            # template) is accepted here at once; any other goes through _check_ft_call,
            # which accepts exactly these with the same values and words the errors.
            ok = False
            if (type(time_s) in _FLOATS and type(depth_m) in _FLOATS and type(wrench) is np.ndarray
                    and type(roll_rad) is float and roll_rad == 0.0 and template_force is None):
                t, b = float(time_s), float(depth_m)
                if (self._last_t < t < math.inf and 0.0 <= b <= self._length and wrench.dtype is _F64
                        and wrench.size == 6):
                    w = wrench.tolist()
                    ok = type(w[0]) is float  # (a 2-D array of six entries gives lists)
            if ok:
                roll, tpl_x, tpl_y, sensed = 0.0, math.nan, math.nan, False
            else:
                t, b, w, roll, tpl_x, tpl_y, sensed = _check_ft_call(self, time_s, depth_m, wrench, roll_rad,
                                                                      template_force)
            # -- commit: nothing below raises --
            if self._len == self._cap:
                self._make_room()
            pos = self._len
            # packing, pending detections, the step, its detections, the error model, the
            # variance scale and the readout: one compiled call (fusion/_step.py)
            fields, full = self._call(pos, t, b, *w, roll, tpl_x, tpl_y, sensed)
            self._len = pos + 1
            self._last_t = t
            if full:  # the noise window is full: measured once, for the later samples
                S.measure_noise(self._pk, self._nb, self.config, self.planes)
            if self._two is None:
                # one plane: the x fields' defaults, the math.nan objects themselves (tuple
                # equality takes identical objects as equal: NaN fields compare equal)
                fields = fields[:5] + _NO_X
            # the named tuple from its seven fields without its Python __new__ (a third of the cost)
            return _tuple_new(Estimate, fields)
        finally:
            self._lock.release()

    def add_us(
        self,
        time_s: float,
        z_m: float,
        deflection_m: float,
        sigma_m: float | None = None,
        deflection_x_m: float | None = None,
    ) -> None:
        """Fuse one ultrasound detection, stamped with its acquisition time.

        Call it when the detection arrives.  ``z_m`` is the position along the
        needle of the imaged cross-section, ``deflection_m`` the detected
        lateral position there, ``sigma_m`` its 1-sigma (default
        ``config.us_sigma_m``).  ``deflection_x_m`` (``planes=2`` only): the
        x-plane position of the same detection, which then updates both
        planes (None or NaN: y only).  Ignored by the ``kf`` variant.
        """
        if not self._lock.acquire(False):
            raise self._busy()
        try:
            self._add_us(time_s, z_m, deflection_m, sigma_m, deflection_x_m)
        finally:
            self._lock.release()

    def _add_us(
        self, time_s: object, z_m: object, deflection_m: object, sigma_m: object, deflection_x_m: object,
    ) -> None:
        # Transactional as _add_ft: every check before the first change.
        t, z, y, sig, ux = _check_us_call(self, time_s, z_m, deflection_m, sigma_m, deflection_x_m)
        if not self.config.use_ultrasound:
            return
        r = sig * sig + self.config.us_model_sigma_m**2
        dets = self._dets
        if dets.m == dets.f.shape[0]:
            dets.grow()
        # the row, the arrival and the replay: one compiled call
        state = self._arrive(*self._a[:4], self._two, self._len, t, z, y, r, ux)
        dets.m = int(self._a[3][S.L_M])
        self._d = dets.view()
        if state == K.DET_DROPPED:
            dets.dropped_on_arrival += 1

    @_exclusive
    def deflection(self, z_m: ArrayLike, planes: str = "y") -> tuple[NDArray, ...]:
        """Current needle shape and its 1-sigma at positions ``z_m`` (m).

        ``planes="y"`` (default): ``(u_y, sigma_y)``, the y plane (as for a
        planar estimator).  ``planes="both"`` (an estimator with ``planes=2``):
        ``(u_y, sigma_y, u_x, sigma_x)``.
        """
        if planes not in ("y", "both"):
            raise ParameterError(f"planes must be 'y' or 'both', got {planes!r}")
        if planes == "both" and self.planes != 2:
            raise ParameterError("planes='both' needs an estimator built with planes=2")
        if self.n_samples == 0:
            raise DataError("no force/torque sample yet: the depth is unknown")
        z = np.asarray(z_m)
        if z.dtype.kind not in "fiu":
            raise DataError(f"z_m must be real numbers, got dtype {z.dtype}")
        z = z.astype(float)
        if not ((z >= 0.0) & (z <= self.needle.length_m)).all():
            # as add_us: the shape is defined on the needle only
            raise DataError(f"z_m must be within [0, L] = [0, {self.needle.length_m}], got {z_m!r}")
        depth = self._s.f[self._len - 1, K.S_DEPTH_M]
        lam = float(self._ss[S.SS_LAM])
        if self.planes == 2:
            out = _shape2(self, z, depth, self._s.f[self._len - 1, K.S_ROLL_RAD], lam)
            return tuple(out) if planes == "both" else tuple(out[:2])
        return _shape1(self, z, depth, lam)

    @_exclusive
    def ultrasound_summary(self) -> dict[str, int]:
        """Detections since the start: used, rejected by the gate, dropped (too late), pending.

        Totals, including detections whose samples have left the replay
        history: ``used + rejected + dropped + pending`` is every detection
        passed to :meth:`add_us` (by a variant that fuses them).  ``pending``
        includes detections held until the first force/torque update.
        """
        return self._dets.summary()

    @property
    def n_us_dropped(self) -> int:
        """Detections dropped on arrival (more than ``history_s`` late) still in the history."""
        return self._dets.dropped_on_arrival

    @_exclusive
    def ft_summary(self) -> dict[str, int]:
        """Force/torque samples since the start, by what happened to them.

        ``used`` (updated the state), ``rejected`` (beyond the innovation gate
        ``config.ft_gate_chi2``: prediction only), ``implausible`` (beyond
        ``config.ft_max_fy_n`` / ``ft_max_mx_nm``: prediction only),
        ``shallow`` (below ``min_depth_m``), ``nonfinite`` (skipped) and
        ``reset`` (the state stopped being finite and restarted from the
        prior).  They add up to :attr:`n_samples`.  A late detection's replay
        may change the verdicts of the replayed samples; these are the current
        ones, equal to :func:`~needlefuse.fusion.run_filter`'s.
        """
        counts = ft_counts(self._s.flags[: self._len])
        gone = self._dets.forgotten
        return {key: v + int(gone[i]) for i, (key, v) in enumerate(counts.items())}

    @property
    def sigma_scale(self) -> float:
        """The variance scale measured from the detections so far (1 before any,
        and for ``kf``): the reported variances are the filter's own times this
        (``FilterConfig.sigma_from_innovations``; :attr:`covariance` is not scaled)."""
        return float(self._ss[S.SS_LAM])

    def _busy(self) -> ConcurrentUseError:
        return ConcurrentUseError(
            "OnlineEstimator called while another call on it is running (another thread?): "
            "an estimator is used by one thread at a time (docs/fusion.md)"
        )


def _checked_gap(template_gap_m: object, planes: int) -> float | None:
    """The constructor's ``template_gap_m``: None, or a finite gap >= 0 with two planes."""
    if template_gap_m is None:
        return None
    gap = _real("template_gap_m", template_gap_m)
    if not (math.isfinite(gap) and gap >= 0.0):
        raise DataError(f"template_gap_m must be finite and >= 0, got {template_gap_m!r}")
    if planes != 2:
        raise ParameterError("a grid template needs both planes: construct the estimator with planes=2")
    return gap


def _shape2(est: OnlineEstimator, z: NDArray, depth: float, roll: float, lam: float) -> list[NDArray]:
    """Both planes: ``[u_y, sigma_y, u_x, sigma_x]`` of the current state at ``z``."""
    gap = est.template_gap_m
    gy, gx = shape_rows2(est.needle, est.config, depth, roll, z, gap)
    out: list[NDArray] = []
    for g, plane in ((gy, 0), (gx, 1)):
        mean = g @ est._w.x
        if est._err is None:
            var = np.einsum("...k,kl,...l->...", g, est._w.p, g)
        else:
            gw = shape_rows2(est.needle, est.config.world(), depth, roll, z, gap)[plane]
            var = E.shape_error_variance(est._err[1].c, gw, g)
        out += [mean, np.sqrt(np.maximum(var, 0.0) * lam)]
    return out


def _shape1(est: OnlineEstimator, z: NDArray, depth: float, lam: float) -> tuple[NDArray, NDArray]:
    """One plane: ``(u, sigma)`` of the current state at ``z``."""
    g = est.load_model.shape_map(est.needle, depth, z)
    nl = est.load_model.n_params
    mean = g @ est._w.x[:nl]
    if est._err is None:
        var = np.einsum("...k,kl,...l->...", g, est._w.p[:nl, :nl], g)
    else:
        world = est.config.world()
        gw = load_model_of(world).shape_map(est.needle, depth, z)
        pad = world.n_states - gw.shape[-1]  # bias columns: no deflection of their own
        gw = np.concatenate([gw, np.zeros(gw.shape[:-1] + (pad,))], axis=-1)
        gf = np.concatenate([g, np.zeros(g.shape[:-1] + (est._n_state - nl,))], axis=-1)
        var = E.shape_error_variance(est._err[1].c, gw, gf)
    return mean, np.sqrt(np.maximum(var, 0.0) * lam)
