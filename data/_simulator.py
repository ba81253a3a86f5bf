"""Synthetic needle-insertion logs from a quasi-static finite-element model.

The simulator is the *truth* that the estimators are tested against, so its
physics is deliberately not the estimator's (the seed paper's polynomial load
model, :mod:`needlefuse.model`): the needle is a finite-element
Euler-Bernoulli cantilever, the tissue is a bed of lateral springs anchored on
the path that the bevel tip cut, and the tissue load is whatever the springs
push back with -- its shape along the needle is an outcome, not a polynomial.
See ``docs/simulator.md``.

Frames and signs are those of ``log-format-v1``: ``z`` from the clamp tip
(``0``) to the needle tip (``L``), deflection ``u`` along ``+y``, inserted
length ``b`` and ``a = L - b`` outside the tissue; tissue depth of a needle
point is ``s = z - a``.  The wrench is what the needle exerts on the sensor,
moments about the sensor centre a distance ``c`` behind the clamp tip:
``Fy = V(0)``, ``Mx = M(0) - c V(0)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import PchipInterpolator
from scipy.linalg import solveh_banded
from scipy.signal import lfilter

from needlefuse.model import Needle

from ._types import (
    ExperimentLog,
    ForceTorqueStream,
    Reference,
    ShapeReference,
    TipReference,
    Trial,
    UltrasoundStream,
)

__all__ = [
    "PAPER_NEEDLE_GEOMETRY",
    "SIMULATOR_VERSION",
    "TISSUES",
    "BeamFE",
    "BeamSolution",
    "Foundation",
    "InsertionProtocol",
    "SensorModel",
    "SimulationTruth",
    "TissueLayer",
    "TissuePreset",
    "TissueRealization",
    "paper_needle",
    "simulate_benchmark",
    "simulate_log",
    "simulate_trial",
]

#: Bumped whenever the simulated physics or sensors change, so that cached
#: benchmark logs are never reused across versions.
SIMULATOR_VERSION = "1"

# ---------------------------------------------------------------------------
# Needle
# ---------------------------------------------------------------------------

#: The seed paper's needle: 200 mm 18G stainless-steel brachytherapy tube.
PAPER_NEEDLE_GEOMETRY: dict[str, float] = {
    "youngs_modulus_pa": 200e9,
    "outer_diameter_m": 1.27e-3,
    "inner_diameter_m": 0.838e-3,
}
#: Free length after clamping (200 mm needle, 10 mm in the clamp).
PAPER_FREE_LENGTH_M = 0.19
#: Sensor centre to clamp tip.
PAPER_CLAMP_OFFSET_M = 0.05275


def paper_needle() -> Needle:
    """The seed paper's needle: ``L = 190 mm``, ``c = 52.75 mm``, ``EI ~ 0.0207 N m^2``.

    Examples
    --------
    >>> n = paper_needle()
    >>> n.length_m, n.clamp_offset_m, round(n.flexural_rigidity_nm2, 4)
    (0.19, 0.05275, 0.0207)
    """
    return Needle.tube(
        length_m=PAPER_FREE_LENGTH_M,
        clamp_offset_m=PAPER_CLAMP_OFFSET_M,
        **PAPER_NEEDLE_GEOMETRY,
    )


# ---------------------------------------------------------------------------
# Beam finite elements
# ---------------------------------------------------------------------------

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(3)
# local (p, q) index pairs of the upper triangle of a 4x4 element matrix
_UPPER = [(p, q) for p in range(4) for q in range(p, 4)]


def _hermite(xi: NDArray, h: float) -> NDArray:
    """Cubic Hermite shape functions ``[N_u0, N_t0, N_u1, N_t1]`` at ``xi`` in [0, 1]."""
    xi2 = xi * xi
    xi3 = xi2 * xi
    return np.stack(
        [1 - 3 * xi2 + 2 * xi3, h * (xi - 2 * xi2 + xi3), 3 * xi2 - 2 * xi3, h * (xi3 - xi2)],
        axis=-1,
    )


def _hermite_slope(xi: NDArray, h: float) -> NDArray:
    xi2 = xi * xi
    return np.stack(
        [(-6 * xi + 6 * xi2) / h, 1 - 4 * xi + 3 * xi2, (6 * xi - 6 * xi2) / h, 3 * xi2 - 2 * xi],
        axis=-1,
    )


@dataclass(frozen=True)
class Foundation:
    """Lateral springs on the inserted part of the needle.

    Parameters
    ----------
    entry_m : float
        ``a``: the needle point at the tissue surface; springs act on ``z > a``.
    stiffness : callable
        ``k(s)`` in N/m^2 at tissue depth ``s = z - a`` (vectorised).
    anchor : callable
        ``y_path(s)`` in m, where each spring is anchored (vectorised).
    """

    entry_m: float
    stiffness: Callable[[NDArray], NDArray]
    anchor: Callable[[NDArray], NDArray]


@dataclass(frozen=True, eq=False)
class BeamSolution:
    """A solved cantilever: nodal ``(u, theta)`` and the clamp reactions.

    ``base_force_n = V(0)`` is the total lateral load on the needle and
    ``base_moment_nm = M(0)`` minus the moment of the lateral loads about the
    clamp tip, both from the clamp reactions of the assembled system.
    """

    nodes_m: NDArray
    dofs: NDArray
    base_force_n: float
    base_moment_nm: float

    def deflection(self, z_m: ArrayLike) -> NDArray:
        """``u(z)`` (Hermite interpolation within elements)."""
        return _eval_field(self.nodes_m, self.dofs, np.asarray(z_m, float), slope=False)

    def slope(self, z_m: ArrayLike) -> NDArray:
        """``theta(z) = du/dz``."""
        return _eval_field(self.nodes_m, self.dofs, np.asarray(z_m, float), slope=True)

    @property
    def tip_deflection_m(self) -> float:
        return float(self.dofs[-1, 0])

    @property
    def tip_slope_rad(self) -> float:
        return float(self.dofs[-1, 1])


def _eval_field(nodes: NDArray, dofs: NDArray, z: NDArray, *, slope: bool) -> NDArray:
    """Evaluate ``u`` (or ``theta``) from nodal dofs ``(..., n_nodes, 2)`` at ``z``
    (``dofs`` may carry leading axes that broadcast against ``z``)."""
    h = nodes[1] - nodes[0]
    n_el = nodes.shape[0] - 1
    e = np.clip(np.floor(z / h).astype(int), 0, n_el - 1)
    xi = (z - nodes[e]) / h
    shp = (_hermite_slope if slope else _hermite)(xi, h)
    if dofs.ndim == 2:
        d = np.stack([dofs[e, 0], dofs[e, 1], dofs[e + 1, 0], dofs[e + 1, 1]], axis=-1)
    else:  # per-point dofs: dofs has shape z.shape + (n_nodes, 2)
        idx = e[..., None]
        d0 = np.take_along_axis(dofs, idx[..., None], axis=-2)[..., 0, :]
        d1 = np.take_along_axis(dofs, (idx + 1)[..., None], axis=-2)[..., 0, :]
        d = np.concatenate([d0, d1], axis=-1)
    return np.sum(shp * d, axis=-1)


class BeamFE:
    """Euler-Bernoulli cantilever in cubic Hermite elements, clamped at ``z = 0``.

    Two degrees of freedom per node (``u``, ``theta``); the clamp node is
    fixed.  Lateral springs (a :class:`Foundation`) are integrated into the
    element matrices by 5-point Gauss quadrature over the *inserted* portion of
    each element only (the element holding the entry point is split there).

    Parameters
    ----------
    needle : Needle
    element_length_m : float
        Target element length; the free length is divided into equal elements.

    Examples
    --------
    >>> fe = BeamFE(paper_needle())
    >>> sol = fe.solve(tip_force_n=0.01)
    >>> n = paper_needle()
    >>> round(sol.tip_deflection_m / (0.01 * n.length_m**3 / (3 * n.flexural_rigidity_nm2)), 6)
    1.0
    """

    def __init__(
        self,
        needle: Needle,
        element_length_m: float = 2e-3,
        quadrature_step_m: float | None = 0.25e-3,
    ) -> None:
        if not (element_length_m > 0):
            raise ValueError(f"element_length_m must be > 0, got {element_length_m!r}")
        if quadrature_step_m is not None and not (quadrature_step_m > 0):
            raise ValueError(f"quadrature_step_m must be > 0, got {quadrature_step_m!r}")
        self.needle = needle
        L = needle.length_m
        n = max(4, int(math.ceil(L / element_length_m - 1e-9)))
        self.n_elements = n
        self.h = h = L / n
        self.nodes_m = np.linspace(0.0, L, n + 1)
        self._z0 = self.nodes_m[:-1]
        q = h if quadrature_step_m is None else quadrature_step_m
        self.n_subintervals = max(1, int(round(h / q)))
        # sub-interval start offsets within an element
        self._sub = np.arange(self.n_subintervals) * (h / self.n_subintervals)
        # the standard quadrature of a whole element (local xi, weights, N, N N^T)
        hs = h / self.n_subintervals
        self._xi_std = ((self._sub[:, None] + (_GAUSS_X + 1.0) * hs / 2.0) / h).ravel()
        self._w_std = np.tile(_GAUSS_W * hs / 2.0, self.n_subintervals)
        self._n_std = _hermite(self._xi_std, h)
        self._nn_std = np.einsum("gp,gq->gpq", self._n_std, self._n_std).reshape(-1, 16)
        ei = needle.flexural_rigidity_nm2
        self._kb = (ei / h**3) * np.array(
            [
                [12, 6 * h, -12, 6 * h],
                [6 * h, 4 * h * h, -6 * h, 2 * h * h],
                [-12, -6 * h, 12, -6 * h],
                [6 * h, 2 * h * h, -6 * h, 4 * h * h],
            ]
        )
        self._ndof = 2 * (n + 1)
        ab = np.zeros((4, self._ndof))
        for p, q in _UPPER:
            ab[3 + p - q, q : q + 2 * n : 2] += self._kb[p, q]
        self._ab_beam = ab

    # -- assembly -----------------------------------------------------------
    def _gauss(self, start: float = -math.inf) -> tuple[NDArray, NDArray, NDArray]:
        """Gauss points ``z`` (n_el, g), weights and shape functions (n_el, g, 4).

        Each element is split into ``n_subintervals`` equal pieces with 3 Gauss
        points each, and every piece is clipped to ``z >= start`` (the entry
        point), so that loads that are only piecewise smooth on the
        sub-interval grid (the cut path, sampled every depth step) integrate
        accurately.
        """
        lo = self._z0[:, None] + self._sub[None, :]
        hi = lo + self.h / self.n_subintervals
        lo = np.maximum(lo, start)
        half = np.clip(hi - lo, 0.0, None) / 2.0
        zg = lo[..., None] + (_GAUSS_X + 1.0) * half[..., None]
        wg = _GAUSS_W * half[..., None]
        n_el = self.n_elements
        zg = zg.reshape(n_el, -1)
        wg = wg.reshape(n_el, -1)
        shp = _hermite((zg - self._z0[:, None]) / self.h, self.h)
        return zg, wg, shp

    def _foundation_terms(self, fnd: Foundation) -> tuple[NDArray, NDArray]:
        """Element spring stiffness ``(n_el, 4, 4)`` and anchor load ``(n_el, 4)``.

        Only elements that reach into the tissue are integrated; in the element
        holding the entry point, sub-intervals before it are dropped and the one
        straddling it is clipped to ``[a, ...]`` (its own Gauss points).
        """
        n, h = self.n_elements, self.h
        hs = h / self.n_subintervals
        a = float(fnd.entry_m)
        ke = np.zeros((n, 4, 4))
        fe = np.zeros((n, 4))
        if a >= self.needle.length_m:
            return ke, fe
        e0 = min(max(int(math.floor(a / h)), 0), n - 1)
        zg = self._z0[e0:, None] + self._xi_std * h
        w = np.broadcast_to(self._w_std, zg.shape).copy()
        j = max((a - self._z0[e0]) / hs, 0.0)
        jf = int(math.floor(j + 1e-9))
        partial = (j - jf) > 1e-9 and jf < self.n_subintervals
        ng = _GAUSS_X.size
        w[0, : ng * (jf + int(partial))] = 0.0
        s = zg - a
        w[s <= 0] = 0.0
        s = np.maximum(s, 0.0)
        kw = np.asarray(fnd.stiffness(s), float) * w
        y = np.asarray(fnd.anchor(s), float)
        ke[e0:] = (kw @ self._nn_std).reshape(-1, 4, 4)
        fe[e0:] = (kw * y) @ self._n_std
        if partial:
            lo, hi = a, self._z0[e0] + (jf + 1) * hs
            zp = lo + (_GAUSS_X + 1.0) * (hi - lo) / 2.0
            wp = _GAUSS_W * (hi - lo) / 2.0
            npt = _hermite((zp - self._z0[e0]) / h, h)
            sp = zp - a
            kwp = np.asarray(fnd.stiffness(sp), float) * wp
            ke[e0] += np.einsum("g,gp,gq->pq", kwp, npt, npt)
            fe[e0] += (kwp * np.asarray(fnd.anchor(sp), float)) @ npt
        return ke, fe

    def _load_terms(self, q: Callable[[NDArray], NDArray] | float) -> NDArray:
        zg, wg, shp = self._gauss()
        qv = np.broadcast_to(q(zg) if callable(q) else float(q), zg.shape)
        return np.einsum("eg,egp->ep", qv * wg, shp)

    def _solve(self, ke: NDArray | None, fe: NDArray, tip_force: float) -> BeamSolution:
        n = self.n_elements
        ab = self._ab_beam.copy()
        if ke is not None:
            for p, q in _UPPER:
                ab[3 + p - q, q : q + 2 * n : 2] += ke[:, p, q]
        f = np.zeros(self._ndof)
        for p in range(4):
            f[p : p + 2 * n : 2] += fe[:, p]
        f[-2] += tip_force
        d = np.zeros(self._ndof)
        d[2:] = solveh_banded(ab[:, 2:], f[2:], check_finite=False)
        # clamp reactions R = (K d - f) at node 0: only element 0 couples to it
        k0 = self._kb if ke is None else self._kb + ke[0]
        r = k0[0:2, 2:4] @ d[2:4] - fe[0, 0:2]
        # R_u + total load = 0 -> V(0) = -R_u;  R_theta = -sum F z = M(0)
        return BeamSolution(self.nodes_m, d.reshape(-1, 2), float(-r[0]), float(r[1]))

    def solve(
        self,
        *,
        tip_force_n: float = 0.0,
        distributed_load: Callable[[NDArray], NDArray] | float | None = None,
        foundation: Foundation | None = None,
    ) -> BeamSolution:
        """Static solution under a tip force (+y), a load density ``q(z)`` (N/m,
        over the whole free length) and/or a spring foundation.

        Examples
        --------
        >>> n = paper_needle()
        >>> sol = BeamFE(n).solve(distributed_load=1.0)      # 1 N/m uniform
        >>> round(sol.tip_deflection_m / (n.length_m**4 / (8 * n.flexural_rigidity_nm2)), 6)
        1.0
        """
        fe = np.zeros((self.n_elements, 4))
        ke = None
        if distributed_load is not None:
            fe = fe + self._load_terms(distributed_load)
        if foundation is not None:
            ke, ff = self._foundation_terms(foundation)
            fe = fe + ff
        return self._solve(ke, fe, float(tip_force_n))


# ---------------------------------------------------------------------------
# Tissue
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class TissueLayer:
    """One tissue layer along the insertion direction.

    Parameters
    ----------
    name : str
    youngs_modulus_pa : float
        Nominal modulus.
    thickness_m : float
        Nominal thickness (``inf`` for the last, semi-infinite layer).
    thickness_variation : float
        Relative 1-sigma of the thickness between trial locations.
    modulus_variation : float
        Relative 1-sigma of the layer's mean modulus between trial locations.
    inhomogeneity : float
        Relative 1-sigma of the smooth random field within the layer.
    """

    name: str
    youngs_modulus_pa: float
    thickness_m: float = math.inf
    thickness_variation: float = 0.0
    modulus_variation: float = 0.0
    inhomogeneity: float = 0.0


@dataclass(frozen=True)
class TissuePreset:
    """A tissue sample: layers, spring and bevel constants, pre-insertion.

    The spring stiffness per unit length is ``k(s) = stiffness_ratio * E(s)``;
    the bevel force at the tip ``F_bevel = bevel_force_per_pa * E(b)`` (N per
    Pa of local modulus) and the cut runs at ``bevel_cut_angle_rad`` to the tip
    tangent; both vary between trials by ``bevel_variation`` (relative
    1-sigma).  The axial force is ``-(axial_cutting_m2 * E(b) +
    axial_friction_m * integral_0^b E ds)`` while moving (friction relaxes to
    half at rest).
    """

    name: str
    layers: tuple[TissueLayer, ...]
    pre_insertion_m: float = 0.010
    description: str = ""
    stiffness_ratio: float = 2.0
    bevel_force_per_pa: float = 4.0e-6
    bevel_cut_angle_rad: float = 0.008
    bevel_variation: float = 0.10
    correlation_length_m: float = 0.015
    interface_width_m: float = 0.001
    axial_cutting_m2: float = 6.0e-6
    axial_friction_m: float = 2.2e-4

    def __post_init__(self) -> None:
        if not self.layers:
            raise ValueError("a tissue preset needs at least one layer")
        object.__setattr__(self, "layers", tuple(self.layers))

    def realize(self, rng: np.random.Generator, *, max_depth_m: float = 0.25) -> "TissueRealization":
        """Draw one trial location: layer thicknesses, moduli, random field, bevel."""
        grid = np.linspace(0.0, max_depth_m, int(round(max_depth_m / 1e-4)) + 1)
        bounds = []
        depth = 0.0
        for layer in self.layers[:-1]:
            t = layer.thickness_m * max(0.3, 1.0 + layer.thickness_variation * rng.standard_normal())
            depth += t
            bounds.append(depth)
        w = max(self.interface_width_m, 1e-6)
        # smooth partition of unity over the layers
        steps = [0.5 * (1.0 + np.tanh((grid - z) / w)) for z in bounds]
        edges = [np.ones_like(grid)] + steps + [np.zeros_like(grid)]
        modulus = np.zeros_like(grid)
        for i, layer in enumerate(self.layers):
            window = edges[i] - edges[i + 1]
            e_mean = layer.youngs_modulus_pa * max(
                0.3, 1.0 + layer.modulus_variation * rng.standard_normal()
            )
            fieldv = _random_field(rng, grid, self.correlation_length_m)
            modulus += window * e_mean * np.maximum(0.3, 1.0 + layer.inhomogeneity * fieldv)
        scale = max(0.5, 1.0 + self.bevel_variation * rng.standard_normal())
        cut = self.bevel_cut_angle_rad * max(0.5, 1.0 + self.bevel_variation * rng.standard_normal())
        return TissueRealization(
            preset=self,
            boundaries_m=tuple(bounds),
            depth_grid_m=grid,
            modulus_grid_pa=modulus,
            bevel_force_per_pa=self.bevel_force_per_pa * scale,
            bevel_cut_angle_rad=cut,
        )


def _random_field(rng: np.random.Generator, s: NDArray, corr: float, n_modes: int = 24) -> NDArray:
    """Smooth zero-mean, unit-variance (in expectation) random field (random
    Fourier features of a squared-exponential covariance, length ``corr``)."""
    k = rng.standard_normal(n_modes) / corr
    ph = rng.uniform(0.0, 2.0 * np.pi, n_modes)
    return math.sqrt(2.0 / n_modes) * np.cos(np.outer(s, k) + ph).sum(axis=1)


@dataclass(frozen=True, eq=False)
class TissueRealization:
    """One trial's tissue: tabulated modulus ``E(s)`` (0.1 mm grid) and bevel."""

    preset: TissuePreset
    boundaries_m: tuple[float, ...]
    depth_grid_m: NDArray
    modulus_grid_pa: NDArray
    bevel_force_per_pa: float
    bevel_cut_angle_rad: float

    def youngs_modulus_pa(self, s_m: ArrayLike) -> NDArray:
        s = np.asarray(s_m, float)
        return np.where(s >= 0, np.interp(s, self.depth_grid_m, self.modulus_grid_pa), 0.0)

    def stiffness_n_per_m2(self, s_m: ArrayLike) -> NDArray:
        """Spring stiffness per unit length ``k(s) = stiffness_ratio * E(s)``."""
        return self.preset.stiffness_ratio * self.youngs_modulus_pa(s_m)

    def bevel_force_n(self, depth_m: ArrayLike) -> NDArray:
        """Lateral (+y) bevel force at the tip at inserted length ``b``."""
        b = np.asarray(depth_m, float)
        return np.where(b > 0, self.bevel_force_per_pa * self.youngs_modulus_pa(b), 0.0)

    def axial_force_n(self, depth_m: ArrayLike, moving: ArrayLike = 1.0) -> NDArray:
        """Magnitude of the axial (insertion) force; ``moving`` in [0, 1]."""
        b = np.asarray(depth_m, float)
        m = np.asarray(moving, float)
        cum = np.concatenate(
            [[0.0], np.cumsum(np.diff(self.depth_grid_m) * 0.5
                              * (self.modulus_grid_pa[1:] + self.modulus_grid_pa[:-1]))]
        )
        friction = self.preset.axial_friction_m * np.interp(b, self.depth_grid_m, cum)
        cutting = self.preset.axial_cutting_m2 * self.youngs_modulus_pa(b)
        return cutting * m + friction * (0.5 + 0.5 * m)


_GEL = "gelatin phantom, homogeneous up to a few % smooth inhomogeneity"

#: Tissue presets by name (the seed paper's Tissues 1-3).
TISSUES: dict[str, TissuePreset] = {
    "gelatin-160": TissuePreset(
        name="gelatin-160",
        description=f"Tissue 1: 160 g/l {_GEL} (E ~ 45 kPa)",
        layers=(TissueLayer("gelatin 160 g/l", 45e3, modulus_variation=0.02, inhomogeneity=0.03),),
        pre_insertion_m=0.010,
    ),
    "gelatin-194": TissuePreset(
        name="gelatin-194",
        description=f"Tissue 2: 194 g/l {_GEL} (E ~ 60 kPa)",
        layers=(TissueLayer("gelatin 194 g/l", 60e3, modulus_variation=0.02, inhomogeneity=0.03),),
        pre_insertion_m=0.010,
    ),
    "porcine-loin": TissuePreset(
        name="porcine-loin",
        description=(
            "Tissue 3: porcine loin embedded in 150 g/l gelatin; layered "
            "(gelatin, fascia, muscle, fat seam, muscle), ~25 % inhomogeneous"
        ),
        layers=(
            TissueLayer("gelatin 150 g/l", 40e3, 0.022, 0.25, 0.02, 0.03),
            TissueLayer("fascia", 120e3, 0.002, 0.25, 0.20, 0.10),
            TissueLayer("muscle", 55e3, 0.050, 0.25, 0.15, 0.25),
            TissueLayer("fat seam", 20e3, 0.008, 0.30, 0.20, 0.20),
            TissueLayer("muscle", 55e3, math.inf, 0.0, 0.15, 0.25),
        ),
        pre_insertion_m=0.015,
    ),
}


def _preset(tissue: str | TissuePreset) -> TissuePreset:
    if isinstance(tissue, TissuePreset):
        return tissue
    try:
        return TISSUES[tissue]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown tissue {tissue!r}; known tissues: {', '.join(TISSUES)}"
        ) from None


# ---------------------------------------------------------------------------
# Protocol and sensors
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class InsertionProtocol:
    """Insertion protocol and FE discretisation.

    Parameters
    ----------
    final_depth_m : float
        Inserted length at the end (paper: 140 mm).
    speed_m_per_s : float
        Constant insertion speed (paper: 5 mm/s).
    rest_before_s, rest_after_s : float
        Logged rests at the pre-inserted and at the final depth.
    pre_insertion_m : float or None
        Depth reached (unlogged) before logging starts; ``None`` = the tissue
        preset's (10 mm gelatin, 15 mm porcine).
    depth_step_m : float
        Depth grid of the quasi-static FE solves.
    element_length_m : float
        Beam element length.
    """

    final_depth_m: float = 0.140
    speed_m_per_s: float = 0.005
    rest_before_s: float = 0.5
    rest_after_s: float = 0.5
    pre_insertion_m: float | None = None
    depth_step_m: float = 0.00025
    element_length_m: float = 0.002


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
    ``us_latency_s`` +- ``us_latency_jitter_s`` (clipped at 2 sigma).

    Camera reference: tip at ``camera_rate_hz`` with noise ``camera_sigma_m``;
    shape snapshots every ``shape_interval_s`` (``None``: only the final one)
    at points every ``shape_spacing_m`` from ``shape_start_m`` below the entry
    to the tip.
    """

    ft_rate_hz: float = 1000.0
    ft_noise_force_n: float = 0.007
    ft_noise_fz_n: float = 0.02
    ft_noise_moment_nm: float = 0.4e-3
    ft_noise_mz_nm: float = 0.1e-3
    ft_drift_force_n: float = 0.01
    ft_drift_moment_nm: float = 0.5e-3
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
    camera_rate_hz: float = 15.0
    camera_sigma_m: float = 0.1e-3
    camera_pixel_m: float = 0.192e-3
    shape_interval_s: float | None = 1.0
    shape_spacing_m: float = 0.003
    shape_start_m: float = 0.002
    include_us: bool = True
    include_reference: bool = True

    @classmethod
    def noiseless(cls, **overrides) -> "SensorModel":
        """All noise, drift, drops, outliers and latency jitter off."""
        base = dict(
            ft_noise_force_n=0.0, ft_noise_fz_n=0.0, ft_noise_moment_nm=0.0,
            ft_noise_mz_nm=0.0, ft_drift_force_n=0.0, ft_drift_moment_nm=0.0,
            ft_drop_fraction=0.0, us_sigma_m=0.0, us_pixel_m=0.0,
            us_outlier_fraction=0.0, us_latency_jitter_s=0.0, camera_sigma_m=0.0,
        )
        base.update(overrides)
        return cls(**base)


# ---------------------------------------------------------------------------
# Quasi-static insertion
# ---------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SimulationTruth:
    """Noise-free truth of one simulated trial (from ``return_truth=True``).

    Per force/torque sample: ``time_s``, ``depth_m``, ``tip_deflection_m``,
    ``base_force_n`` (``V(0)``), ``base_moment_nm`` (``M(0)``) and the
    noise-free ``wrench``.  On the FE depth grid: ``grid_depth_m``,
    ``grid_dofs`` (nodal ``(u, theta)``, shape ``(D, n_nodes, 2)``),
    ``grid_base_force_n``, ``grid_base_moment_nm``, ``grid_bevel_force_n``.
    ``path_depth_m``/``path_m`` is the cut path ``y_path(s)`` (springs' anchors,
    linear between knots); ``final_z_m``/``final_deflection_m`` the true shape
    at the final depth on the FE nodes.
    """

    needle: Needle
    tissue: TissueRealization
    time_s: NDArray
    depth_m: NDArray
    tip_deflection_m: NDArray
    base_force_n: NDArray
    base_moment_nm: NDArray
    wrench: NDArray
    nodes_m: NDArray
    grid_depth_m: NDArray
    grid_dofs: NDArray
    grid_base_force_n: NDArray
    grid_base_moment_nm: NDArray
    grid_bevel_force_n: NDArray
    path_depth_m: NDArray
    path_m: NDArray
    final_depth_m: float
    final_z_m: NDArray
    final_deflection_m: NDArray

    def path(self, s_m: ArrayLike) -> NDArray:
        """Spring anchor ``y_path(s)`` at tissue depth ``s``."""
        return np.interp(np.asarray(s_m, float), self.path_depth_m, self.path_m)

    def deflection(self, depth_m: ArrayLike, z_m: ArrayLike) -> NDArray:
        """True ``u(z)`` at inserted length ``depth_m`` (broadcast together;
        linear in depth between FE solves, Hermite in ``z``)."""
        b, z = np.broadcast_arrays(np.asarray(depth_m, float), np.asarray(z_m, float))
        g = self.grid_depth_m
        i = np.clip(np.searchsorted(g, b, side="right") - 1, 0, g.size - 2)
        w = np.clip((b - g[i]) / (g[i + 1] - g[i]), 0.0, 1.0)
        u0 = _eval_field(self.nodes_m, self.grid_dofs[i], z, slope=False)
        u1 = _eval_field(self.nodes_m, self.grid_dofs[i + 1], z, slope=False)
        return (1 - w) * u0 + w * u1


@dataclass(frozen=True, eq=False)
class _Insertion:
    depth: NDArray
    dofs: NDArray
    base_force: NDArray
    base_moment: NDArray
    bevel: NDArray
    path_s: NDArray
    path_y: NDArray


def _insert(fe: BeamFE, tissue: TissueRealization, final_depth: float, step: float) -> _Insertion:
    """Quasi-static insertion from ``b = 0`` to ``final_depth``.

    At each depth step the needle advances by ``db``; the tip cuts the new
    stretch of path along its tangent (slope extrapolated to the middle of the
    step, second order) turned by the bevel cut angle; springs on the whole
    inserted length are anchored on the cut path; the bevel force acts at the
    tip; the static FE problem is solved.
    """
    n_steps = max(1, int(math.ceil(final_depth / step - 1e-9)))
    depths = np.linspace(0.0, final_depth, n_steps + 1)
    L = fe.needle.length_m
    n_nodes = fe.nodes_m.size
    dofs = np.zeros((n_steps + 1, n_nodes, 2))
    vb = np.zeros(n_steps + 1)
    mb = np.zeros(n_steps + 1)
    bevel = tissue.bevel_force_n(depths)
    ps = np.zeros(n_steps + 1)
    py = np.zeros(n_steps + 1)
    phi = tissue.bevel_cut_angle_rad
    th, th_prev = 0.0, 0.0
    kfun = tissue.stiffness_n_per_m2
    for k in range(1, n_steps + 1):
        b = depths[k]
        ps[k] = b
        slope = th + 0.5 * (th - th_prev) if k > 1 else th
        py[k] = py[k - 1] + (b - depths[k - 1]) * (slope + phi)
        s_knots, y_knots = ps[: k + 1], py[: k + 1]
        fnd = Foundation(L - b, kfun, lambda s, sk=s_knots, yk=y_knots: np.interp(s, sk, yk))
        ke, ff = fe._foundation_terms(fnd)
        sol = fe._solve(ke, ff, float(bevel[k]))
        dofs[k] = sol.dofs
        vb[k], mb[k] = sol.base_force_n, sol.base_moment_nm
        th_prev, th = th, sol.tip_slope_rad
    return _Insertion(depths, dofs, vb, mb, bevel, ps, py)


def _timeline(protocol: InsertionProtocol, pre: float, t: NDArray) -> tuple[NDArray, NDArray]:
    """Depth ``b(t)`` and speed fraction (1 while moving) at times ``t``."""
    t1 = protocol.rest_before_s
    t2 = t1 + (protocol.final_depth_m - pre) / protocol.speed_m_per_s
    b = np.interp(t, [0.0, t1, t2], [pre, pre, protocol.final_depth_m])
    moving = ((t >= t1) & (t < t2)).astype(float)
    return b, moving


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


def simulate_trial(
    tissue: str | TissuePreset,
    *,
    rng: np.random.Generator,
    name: str,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    needle: Needle | None = None,
    return_truth: bool = False,
) -> Trial | tuple[Trial, SimulationTruth]:
    """Simulate one insertion and its sensor streams.

    Parameters
    ----------
    tissue : str or TissuePreset
        A name from :data:`TISSUES` or a custom preset.
    rng : numpy.random.Generator
        Source of all randomness (tissue location, bevel, sensor errors).
    name : str
        Trial name.
    protocol : InsertionProtocol, optional
    sensors : SensorModel, optional
    needle : Needle, optional
        Default :func:`paper_needle`.
    return_truth : bool
        Also return the :class:`SimulationTruth`.

    Returns
    -------
    Trial or (Trial, SimulationTruth)
    """
    preset = _preset(tissue)
    protocol = protocol or InsertionProtocol()
    sensors = sensors or SensorModel()
    needle = needle or paper_needle()
    L, c = needle.length_m, needle.clamp_offset_m
    pre = preset.pre_insertion_m if protocol.pre_insertion_m is None else protocol.pre_insertion_m
    if not (0.0 < pre <= protocol.final_depth_m <= L):
        raise ValueError(
            f"need 0 < pre-insertion ({pre!r}) <= final depth "
            f"({protocol.final_depth_m!r}) <= needle length ({L!r})"
        )
    if protocol.speed_m_per_s <= 0 or protocol.depth_step_m <= 0:
        raise ValueError("speed_m_per_s and depth_step_m must be > 0")
    r_tissue, r_ft, r_us, r_cam = rng.spawn(4)

    real = preset.realize(r_tissue, max_depth_m=max(L, protocol.final_depth_m) + 0.01)
    fe = BeamFE(needle, protocol.element_length_m, quadrature_step_m=protocol.depth_step_m)
    ins = _insert(fe, real, protocol.final_depth_m, protocol.depth_step_m)

    # -- time base and noise-free loads ------------------------------------
    duration = (
        protocol.rest_before_s
        + (protocol.final_depth_m - pre) / protocol.speed_m_per_s
        + protocol.rest_after_s
    )
    n_ft = int(math.floor(duration * sensors.ft_rate_hz + 1e-9)) + 1
    t = np.arange(n_ft) / sensors.ft_rate_hz
    b, moving_raw = _timeline(protocol, pre, t)
    b = np.clip(b, 0.0, L)
    tau = 0.15  # s, smooth onset/offset of the axial cutting and friction
    alpha = 1.0 - math.exp(-1.0 / (sensors.ft_rate_hz * tau))
    moving = lfilter([alpha], [1.0, alpha - 1.0], moving_raw)
    vb_i = PchipInterpolator(ins.depth, ins.base_force)
    mb_i = PchipInterpolator(ins.depth, ins.base_moment)
    tip_i = PchipInterpolator(ins.depth, ins.dofs[:, -1, 0])
    fy = vb_i(b)
    m0 = mb_i(b)
    tip = tip_i(b)
    fz = -real.axial_force_n(b, moving)
    true_w = np.zeros((n_ft, 6))
    true_w[:, 1] = fy
    true_w[:, 2] = fz
    true_w[:, 3] = m0 - c * fy

    # -- force/torque sensor -----------------------------------------------
    s = sensors
    sig = np.array([s.ft_noise_force_n, s.ft_noise_force_n, s.ft_noise_fz_n,
                    s.ft_noise_moment_nm, s.ft_noise_moment_nm, s.ft_noise_mz_nm])
    drift = np.array([s.ft_drift_force_n, s.ft_drift_force_n, 5 * s.ft_drift_force_n,
                      s.ft_drift_moment_nm, s.ft_drift_moment_nm, 0.3 * s.ft_drift_moment_nm])
    w = true_w + r_ft.standard_normal((n_ft, 6)) * sig
    for j in range(6):
        w[:, j] += _random_walk(r_ft, t, drift[j], s.ft_drift_horizon_s)
    n_drop = int(r_ft.binomial(max(n_ft - 2, 0), s.ft_drop_fraction)) if s.ft_drop_fraction > 0 else 0
    if n_drop:
        w[1 + r_ft.choice(n_ft - 2, size=n_drop, replace=False)] = np.nan
    ft = ForceTorqueStream(time_s=t, depth_m=b.copy(), wrench=w)

    truth = SimulationTruth(
        needle=needle, tissue=real, time_s=t, depth_m=b, tip_deflection_m=tip,
        base_force_n=fy, base_moment_nm=m0, wrench=true_w, nodes_m=fe.nodes_m,
        grid_depth_m=ins.depth, grid_dofs=ins.dofs, grid_base_force_n=ins.base_force,
        grid_base_moment_nm=ins.base_moment, grid_bevel_force_n=ins.bevel,
        path_depth_m=ins.path_s, path_m=ins.path_y,
        final_depth_m=float(ins.depth[-1]), final_z_m=fe.nodes_m.copy(),
        final_deflection_m=ins.dofs[-1, :, 0].copy(),
    )

    # -- ultrasound ----------------------------------------------------------
    us = None
    if s.include_us and s.us_rate_hz > 0:
        period = 1.0 / s.us_rate_hz
        t_us = r_us.uniform(0.0, period) + period * np.arange(int(duration * s.us_rate_hz) + 1)
        t_us = t_us + r_us.uniform(-0.05, 0.05, t_us.size) * period
        t_us = t_us[(t_us >= 0.0) & (t_us <= duration)]
        # probe (world frame) follows the tip, offset behind it, first-order lag
        tau_p = max(s.us_tracking_time_constant_s, 1e-6)
        a_p = 1.0 - math.exp(-1.0 / (s.ft_rate_hz * tau_p))
        target = b - s.us_probe_offset_m
        probe = lfilter([a_p], [1.0, a_p - 1.0], target - target[0]) + target[0]
        behind = np.interp(t_us, t, b - probe)
        b_us = np.interp(t_us, t, b)
        behind = np.clip(behind, 0.5e-3, np.maximum(b_us - 1e-3, 0.5e-3))
        z_us = L - behind
        u_us = truth.deflection(b_us, z_us)
        det = u_us + r_us.standard_normal(t_us.size) * s.us_sigma_m
        if s.us_pixel_m > 0:
            det = np.round(det / s.us_pixel_m) * s.us_pixel_m
        out = r_us.random(t_us.size) < s.us_outlier_fraction
        lo_o, hi_o = s.us_outlier_range_m
        det = np.where(out, det + r_us.choice([-1.0, 1.0], t_us.size)
                       * r_us.uniform(lo_o, hi_o, t_us.size), det)
        lat = s.us_latency_s + r_us.standard_normal(t_us.size) * s.us_latency_jitter_s
        lat = np.clip(lat, max(0.0, s.us_latency_s - 2 * s.us_latency_jitter_s),
                      s.us_latency_s + 2 * s.us_latency_jitter_s)
        us = UltrasoundStream(time_s=t_us, z_m=z_us, deflection_m=det,
                              sigma_m=np.full(t_us.size, s.us_sigma_m),
                              available_time_s=t_us + lat)

    # -- camera reference ------------------------------------------------------
    ref = None
    if s.include_reference:
        t_cam = np.arange(0.0, duration + 1e-12, 1.0 / s.camera_rate_hz)
        tip_cam = tip_i(np.interp(t_cam, t, b)) + r_cam.standard_normal(t_cam.size) * s.camera_sigma_m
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
            us_ = truth.deflection(bs, zs) + r_cam.standard_normal(zs.size) * s.camera_sigma_m
            rows_z.append(zs)
            rows_u.append(us_)
        width = max(r.size for r in rows_z)
        zpad = np.full((t_sh.size, width), np.nan)
        upad = np.full((t_sh.size, width), np.nan)
        for i, (zr, ur) in enumerate(zip(rows_z, rows_u)):
            zpad[i, : zr.size] = zr
            upad[i, : ur.size] = ur
        ref = Reference(
            source="simulated-camera",
            tip=TipReference(time_s=t_cam, deflection_m=tip_cam),
            shape=ShapeReference(time_s=t_sh, z_m=zpad, deflection_m=upad),
        )

    desc = (
        f"simulated insertion into {preset.name} ({preset.description}); "
        f"bevel {real.bevel_force_per_pa * 1e6:.3f} N/MPa, cut angle "
        f"{math.degrees(real.bevel_cut_angle_rad):.3f} deg; layers at "
        + (", ".join(f"{x * 1e3:.1f}" for x in real.boundaries_m) or "none")
        + " mm"
    )
    trial = Trial(name=name, tissue=preset.name, ft=ft, us=us, reference=ref, description=desc)
    if return_truth:
        return trial, truth
    return trial


def simulate_log(
    tissue: str,
    *,
    n_trials: int = 6,
    seed: int = 0,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ExperimentLog:
    """Simulate ``n_trials`` insertions (``"t1"``, ``"t2"``, ...) into one tissue.

    ``progress``, if given, is called as ``progress(done, n_trials)`` after
    every trial.

    Deterministic for a given ``(seed, tissue)``: trial ``i`` draws from the
    ``i``-th child of ``np.random.SeedSequence([seed, tissue_index])``, with
    ``tissue_index`` the tissue's position in :data:`TISSUES`.

    Examples
    --------
    >>> from needlefuse.data._simulator import InsertionProtocol, simulate_log
    >>> log = simulate_log("gelatin-160", n_trials=2, seed=1,
    ...                    protocol=InsertionProtocol(final_depth_m=0.03))
    >>> list(log.trials)
    ['t1', 't2']
    >>> t1 = log.trials["t1"]
    >>> t1.ft.wrench.shape[1], t1.reference.source
    (6, 'simulated-camera')
    >>> bool(0.009 < t1.ft.depth_m[0] < 0.011 and abs(t1.ft.depth_m[-1] - 0.03) < 1e-12)
    True
    """
    preset = _preset(tissue)
    if preset.name not in TISSUES or TISSUES[preset.name] is not preset:
        raise ValueError(
            f"simulate_log takes a tissue name; known tissues: {', '.join(TISSUES)} "
            "(use simulate_trial for a custom TissuePreset)"
        )
    if isinstance(n_trials, bool) or int(n_trials) != n_trials or n_trials < 1:
        raise ValueError(f"n_trials must be an integer >= 1, got {n_trials!r}")
    index = list(TISSUES).index(preset.name)
    children = np.random.SeedSequence([int(seed), index]).spawn(int(n_trials))
    trials = {}
    for i, child in enumerate(children):
        name = f"t{i + 1}"
        trials[name] = simulate_trial(
            preset, rng=np.random.default_rng(child), name=name,
            protocol=protocol, sensors=sensors,
        )
        if progress is not None:
            progress(i + 1, int(n_trials))
    return ExperimentLog(
        needle=paper_needle(), trials=trials, needle_geometry=dict(PAPER_NEEDLE_GEOMETRY)
    )


def simulate_benchmark(
    *,
    seed: int = 0,
    tissues: list[str] | tuple[str, ...] | None = None,
    n_trials: int = 6,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, ExperimentLog]:
    """The paper's benchmark: ``n_trials`` insertions into each tissue.

    Returns ``{tissue name: ExperimentLog}``, each log identical to
    ``simulate_log(name, n_trials=n_trials, seed=seed, ...)``.  ``progress``,
    if given, is called as ``progress(done, total)`` after every trial.
    """
    names = list(TISSUES) if tissues is None else [_preset(t).name for t in tissues]
    for nm in names:
        if nm not in TISSUES:
            raise ValueError(f"unknown tissue {nm!r}; known tissues: {', '.join(TISSUES)}")
    if isinstance(n_trials, bool) or int(n_trials) != n_trials or n_trials < 1:
        raise ValueError(f"n_trials must be an integer >= 1, got {n_trials!r}")
    total = len(names) * int(n_trials)
    out: dict[str, ExperimentLog] = {}
    for k, nm in enumerate(names):
        step = None
        if progress is not None:
            def step(done: int, _n: int, _base: int = k * int(n_trials)) -> None:
                progress(_base + done, total)
        out[nm] = simulate_log(
            nm, n_trials=n_trials, seed=seed, protocol=protocol, sensors=sensors, progress=step
        )
    return out
