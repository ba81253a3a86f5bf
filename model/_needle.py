"""The needle: an Euler-Bernoulli cantilever clamped at ``z = 0``."""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["Needle"]


def _check_positive(name: str, value: float, *, allow_zero: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")
    return v


@dataclass(frozen=True)
class Needle:
    """A needle modelled as a cantilever of constant flexural rigidity.

    Parameters
    ----------
    length_m : float
        Free length ``L`` from the clamp tip (``z = 0``) to the needle tip, m.
    clamp_offset_m : float
        Distance ``c`` from the force/torque sensor centre to the clamp tip, m.
    flexural_rigidity_nm2 : float
        ``E I`` in N·m².

    Examples
    --------
    >>> n = Needle.tube(length_m=0.19, outer_diameter_m=1.27e-3,
    ...                 inner_diameter_m=0.838e-3, youngs_modulus_pa=200e9,
    ...                 clamp_offset_m=0.05275)
    >>> round(n.flexural_rigidity_nm2, 4)
    0.0207
    """

    length_m: float
    clamp_offset_m: float
    flexural_rigidity_nm2: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "length_m", _check_positive("length_m", self.length_m))
        object.__setattr__(
            self,
            "clamp_offset_m",
            _check_positive("clamp_offset_m", self.clamp_offset_m, allow_zero=True),
        )
        object.__setattr__(
            self,
            "flexural_rigidity_nm2",
            _check_positive("flexural_rigidity_nm2", self.flexural_rigidity_nm2),
        )

    @staticmethod
    def tube_rigidity(
        outer_diameter_m: float, inner_diameter_m: float, youngs_modulus_pa: float
    ) -> float:
        """``E I`` of a round tube (``inner_diameter_m = 0`` for a solid rod), N·m²."""
        od = _check_positive("outer_diameter_m", outer_diameter_m)
        idm = _check_positive("inner_diameter_m", inner_diameter_m, allow_zero=True)
        e = _check_positive("youngs_modulus_pa", youngs_modulus_pa)
        if idm >= od:
            raise ValueError(
                f"inner_diameter_m ({idm!r}) must be smaller than outer_diameter_m ({od!r})"
            )
        return e * math.pi * (od**4 - idm**4) / 64.0

    @classmethod
    def tube(
        cls,
        length_m: float,
        outer_diameter_m: float,
        inner_diameter_m: float,
        youngs_modulus_pa: float,
        clamp_offset_m: float = 0.0,
    ) -> Needle:
        """A hollow round needle of the given geometry and Young's modulus."""
        return cls(
            length_m=length_m,
            clamp_offset_m=clamp_offset_m,
            flexural_rigidity_nm2=cls.tube_rigidity(
                outer_diameter_m, inner_diameter_m, youngs_modulus_pa
            ),
        )
