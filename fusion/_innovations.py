"""What the filter predicted for each ultrasound detection, and how sure it was.

For tuning (``needlefuse tune``) and for the consistency figure of
``evaluate`` (mean NIS): each detection ``y`` at ``z`` against the filter's
prediction ``y_hat`` from the data before it, with the variance ``S`` of
``y - y_hat`` that the filter implies.

* A filter that fuses detections (``kf-us``): its innovation.  ``y_hat`` and
  ``S = g P g' + R`` come from the state after the F/T update of the sample
  the detection was acquired in, before that sample's detections (the
  kernels' ``pre_x``/``pre_p``; ``R`` includes ``us_model_sigma_m``).  Two
  detections acquired within the same 1 ms sample are each compared with
  that state (the kernel applies them in turn); at 1 kHz F/T and tens of Hz
  ultrasound this does not happen in practice.
* A filter without detections (``kf``): its estimate at the acquisition
  sample, ``S`` = the variance of its error there under the fuller world
  model (``fusion/_errormodel.py``: the same covariance as its reported
  sigma, at ``z`` instead of the tip) plus ``R``.

Either way ``nu^2 / S`` is about 1 on average when the filter's noises are
right, and ``log(2 pi S) + nu^2 / S`` is the negative log-likelihood of the
detection.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlefuse.model import US_SIGMA_MAX_M, ForceTorqueStream, Needle, ParameterError, UltrasoundStream

from . import _errormodel as E
from . import _kernels as K
from ._config import FilterConfig
from ._filter import (
    FilterRun,
    Trace,
    _green,
    _per_zg,
    _rows2,
    error_model_of,
    execute,
    filter_trace,
    load_model_of,
    pre_state,
    prepare,
    report,
    shape_rows2,
    template_zg,
    within_needle,
)

__all__ = ["DetectionPredictions", "detection_predictions", "filter_with_predictions"]


@dataclass(frozen=True, eq=False)
class DetectionPredictions:
    """Per detection (input order): residual ``y - y_hat`` (m) and its predicted
    variance (m²), for y and, where the detection has x, for x; NaN where the
    detection was not compared (outside the needle, not yet attached, ...)."""

    residual_m: NDArray
    variance_m2: NDArray
    residual_x_m: NDArray
    variance_x_m2: NDArray

    def nis(self) -> NDArray:
        """Normalised innovation squared per detection (y and x pooled: their sum), NaN if none."""
        y = self.residual_m**2 / self.variance_m2
        x = self.residual_x_m**2 / self.variance_x_m2
        return np.where(np.isfinite(x), y + x, y)


def _rows(needle: Needle, cfg: FilterConfig, planes: int, depth: float, roll: float, z: float,
          n: int, gap: float | None = None) -> tuple[NDArray, NDArray | None]:
    if planes == 2:
        gy, gx = shape_rows2(needle, cfg, depth, roll, np.array([z]), gap)
        return gy[0], gx[0]
    g = load_model_of(cfg).shape_map(needle, depth, np.array([z]))[0]
    row = np.zeros(n)
    row[: g.size] = g
    return row, None


def _rows_all(needle: Needle, cfg: FilterConfig, planes: int, depth: NDArray, roll: NDArray | None,
              z: NDArray, n: int, gap: float | None = None) -> tuple[NDArray, NDArray | None]:
    """:func:`_rows` of many detections at once: rows ``(M, n)`` at per-detection depth,
    roll and ``z`` (y; x for two planes, else None)."""
    planar = load_model_of(cfg).shape_map(needle, depth, z[:, None])[:, 0]
    if planes == 2:
        zg = template_zg(needle, depth, gap)
        tpl = None if zg is None else _green(z, zg) * _per_zg(zg) / needle.flexural_rigidity_nm2
        return _rows2(cfg, planar, roll, tpl)
    row = np.zeros((depth.size, n))
    row[:, : planar.shape[1]] = planar
    return row, None


def detection_predictions(
    needle: Needle,
    ft: ForceTorqueStream,
    us: UltrasoundStream,
    *,
    config: FilterConfig | None = None,
    planes: int | None = None,
    template_gap_m: float | None = None,
) -> DetectionPredictions:
    """Each detection against the filter's prediction for it (module text).

    Parameters
    ----------
    needle, ft, us, config, planes, template_gap_m
        As for :func:`run_filter` (a grid template: its reaction is in the
        state and its bending in the predictions); ``config.use_ultrasound`` decides which of
        the two cases applies.

    Examples
    --------
    >>> import numpy as np
    >>> from needlefuse.data import InsertionProtocol, simulate_log
    >>> log = simulate_log("gelatin-160", n_trials=1, seed=2,
    ...                    protocol=InsertionProtocol(final_depth_m=0.04))
    >>> trial = log.trials["t1"]
    >>> pred = detection_predictions(log.needle, trial.ft, trial.us)
    >>> bool(0.1 < np.nanmedian(pred.nis()) < 2)    # chi-square(1) median: 0.45
    True
    """
    cfg = config or FilterConfig()
    k_us = len(us)
    out = DetectionPredictions(*(np.full(k_us, np.nan) for _ in range(4)))
    if cfg.use_ultrasound:
        _fused_predictions(needle, ft, us, cfg, planes, template_gap_m, out)
    else:
        _kf_predictions(needle, ft, us, cfg, planes, template_gap_m, out)
    return out


def _fused_predictions(
    needle: Needle, ft: ForceTorqueStream, us: UltrasoundStream, cfg: FilterConfig, planes: int | None,
    template_gap_m: float | None, out: DetectionPredictions,
) -> None:
    """A filter that fuses detections: each one's innovation against its step's stored
    pre-detection state (the snapshot the kernels keep per detection)."""
    res, var, res_x, var_x = out.residual_m, out.variance_m2, out.residual_x_m, out.variance_x_m2
    _, trace = filter_trace(needle, ft, us, config=cfg, planes=planes, template_gap_m=template_gap_m)
    prep = trace.prep
    df, di, order = prep.dets.f, prep.dets.i, prep.order
    pl, n, gap = prep.planes, trace.x.shape[1], prep.gap
    for r in range(df.shape[0]):
        if di[r, K.I_STATE] != K.DET_ATTACHED:
            continue
        k = int(di[r, K.I_SLOT]) - 1
        if k < 0:
            continue
        x, p = pre_state(df, r, n)
        roll = df[r, K.D_ROLL_RAD] if pl == 2 else 0.0
        gy, gx = _rows(needle, cfg, pl, df[r, K.D_DEPTH_M], roll, df[r, K.D_Z_M], n, gap)
        j = order[r]
        res[j] = df[r, K.D_Y_M] - gy @ x
        var[j] = gy @ p @ gy + df[r, K.D_R_M2]
        if gx is not None and np.isfinite(df[r, K.D_X_M]):
            res_x[j] = df[r, K.D_X_M] - gx @ x
            var_x[j] = gx @ p @ gx + df[r, K.D_R_M2]


def filter_with_predictions(
    needle: Needle, ft: ForceTorqueStream, us: UltrasoundStream | None, *, config: FilterConfig | None = None,
    planes: int | None = None, template_gap_m: float | None = None,
) -> tuple[FilterRun, DetectionPredictions | None]:
    """:func:`~needlefuse.fusion.run_filter` of a filter that does not fuse detections
    (``kf``) and its :func:`detection_predictions` for ``us``, from one run of the
    kernels and one pass of the world-model error (which gives both the reported
    sigma and the predictions' variances): bit for bit the two calls, at about half
    their cost.  ``us`` None or empty: the run and None.

    Raises
    ------
    ParameterError
        For a configuration that fuses detections (``use_ultrasound``).
    """
    cfg = config or FilterConfig()
    if cfg.use_ultrasound:
        raise ParameterError(
            "filter_with_predictions is for a filter without detections (use_ultrasound off)"
        )
    prep = prepare(needle, ft, None, config=cfg, planes=planes, template_gap_m=template_gap_m)
    if us is None or not len(us):
        return report(execute(prep), ft), None
    pl = planes if planes is not None else (2 if template_gap_m is not None else _planes(ft, us))
    out = DetectionPredictions(*(np.full(len(us), np.nan) for _ in range(4)))
    if pl != prep.planes:  # the predictions read x detections the run does not: two runs
        _kf_predictions(needle, ft, us, cfg, pl, template_gap_m, out)
        return report(execute(prep), ft), out
    trace = execute(prep, every_step=not cfg.has_error_model)
    error_var = _kf_from_trace(trace, needle, ft, us, cfg, out, whole_run=True)
    return report(trace, ft, error_var=error_var), out


def _kf_predictions(
    needle: Needle, ft: ForceTorqueStream, us: UltrasoundStream, cfg: FilterConfig, planes: int | None,
    template_gap_m: float | None, out: DetectionPredictions,
) -> None:
    """A filter without detections: its estimate at each detection's acquisition sample,
    the variance its world-model error there (or its own covariance) plus ``R``."""
    # kf: the estimate at the acquisition sample and its world-model error there
    if planes is None:
        planes = 2 if template_gap_m is not None else _planes(ft, us)
    _, trace = filter_trace(needle, ft, None, config=cfg, planes=planes, template_gap_m=template_gap_m,
                            every_step=not cfg.has_error_model, reported_sigma=False)
    _kf_from_trace(trace, needle, ft, us, cfg, out)


def _kf_from_trace(
    trace: Trace, needle: Needle, ft: ForceTorqueStream, us: UltrasoundStream, cfg: FilterConfig,
    out: DetectionPredictions, *, whole_run: bool = False,
) -> tuple[NDArray, NDArray] | None:
    """:func:`_kf_predictions` from a run's trace.  ``whole_run``: step the error model
    to the end and return the reported variances of every sample (what
    :func:`~needlefuse.fusion._filter.report` computes; None without an error model)."""
    res, var, res_x, var_x = out.residual_m, out.variance_m2, out.residual_x_m, out.variance_x_m2
    k_us = len(us)
    ux_all = getattr(us, "deflection_x_m", None)
    samples, out_x, pl, gap = trace.prep.samples, trace.x, trace.prep.planes, trace.prep.gap
    t = np.asarray(ft.time_s, dtype=float)
    sf, flags = samples.f, samples.flags
    ut = np.asarray(us.time_s, dtype=float)
    uz = within_needle(np.asarray(us.z_m, dtype=float), needle.length_m)
    uy = np.asarray(us.deflection_m, dtype=float)
    sig = np.full(k_us, cfg.us_sigma_m) if us.sigma_m is None else np.asarray(us.sigma_m, dtype=float)
    with np.errstate(over="ignore"):  # an absurd sigma (1e200) is left out below, not squared into a warning
        r_all = sig**2 + cfg.us_model_sigma_m**2
    ux = np.full(k_us, np.nan) if ux_all is None else np.asarray(ux_all, dtype=float)
    k_of = np.searchsorted(t, ut, side="right") - 1
    ok = (k_of >= 0) & np.isfinite(ut) & np.isfinite(uy) & (uz >= 0) & (uz <= needle.length_m)
    ok &= np.isfinite(sig) & (sig > 0) & (sig <= US_SIGMA_MAX_M)  # as run_filter's admissible rows
    valid = flags[:, K.F_VALID] & ~flags[:, K.F_RESET]
    ok &= valid[np.clip(k_of, 0, t.size - 1)]
    # every admissible detection at once, in sample order: the depth and roll at
    # acquisition (one interpolation over contiguous columns, not one per
    # detection over a strided one: that made the cost samples x detections)
    # and the rows; only the error model's covariance is stepped in order
    sel = np.flatnonzero(ok)
    sel = sel[np.argsort(k_of[sel], kind="stable")]
    ks = k_of[sel]
    depth = np.interp(ut[sel], t, np.ascontiguousarray(sf[:, K.S_DEPTH_M]))
    roll = np.interp(ut[sel], t, np.ascontiguousarray(sf[:, K.S_ROLL_RAD])) if pl == 2 else None
    err = error_model_of(needle, cfg, pl, gap)
    nf = out_x.shape[1]
    gfy, gfx = _rows_all(needle, cfg, pl, depth, roll, uz[sel], nf, gap)
    xk = out_x[ks]
    res[sel] = uy[sel] - np.einsum("mk,mk->m", gfy, xk)
    has_x = gfx is not None
    if has_x:
        xs = np.isfinite(ux[sel])
        res_x[sel[xs]] = ux[sel[xs]] - np.einsum("mk,mk->m", gfx[xs], xk[xs])
    whole = None
    if err is None:
        p = trace.work.pre_p[ks]  # no detections: the posterior of each sample k
        vy = np.einsum("mk,mkl,ml->m", gfy, p, gfy)
        vx = np.einsum("mk,mkl,ml->m", gfx, p, gfx) if has_x else None
    else:
        vy, vx, whole = _error_at(err, samples, needle, cfg, pl, depth, roll, uz[sel], ks, gfy, gfx, gap,
                                  whole_run)
    var[sel] = vy + r_all[sel]
    if has_x:
        var_x[sel[xs]] = vx[xs] + r_all[sel[xs]]
    return whole


def _error_at(
    err: tuple, samples: K.Samples, needle: Needle, cfg: FilterConfig, pl: int, depth: NDArray,
    roll: NDArray | None, z: NDArray, ks: NDArray, gfy: NDArray, gfx: NDArray | None, gap: float | None,
    whole_run: bool,
) -> tuple[NDArray, NDArray | None, tuple[NDArray, NDArray] | None]:
    """The world-model error variance at each detection (its sample ``ks``, rows ``gf*``),
    stepping the joint covariance once in sample order; ``whole_run``: on to the end,
    with the reported tip variances of every sample (else None)."""
    nf, n_s = gfy.shape[1], samples.f.shape[0]
    nw = err[1].c.shape[0] - nf
    gwy, gwx = _rows_all(needle, cfg.world(), pl, depth, roll, z, nw, gap)
    vy = np.empty(ks.size)
    vx = np.empty(ks.size) if gfx is not None else None
    scratch_var = np.empty(n_s)
    scratch_x = np.empty(n_s if pl == 2 else 1)
    two = K.two_flag(pl)
    # detections of one sample share its joint covariance: one step and one
    # quadratic form per sample that has detections
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]) if ks.size else np.zeros(0, dtype=int)
    ends = np.r_[starts[1:], ks.size]
    done = 0
    for a, b in zip(starts.tolist(), ends.tolist()):
        k = int(ks[a])
        E.error_steps(err[0], samples, err[1], done, k + 1, scratch_var[done:k + 1],
                      scratch_x[done:k + 1] if pl == 2 else scratch_x, two)
        done = k + 1
        vy[a:b] = E.shape_error_variance(err[1].c, gwy[a:b], gfy[a:b])
        if vx is not None:
            vx[a:b] = E.shape_error_variance(err[1].c, gwx[a:b], gfx[a:b])
    if not whole_run:
        return vy, vx, None
    E.error_steps(err[0], samples, err[1], done, n_s, scratch_var[done:], scratch_x[done:] if pl == 2
                  else scratch_x, two)
    return vy, vx, (scratch_var, scratch_x)




def _planes(ft: ForceTorqueStream, us: UltrasoundStream) -> int:
    from ._filter import planes_of

    return planes_of(ft, us)
