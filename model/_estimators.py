"""Closed-form load estimation from the base wrench (paper Section IV-B, eq. 13).

With two measurements (base force ``F_b`` and base moment ``M_b``) a load model
with exactly two parameters is determined: ``p = H(b)^-1 [F_b, M_b]``.  The
2x2 inverse is written out so that a whole insertion is solved in a handful of
vectorised numpy operations.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._errors import UnidentifiableError
from ._estimate import TrialEstimate
from ._loads import LoadModel, PointLoad
from ._needle import Needle
from ._streams import ForceTorqueStream
from ._template import TemplateReaction, template_reaction

__all__ = [
    "MIN_DEPTH_M",
    "PAPER_MODELS",
    "ClosedFormEstimator",
    "apply_template",
    "base_loads",
    "paper_load_model",
    "world_base_loads",
    "world_wrench",
]

#: Below this inserted length the 2x2 system is too ill-conditioned to use:
#: ``det H`` vanishes like ``b**2`` (Model 2) or ``b**3`` (Model 3), so sensor
#: noise of 0.01 N would become loads of hundreds of N/m.  Estimates there are
#: NaN.  5 mm is half the paper's 10 mm pre-insertion.
MIN_DEPTH_M = 0.005

#: The seed paper's three estimators by their spec names (evaluation.md).
PAPER_MODELS: dict[str, LoadModel] = {
    "model1": LoadModel((PointLoad("centroid"), PointLoad("tip"))),
    "model2": LoadModel.polynomial(0, tip_load=True),
    "model3": LoadModel.polynomial(1, tip_load=False),
}


def paper_load_model(name: str) -> LoadModel:
    """The load model of the paper's ``model1``, ``model2`` or ``model3``."""
    try:
        return PAPER_MODELS[name]
    except KeyError:
        raise ValueError(
            f"unknown paper model {name!r}; expected one of {', '.join(PAPER_MODELS)}"
        ) from None


def base_loads(wrench: ArrayLike, clamp_offset_m: float) -> tuple[NDArray, NDArray]:
    """In-plane base loads from wrench samples (log-format-v1.md).

    ``F_b = Fy`` and ``M_b = Mx + c * Fy`` for rows ``[Fx, Fy, Fz, Mx, My, Mz]``.

    Examples
    --------
    A tip force ``P`` gives ``Fy = P`` and ``Mx = -P (L + c)``:

    >>> fb, mb = base_loads([[0.0, 0.5, 0.0, -0.5 * (0.19 + 0.05), 0.0, 0.0]], 0.05)
    >>> float(fb[0]), round(float(mb[0]), 6)
    (0.5, -0.095)
    """
    w = _wrench_array(wrench)
    fy = w[..., 1]
    return fy, w[..., 3] + clamp_offset_m * fy


def _wrench_array(wrench: ArrayLike) -> NDArray:
    w = np.asarray(wrench, dtype=float)
    if w.shape[-1:] != (6,):
        raise ValueError(f"wrench must have 6 columns [Fx, Fy, Fz, Mx, My, Mz], got shape {w.shape}")
    return w


def world_wrench(wrench: ArrayLike, roll_rad: ArrayLike | None) -> NDArray:
    """The wrench rows de-rotated from the sensor frame to the world frame.

    ``[Fx, Fy]_W = R(θ) [Fx, Fy]_S`` and ``[Mx, My]_W = R(θ) [Mx, My]_S`` with
    ``R(θ) = [[cos θ, -sin θ], [sin θ, cos θ]]``; ``Fz`` and ``Mz`` are
    unchanged (log-format-v1.md, format 1.1).  ``roll_rad`` None means roll 0:
    the rows are returned as they are (a float64 array, not a copy when
    already one).

    Parameters
    ----------
    wrench : array_like, (..., 6)
        Sensor-frame rows ``[Fx, Fy, Fz, Mx, My, Mz]`` (N, N·m).
    roll_rad : array_like or None
        θ per row (broadcast against the rows), radians.

    Returns
    -------
    ndarray, (..., 6)
    """
    w = _wrench_array(wrench)
    if roll_rad is None:
        return w
    th = np.asarray(roll_rad, dtype=float)
    cos, sin = np.cos(th), np.sin(th)
    out = w.copy()
    out[..., 0] = cos * w[..., 0] - sin * w[..., 1]
    out[..., 1] = sin * w[..., 0] + cos * w[..., 1]
    out[..., 3] = cos * w[..., 3] - sin * w[..., 4]
    out[..., 4] = sin * w[..., 3] + cos * w[..., 4]
    return out


def world_base_loads(
    wrench: ArrayLike, roll_rad: ArrayLike | None, clamp_offset_m: float
) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Both planes' base loads in the world frame from sensor-frame wrench rows.

    The wrench is de-rotated by the roll θ (:func:`world_wrench`), then

    * plane y: ``F_b = Fy_W``, ``M_b = Mx_W + c * Fy_W`` (deflection along +y);
    * plane x: ``F_b = Fx_W``, ``M_b = -My_W + c * Fx_W`` (deflection along +x).

    Every closed-form variant goes through this function, so no estimator can
    forget the rotation.  With ``roll_rad`` None (roll 0, format 1.0) no
    rotation is computed and ``(fb_y, mb_y)`` are bit-identical to
    :func:`base_loads`.

    Parameters
    ----------
    wrench : array_like, (..., 6)
        ``[Fx, Fy, Fz, Mx, My, Mz]`` in the sensor frame (N, N·m); all-NaN
        rows give NaN loads.
    roll_rad : array_like or None
        Roll angle per row, radians (None: 0).
    clamp_offset_m : float
        ``c``, sensor centre to clamp tip.

    Returns
    -------
    fb_y, mb_y, fb_x, mb_x : ndarray
        Base force (N) and base moment (N·m) of plane y, then of plane x.

    Examples
    --------
    The spec's worked example: a tip force ``P`` along ``+y_W`` with the
    needle rolled by ``θ = π/2`` reads ``Fx_S = P``, ``My_S = P (L + c)``:

    >>> import numpy as np
    >>> P, L, c = 0.5, 0.19, 0.05
    >>> fb_y, mb_y, fb_x, mb_x = world_base_loads(
    ...     [[P, 0.0, 0.0, 0.0, P * (L + c), 0.0]], [np.pi / 2], c)
    >>> round(float(fb_y[0]), 12), round(float(mb_y[0]), 12)   # P, -P L
    (0.5, -0.095)
    >>> abs(float(fb_x[0])) < 1e-12 and abs(float(mb_x[0])) < 1e-12
    True
    """
    w = world_wrench(wrench, roll_rad)
    c = clamp_offset_m
    fy = w[..., 1]
    fx = w[..., 0]
    return fy, w[..., 3] + c * fy, fx, -w[..., 4] + c * fx


class ClosedFormEstimator:
    """The paper's estimator: solve eq. 13 per sample, then evaluate eq. 11.

    Parameters
    ----------
    needle : Needle
    load_model : LoadModel or str
        A two-parameter load model, or a paper model name (``"model3"``...).
    min_depth_m : float
        Depths below this give NaN (see :data:`MIN_DEPTH_M`).

    Examples
    --------
    >>> import numpy as np
    >>> from needlefuse.model import ClosedFormEstimator, Needle
    >>> needle = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
    >>> est = ClosedFormEstimator(needle, "model2")
    >>> # a pure tip load of 0.1 N at depth 0.1 m: F_b = 0.1 N, M_b = -0.1 N * L
    >>> e = est.estimate([0.1], [0.1], [-0.1 * 0.19])
    >>> np.round(e.params, 6)
    array([[-0. ,  0.1]])
    >>> round(float(e.tip_m[0]) * 1e3, 3)           # 0.1 * L**3 / (3 EI) in mm
    11.045
    """

    def __init__(
        self,
        needle: Needle,
        load_model: LoadModel | str,
        *,
        min_depth_m: float = MIN_DEPTH_M,
    ) -> None:
        if isinstance(load_model, str):
            load_model = paper_load_model(load_model)
        if load_model.n_params != 2:
            raise UnidentifiableError(
                f"load model '{load_model.describe()}' has {load_model.n_params} parameters, "
                "but the base force and moment give only 2 equations; use a 2-parameter "
                "model, or needlefuse.fusion to add ultrasound measurements"
            )
        if not (0.0 <= float(min_depth_m) <= needle.length_m):
            raise ValueError(f"min_depth_m must be within [0, L], got {min_depth_m!r}")
        self.needle = needle
        self.load_model = load_model
        self.min_depth_m = float(min_depth_m)

    def solve(
        self, depth_m: ArrayLike, base_force_n: ArrayLike, base_moment_nm: ArrayLike
    ) -> NDArray:
        """Load parameters ``(N, 2)``; NaN for shallow or dropped samples."""
        b = np.asarray(depth_m, dtype=float)
        f = np.asarray(base_force_n, dtype=float)
        m = np.asarray(base_moment_nm, dtype=float)
        # the columns of H straight from the two components (no (N, 2, 2) array)
        c0, c1 = self.load_model.components
        h00, h10 = c0.base(self.needle.length_m, b)
        h01, h11 = c1.base(self.needle.length_m, b)
        det = h00 * h11 - h01 * h10
        ok = b >= max(self.min_depth_m, 1e-12)
        det = np.where(ok, det, np.nan)
        p0 = (h11 * f - h01 * m) / det
        p1 = (h00 * m - h10 * f) / det
        return np.stack([p0, p1], axis=-1)

    def estimate(
        self,
        depth_m: ArrayLike,
        base_force_n: ArrayLike,
        base_moment_nm: ArrayLike,
        z_m: ArrayLike | None = None,
    ) -> TrialEstimate:
        """Parameters, tip deflection and (if ``z_m`` is given) the shape."""
        b = np.asarray(depth_m, dtype=float)
        params = self.solve(b, base_force_n, base_moment_nm)
        c0, c1 = self.load_model.components
        L, ei = self.needle.length_m, self.needle.flexural_rigidity_nm2
        tip = (c0.tip_response(L, b) * params[..., 0] + c1.tip_response(L, b) * params[..., 1]) / ei
        shape = None
        if z_m is not None:
            gz = self.load_model.shape_map(self.needle, b, z_m)
            shape = np.einsum("...zk,...k->...z", gz, params)
        return TrialEstimate(tip_m=tip, params=params, load_model=self.load_model,
                             depth_m=b, shape_m=shape)

    def estimate_wrench(
        self,
        depth_m: ArrayLike,
        wrench: ArrayLike,
        z_m: ArrayLike | None = None,
        roll_rad: ArrayLike | None = None,
        *,
        template_gap_m: float | None = None,
        template_force: ArrayLike | None = None,
    ) -> TrialEstimate:
        """Both planes from raw sensor-frame wrench rows (all-NaN rows give NaN).

        The loads are de-rotated by ``roll_rad`` (None: roll 0) with
        :func:`world_base_loads`; the closed form is applied to each plane
        separately.  ``tip_m``/``params``/``shape_m`` are the world ``y``
        plane (with roll None exactly :meth:`estimate` on
        :func:`base_loads`), ``tip_x_m``/``params_x``/``shape_x_m`` the ``x``
        plane.

        With ``template_gap_m`` (a grid template, format 1.1) the measured
        ``template_force`` (world ``[F_x, F_y]``, N) is taken out of the base
        loads and its own bending added (:func:`apply_template`); a dropped
        template row where the template acts gives NaN.  Raises
        :class:`UnidentifiableError` when the template acts but
        ``template_force`` is None.
        """
        loads = world_base_loads(wrench, roll_rad, self.needle.clamp_offset_m)
        template = template_reaction(self.needle, depth_m, template_gap_m, template_force)
        if template is not None:
            loads = template.tissue_base_loads(*loads)
        fb_y, mb_y, fb_x, mb_x = loads
        y = self.estimate(depth_m, fb_y, mb_y, z_m)
        x = self.estimate(depth_m, fb_x, mb_x, z_m)
        out = dataclasses.replace(y, tip_x_m=x.tip_m, params_x=x.params, shape_x_m=x.shape_m)
        if template is not None:
            out = apply_template(out, self.needle, template, z_m)
        return out

    def estimate_stream(
        self,
        ft: ForceTorqueStream,
        *,
        template_gap_m: float | None,
        z_m: ArrayLike | None = None,
    ) -> TrialEstimate:
        """Both planes of a whole force/torque stream: roll, template and all.

        The one entry point of the evaluation's closed-form variants:
        ``template_gap_m`` (the trial's, None for no template) is required so
        that no caller can forget the template.  ``time_s``/``depth_m`` of the
        result are the stream's.

        Raises
        ------
        UnidentifiableError
            A template that acts on the needle without ``ft.template_force``.
        """
        e = self.estimate_wrench(ft.depth_m, ft.wrench, z_m, ft.roll_rad,
                                 template_gap_m=template_gap_m,
                                 template_force=ft.template_force)
        return dataclasses.replace(e, time_s=ft.time_s, depth_m=ft.depth_m)


def apply_template(
    estimate: TrialEstimate,
    needle: Needle,
    template: TemplateReaction,
    z_m: ArrayLike | None = None,
) -> TrialEstimate:
    """Add the template force's own bending to an estimate of the tissue loads.

    ``tip_m`` (and ``tip_x_m``, when set) gain ``R z_g² (3L - z_g) / (6 EI)``
    of their plane, the shapes (when ``z_m`` is given and the estimate has
    them) the point-load deflection at ``z_g``; the result carries
    ``template`` so that :meth:`TrialEstimate.shape_at` adds it too.  The
    estimate's loads must already be those of the tissue alone
    (:meth:`TemplateReaction.tissue_base_loads`).
    """
    changes: dict = {"template": template, "tip_m": estimate.tip_m + template.tip_m(needle, "y")}
    if estimate.tip_x_m is not None:
        changes["tip_x_m"] = estimate.tip_x_m + template.tip_m(needle, "x")
    if z_m is not None and estimate.shape_m is not None:
        changes["shape_m"] = estimate.shape_m + template.deflection_m(needle, z_m, "y")
    if z_m is not None and estimate.shape_x_m is not None:
        changes["shape_x_m"] = estimate.shape_x_m + template.deflection_m(needle, z_m, "x")
    return dataclasses.replace(estimate, **changes)
