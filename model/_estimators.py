"""Closed-form load estimation from the base wrench (paper Section IV-B, eq. 13).

With two measurements (base force ``F_b`` and base moment ``M_b``) a load model
with exactly two parameters is determined: ``p = H(b)^-1 [F_b, M_b]``.  The
2x2 inverse is written out so that a whole insertion is solved in a handful of
vectorised numpy operations.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._errors import UnidentifiableError
from ._estimate import TrialEstimate
from ._loads import LoadModel, PointLoad
from ._needle import Needle

__all__ = [
    "MIN_DEPTH_M",
    "PAPER_MODELS",
    "ClosedFormEstimator",
    "base_loads",
    "paper_load_model",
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
    w = np.asarray(wrench, dtype=float)
    if w.shape[-1:] != (6,):
        raise ValueError(f"wrench must have 6 columns [Fx, Fy, Fz, Mx, My, Mz], got shape {w.shape}")
    fy = w[..., 1]
    return fy, w[..., 3] + clamp_offset_m * fy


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
        self, depth_m: ArrayLike, wrench: ArrayLike, z_m: ArrayLike | None = None
    ) -> TrialEstimate:
        """:meth:`estimate` from raw wrench rows (all-NaN rows give NaN)."""
        f, m = base_loads(wrench, self.needle.clamp_offset_m)
        return self.estimate(depth_m, f, m, z_m)
