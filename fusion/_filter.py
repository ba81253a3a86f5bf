"""Whole-insertion runs of the load-state Kalman filter (online replay and smoothed)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlefuse.model import (
    DEPTH_TOLERANCE_M,
    ROLL_MAX_ABS_RAD,
    US_SIGMA_MAX_M,
    DataError,
    ForceTorqueStream,
    LoadModel,
    Needle,
    ParameterError,
    TemplateReaction,
    TrialEstimate,
    UltrasoundStream,
    UnidentifiableError,
    template_position_m,
)

from . import _errormodel as E
from . import _kernels as K
from . import _sigmascale as SC
from . import _step as S
from ._config import FilterConfig

__all__ = ["FilterRun", "filter_insertion", "ft_counts", "load_model_of", "measure_ft_noise", "run_filter"]

#: Why a filter without detections refuses an unsensed template that acts.
TEMPLATE_UNSENSED_REASON = (
    "the needle passes through a grid template without a measured template force "
    "(ft/template_force): force/torque alone cannot tell the template reaction from the "
    "tissue loads; the filter needs ultrasound beyond the template (kf-us)"
)

#: ``scipy.stats.median_abs_deviation(d, scale="normal")`` is ``MAD / this``
#: (the normal distribution's MAD per unit sigma, ``scipy.stats.norm.ppf(0.75)``,
#: the same double; tested against scipy).  The online estimator measures its
#: noise at sample ``noise_window`` inside a 1 kHz loop, where scipy's function
#: costs ~0.6 ms a call (array-API dispatch); the same arithmetic in two
#: ``np.median`` calls costs ~20 µs and is tested equal.  A literal, not
#: scipy.stats: importing that costs ~0.5 s of every ``import needlefuse.fusion``.
_NORMAL_MAD = 0.6744897501960817

#: Keys of the force/torque counts (``ft_counts``, ``FilterRun.ft_summary``,
#: ``OnlineEstimator.ft_summary``); every sample is in exactly one of them.
FT_COUNT_KEYS = ("used", "rejected", "implausible", "shallow", "nonfinite", "reset")


def ft_counts(flags: NDArray) -> dict[str, int]:
    """What happened to each force/torque sample, counted from ``Samples.flags`` rows.

    ``used``: updated the state (also through an open gate); ``rejected``: beyond
    the innovation gate; ``implausible``: beyond the physical bound;
    ``shallow``: below ``min_depth_m`` (prediction only); ``nonfinite``: a
    non-finite wrench (skipped); ``reset``: the state stopped being finite
    and restarted from the prior.  A sample is counted once, in that order
    of precedence from the last: a reset sample is only ``reset``.
    """
    out = np.zeros(S.N_T, dtype=np.int64)
    f = np.require(flags, np.bool_, ["C"])
    S.count_ft(f, 0, f.shape[0], out)
    return dict(zip(FT_COUNT_KEYS, (int(v) for v in out[: len(FT_COUNT_KEYS)])))


def new_counts() -> NDArray:
    """The kernels' ``Dets.count`` at the start: nothing pending, no F/T update yet."""
    cnt = np.zeros(K.N_COUNTS, dtype=np.int64)
    cnt[K.CNT_FIRST_UPDATE] = -1
    return cnt


@dataclass(frozen=True, eq=False)
class FilterRun:
    """A batch run of the filter (:func:`run_filter`): the estimate and what the
    protections did.

    Attributes
    ----------
    estimate : TrialEstimate
        What :func:`filter_insertion` returns.
    ft_rejected : (N,) bool
        Samples the force/torque innovation gate rejected (not used; the
        prediction still happened).
    ft_implausible : (N,) bool
        Samples beyond the plausibility bound ``ft_max_fy_n`` / ``ft_max_mx_nm``.
    reset : (N,) bool
        Samples at which the state stopped being finite and restarted from
        the prior; their estimate is NaN.
    ft_nis : (N,) float
        The larger of the Fy and Mx normalised innovations squared of each
        updating sample (NaN where none was computed).
    counts : dict
        :func:`ft_counts` of the run.
    us_held : (K,) bool
        Detections (input order) still held at the end because no F/T sample
        ever updated the state (they were not fused).
    sigma_scale : (N,) float
        The variance scale measured from the detections that multiplies the
        filter's own tip variance in the reported sigma
        (``FilterConfig.sigma_from_innovations``; 1 where off).
    """

    estimate: TrialEstimate
    ft_rejected: NDArray
    ft_implausible: NDArray
    reset: NDArray
    ft_nis: NDArray
    counts: dict
    us_held: NDArray
    sigma_scale: NDArray | None = None

    def ft_summary(self) -> dict[str, int]:
        """Force/torque samples per outcome (keys ``FT_COUNT_KEYS``), as online."""
        return dict(self.counts)


def sigma_scaled(cfg: FilterConfig) -> bool:
    """Whether the reported sigma carries the detections' variance scale."""
    return cfg.use_ultrasound and cfg.sigma_from_innovations and not cfg.has_error_model


def sigma_scale_series(
    c: K.Consts, cfg: FilterConfig, t: NDArray, d: K.Dets, w: K.Work, *, smooth: bool = False
) -> NDArray:
    """Per sample, the variance scale of :mod:`._sigmascale` after a whole run.

    Causal: detection ``j`` is folded in at the first sample ``k`` with
    ``det_t < t_k - (history_s + SETTLE_S)``, exactly as
    :class:`OnlineEstimator` does at that sample, from the same stored
    pre-detection states (final by then: no replay reaches them).  With
    ``smooth`` (offline) every sample gets the scale of all detections.
    """
    df, di = d.f, d.i
    n = t.size
    first = int(d.count[K.CNT_FIRST_UPDATE])
    lam = np.ones(n)
    if first < 0:
        return lam
    settle = cfg.history_s + SC.SETTLE_S
    fold = np.searchsorted(t - settle, df[:, K.D_TIME_S], side="right")
    scale = SC.SigmaScale(cfg.sigma_scale_pseudo_detections)
    gate = cfg.gate_chi2
    value = 1.0
    start = 0  # first sample not yet assigned
    for j in range(df.shape[0]):
        k = int(fold[j])
        if k >= n and not smooth:
            break
        if not smooth and k > start:
            lam[start:k] = value
            start = k
        if SC.eligible(df, di, j, first, gate):
            scale.add_det(c, df, j, *pre_state(df, j, w.x.size))
            value = scale.value()
    lam[start:] = value
    return lam


def f64(a: ArrayLike) -> NDArray:
    """A writable C-contiguous float64 copy (one numba specialisation per kernel)."""
    return np.array(a, dtype=np.float64, order="C", copy=True)


def i64(a: ArrayLike) -> NDArray:
    """A writable C-contiguous int64 copy."""
    return np.array(a, dtype=np.int64, order="C", copy=True)


def load_model_of(config: FilterConfig) -> LoadModel:
    """The load model whose magnitudes are the filter's first states."""
    return LoadModel.polynomial(config.order, tip_load=config.tip_load)


def columns_of(config: FilterConfig, planes: int = 1, template: bool = False) -> NDArray:
    """The state layout ``(3, n)``: kind (``K.COL_*``), power, plane
    (:meth:`FilterConfig.layout`, ``fusion/_layout.py``: its one owner).

    Two planes: the loads of y, the loads of x (same kinds; the tip load in
    the needle frame when ``config.tip_in_needle_frame``), then the
    sensor-frame biases of Fy, Mx, Fx, My, then (``template``) the grid
    template's reaction in W, y and x.
    """
    if template and planes != 2:
        raise ParameterError("the grid template needs the two-plane filter (planes=2)")
    return config.layout(planes, template).cols()


def consts_of(
    needle: Needle, config: FilterConfig, planes: int = 1, template_gap_m: float | None = None
) -> K.Consts:
    """The kernels' constants: needle, state layout (columns), tuning, prior, noise.

    ``planes = 1`` is today's planar filter (y, exactly); ``2`` both planes
    with the sensor-frame channels and the roll.  ``template_gap_m`` (two
    planes): a grid template, whose reaction joins the state.
    """
    tpl = template_gap_m is not None
    x0, p0 = config.prior(planes, tpl)
    qd = config.process_noise(planes, tpl)
    if planes == 1:
        qd = np.vstack([qd, np.zeros((1, qd.shape[1]))])  # no roll: unused row
    return K.Consts(
        length_m=float(needle.length_m),
        ei_nm2=float(needle.flexural_rigidity_nm2),
        clamp_m=float(needle.clamp_offset_m),
        cols=columns_of(config, planes, tpl),
        qdiag=f64(qd),
        x0=f64(x0),
        p0=f64(p0),
        gate_chi2=float(config.gate_chi2),
        history_s=float(config.history_s),
        ft_gate_chi2=float(config.ft_gate_chi2),
        ft_gate_max_run_s=float(config.ft_gate_max_run_s),
        planes=int(planes),
        template_gap_m=-1.0 if template_gap_m is None else float(template_gap_m),
    )


def error_model_of(
    needle: Needle, config: FilterConfig, planes: int = 1, template_gap_m: float | None = None
) -> tuple[E.ErrorModel, E.ErrorState] | None:
    """The world-model error propagation of a reduced filter (``kf``), or None
    (``template_gap_m``: both models carry the template reaction)."""
    if not config.has_error_model:
        return None
    cf = consts_of(needle, config, planes, template_gap_m)
    cw = consts_of(needle, config.world(), planes, template_gap_m)
    nf, nw = cf.x0.size, cw.x0.size
    joint = np.zeros((nw + nf, nw + nf))
    joint[:nw, :nw] = cw.p0  # the estimate starts at the prior mean: no spread of its own
    em = E.ErrorModel(
        length_m=cf.length_m, ei_nm2=cf.ei_nm2, clamp_m=cf.clamp_m,
        cols=i64(np.concatenate([cw.cols, cf.cols], axis=1)), qdiag_f=cf.qdiag, qdiag_w=cw.qdiag,
        p0_f=cf.p0.copy(), c0=joint.copy(), planes=int(planes), template_gap_m=cf.template_gap_m,
    )
    st = E.ErrorState(p=cf.p0.copy(), c=joint, scratch=np.zeros((8, nw + nf)))
    return em, st


def pre_state(df: NDArray, j: int, n: int) -> tuple[NDArray, NDArray]:
    """Batch: detection row ``j``'s stored pre-detection state ``(x, P)`` of its step
    (the snapshot columns ``K.D_PRE``..., written by the kernels; views)."""
    a = K.D_PRE
    return df[j, a : a + n], df[j, a + n : a + n + n * n].reshape(n, n)


def replay_window(t: NDArray, history_s: float) -> int:
    """Rows of the ring of stored pre-detection states (``Work.pre_*``) that a batch
    run needs: a late detection rolls back to the step holding its acquisition time,
    at most ``history_s`` before the newest sample (and one step before that), so the
    ring must hold the steps from there to the newest; at least 1, at most ``t.size``."""
    if t.size == 0:
        return 1
    lo = np.searchsorted(t, t - history_s, side="left")
    return int(min(max(int(np.max(np.arange(t.size) - lo)) + 3, 1), t.size))


def work_of(consts: K.Consts, n_samples: int, ring: int | None = None) -> K.Work:
    """Filter state at the prior, the stored pre-detection states (a ring of ``ring``
    rows, default ``n_samples``: every step), scratch rows."""
    n = consts.x0.shape[0]
    rows = n_samples if ring is None else ring
    return K.Work(
        x=consts.x0.copy(), p=consts.p0.copy(),
        pre_x=np.zeros((rows, n)), pre_p=np.zeros((rows, n, n)),
        scratch=np.zeros((6, n)) if consts.planes == 1 else np.zeros((12, max(n, 4))),
    )


def measure_ft_noise(fy: NDArray, mx: NDArray, config: FilterConfig) -> tuple[float, float]:
    """F/T white-noise variances from a block of samples.

    Robust spread of first differences (the median absolute deviation scaled
    to the normal standard deviation, ``scipy.stats.median_abs_deviation(...,
    scale="normal")``: 1.482602...·MAD), divided by sqrt(2): the signal moves
    by micro-newtons per millisecond, the noise by its full size, so
    differences see the noise alone.  Floors keep a noise-free (synthetic)
    block from making the filter infinitely confident.
    """
    out = []
    for x, floor in ((fy, 1e-4), (mx, 1e-6)):
        d = np.diff(np.asarray(x, dtype=float))
        mad = float(np.median(np.abs(d - np.median(d)))) / _NORMAL_MAD
        sigma = max(mad / np.sqrt(2.0), floor)
        out.append(sigma * sigma * config.ft_noise_inflation)
    return out[0], out[1]


#: Median of the Rayleigh distribution over its scale: the median length of a
#: 2-D vector of two independent N(0, s^2) components is s * sqrt(2 ln 2).
_RAYLEIGH_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))


def measure_ft_noise_pairs(
    fx: NDArray, fy: NDArray, mx: NDArray, my: NDArray, config: FilterConfig
) -> tuple[float, float]:
    """Two planes: one force and one moment noise variance for both lateral channels.

    The sensor's lateral channels are alike (a round needle, the same gauge
    bridges), so the noise is taken as isotropic in the (Fx, Fy) and the
    (Mx, My) planes and measured from the length of each first-difference
    vector: its median is ``sigma * sqrt(2) * sqrt(2 ln 2)`` (Rayleigh).  A
    length does not change when the sensor is turned, so a log rolled by a
    constant angle gets exactly the same noise and the same world-frame
    estimates as the unrolled log (per-channel spreads would differ by their
    sampling error).  Floors as :func:`measure_ft_noise`.
    """
    out = []
    for (a, c), floor in (((fx, fy), 1e-4), ((mx, my), 1e-6)):
        da = np.diff(np.asarray(a, dtype=float))
        dc = np.diff(np.asarray(c, dtype=float))
        sigma = max(float(np.median(np.hypot(da, dc))) / (_RAYLEIGH_MEDIAN * np.sqrt(2.0)), floor)
        out.append(sigma * sigma * config.ft_noise_inflation)
    return out[0], out[1]


def hole_variance(config: FilterConfig, dt_s: ArrayLike) -> NDArray:
    """Noise variance of the hole constraint at a sample ``dt_s`` after the previous
    valid one: ``sigma_hole^2 * interval / dt`` (``config.template_hole_*``), so
    that the constraint carries one reading's information per interval at any
    F/T rate."""
    dt = np.asarray(dt_s, dtype=float)
    return config.template_hole_sigma_m**2 * config.template_hole_interval_s / dt


def _ft_samples(
    t: NDArray, b: NDArray, w: NDArray, config: FilterConfig, roll: NDArray | None = None,
    template: tuple[NDArray | None] | None = None,
) -> K.Samples:
    """The kernels' sample arrays; ``roll`` (rad) given: the two-plane filter;
    ``template`` given, ``(force,)`` with the measured ``(N, 2)`` template force
    or None (unsensed): its columns (``K.S_TPL_*``, ``K.S_R_TPL``, ``K.S_R_HOLE``).

    Row by row with :func:`fusion._step.pack`, the function the online estimator
    packs each sample with; the F/T noise is measured (:func:`fusion._step.measure_noise`)
    when the window fills, as online."""
    n = t.size
    sf = np.zeros((n, K.N_S_FIELDS))
    flags = np.zeros((n, K.N_F_FIELDS), dtype=np.bool_)
    pk, nb = S.new_packer(config, template is not None)
    force = None if template is None else template[0]
    tpl = np.zeros((0, 2)) if force is None else np.require(force, np.float64, ["C", "W"])
    rr = np.zeros(0) if roll is None else np.require(roll, np.float64, ["C", "W"])
    planes = 1 if roll is None else 2
    window = int(config.noise_window)
    args = (np.require(t, np.float64, ["C", "W"]), np.require(b, np.float64, ["C", "W"]),
            np.require(w, np.float64, ["C", "W"]), rr, tpl)
    k, measured = 0, False
    while True:
        k = S.pack_samples(sf, flags, pk, nb, *args, k, K.two_flag(planes))
        if window and not measured and pk[S.PK_N_VALID] >= window:
            S.measure_noise(pk, nb, config, planes)  # from the next valid sample on
            measured = True
        if k >= n:
            return K.Samples(sf, flags)


def _check_ft(ft: ForceTorqueStream, length_m: float) -> tuple[NDArray, NDArray, NDArray]:
    """The force/torque arrays as float64 copies, or a DataError naming the field."""
    w = np.asarray(ft.wrench, dtype=float)
    if w.ndim != 2 or w.shape[1] != 6:
        raise DataError(f"ft.wrench must have shape (N, 6), got {w.shape}")
    n = w.shape[0]
    t = np.asarray(ft.time_s, dtype=float)
    b = np.asarray(ft.depth_m, dtype=float)
    for name, a in (("ft.time_s", t), ("ft.depth_m", b)):
        if a.shape != (n,):
            raise DataError(f"{name} must be 1-D of length N = {n} (wrench rows), got shape {a.shape}")
    if not np.isfinite(t).all():
        raise DataError(f"ft.time_s must be finite (first bad sample {int(np.argmin(np.isfinite(t)))})")
    if n > 1 and not (np.diff(t) > 0).all():
        k = int(np.argmin(np.diff(t) > 0)) + 1
        raise DataError(
            f"ft.time_s must increase strictly: sample {k} ({float(t[k])!r} s) is not after the "
            "previous one"
        )
    b = within_needle(b, length_m)
    bad = ~((b >= 0.0) & (b <= length_m))
    if bad.any():
        k = int(np.argmax(bad))
        raise DataError(
            f"ft.depth_m must be within [0, L] = [0, {float(length_m)!r}] m: sample {k} is {float(b[k])!r}"
        )
    return f64(t), f64(b), w


def within_needle(a: NDArray, length_m: float) -> NDArray:
    """``a`` (depths or detection positions) with values up to ``L + DEPTH_TOLERANCE_M``
    set to ``L`` (as the log readers and :class:`OnlineEstimator` accept them); a copy
    where one is changed, else ``a`` itself."""
    over = (a > length_m) & (a <= length_m + DEPTH_TOLERANCE_M)
    if not over.any():
        return a
    out = np.array(a, dtype=np.float64, copy=True)
    out[over] = length_m
    return out


def _check_roll(ft: ForceTorqueStream) -> NDArray | None:
    """The roll (rad) as a float64 copy, None when the stream has none; a finite
    roll beyond ``ROLL_MAX_ABS_RAD`` is a DataError (a non-finite one: a dropped reading)."""
    roll = getattr(ft, "roll_rad", None)
    if roll is None:
        return None
    r = np.asarray(roll, dtype=float)
    if r.shape != (len(ft),):
        raise DataError(f"ft.roll_rad must be 1-D of length N = {len(ft)} (wrench rows), got shape {r.shape}")
    big = np.isfinite(r) & (np.abs(r) > ROLL_MAX_ABS_RAD)
    if big.any():
        k = int(np.argmax(big))
        raise DataError(
            f"ft.roll_rad must be within +-{ROLL_MAX_ABS_RAD!r} rad (a few turns): "
            f"sample {k} is {float(r[k])!r}"
        )
    return f64(r)


def _check_template(
    ft: ForceTorqueStream, gap_m: float | None, length_m: float, depth_m: NDArray
) -> tuple[float | None, NDArray | None]:
    """``(gap, force)`` of a template that acts at some sample (``z_g > 0``), else
    ``(None, None)``: a template that never reaches the free needle changes
    nothing (the filter is today's, bit for bit).  ``force``: ``ft.template_force``
    as a float64 copy, None when not measured."""
    force = getattr(ft, "template_force", None)
    if gap_m is None:
        return None, None
    gap = float(gap_m)
    if not (np.isfinite(gap) and gap >= 0.0):
        raise DataError(f"template_gap_m must be finite and >= 0, got {gap!r}")
    if not np.isfinite(template_position_m(length_m, depth_m, gap)).any():
        return None, None
    if force is None:
        return gap, None
    f = f64(force)
    if f.shape != (depth_m.size, 2):
        raise DataError(f"ft.template_force must have shape (N, 2) = ({depth_m.size}, 2), got {f.shape}")
    return gap, f


def planes_of(ft: ForceTorqueStream, us: UltrasoundStream | None) -> int:
    """2 when the data need both planes (a roll that is not all zero, or a
    finite x detection), else 1: a format 1.0 log keeps today's planar filter."""
    roll = getattr(ft, "roll_rad", None)
    if roll is not None and np.any(np.asarray(roll, dtype=float) != 0.0):
        return 2
    ux = getattr(us, "deflection_x_m", None) if us is not None else None
    if ux is not None and np.isfinite(np.asarray(ux, dtype=float)).any():
        return 2
    return 1


def _rows2(
    config: FilterConfig, planar: NDArray, roll_rad: NDArray, template: NDArray | None = None
) -> tuple[NDArray, NDArray]:
    """Both planes: rows ``(..., n)`` of y and of x from a plane's rows ``(..., nl)``;
    ``template`` (broadcast to ``planar.shape[:-1]``): the template columns' entry
    in its own plane (its point-load response), the layout with them."""
    cols = columns_of(config, 2, template is not None)
    n = cols.shape[1]
    nl = planar.shape[-1]
    gy = np.zeros(planar.shape[:-1] + (n,))
    gx = np.zeros_like(gy)
    gy[..., :nl] = planar
    gx[..., nl : 2 * nl] = planar
    cs, sn = np.cos(roll_rad), np.sin(roll_rad)
    for k in range(2 * nl):
        if cols[0, k] == K.COL_TIP_NEEDLE:
            g = planar[..., nl - 1]
            if cols[2, k] == K.PLANE_Y:
                gy[..., k], gx[..., k] = cs * g, -(sn * g)
            else:
                gy[..., k], gx[..., k] = sn * g, cs * g
    if template is not None:
        gy[..., n - 2] = template
        gx[..., n - 1] = template
    return gy, gx


def _green(z_m: ArrayLike, s_m: ArrayLike) -> NDArray:
    """``EI u(z)`` of a unit point load at ``s_m`` (numpy twin of ``K._green``)."""
    z, s = np.asarray(z_m, dtype=float), np.asarray(s_m, dtype=float)
    return np.where(z <= s, z * z * (3.0 * s - z) / 6.0, s * s * (3.0 * z - s) / 6.0)


def _per_zg(zg: NDArray) -> NDArray:
    """``1 / z_g`` where the template acts, 0 elsewhere: the reaction ``R = m / z_g``
    of the template state ``m``."""
    return np.divide(1.0, zg, out=np.zeros_like(zg, dtype=float), where=zg > 0)


def template_zg(needle: Needle, depth_m: ArrayLike, template_gap_m: float | None) -> NDArray | None:
    """``z_g`` per depth, 0 where the template does not act (as ``K._zg``); None without one."""
    if template_gap_m is None:
        return None
    return np.nan_to_num(template_position_m(needle.length_m, depth_m, template_gap_m), nan=0.0)


def tip_rows2(
    needle: Needle, config: FilterConfig, depth_m: NDArray, roll_rad: NDArray,
    template_gap_m: float | None = None,
) -> tuple[NDArray, NDArray]:
    """Both planes: the tip rows ``(N, n)`` of y and of x (numpy twin of ``K._shape_row2``;
    ``template_gap_m``: the layout with the template reaction)."""
    zg = template_zg(needle, depth_m, template_gap_m)
    tpl = None if zg is None else _green(needle.length_m, zg) * _per_zg(zg) / needle.flexural_rigidity_nm2
    return _rows2(config, load_model_of(config).tip_map(needle, depth_m), roll_rad, tpl)


def shape_rows2(
    needle: Needle, config: FilterConfig, depth_m: float, roll_rad: float, z_m: NDArray,
    template_gap_m: float | None = None,
) -> tuple[NDArray, NDArray]:
    """Both planes: the shape rows ``(..., n)`` of y and of x at positions ``z_m``
    (``template_gap_m`` as :func:`tip_rows2`)."""
    zg = template_zg(needle, depth_m, template_gap_m)
    tpl = None if zg is None else _green(z_m, zg) * _per_zg(zg) / needle.flexural_rigidity_nm2
    return _rows2(config, load_model_of(config).shape_map(needle, depth_m, z_m), roll_rad, tpl)


def world_params(config: FilterConfig, x: NDArray, roll_rad: NDArray) -> tuple[NDArray, NDArray]:
    """Both planes: the load magnitudes of y and of x in the world frame, ``(N, nl)`` each
    (a needle-frame tip load turned by the roll), for ``LoadModel`` shapes."""
    nl = config.n_loads
    py = x[..., :nl].copy()
    px = x[..., nl : 2 * nl].copy()
    if config.tip_load and config.tip_in_needle_frame:
        cs, sn = np.cos(roll_rad), np.sin(roll_rad)
        ty, tx = x[..., nl - 1], x[..., 2 * nl - 1]
        py[..., nl - 1] = cs * ty + sn * tx
        px[..., nl - 1] = cs * tx - sn * ty
    return py, px


def _check_us(us: UltrasoundStream) -> tuple[NDArray, ...]:
    """The detection arrays (sigma and availability may be None), or a DataError."""
    ut = np.asarray(us.time_s, dtype=float) if us.time_s is not None else None
    if ut is None or ut.ndim != 1:
        raise DataError(f"us.time_s must be a 1-D array, got {None if ut is None else ut.shape}")
    out = [ut]
    for name in ("z_m", "deflection_m", "sigma_m", "available_time_s", "deflection_x_m"):
        v = getattr(us, name)
        if v is None:
            if name in ("z_m", "deflection_m"):
                raise DataError(f"us.{name} is missing (required with us.time_s)")
            out.append(None)
            continue
        a = np.asarray(v, dtype=float)
        if a.shape != ut.shape:
            raise DataError(f"us.{name} must have the length of us.time_s ({ut.size}), got shape {a.shape}")
        out.append(a)
    return tuple(out)


def filter_insertion(
    needle: Needle,
    ft: ForceTorqueStream,
    us: UltrasoundStream | None = None,
    *,
    config: FilterConfig | None = None,
    smooth: bool = False,
    planes: int | None = None,
    template_gap_m: float | None = None,
) -> TrialEstimate:
    """Run the filter over a whole insertion.

    ``ft`` holds the force/torque samples, ``us`` (optional) the ultrasound
    detections; ``config`` defaults to :class:`FilterConfig` ().

    Without ``smooth`` this is the causal online replay: sample for sample
    what :class:`~needlefuse.fusion.OnlineEstimator` returns when fed the
    force/torque samples in order and each detection when it becomes
    available (``us.available_time_s``, default ``us.time_s``).  With
    ``smooth`` every detection is applied at its acquisition time and a
    Rauch-Tung-Striebel pass uses the whole insertion (offline).

    Parameters
    ----------
    needle : Needle
    ft : ForceTorqueStream
        ``time_s`` (s, strictly increasing, finite), ``depth_m`` (m, within
        ``[0, L]``), ``wrench`` of shape ``(N, 6)`` (a non-finite row is a
        dropped sample: skipped).
    us : UltrasoundStream, optional
        Detections; every array must have the length of ``us.time_s``.
        Detections outside the needle or non-finite are ignored.
    config : FilterConfig, optional
    smooth : bool
        Offline Rauch-Tung-Striebel smoothing instead of the causal replay.
    planes : {None, 1, 2}
        1: the planar filter of the y plane (a format 1.0 log); 2: both planes
        with the roll (``ft.roll_rad``, sensor-frame wrench) and x detections
        (``us.deflection_x_m``); None (default): 2 when the data have a
        non-zero roll or a finite x detection, else 1.
    template_gap_m : float, optional
        A grid template this far in front of the tissue entry point (the
        trial's ``template_gap_m``, format 1.1).  While it acts (``z_g = L -
        b - gap > 0``) its reaction per plane is a state; ``ft.template_force``
        (``(N, 2)`` world ``[R_x, R_y]``, NaN rows dropped) measures it, else
        the hole constraint ``u(z_g) = 0`` does (docs/fusion.md).  Needs both
        planes (None picks them).

    Returns
    -------
    TrialEstimate
        Per sample: tip (m), its 1-sigma, the state; per detection: used, NIS.
        With two planes also ``tip_x_m``, ``tip_x_sigma_m``, ``params_x``
        (``tip_m`` and ``params`` stay the y plane's).  With a template
        that acts: ``template`` (a ``TemplateReaction`` with the filter's
        estimate of the reaction, NaN where there is no estimate), and the
        tips and shapes include its bending.

    Raises
    ------
    DataError
        Input arrays of the wrong shape or length, non-increasing or
        non-finite time, depth outside ``[0, L]``; the message names the field.
    UnidentifiableError
        An acting template without ``ft.template_force`` and without
        ultrasound (``use_ultrasound`` off or no detections).

    Examples
    --------
    >>> import numpy as np
    >>> from needlefuse.model import ForceTorqueStream, Needle
    >>> from needlefuse.fusion import filter_insertion
    >>> needle = Needle(length_m=0.19, clamp_offset_m=0.05, flexural_rigidity_nm2=0.0207)
    >>> t = np.arange(0.0, 1.0, 0.001)
    >>> depth = 0.02 + 0.005 * t
    >>> wrench = np.zeros((t.size, 6))
    >>> wrench[:, 1] = 0.05                       # Fy: a tip force of 0.05 N
    >>> wrench[:, 3] = -0.05 * (0.19 + 0.05)      # Mx about the sensor centre
    >>> res = filter_insertion(needle, ForceTorqueStream(t, depth, wrench))
    >>> res.tip_m.shape, bool(res.tip_sigma_m[-1] < res.tip_sigma_m[0])
    ((1000,), True)
    """
    return run_filter(
        needle, ft, us, config=config, smooth=smooth, planes=planes, template_gap_m=template_gap_m
    ).estimate


def run_filter(
    needle: Needle,
    ft: ForceTorqueStream,
    us: UltrasoundStream | None = None,
    *,
    config: FilterConfig | None = None,
    smooth: bool = False,
    planes: int | None = None,
    template_gap_m: float | None = None,
) -> FilterRun:
    """:func:`filter_insertion` with what the protections did per sample.

    Same arguments and the same estimate (``.estimate``); the rest of the
    :class:`FilterRun` says which force/torque samples the innovation gate
    rejected, which were implausible, where the state was restarted, and
    which detections are still held.  ``run.ft_summary()`` gives the counts
    that :meth:`OnlineEstimator.ft_summary` gives online.

    Parameters
    ----------
    needle, ft, us, config, smooth, planes, template_gap_m
        As for :func:`filter_insertion`.

    Returns
    -------
    FilterRun

    Raises
    ------
    DataError
        As :func:`filter_insertion`.
    """
    prep = prepare(needle, ft, us, config=config, smooth=smooth, planes=planes,
                   template_gap_m=template_gap_m)
    return report(execute(prep), ft)


def filter_trace(
    needle: Needle, ft: ForceTorqueStream, us: UltrasoundStream | None = None, *,
    config: FilterConfig | None = None, planes: int | None = None, template_gap_m: float | None = None,
    every_step: bool = False, reported_sigma: bool = True,
) -> tuple[FilterRun, Trace]:
    """:func:`run_filter` (causal) and its :class:`Trace` (for
    :func:`~needlefuse.fusion.detection_predictions`).  ``every_step``: keep every
    step's pre-detection state (a filter without detections reads them all);
    ``reported_sigma=False``: skip the world-model error pass of the reported sigma
    (a caller that steps the error model itself)."""
    prep = prepare(needle, ft, us, config=config, planes=planes, template_gap_m=template_gap_m)
    trace = execute(prep, every_step=every_step)
    return report(trace, ft, reported_sigma=reported_sigma), trace


@dataclass(frozen=True, eq=False)
class Prepared:
    """A trial in the kernels' form (:func:`prepare`): checked inputs, the sample rows,
    the constants and the admissible detections (rows sorted by acquisition time;
    ``order[r]`` is row r's index in the input, ``n_us`` the input's length)."""

    needle: Needle
    config: FilterConfig
    planes: int
    gap: float | None
    smooth: bool
    time_s: NDArray
    depth_m: NDArray
    samples: K.Samples
    consts: K.Consts
    dets: K.Dets
    order: NDArray
    n_us: int


@dataclass(frozen=True, eq=False)
class Trace:
    """What one run of the kernels leaves (:func:`execute`): the filter state and its
    stored pre-detection states (``work``; a ring unless ``every_step``), the
    per-sample means ``x`` and tip readout ``tip`` (``(N, 4)``: tip, variance, y then
    x), both smoothed with ``prep.smooth``, and the final covariance."""

    prep: Prepared
    work: K.Work
    x: NDArray
    tip: NDArray
    final_cov: NDArray


def prepare(
    needle: Needle, ft: ForceTorqueStream, us: UltrasoundStream | None = None, *,
    config: FilterConfig | None = None, smooth: bool = False, planes: int | None = None,
    template_gap_m: float | None = None,
) -> Prepared:
    """Check the inputs (DataError / ParameterError / UnidentifiableError as
    :func:`run_filter`) and put them in the kernels' form."""
    cfg = config or FilterConfig()
    if smooth and cfg.has_error_model:
        raise ParameterError(
            "smooth=True with sigma_includes_tip_load / sigma_includes_bias is not supported: "
            "the world-model error is propagated causally only"
        )
    t, b, w = _check_ft(ft, needle.length_m)
    roll = _check_roll(ft)
    gap, tpl_force = _check_template(ft, template_gap_m, needle.length_m, b)
    has_us = cfg.use_ultrasound and us is not None and len(us) > 0
    if gap is not None and tpl_force is None and not has_us:
        raise UnidentifiableError(TEMPLATE_UNSENSED_REASON)
    if planes is None:
        planes = 2 if gap is not None else planes_of(ft, us)
    if planes not in (1, 2):
        raise ParameterError(f"planes must be 1 or 2, got {planes!r}")
    if gap is not None and planes != 2:
        raise ParameterError("a grid template needs both planes (planes=2 or None)")
    two = planes == 2
    if two and roll is None:
        roll = np.zeros(t.size)
    samples = _ft_samples(t, b, w, cfg, roll if two else None,
                          None if gap is None else (tpl_force,))
    consts = consts_of(needle, cfg, planes, gap)
    dets, order, n_us = _prepare_dets(needle, cfg, t, us if has_us else None, smooth, two, consts.x0.size)
    return Prepared(needle, cfg, int(planes), gap, bool(smooth), t, b, samples, consts, dets, order, n_us)


def _prepare_dets(
    needle: Needle, cfg: FilterConfig, t: NDArray, us: UltrasoundStream | None, smooth: bool, two: bool,
    n: int,
) -> tuple[K.Dets, NDArray, int]:
    """The admissible detections as the kernels' rows (sorted by acquisition time, with
    the snapshot columns ``K.D_PRE``...), their input indices, the input's length."""
    ux = None
    if us is not None:
        ut, uz, uy, us_sig, ua, ux = _check_us(us)
        if us_sig is None:
            us_sig = np.full(ut.shape, cfg.us_sigma_m)
        if ua is None or smooth:
            ua = ut  # offline: every detection at its acquisition time
    else:
        ut = uz = uy = us_sig = ua = np.zeros(0)
    uz = within_needle(uz, needle.length_m)
    usable = (
        (uz >= 0) & (uz <= needle.length_m) & np.isfinite(uy) & np.isfinite(ut)
        # a non-finite or non-positive sigma would make the update itself NaN; one
        # beyond US_SIGMA_MAX_M carries no information (and squared, may overflow):
        # ignored, as OnlineEstimator.add_us refuses it
        & np.isfinite(us_sig) & (us_sig > 0) & (us_sig <= US_SIGMA_MAX_M)
    )
    # a detection stamped more than the horizon after the newest F/T sample
    # when it arrives has a wrong clock: ignored (the online API raises)
    arrive = np.searchsorted(t, ua, side="left")
    newest = t[np.maximum(arrive - 1, 0)] if t.size else np.zeros(ua.shape)
    usable &= ~((arrive > 0) & (ut > newest + cfg.us_future_horizon_s))
    idx = np.flatnonzero(usable)
    order = idx[np.argsort(ut[idx], kind="stable")]
    det_t = f64(ut[order])
    det_slot = i64(np.searchsorted(t, det_t, side="right"))
    slots = np.arange(t.size + 1)
    avail = ua[order]
    m = det_t.size
    # (the snapshot columns K.D_PRE...: each detection's pre-detection state)
    df = np.zeros((m, K.D_PRE + n + n * n))
    df[:, K.D_TIME_S] = det_t
    df[:, K.D_Z_M] = uz[order]
    df[:, K.D_Y_M] = uy[order]
    df[:, K.D_R_M2] = us_sig[order] ** 2 + cfg.us_model_sigma_m**2
    df[:, K.D_NIS] = np.nan
    # x: NaN means y only (a planar filter never reads it)
    df[:, K.D_X_M] = np.nan if ux is None or not two else ux[order]
    di = np.zeros((m, K.N_I_FIELDS), dtype=np.int64)
    di[:, K.I_SLOT] = det_slot
    di[:, K.I_STATE] = K.DET_NOT_ARRIVED
    di[:, K.I_AVAIL_STEP] = np.searchsorted(t, avail, side="left")
    di[:, K.I_BY_AVAIL] = np.lexsort((det_t, avail))
    slot_ranges = np.zeros((t.size + 1, 2), dtype=np.int64)
    slot_ranges[:, 0] = np.searchsorted(det_slot, slots, side="left")
    slot_ranges[:, 1] = np.searchsorted(det_slot, slots, side="right")
    return K.Dets(df, di, slot_ranges, new_counts()), order, int(ut.size)


def execute(prep: Prepared, *, every_step: bool = False) -> Trace:
    """Run the kernels over the prepared trial (and the smoother with ``prep.smooth``)."""
    consts, samples, n_samples = prep.consts, prep.samples, prep.time_s.size
    n = consts.x0.size
    # the stored pre-detection states: only the replay window (a ring), not N x n x n
    ring = None if every_step else replay_window(prep.time_s, prep.config.history_s)
    work = work_of(consts, n_samples, ring)
    out = K.Out(
        x=np.empty((n_samples, n)),
        tip=np.empty((n_samples, 4)),
        p=np.empty((n_samples if prep.smooth else 1, n, n)),
        store_p=prep.smooth,
    )
    K.run_trial(consts, samples, prep.dets, work, out, K.two_flag(consts.planes))
    if not prep.smooth:
        return Trace(prep, work, out.x, out.tip, work.p.copy())
    _smooth(prep, out)
    return Trace(prep, work, out.x, out.tip, out.p[-1].copy())


def _smooth(prep: Prepared, out: K.Out) -> None:
    """The RTS smoother over ``out`` in place: means, posteriors and the tip readout."""
    qd, sf, two = prep.consts.qdiag, prep.samples.f, prep.planes == 2
    out_x, out_p = out.x, out.p

    def q_rows(lo: int, hi: int) -> NDArray:
        """The process noise going into steps lo..hi-1 (built per smoother block)."""
        qs = qd[0][None, :] * sf[lo:hi, K.S_DSPAN_M, None] + qd[1][None, :] * sf[lo:hi, K.S_TSPAN_S, None]
        if two:
            qs = qs + qd[2][None, :] * sf[lo:hi, K.S_RSPAN_RAD, None]
        return qs

    # a restart from the prior cuts the chain: each stretch is smoothed alone
    cuts = [0, *np.flatnonzero(prep.samples.flags[:, K.F_RESET]).tolist(), out_x.shape[0]]
    for a, z in zip(cuts[:-1], cuts[1:]):
        if z > a:
            K.rts_identity_inplace(out_x[a:z], out_p[a:z], lambda lo, hi, a=a: q_rows(a + lo, a + hi))
    needle, cfg, b = prep.needle, prep.config, prep.depth_m
    # the readout of the smoothed states, into the same (N, 4) array
    if two:
        gy, gx = tip_rows2(needle, cfg, b, sf[:, K.S_ROLL_RAD], prep.gap)
        out.tip[:, 0] = np.einsum("nk,nk->n", gy, out_x)
        out.tip[:, 1] = np.einsum("nk,nkl,nl->n", gy, out_p, gy)
        out.tip[:, 2] = np.einsum("nk,nk->n", gx, out_x)
        out.tip[:, 3] = np.einsum("nk,nkl,nl->n", gx, out_p, gx)
    else:
        g = load_model_of(cfg).tip_map(needle, b)
        nl = g.shape[1]
        out.tip[:, 0] = np.einsum("nk,nk->n", g, out_x[:, :nl])
        out.tip[:, 1] = np.einsum("nk,nkl,nl->n", g, out_p[:, :nl, :nl], g)


def report(
    trace: Trace, ft: ForceTorqueStream, *, reported_sigma: bool = True,
    error_var: tuple[NDArray, NDArray] | None = None,
) -> FilterRun:
    """The :class:`FilterRun` of an executed trial: estimates, sigmas (the world-model
    error of ``kf``, the detections' variance scale of ``kf-us``), counts.
    ``error_var``: ``kf``'s reported variances (y, x) computed already (by
    ``filter_with_predictions``, which steps the error model once for both)."""
    prep = trace.prep
    cfg, flags, n_samples, two = prep.config, prep.samples.flags, prep.time_s.size, prep.planes == 2
    out_var, out_var_x = trace.tip[:, 1], trace.tip[:, 3]
    # (reported_sigma=False: detection_predictions, which steps the error model itself)
    own = reported_sigma and error_var is None
    err = error_model_of(prep.needle, cfg, prep.planes, prep.gap) if own else None
    if error_var is not None:
        out_var, out_var_x = error_var
    if err is not None:
        # the reported variance: of the estimate's error in the fuller world
        out_var = np.empty(n_samples)
        out_var_x = np.empty(n_samples if two else 1)
        E.error_steps(err[0], prep.samples, err[1], 0, n_samples, out_var, out_var_x,
                      K.two_flag(prep.planes))
    lam = np.ones(n_samples)
    if sigma_scaled(cfg) and prep.dets.f.shape[0]:
        lam = sigma_scale_series(prep.consts, cfg, prep.time_s, prep.dets, trace.work, smooth=prep.smooth)
    reset = flags[:, K.F_RESET]
    # a sample whose state was restarted has no estimate (like a dropped row)
    valid = flags[:, K.F_VALID] & ~reset
    sigma = np.where(valid, np.sqrt(np.maximum(out_var, 0.0) * lam), np.nan)
    x_fields = {}
    if two:
        x_fields = dict(tip_x_m=np.where(valid, trace.tip[:, 2], np.nan),
                        tip_x_sigma_m=np.where(valid, np.sqrt(np.maximum(out_var_x, 0.0) * lam), np.nan))
    estimate = _estimate(trace, ft, valid, sigma, x_fields)
    held = np.zeros(prep.n_us, dtype=bool)
    held[prep.order] = prep.dets.i[:, K.I_STATE] == K.DET_HELD
    return FilterRun(
        estimate=estimate,
        ft_rejected=flags[:, K.F_REJECTED].copy(),
        ft_implausible=flags[:, K.F_IMPLAUSIBLE] & ~reset,
        reset=reset.copy(),
        ft_nis=prep.samples.f[:, K.S_FT_NIS].copy(),
        counts=ft_counts(flags),
        us_held=held,
        sigma_scale=lam,
    )


def _estimate(
    trace: Trace, ft: ForceTorqueStream, valid: NDArray, sigma: NDArray, x_fields: dict
) -> TrialEstimate:
    """The :class:`TrialEstimate` of a trace (parameters per plane, the template's reaction)."""
    prep = trace.prep
    cfg, out_x, n = prep.config, trace.x, trace.x.shape[1]
    df, di, order = prep.dets.f, prep.dets.i, prep.order
    used = np.zeros(prep.n_us, dtype=bool)
    nis = np.full(prep.n_us, np.nan)
    gate = cfg.gate_chi2
    det_nis = df[:, K.D_NIS]
    used[order] = (di[:, K.I_STATE] == K.DET_ATTACHED) & ((gate <= 0) | (det_nis <= gate))
    nis[order] = det_nis
    model = load_model_of(cfg)
    params = out_x[:, : model.n_params]
    if prep.planes == 2:
        params, x_fields["params_x"] = world_params(cfg, out_x, prep.samples.f[:, K.S_ROLL_RAD])
    if prep.gap is not None:
        # the filter's estimate of the reaction, [R_x, R_y] = m / z_g in W, where it acts
        zg = template_position_m(prep.needle.length_m, prep.depth_m, prep.gap)
        act = valid & np.isfinite(zg)
        r = np.where(act[:, None], out_x[:, [n - 1, n - 2]] * _per_zg(np.nan_to_num(zg))[:, None], np.nan)
        x_fields["template"] = TemplateReaction(gap_m=prep.gap, position_m=zg, force_n=r)
    return TrialEstimate(
        tip_m=np.where(valid, trace.tip[:, 0], np.nan),
        params=params,
        load_model=model,
        time_s=np.asarray(ft.time_s),
        depth_m=np.asarray(ft.depth_m),
        tip_sigma_m=sigma,
        final_cov=trace.final_cov,
        state=out_x,
        state_names=cfg.state_names(prep.planes, prep.gap is not None),
        us_used=used,
        us_nis=nis,
        **x_fields,
    )
