"""Simulated sensors: force/torque, ultrasound tip tracking and the camera reference.

Each function turns the noise-free truth of one insertion into one sensor
stream, drawing only from its own generator (the trial's generator is split
into tissue, F/T, ultrasound and camera streams), so changing one sensor's
settings leaves the others' data unchanged.  The error models are those of
:class:`SensorModel`; see ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import PchipInterpolator
from scipy.signal import lfilter

from ._params import check_range
from ._types import ForceTorqueStream, Reference, ShapeReference, TipReference, UltrasoundStream

__all__ = [
    "SensedTruth",
    "SensorModel",
    "camera_arrays",
    "camera_reference",
    "force_torque_stream",
    "ft_arrays",
    "template_force_array",
    "ultrasound_stream",
    "us_arrays",
]

#: ``u(depth, z)``: the true deflection at inserted length ``depth`` (broadcast together).
DeflectionField = Callable[[ArrayLike, ArrayLike], NDArray]

# Fields of SensorModel that must be > 0 (rates, lengths); fractions must be in
# [0, 1]; every other float field is an error size and must be >= 0.
_POSITIVE = ("ft_rate_hz", "ft_drift_horizon_s", "camera_rate_hz", "shape_spacing_m")
_FRACTIONS = ("ft_drop_fraction", "us_outlier_fraction", "us_x_missing_fraction",
              "template_drop_fraction")


@dataclass(frozen=True)
class SensorModel:
    """Sensor rates and error models (defaults: the seed paper's setup).

    Force/torque (JR3 at 1 kHz): white noise ``ft_noise_force_n`` on Fx, Fy,
    ``ft_noise_fz_n`` on Fz, ``ft_noise_moment_nm`` on Mx, My,
    ``ft_noise_mz_nm`` on Mz; a bias drift per channel (random walk from 0 at
    ``t = 0``, 1-sigma ``ft_drift_force_n`` / ``ft_drift_moment_nm`` after
    ``ft_drift_horizon_s``); a fraction ``ft_drop_fraction`` of all-NaN rows.

    Ultrasound tip tracking: frames at ``us_rate_hz``; the probe follows the
    tip ``us_probe_offset_m`` behind it with a first-order lag
    ``us_tracking_time_constant_s``; detection noise ``us_sigma_m`` quantised to
    ``us_pixel_m``; a fraction ``us_outlier_fraction`` of outliers with errors
    uniform in ``us_outlier_range_m`` (random sign); available after
    ``us_latency_s`` +- ``us_latency_jitter_s`` (clipped at 2 sigma).  In 3D
    mode a fraction ``us_x_missing_fraction`` of the detections find only
    ``y`` (``deflection_x_m`` NaN).

    Camera reference: tip at ``camera_rate_hz`` with noise ``camera_sigma_m``;
    shape snapshots every ``shape_interval_s`` (``None``: only the final one)
    at points every ``shape_spacing_m`` from ``shape_start_m`` below the entry
    to the tip.

    Sensorised grid template (only with a sensed ``GridTemplate``), sampled
    with the F/T sensor: white noise ``template_noise_n`` and a bias drift of
    1-sigma ``template_drift_n`` after ``ft_drift_horizon_s`` on each of
    ``[Fx, Fy]``, and a fraction ``template_drop_fraction`` of all-NaN rows
    (a small 6-axis transducer of the ATI Nano17 class; docs/simulator.md).
    """

    ft_rate_hz: float = 1000.0
    ft_noise_force_n: float = 0.0015
    ft_noise_fz_n: float = 0.02
    ft_noise_moment_nm: float = 0.085e-3
    ft_noise_mz_nm: float = 0.1e-3
    ft_drift_force_n: float = 0.002
    ft_drift_moment_nm: float = 0.1e-3
    ft_drift_horizon_s: float = 27.0
    ft_drop_fraction: float = 5e-4
    us_rate_hz: float = 20.0
    us_sigma_m: float = 0.15e-3
    us_pixel_m: float = 0.064e-3
    us_outlier_fraction: float = 0.03
    us_outlier_range_m: tuple[float, float] = (1.5e-3, 5e-3)
    us_latency_s: float = 0.09
    us_latency_jitter_s: float = 0.015
    us_probe_offset_m: float = 0.003
    us_tracking_time_constant_s: float = 0.5
    us_x_missing_fraction: float = 0.0
    template_noise_n: float = 0.003
    template_drift_n: float = 0.005
    template_drop_fraction: float = 5e-4
    camera_rate_hz: float = 15.0
    camera_sigma_m: float = 0.05e-3
    camera_pixel_m: float = 0.192e-3
    shape_interval_s: float | None = 1.0
    shape_spacing_m: float = 0.003
    shape_start_m: float = 0.002
    include_us: bool = True
    include_reference: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in _POSITIVE:
                check_range(f.name, value, 0.0, low_open=True)
            elif f.name in _FRACTIONS:
                check_range(f.name, value, 0.0, 1.0)
            elif f.name == "shape_interval_s":
                if value is not None:  # 0 and None both mean: only the final snapshot
                    check_range(f.name, value, 0.0)
            elif f.name == "us_outlier_range_m":
                lo, hi = value
                check_range("us_outlier_range_m[0]", lo, 0.0)
                check_range("us_outlier_range_m[1]", hi, lo)
            elif f.type == "float":  # an error size or delay
                check_range(f.name, value, 0.0)

    @classmethod
    def noiseless(cls, **overrides) -> SensorModel:
        """All noise, drift, drops, outliers and latency jitter off."""
        base = dict(
            ft_noise_force_n=0.0, ft_noise_fz_n=0.0, ft_noise_moment_nm=0.0,
            ft_noise_mz_nm=0.0, ft_drift_force_n=0.0, ft_drift_moment_nm=0.0,
            ft_drop_fraction=0.0, us_sigma_m=0.0, us_pixel_m=0.0,
            us_outlier_fraction=0.0, us_latency_jitter_s=0.0, camera_sigma_m=0.0,
            template_noise_n=0.0, template_drift_n=0.0, template_drop_fraction=0.0,
        )
        base.update(overrides)
        return cls(**base)


def _random_walk(rng: np.random.Generator, t: NDArray, sigma_at_horizon: float, horizon: float) -> NDArray:
    """Low-frequency random walk, 0 at ``t[0]``, 1-sigma ``sigma_at_horizon`` at ``horizon``."""
    if sigma_at_horizon <= 0 or t.size == 0:
        return np.zeros_like(t)
    dt = 0.1
    n = int(math.ceil((t[-1] - t[0]) / dt)) + 2
    tc = t[0] + dt * np.arange(n)
    steps = rng.standard_normal(n - 1) * sigma_at_horizon * math.sqrt(dt / horizon)
    walk = np.concatenate([[0.0], np.cumsum(steps)])
    return PchipInterpolator(tc, walk)(t)


@dataclass(frozen=True, eq=False)
class SensedTruth:
    """The noise-free insertion as the sensors observe it, on the F/T time base.

    Parameters
    ----------
    time_s, depth_m : ndarray, shape (n,)
        F/T sample times and the exact depth ``b(t)`` on them (the probe lag
        is filtered at that rate too).
    wrench : ndarray, shape (n, 6)
        Noise-free ``[Fx, Fy, Fz, Mx, My, Mz]`` (N, N m).
    duration_s : float
        Length of the logged trial.
    length_m : float
        Needle free length ``L``.
    tip_at_depth : callable
        True tip deflection as a function of inserted length.
    deflection : callable
        True ``u(depth, z)``.
    roll_rad : ndarray, shape (n,), optional
        3D mode: the needle's roll on the F/T time base; ``wrench`` is then in
        the sensor frame, which turns with the needle.
    tip_x_at_depth, deflection_x : callable, optional
        3D mode: the same as ``tip_at_depth`` and ``deflection`` for the x
        plane (world frame).
    """

    time_s: NDArray
    depth_m: NDArray
    wrench: NDArray
    duration_s: float
    length_m: float
    tip_at_depth: Callable[[NDArray], NDArray]
    deflection: DeflectionField
    roll_rad: NDArray | None = None
    tip_x_at_depth: Callable[[NDArray], NDArray] | None = None
    deflection_x: DeflectionField | None = None

    @property
    def three_d(self) -> bool:
        return self.deflection_x is not None


def force_torque_stream(
    sensors: SensorModel, rng: np.random.Generator, seen: SensedTruth
) -> ForceTorqueStream:
    """The F/T stream: the true wrench plus white noise, bias drift and dropped rows.

    ``rng`` is the F/T sensor's own generator; the depth (and in 3D mode the
    roll, from the rotation stage's encoder) is logged exactly.  In 3D mode
    the stream carries ``roll_rad`` (format 1.1).
    """
    return ForceTorqueStream(**ft_arrays(sensors, rng, seen))


def ft_arrays(sensors: SensorModel, rng: np.random.Generator, seen: SensedTruth) -> dict:
    """:func:`force_torque_stream` as the keyword arguments of ``ForceTorqueStream``."""
    s = sensors
    t = seen.time_s
    n_ft = seen.wrench.shape[0]
    sig = np.array([s.ft_noise_force_n, s.ft_noise_force_n, s.ft_noise_fz_n,
                    s.ft_noise_moment_nm, s.ft_noise_moment_nm, s.ft_noise_mz_nm])
    # Fz drifts 5x the lateral forces and Mz 0.3x the bending moments (docs/simulator.md)
    drift = np.array([s.ft_drift_force_n, s.ft_drift_force_n, 5 * s.ft_drift_force_n,
                      s.ft_drift_moment_nm, s.ft_drift_moment_nm, 0.3 * s.ft_drift_moment_nm])
    w = seen.wrench + rng.standard_normal((n_ft, 6)) * sig
    for j in range(6):
        w[:, j] += _random_walk(rng, t, drift[j], s.ft_drift_horizon_s)
    # the first and last rows are never dropped, so the stream spans the whole trial
    n_drop = int(rng.binomial(max(n_ft - 2, 0), s.ft_drop_fraction)) if s.ft_drop_fraction > 0 else 0
    if n_drop:
        w[1 + rng.choice(n_ft - 2, size=n_drop, replace=False)] = np.nan
    out = dict(time_s=t, depth_m=seen.depth_m.copy(), wrench=w)
    if seen.roll_rad is not None:
        # sensor noise, drift and drops are in the sensor frame (added above)
        out["roll_rad"] = np.array(seen.roll_rad, float)
    return out


def template_force_array(
    sensors: SensorModel, rng: np.random.Generator, time_s: NDArray, force_n: NDArray
) -> NDArray:
    """The sensorised template's ``ft/template_force`` ``(N, 2)``: the true force
    ``[Fx, Fy]`` (world frame) the template exerts on the needle plus white
    noise, bias drift and all-NaN dropped rows (never the first or last).

    ``rng`` is the template sensor's own generator.
    """
    s = sensors
    n = force_n.shape[0]
    out = np.array(force_n, float) + rng.standard_normal((n, 2)) * s.template_noise_n
    for j in range(2):
        out[:, j] += _random_walk(rng, time_s, s.template_drift_n, s.ft_drift_horizon_s)
    n_drop = (int(rng.binomial(max(n - 2, 0), s.template_drop_fraction))
              if s.template_drop_fraction > 0 else 0)
    if n_drop:
        out[1 + rng.choice(n - 2, size=n_drop, replace=False)] = np.nan
    return out


def ultrasound_stream(
    sensors: SensorModel, rng: np.random.Generator, seen: SensedTruth
) -> UltrasoundStream | None:
    """Ultrasound tip-tracking detections, or ``None`` if ultrasound is off.

    ``rng`` is the ultrasound's own generator.  In 3D mode the transverse
    image sees the needle's x too (``deflection_x_m``, format 1.1).
    """
    d = us_arrays(sensors, rng, seen)
    return None if d is None else UltrasoundStream(**d)


def us_arrays(sensors: SensorModel, rng: np.random.Generator, seen: SensedTruth) -> dict | None:
    """:func:`ultrasound_stream` as the keyword arguments of ``UltrasoundStream``."""
    s = sensors
    t, b, L, duration = seen.time_s, seen.depth_m, seen.length_m, seen.duration_s
    if not (s.include_us and s.us_rate_hz > 0):
        return None
    period = 1.0 / s.us_rate_hz
    t_us = rng.uniform(0.0, period) + period * np.arange(int(duration * s.us_rate_hz) + 1)
    t_us = t_us + rng.uniform(-0.05, 0.05, t_us.size) * period
    t_us = t_us[(t_us >= 0.0) & (t_us <= duration)]
    # probe (world frame) follows the tip, offset behind it, first-order lag
    tau_p = max(s.us_tracking_time_constant_s, 1e-6)
    a_p = 1.0 - math.exp(-1.0 / (s.ft_rate_hz * tau_p))
    target = b - s.us_probe_offset_m
    probe = lfilter([a_p], [1.0, a_p - 1.0], target - target[0]) + target[0]
    behind = np.interp(t_us, t, b - probe)
    b_us = np.interp(t_us, t, b)
    # the imaged point stays inside the tissue and short of the tip
    behind = np.clip(behind, 0.5e-3, np.maximum(b_us - 1e-3, 0.5e-3))
    z_us = L - behind
    u_us = seen.deflection(b_us, z_us)
    det = u_us + rng.standard_normal(t_us.size) * s.us_sigma_m
    if s.us_pixel_m > 0:
        det = np.round(det / s.us_pixel_m) * s.us_pixel_m
    out_rows = rng.random(t_us.size) < s.us_outlier_fraction
    lo_o, hi_o = s.us_outlier_range_m
    det = np.where(out_rows, det + rng.choice([-1.0, 1.0], t_us.size)
                   * rng.uniform(lo_o, hi_o, t_us.size), det)
    lat = s.us_latency_s + rng.standard_normal(t_us.size) * s.us_latency_jitter_s
    lat = np.clip(lat, max(0.0, s.us_latency_s - 2 * s.us_latency_jitter_s),
                  s.us_latency_s + 2 * s.us_latency_jitter_s)
    out = dict(time_s=t_us, z_m=z_us, deflection_m=det,
               sigma_m=np.full(t_us.size, s.us_sigma_m), available_time_s=t_us + lat)
    if seen.deflection_x is not None:
        # drawn after every y draw, so the y detections do not depend on the mode;
        # x has the same noise and pixel, and an outlier (a wrong blob in the
        # transverse image) is off in x too, by an independent amount
        n = t_us.size
        det_x = seen.deflection_x(b_us, z_us) + rng.standard_normal(n) * s.us_sigma_m
        if s.us_pixel_m > 0:
            det_x = np.round(det_x / s.us_pixel_m) * s.us_pixel_m
        det_x = np.where(out_rows, det_x + rng.choice([-1.0, 1.0], n)
                         * rng.uniform(lo_o, hi_o, n), det_x)
        if s.us_x_missing_fraction > 0:  # drawn last: the other x values stay the same
            det_x = np.where(rng.random(n) < s.us_x_missing_fraction, np.nan, det_x)
        out["deflection_x_m"] = det_x
    return out


def camera_reference(sensors: SensorModel, rng: np.random.Generator, seen: SensedTruth) -> Reference | None:
    """The camera reference (tip track and shape snapshots), or ``None`` if off.

    ``rng`` is the camera's own generator.  In 3D mode (a stereo camera) the
    tip and shapes carry x too (``deflection_x_m``, format 1.1).
    """
    d = camera_arrays(sensors, rng, seen)
    if d is None:
        return None
    return Reference(source=d["source"], tip=TipReference(**d["tip"]),
                     shape=ShapeReference(**d["shape"]))


def camera_arrays(sensors: SensorModel, rng: np.random.Generator, seen: SensedTruth) -> dict | None:
    """:func:`camera_reference` as ``{"source", "tip": kwargs, "shape": kwargs}``."""
    s = sensors
    t, b, L, duration = seen.time_s, seen.depth_m, seen.length_m, seen.duration_s
    if not s.include_reference:
        return None
    t_cam = np.arange(0.0, duration + 1e-12, 1.0 / s.camera_rate_hz)
    tip_cam = seen.tip_at_depth(np.interp(t_cam, t, b)) + rng.standard_normal(t_cam.size) * s.camera_sigma_m
    if s.shape_interval_s:
        t_sh = list(np.arange(0.0, duration - 1e-9, s.shape_interval_s))
    else:
        t_sh = []
    t_sh = np.array(t_sh + [duration])
    rows_z, rows_u = [], []
    for ts in t_sh:
        bs = float(np.interp(ts, t, b))
        depths_s = np.arange(s.shape_start_m, bs - 0.25 * s.shape_spacing_m, s.shape_spacing_m)
        zs = np.concatenate([L - bs + depths_s, [L]])
        us_ = seen.deflection(bs, zs) + rng.standard_normal(zs.size) * s.camera_sigma_m
        rows_z.append(zs)
        rows_u.append(us_)
    width = max(r.size for r in rows_z)
    zpad = np.full((t_sh.size, width), np.nan)
    upad = np.full((t_sh.size, width), np.nan)
    for i, (zr, ur) in enumerate(zip(rows_z, rows_u)):
        zpad[i, : zr.size] = zr
        upad[i, : ur.size] = ur
    tip = dict(time_s=t_cam, deflection_m=tip_cam)
    shape = dict(time_s=t_sh, z_m=zpad, deflection_m=upad)
    if seen.deflection_x is not None and seen.tip_x_at_depth is not None:
        # x drawn after every y draw (the y data do not depend on the mode)
        tip["deflection_x_m"] = (seen.tip_x_at_depth(np.interp(t_cam, t, b))
                                 + rng.standard_normal(t_cam.size) * s.camera_sigma_m)
        xpad = np.full((t_sh.size, width), np.nan)
        for i, (ts, zr) in enumerate(zip(t_sh, rows_z)):
            bs = float(np.interp(ts, t, b))
            xpad[i, : zr.size] = seen.deflection_x(bs, zr) + rng.standard_normal(zr.size) * s.camera_sigma_m
        shape["deflection_x_m"] = xpad
    return {"source": "simulated-camera", "tip": tip, "shape": shape}
