"""The online estimator: one call per force/torque sample, detections when they arrive."""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlefuse.model import Needle

from . import _kernels as K
from ._config import VARIANT_CONFIGS, FilterConfig
from ._filter import load_model_of, measure_ft_noise

__all__ = ["Estimate", "OnlineEstimator"]

_TRIM_MARGIN_S = 0.5


class Estimate(NamedTuple):
    """The estimate right after one force/torque sample.

    ``skipped`` is True when the sample was not used (non-finite wrench): the
    state is untouched and the values are those of the previous estimate.
    """

    time_s: float
    depth_m: float
    tip_m: float
    tip_sigma_m: float
    skipped: bool


@dataclass
class _Detection:
    time_s: float
    z_m: float
    deflection_m: float
    variance_m2: float
    depth_m: float = math.nan
    nis: float = math.nan


class OnlineEstimator:
    """Causal, latency-aware Kalman filter over the needle's load parameters.

    Feed every force/torque sample with :meth:`add_ft` (it returns the
    current estimate) and every ultrasound detection with :meth:`add_us` as
    soon as it arrives, stamped with its *acquisition* time.  A late
    detection is applied at its acquisition time (with the depth the needle
    had then) and the force/torque samples since are replayed: exact for a
    linear filter.  Detections more than ``config.history_s`` late are
    dropped; outliers are rejected by an innovation gate.

    Parameters
    ----------
    needle : Needle
    variant : {"kf-us", "kf"}
        ``"kf"`` ignores detections.
    config : FilterConfig, optional
        Overrides the variant's tuning.

    Examples
    --------
    >>> from needlefuse.model import Needle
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
    ) -> None:
        if variant not in VARIANT_CONFIGS:
            raise ValueError(
                f"unknown online variant {variant!r}; expected one of {', '.join(VARIANT_CONFIGS)}"
            )
        self.needle = needle
        self.variant = variant
        self.config = cfg = config or VARIANT_CONFIGS[variant]
        if variant == "kf" and cfg.use_ultrasound:
            self.config = cfg = cfg.with_(use_ultrasound=False)
        self.load_model = load_model_of(cfg)
        self._x0, self._p0 = cfg.prior()
        self._x = self._x0.copy()
        self._p = self._p0.copy()
        self._qdiag = cfg.process_noise()
        self._n_state = n = self._x0.size
        self._hh = np.zeros((2, n))
        self._ph = np.zeros(n)
        self._row = np.zeros(n)
        self._no_det = np.zeros(0)
        self._no_slot = np.zeros(0, dtype=np.int64)
        self._consts = (
            needle.length_m,
            needle.flexural_rigidity_nm2,
            needle.clamp_offset_m,
            cfg.order,
            cfg.tip_load,
            cfg.bias_states,
        )
        self._alloc(4096)
        self._len = 0  # samples in the buffer
        self._base = 0  # global index of buffer slot 0
        self._last_t = -math.inf
        self._last_valid: tuple[float, float] | None = None
        self._n_valid = 0
        self._noise_fy: list[float] = []
        self._noise_mx: list[float] = []
        self._r = (cfg.ft_sigma_fy_n**2, cfg.ft_sigma_mx_nm**2)
        self._attached: dict[int, list[_Detection]] = {}
        self._pending: list[_Detection] = []
        self.n_us_dropped = 0
        self._last_estimate: Estimate | None = None

    # -- buffers ------------------------------------------------------------------
    def _alloc(self, cap: int) -> None:
        n = self._n_state
        old = getattr(self, "_t", None)
        fields = {
            "_t": (cap,), "_b": (cap,), "_fy": (cap,), "_mx": (cap,), "_dspan": (cap,),
            "_tspan": (cap,), "_rfy": (cap,), "_rmx": (cap,), "_pre_x": (cap, n),
            "_pre_p": (cap, n, n),
        }
        for name, shape in fields.items():
            arr = np.zeros(shape)
            if old is not None:
                arr[: self._len] = getattr(self, name)[: self._len]
            setattr(self, name, arr)
        for name in ("_valid", "_update"):
            arr = np.zeros(cap, dtype=np.bool_)
            if old is not None:
                arr[: self._len] = getattr(self, name)[: self._len]
            setattr(self, name, arr)
        self._cap = cap

    def _make_room(self) -> None:
        # Drop samples that no admissible late detection can reach.
        keep_from_t = self._last_t - self.config.history_s - _TRIM_MARGIN_S
        drop = int(np.searchsorted(self._t[: self._len], keep_from_t, side="left")) - 1
        if drop > 0:
            for name in ("_t", "_b", "_fy", "_mx", "_dspan", "_tspan", "_rfy", "_rmx",
                         "_pre_x", "_pre_p", "_valid", "_update"):
                arr = getattr(self, name)
                arr[: self._len - drop] = arr[drop : self._len]
            self._len -= drop
            self._base += drop
            for step in [s for s in self._attached if s < self._base]:
                del self._attached[step]
        if self._len >= self._cap * 3 // 4:
            self._alloc(self._cap * 2)

    # -- public API ---------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        """Force/torque samples seen so far."""
        return self._base + self._len

    @property
    def state(self) -> NDArray:
        """Current state mean (loads, then biases); a copy."""
        return self._x.copy()

    @property
    def covariance(self) -> NDArray:
        return self._p.copy()

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.config.state_names()

    def add_ft(self, time_s: float, depth_m: float, wrench: ArrayLike) -> Estimate:
        """Process one force/torque sample; returns the estimate after it.

        Parameters
        ----------
        time_s : float
            Sample time; must increase strictly from call to call.
        depth_m : float
            Inserted length, within ``[0, L]``.
        wrench : sequence of 6 floats
            ``[Fx, Fy, Fz, Mx, My, Mz]`` as in the log format.  A non-finite
            wrench is skipped: the state is untouched and the estimate flagged.
        """
        t = float(time_s)
        b = float(depth_m)
        if not math.isfinite(t):
            raise ValueError(f"time_s must be finite, got {time_s!r}")
        if t <= self._last_t:
            raise ValueError(
                f"time_s must increase: {t!r} is not after the previous sample ({self._last_t!r})"
            )
        if not (0.0 <= b <= self.needle.length_m):
            raise ValueError(f"depth_m must be within [0, L] = [0, {self.needle.length_m}], got {depth_m!r}")
        if len(wrench) != 6:
            raise ValueError(f"wrench must have 6 components, got {len(wrench)}")
        fy = float(wrench[1])
        mx = float(wrench[3])
        valid = all(math.isfinite(float(v)) for v in wrench)
        if self._len == self._cap:
            self._make_room()
        pos = self._len
        self._t[pos] = t
        self._b[pos] = b
        self._fy[pos] = fy
        self._mx[pos] = mx
        self._valid[pos] = valid
        self._update[pos] = valid and b >= self.config.min_depth_m
        if valid:
            if self._last_valid is None:
                self._dspan[pos] = 0.0
                self._tspan[pos] = 0.0
            else:
                self._dspan[pos] = abs(b - self._last_valid[1])
                self._tspan[pos] = t - self._last_valid[0]
            self._last_valid = (t, b)
            self._rfy[pos], self._rmx[pos] = self._noise(fy, mx)
        self._len += 1
        self._last_t = t
        k = self._base + pos
        if self._pending:
            early = [d for d in self._pending if d.time_s < t]
            if early:
                self._pending = [d for d in self._pending if d.time_s >= t]
                for d in early:
                    self._attach(d, k - 1)
                self._recompute(k - 1, k)
        tip, var = K.online_step(
            self._x, self._p, pos, self._pre_x, self._pre_p, self._qdiag, self._b, self._fy,
            self._mx, self._valid, self._update, self._dspan, self._tspan, self._rfy,
            self._rmx, *self._consts, self._hh, self._ph, self._row, self._no_det,
            self._no_slot,
        )
        if self._pending:
            exact = [d for d in self._pending if d.time_s == t]
            if exact:
                self._pending = [d for d in self._pending if d.time_s != t]
                for d in exact:
                    self._attach(d, k)
                self._apply(k)
                tip, var = self._tip()
        est = Estimate(t, b, tip, math.sqrt(max(var, 0.0)), not valid)
        self._last_estimate = est
        return est

    def add_us(
        self,
        time_s: float,
        z_m: float,
        deflection_m: float,
        sigma_m: float | None = None,
    ) -> None:
        """Fuse one ultrasound detection, stamped with its acquisition time.

        Call it when the detection arrives.  ``z_m`` is the position along the
        needle of the imaged cross-section, ``deflection_m`` the detected
        lateral position there, ``sigma_m`` its 1-sigma (default
        ``config.us_sigma_m``).  Ignored by the ``kf`` variant.
        """
        t = float(time_s)
        z = float(z_m)
        y = float(deflection_m)
        if not (math.isfinite(t) and math.isfinite(y)):
            raise ValueError(f"detection time and deflection must be finite, got {time_s!r}, {deflection_m!r}")
        if not (0.0 <= z <= self.needle.length_m):
            raise ValueError(f"z_m must be within [0, L] = [0, {self.needle.length_m}], got {z_m!r}")
        sig = self.config.us_sigma_m if sigma_m is None else float(sigma_m)
        if not (math.isfinite(sig) and sig > 0):
            raise ValueError(f"sigma_m must be finite and > 0, got {sigma_m!r}")
        if not self.config.use_ultrasound:
            return
        det = _Detection(t, z, y, sig * sig + self.config.us_model_sigma_m**2)
        if self.n_samples == 0 or t > self._last_t:
            self._pending.append(det)
            return
        if self._last_t - t > self.config.history_s:
            self.n_us_dropped += 1
            return
        local = int(np.searchsorted(self._t[: self._len], t, side="right")) - 1
        step = self._base + local
        if local < 0 and self._base > 0:
            self.n_us_dropped += 1
            return
        self._attach(det, step)
        self._recompute(step, self.n_samples)
        if self._last_estimate is not None:
            tip, var = self._tip()
            self._last_estimate = self._last_estimate._replace(
                tip_m=tip, tip_sigma_m=math.sqrt(max(var, 0.0))
            )

    def deflection(self, z_m: ArrayLike) -> tuple[NDArray, NDArray]:
        """Current needle shape and its 1-sigma at positions ``z_m`` (m)."""
        if self.n_samples == 0:
            raise ValueError("no force/torque sample yet: the depth is unknown")
        z = np.asarray(z_m, dtype=float)
        g = self.load_model.shape_map(self.needle, self._b[self._len - 1], z)
        nl = self.load_model.n_params
        mean = g @ self._x[:nl]
        var = np.einsum("...k,kl,...l->...", g, self._p[:nl, :nl], g)
        return mean, np.sqrt(np.maximum(var, 0.0))

    def ultrasound_summary(self) -> dict[str, int]:
        """Counts of retained detections: used, rejected by the gate, dropped, pending."""
        gate = self.config.gate_chi2
        dets = [d for ds in self._attached.values() for d in ds]
        rejected = sum(1 for d in dets if gate > 0 and d.nis > gate)
        return {
            "used": len(dets) - rejected,
            "rejected": rejected,
            "dropped": self.n_us_dropped,
            "pending": len(self._pending),
        }

    # -- internals ----------------------------------------------------------------
    def _noise(self, fy: float, mx: float) -> tuple[float, float]:
        w = self.config.noise_window
        v = self._n_valid
        self._n_valid += 1
        if not w:
            return self._r
        if v < w:
            r = (self.config.ft_sigma_fy_n**2, self.config.ft_sigma_mx_nm**2)
            self._noise_fy.append(fy)
            self._noise_mx.append(mx)
            if v + 1 == w:
                self._r = measure_ft_noise(np.array(self._noise_fy), np.array(self._noise_mx), self.config)
                self._noise_fy, self._noise_mx = [], []
            return r
        return self._r

    def _attach(self, det: _Detection, step: int) -> None:
        local = step - self._base
        det.depth_m = K.depth_at(det.time_s, local, self._t[: self._len], self._b[: self._len])
        dets = self._attached.setdefault(step, [])
        times = [d.time_s for d in dets]
        dets.insert(bisect.bisect_right(times, det.time_s), det)

    def _apply(self, step: int) -> None:
        dets = self._attached.get(step)
        if not dets:
            return
        L, ei, _c, order, tip, _bias = self._consts
        ph, row = self._ph, self._row
        for d in dets:
            K.shape_row(d.z_m, d.depth_m, L, ei, order, tip, row)
            d.nis = K.scalar_update(self._x, self._p, row, d.deflection_m, d.variance_m2,
                                    self.config.gate_chi2, ph)

    def _recompute(self, step: int, end: int) -> None:
        """Restart from the state before ``step``'s detections; redo steps up to ``end``.

        The replay runs in the same compiled kernel as the batch path: the
        attached detections of the replayed steps are laid out as its slot
        arrays (buffer slot ``local + 1`` for step ``local``).
        """
        lo_local = step - self._base
        end_local = end - self._base
        dets: list[_Detection] = []
        counts = np.zeros(self._len + 1, dtype=np.int64)
        for g in range(max(step, self._base - 1), end):
            ds = self._attached.get(g)
            if ds:
                dets.extend(ds)
                counts[g - self._base + 1] = len(ds)
        det_hi = np.cumsum(counts)
        det_lo = det_hi - counts
        m = len(dets)
        det_z = np.fromiter((d.z_m for d in dets), float, m)
        det_y = np.fromiter((d.deflection_m for d in dets), float, m)
        det_r = np.fromiter((d.variance_m2 for d in dets), float, m)
        det_depth = np.fromiter((d.depth_m for d in dets), float, m)
        det_state = np.full(m, 2, dtype=np.int64)
        det_nis = np.full(m, np.nan)
        L, ei, c, order, tip, bias = self._consts
        K._recompute(
            self._x, self._p, lo_local, end_local, self._x0, self._p0, self._pre_x, self._pre_p,
            self._qdiag, self._b, self._fy, self._mx, self._valid, self._update, self._dspan,
            self._tspan, self._rfy, self._rmx, L, ei, c, order, tip, bias,
            det_z, det_y, det_r, det_lo, det_hi, det_state, det_nis, det_depth,
            self.config.gate_chi2, self._hh, self._ph, self._row,
            self._no_det.reshape(0, 1), self._no_det, self._no_det, self._no_det.reshape(0, 1, 1),
            False,
        )
        for d, nis in zip(dets, det_nis):
            d.nis = float(nis)

    def _tip(self) -> tuple[float, float]:
        L, ei, _c, order, tip, _bias = self._consts
        return K.tip_readout(self._x, self._p, self._b[self._len - 1], L, ei, order, tip,
                             self._row)
