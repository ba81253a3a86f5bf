"""Tissue loads on the needle and their closed-form beam response (paper eqs. 1-11).

Conventions (the seed paper's, see ``docs/mechanics.md``): ``z`` runs from the
clamp tip (0) to the needle tip (``L``); ``b`` is the inserted length and
``a = L - b`` the part outside tissue.  A load component is a unit-magnitude
lateral load shape; a :class:`LoadModel` is a list of components whose
magnitudes form the parameter vector ``p``.  For every component the closed
forms give, with the boundary conditions ``V(L) = M(L) = 0`` and
``u(0) = theta(0) = 0``,

* shear ``V(z)`` (eq. 7; ``V(0)`` is the total lateral load),
* moment ``M(z)`` (eq. 9; ``M(0)`` is minus the moment about the clamp tip),
* slope ``theta(z)`` (eq. 10) and deflection ``u(z)`` (eq. 11).

Everything is linear in ``p``, so the model returns *maps*: arrays whose last
axis runs over the parameters, e.g. ``u = G @ p`` and ``[F_b, M_b] = H @ p``.
All functions broadcast over depth arrays, so a whole insertion is one call.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._needle import Needle

__all__ = [
    "LoadComponent",
    "PolynomialLoad",
    "PointLoad",
    "LoadModel",
    "point_load_response",
]

Quantity = Literal["shear", "moment", "slope", "deflection"]
_QUANTITIES = ("shear", "moment", "slope", "deflection")


def point_load_response(quantity: Quantity, position_m: NDArray, z_m: NDArray) -> NDArray:
    """Response at ``z_m`` to a unit lateral point load at ``position_m`` (eq. 4).

    Shear (N), moment (N·m), slope and deflection times ``E I`` of the
    cantilever; the beam formulas of every point load in the model (tip,
    centroid, the grid template).  Broadcasts ``position_m`` against ``z_m``.
    """
    p = position_m
    if quantity == "shear":
        return np.where(z_m < p, 1.0, 0.0)
    if quantity == "moment":
        return -np.maximum(p - z_m, 0.0)
    zc = np.minimum(z_m, p)
    if quantity == "slope":
        return p * zc - zc * zc / 2.0
    if quantity == "deflection":
        return zc * zc * (3.0 * p - zc) / 6.0 + p * p / 2.0 * (z_m - zc)
    raise ValueError(f"unknown quantity {quantity!r}; expected one of {_QUANTITIES}")


class LoadComponent:
    """A unit lateral load shape whose magnitude is one model parameter."""

    name: str
    unit: str

    def response(
        self, quantity: Quantity, length_m: float, depth_m: NDArray, z_m: NDArray
    ) -> NDArray:
        """Response to a unit magnitude; slope and deflection are times ``E I``."""
        raise NotImplementedError

    def base(self, length_m: float, depth_m: NDArray) -> tuple[NDArray, NDArray]:
        """``(V(0), M(0))`` for a unit magnitude."""
        raise NotImplementedError

    def density(self, length_m: float, depth_m: NDArray, z_m: NDArray) -> NDArray:
        """Distributed load density per unit magnitude (0 for point loads)."""
        return np.zeros(np.broadcast_shapes(np.shape(depth_m), np.shape(z_m)))

    def tip_response(self, length_m: float, depth_m: NDArray) -> NDArray:
        """``EI u(L)`` for a unit magnitude (the deflection response at ``z = L``)."""
        return self.response("deflection", length_m, depth_m, np.asarray(length_m, dtype=float))


@dataclass(frozen=True)
class PolynomialLoad(LoadComponent):
    """``q_i / b**i * <z - a>**i`` on the inserted part (eq. 1), magnitude ``q_i`` in N/m."""

    power: int

    def __post_init__(self) -> None:
        if int(self.power) != self.power or self.power < 0:
            raise ValueError(f"polynomial power must be an integer >= 0, got {self.power!r}")

    @property
    def name(self) -> str:  # type: ignore[override]
        return f"q{self.power}_n_per_m"

    unit = "N/m"

    def _s_r(self, length_m: float, depth_m: NDArray, z_m: NDArray) -> tuple[NDArray, NDArray]:
        # s = <z - a>, r = s / b in [0, 1]; written as powers of r so that
        # b -> 0 never divides by zero (s is then 0 on the whole needle).
        a = length_m - depth_m
        s = np.maximum(z_m - a, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(depth_m > 0, s / np.where(depth_m > 0, depth_m, 1.0), 0.0)
        return s, r**self.power

    def response(self, quantity, length_m, depth_m, z_m):
        i = self.power
        b = depth_m
        s, ri = self._s_r(length_m, depth_m, z_m)
        d1 = b / (i + 1)  # eq. 7
        d2 = b * b / ((i + 1) * (i + 2))  # eq. 9
        if quantity == "shear":
            return d1 - s * ri / (i + 1)
        if quantity == "moment":
            return -(s * s * ri / ((i + 1) * (i + 2)) - d1 * (z_m - length_m) - d2)
        if quantity == "slope":
            return (
                s**3 * ri / ((i + 1) * (i + 2) * (i + 3))
                - d1 * z_m * z_m / 2.0
                - (d2 - d1 * length_m) * z_m
            )
        if quantity == "deflection":
            return (
                s**4 * ri / ((i + 1) * (i + 2) * (i + 3) * (i + 4))
                - d1 * z_m**3 / 6.0
                - (d2 - d1 * length_m) * z_m * z_m / 2.0
            )
        raise ValueError(f"unknown quantity {quantity!r}; expected one of {_QUANTITIES}")

    def base(self, length_m, depth_m):
        i = self.power
        b = depth_m
        d1 = b / (i + 1)
        d2 = b * b / ((i + 1) * (i + 2))
        return d1, d2 - d1 * length_m

    def tip_response(self, length_m, depth_m):
        # eq. 11 at z = L, where <z - a> = b and (<z - a> / b)**i = 1
        i = self.power
        b = depth_m
        d1 = b / (i + 1)
        d2 = b * b / ((i + 1) * (i + 2))
        L = length_m
        return (
            b**4 / ((i + 1) * (i + 2) * (i + 3) * (i + 4))
            - d1 * (L**3 / 6.0)
            - (d2 - d1 * L) * (L * L / 2.0)
        )

    def density(self, length_m, depth_m, z_m):
        s, ri = self._s_r(length_m, depth_m, z_m)
        return np.where(s > 0, ri, 0.0)


@dataclass(frozen=True)
class PointLoad(LoadComponent):
    """A lateral point load ``F <z - p>**-1`` (eq. 4), magnitude in N.

    ``where="tip"`` puts it at ``p = L`` (the tip load ``F_t``);
    ``where="centroid"`` at ``p = a + b/2``, the centroid of a uniform load on
    the inserted part (the reduced load ``F_q`` of the paper's Model 1).
    """

    where: Literal["tip", "centroid"] = "tip"

    def __post_init__(self) -> None:
        if self.where not in ("tip", "centroid"):
            raise ValueError(f"point load position must be 'tip' or 'centroid', got {self.where!r}")

    @property
    def name(self) -> str:  # type: ignore[override]
        return "tip_n" if self.where == "tip" else "centroid_n"

    unit = "N"

    def position(self, length_m: float, depth_m: NDArray) -> NDArray:
        if self.where == "tip":
            return np.full(np.shape(depth_m), float(length_m))
        return length_m - depth_m / 2.0

    def response(self, quantity, length_m, depth_m, z_m):
        return point_load_response(quantity, self.position(length_m, depth_m), z_m)

    def base(self, length_m, depth_m):
        p = self.position(length_m, depth_m)
        return np.ones_like(p), -p

    def tip_response(self, length_m, depth_m):
        p = self.position(length_m, depth_m)
        return p * p * (3.0 * length_m - p) / 6.0


@dataclass(frozen=True)
class LoadModel:
    """A superposition of load components; its magnitudes are the parameters.

    Examples
    --------
    >>> import numpy as np
    >>> from needlefuse.model import LoadModel, Needle
    >>> needle = Needle(length_m=0.19, clamp_offset_m=0.05275, flexural_rigidity_nm2=0.0207)
    >>> m3 = LoadModel.polynomial(1, tip_load=False)
    >>> m3.parameter_names
    ('q0_n_per_m', 'q1_n_per_m')
    >>> H = m3.base_map(needle, 0.1)          # eq. 13's C at b = 0.1 m
    >>> np.round(H, 5)
    array([[ 0.1    ,  0.05   ],
           [-0.014  , -0.00783]])
    """

    components: tuple[LoadComponent, ...]

    def __post_init__(self) -> None:
        comps = tuple(self.components)
        if not comps:
            raise ValueError("a load model needs at least one load component")
        object.__setattr__(self, "components", comps)

    @classmethod
    def polynomial(cls, order: int, *, tip_load: bool = False) -> LoadModel:
        """Distributed load of polynomial ``order`` (eq. 3), optionally plus the tip load."""
        if isinstance(order, bool) or int(order) != order or order < 0:
            raise ValueError(f"load order must be an integer >= 0, got {order!r}")
        comps: list[LoadComponent] = [PolynomialLoad(i) for i in range(int(order) + 1)]
        if tip_load:
            comps.append(PointLoad("tip"))
        return cls(tuple(comps))

    @property
    def n_params(self) -> int:
        return len(self.components)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.components)

    @property
    def parameter_units(self) -> tuple[str, ...]:
        return tuple(c.unit for c in self.components)

    # -- maps ---------------------------------------------------------------
    def base_map(self, needle: Needle, depth_m: ArrayLike) -> NDArray:
        """``H`` with ``[F_b, M_b] = H @ p``; shape ``depth.shape + (2, n_params)``."""
        b = np.asarray(depth_m, dtype=float)
        cols = [c.base(needle.length_m, b) for c in self.components]
        v0 = np.stack([np.broadcast_to(c[0], b.shape) for c in cols], axis=-1)
        m0 = np.stack([np.broadcast_to(c[1], b.shape) for c in cols], axis=-1)
        return np.stack([v0, m0], axis=-2)

    def field_map(
        self, quantity: Quantity, needle: Needle, depth_m: ArrayLike, z_m: ArrayLike
    ) -> NDArray:
        """Map from parameters to ``quantity`` at positions ``z_m``.

        ``depth_m`` of shape ``D`` with a scalar ``z_m`` gives ``D + (n_params,)``;
        with a grid ``(Z,)`` shared by all depths, or with per-depth positions of
        shape ``D + (Z,)``, it gives ``D + (Z, n_params)``.
        Shear in N and moment in N·m per unit parameter; slope in rad and
        deflection in m per unit parameter.
        """
        if quantity not in _QUANTITIES:
            raise ValueError(f"unknown quantity {quantity!r}; expected one of {_QUANTITIES}")
        b, z = _align(depth_m, z_m)
        out = np.stack(
            [c.response(quantity, needle.length_m, b, z) for c in self.components], axis=-1
        )
        if quantity in ("slope", "deflection"):
            out = out / needle.flexural_rigidity_nm2
        return out

    def shape_map(self, needle: Needle, depth_m: ArrayLike, z_m: ArrayLike) -> NDArray:
        """``G`` with ``u(z) = G @ p`` (eq. 11), m per unit parameter."""
        return self.field_map("deflection", needle, depth_m, z_m)

    def tip_map(self, needle: Needle, depth_m: ArrayLike) -> NDArray:
        """``g`` with ``u(L) = g @ p``; shape ``depth.shape + (n_params,)``."""
        b = np.asarray(depth_m, dtype=float)
        return np.stack([c.tip_response(needle.length_m, b) for c in self.components], axis=-1) / (
            needle.flexural_rigidity_nm2
        )

    def load_density(
        self, params: ArrayLike, needle: Needle, depth_m: ArrayLike, z_m: ArrayLike
    ) -> NDArray:
        """Distributed load density ``q_d(z)`` in N/m (point loads excluded)."""
        b, z = _align(depth_m, z_m)
        dens = np.stack([c.density(needle.length_m, b, z) for c in self.components], axis=-1)
        p = np.asarray(params, dtype=float)
        p = p.reshape(p.shape[:-1] + (1,) * (dens.ndim - p.ndim) + p.shape[-1:])
        return np.sum(dens * p, axis=-1)

    def describe(self) -> str:
        parts = []
        for c in self.components:
            if isinstance(c, PolynomialLoad):
                parts.append({0: "uniform", 1: "triangular", 2: "parabolic"}.get(
                    c.power, f"order-{c.power}"))
            elif isinstance(c, PointLoad):
                parts.append("tip load" if c.where == "tip" else "point load at centroid")
        return " + ".join(parts)


def _align(depth_m: ArrayLike, z_m: ArrayLike) -> tuple[NDArray, NDArray]:
    """Depths of shape ``D`` against positions: a scalar ``z`` gives ``D``; a
    grid ``(Z,)`` shared by all depths, or per-depth positions ``D + (Z,)``,
    give ``D + (Z,)``."""
    b = np.asarray(depth_m, dtype=float)
    z = np.asarray(z_m, dtype=float)
    if z.ndim >= 1:
        b = b[..., None]
    return b, z
