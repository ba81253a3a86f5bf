"""The simulated needle: the paper's needle preset and its beam finite-element model.

An Euler-Bernoulli cantilever in cubic Hermite elements, clamped at ``z = 0``
(the clamp tip) and free at ``z = L``, loaded by a tip force, a load density
and/or lateral springs (:class:`Foundation`).  It knows nothing of tissue or
sensors; :mod:`._sim_insertion` drives it through an insertion.  See
``docs/simulator.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solveh_banded

from needlefuse.model import Needle, ParameterError

__all__ = [
    "PAPER_CLAMP_OFFSET_M",
    "PAPER_FREE_LENGTH_M",
    "PAPER_NEEDLE_GEOMETRY",
    "BeamFE",
    "BeamSolution",
    "Foundation",
    "eval_field",
    "paper_needle",
]

# ---------------------------------------------------------------------------
# Needle preset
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
        return eval_field(self.nodes_m, self.dofs, np.asarray(z_m, float), slope=False)

    def slope(self, z_m: ArrayLike) -> NDArray:
        """``theta(z) = du/dz``."""
        return eval_field(self.nodes_m, self.dofs, np.asarray(z_m, float), slope=True)

    @property
    def tip_deflection_m(self) -> float:
        return float(self.dofs[-1, 0])

    @property
    def tip_slope_rad(self) -> float:
        return float(self.dofs[-1, 1])


def eval_field(nodes: NDArray, dofs: NDArray, z: NDArray, *, slope: bool) -> NDArray:
    """Evaluate ``u`` (or ``theta``) from nodal dofs ``(..., n_nodes, 2)`` at ``z``
    (``dofs`` may carry leading axes that broadcast against ``z``).

    Shared by :class:`BeamSolution` and the insertion truth, which interpolates
    stored nodal states between depth steps.
    """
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
            raise ParameterError(f"element_length_m must be > 0, got {element_length_m!r}")
        if quadrature_step_m is not None and not (quadrature_step_m > 0):
            raise ParameterError(f"quadrature_step_m must be > 0, got {quadrature_step_m!r}")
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

    def foundation_terms(self, fnd: Foundation) -> tuple[NDArray, NDArray]:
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
        planes = y.ndim == kw.ndim + 1  # anchors (..., 2): both lateral planes, [x, y]
        if planes:
            fe = np.zeros((n, 4, y.shape[-1]))
            fe[e0:] = np.swapaxes(np.swapaxes(kw[..., None] * y, -1, -2) @ self._n_std, -1, -2)
        else:
            fe[e0:] = (kw * y) @ self._n_std
        if partial:
            lo, hi = a, self._z0[e0] + (jf + 1) * hs
            zp = lo + (_GAUSS_X + 1.0) * (hi - lo) / 2.0
            wp = _GAUSS_W * (hi - lo) / 2.0
            npt = _hermite((zp - self._z0[e0]) / h, h)
            sp = zp - a
            kwp = np.asarray(fnd.stiffness(sp), float) * wp
            ke[e0] += np.einsum("g,gp,gq->pq", kwp, npt, npt)
            if planes:
                fe[e0] += np.einsum("g,gk,gp->pk", kwp, np.asarray(fnd.anchor(sp), float), npt)
            else:
                fe[e0] += (kwp * np.asarray(fnd.anchor(sp), float)) @ npt
        return ke, fe

    def _load_terms(self, q: Callable[[NDArray], NDArray] | float) -> NDArray:
        zg, wg, shp = self._gauss()
        qv = np.broadcast_to(q(zg) if callable(q) else float(q), zg.shape)
        return np.einsum("eg,egp->ep", qv * wg, shp)

    def solve_assembled(self, ke: NDArray | None, fe: NDArray, tip_force: float) -> BeamSolution:
        """Solve with element spring matrices ``ke`` ``(n_el, 4, 4)`` (or ``None``),
        element loads ``fe`` ``(n_el, 4)`` and a tip force (N, +y).

        The insertion loop calls this with :meth:`foundation_terms` directly, so
        that each of its hundreds of solves skips :meth:`solve`'s load set-up.
        """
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

    def solve_planes(
        self, ke: NDArray | None, fe: NDArray, tip_force_n: ArrayLike
    ) -> tuple[BeamSolution, BeamSolution]:
        """Both lateral planes at once: ``(x, y)`` solutions.

        The needle is a round tube (the same ``EI`` about every axis) and the
        springs are isotropic, so the planes decouple and share one system
        matrix; only the loads differ.  ``ke`` as in :meth:`solve_assembled`,
        ``fe`` ``(n_el, 4, 2)`` (last axis ``[x, y]``, from
        :meth:`foundation_terms` with anchors ``(..., 2)``), ``tip_force_n``
        ``[F_x, F_y]`` (N).

        Examples
        --------
        >>> fe = BeamFE(paper_needle())
        >>> sx, sy = fe.solve_planes(None, np.zeros((fe.n_elements, 4, 2)), [0.0, 0.01])
        >>> sx.tip_deflection_m, round(sy.tip_deflection_m / fe.solve(tip_force_n=0.01).tip_deflection_m, 12)
        (0.0, 1.0)
        """
        n = self.n_elements
        if fe.ndim == 2:  # no plane axis (e.g. nothing inserted yet): the same loads in both
            fe = np.repeat(fe[..., None], 2, axis=-1)
        ab = self._ab_beam.copy()
        if ke is not None:
            for p, q in _UPPER:
                ab[3 + p - q, q : q + 2 * n : 2] += ke[:, p, q]
        f = np.zeros((self._ndof, 2))
        for p in range(4):
            f[p : p + 2 * n : 2] += fe[:, p]
        f[-2] += np.asarray(tip_force_n, float)
        d = np.zeros((self._ndof, 2))
        d[2:] = solveh_banded(ab[:, 2:], f[2:], check_finite=False)
        k0 = self._kb if ke is None else self._kb + ke[0]
        r = k0[0:2, 2:4] @ d[2:4] - fe[0, 0:2]  # (2 dofs, 2 planes)
        return tuple(  # type: ignore[return-value]
            BeamSolution(self.nodes_m, d[:, j].reshape(-1, 2).copy(), float(-r[0, j]), float(r[1, j]))
            for j in range(2)
        )

    def point_shape(self, z_m: float) -> tuple[int, NDArray]:
        """The element holding ``z_m`` and its Hermite shape functions there, ``(e, N)``.

        ``u(z_m) = N . [u_e, theta_e, u_e+1, theta_e+1]``; a point force ``F``
        at ``z_m`` is the element load ``F N``, a point spring ``k`` the
        element stiffness ``k N N^T`` (the grid template, ``._sim_template``).
        """
        e = min(max(int(math.floor(z_m / self.h)), 0), self.n_elements - 1)
        xi = (z_m - self._z0[e]) / self.h
        return e, _hermite(np.asarray(xi, float), self.h)

    def solve_columns(
        self, ke: NDArray | None, fe: NDArray, tip_force_n: ArrayLike
    ) -> tuple[NDArray, NDArray, NDArray]:
        """Solve one system matrix for several load cases at once.

        ``ke`` as in :meth:`solve_assembled` (it may hold point springs too),
        ``fe`` ``(n_el, 4, m)`` element loads and ``tip_force_n`` ``(m,)`` of
        ``m`` load cases (one banded factorisation).  Returns the nodal dofs
        ``(n_nodes, 2, m)`` and the clamp loads ``V(0)``, ``M(0)`` ``(m,)`` of
        each case, exactly as :meth:`solve_assembled` computes them, so that
        results superpose linearly across columns.
        """
        n = self.n_elements
        m = fe.shape[-1]
        ab = self._ab_beam.copy()
        if ke is not None:
            for p, q in _UPPER:
                ab[3 + p - q, q : q + 2 * n : 2] += ke[:, p, q]
        f = np.zeros((self._ndof, m))
        for p in range(4):
            f[p : p + 2 * n : 2] += fe[:, p]
        f[-2] += np.asarray(tip_force_n, float)
        d = np.zeros((self._ndof, m))
        d[2:] = solveh_banded(ab[:, 2:], f[2:], check_finite=False)
        k0 = self._kb if ke is None else self._kb + ke[0]
        r = k0[0:2, 2:4] @ d[2:4] - fe[0, 0:2]  # (2 dofs, m)
        return d.reshape(-1, 2, m), -r[0], r[1]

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
            ke, ff = self.foundation_terms(foundation)
            fe = fe + ff
        return self.solve_assembled(ke, fe, float(tip_force_n))
