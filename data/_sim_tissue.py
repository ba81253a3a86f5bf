"""Simulated tissue: layered presets and one trial location's realisation.

A :class:`TissuePreset` describes a sample (layers, spring and bevel
constants); :meth:`TissuePreset.realize` draws one trial location from it (layer
depths, moduli, a smooth random field, the bevel) as a
:class:`TissueRealization`, which the insertion loop queries for spring
stiffness, bevel force and axial force.  See ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlefuse.model import ParameterError

__all__ = [
    "CONTRAST_TISSUES", "TISSUES", "TissueLayer", "TissuePreset", "TissueRealization", "resolve_tissue",
]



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

    ``closure_length_m`` (0: off): the cut tissue closes onto the shaft over
    this distance behind the tip, so the springs there stiffen linearly from
    0 at the tip to ``k(s)`` (:meth:`TissueRealization.support`).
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
    closure_length_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.layers:
            raise ParameterError("layers: a tissue preset needs at least one layer")
        object.__setattr__(self, "layers", tuple(self.layers))

    def realize(self, rng: np.random.Generator, *, max_depth_m: float = 0.25) -> TissueRealization:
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

    def support(self, depth_m: float) -> Callable[[ArrayLike], NDArray]:
        """The springs' stiffness ``k(s)`` (N/m^2) at inserted length ``depth_m``.

        Without a closure length this is :meth:`stiffness_n_per_m2`; with one,
        ``k(s) min(1, (b - s) / closure_length_m)``: the freshly cut tissue
        right behind the tip has not yet closed onto the shaft.
        """
        ell = self.preset.closure_length_m
        if not ell > 0:
            return self.stiffness_n_per_m2
        b = float(depth_m)
        return lambda s: self.stiffness_n_per_m2(s) * np.clip((b - np.asarray(s, float)) / ell, 0.0, 1.0)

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
#: Calibrated toward the seed paper's findings (issue 14, docs/simulator.md
#: "Calibration, version 3"): a lateral bevel tip force of 6e-6 m^2 x E
#: (0.27-0.36 N, inside the paper's F_t < 0.5 N; the paper's Table I fits want
#: one), taken up by a stiff foundation (k = 2 E, the stiff end of the usual
#: Winkler range) through a long soft zone behind the tip (the cut closing
#: over 80 mm), so that Model 3 still wins Table III.
_CALIBRATED = dict(stiffness_ratio=2.0, bevel_force_per_pa=6.0e-6, closure_length_m=0.080)

#: Tissue presets by name (the seed paper's Tissues 1-3).
TISSUES: dict[str, TissuePreset] = {
    "gelatin-160": TissuePreset(
        name="gelatin-160",
        description=f"Tissue 1: 160 g/l {_GEL} (E ~ 45 kPa)",
        layers=(TissueLayer("gelatin 160 g/l", 45e3, modulus_variation=0.02, inhomogeneity=0.03),),
        pre_insertion_m=0.010,
        bevel_cut_angle_rad=0.02625,
        **_CALIBRATED,
    ),
    "gelatin-194": TissuePreset(
        name="gelatin-194",
        description=f"Tissue 2: 194 g/l {_GEL} (E ~ 60 kPa)",
        layers=(TissueLayer("gelatin 194 g/l", 60e3, modulus_variation=0.02, inhomogeneity=0.03),),
        pre_insertion_m=0.010,
        bevel_cut_angle_rad=0.02625,
        **_CALIBRATED,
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
        bevel_cut_angle_rad=0.03375,
        **_CALIBRATED,
    ),
}


#: A second preset family, deliberately *unlike* the paper (issue 14): worlds
#: where Model 3's assumptions (a distributed load linear in depth, no tip
#: force) fail, so that the estimators are not judged on one world only.  Not
#: part of the built-in benchmark (:data:`TISSUES`); ``simulate_log`` and
#: ``needlefuse simulate --tissue`` take their names.  docs/simulator.md
#: "Presets unlike the paper", docs/reproduction.md.
CONTRAST_TISSUES: dict[str, TissuePreset] = {
    "stiff-phantom": TissuePreset(
        name="stiff-phantom",
        description=(
            "stiff homogeneous phantom (E ~ 120 kPa, e.g. PVC plastisol) with a real "
            "lateral bevel tip force (~0.5 N) and no closure behind the tip"
        ),
        layers=(TissueLayer("stiff phantom", 120e3, modulus_variation=0.05, inhomogeneity=0.05),),
        pre_insertion_m=0.010,
        stiffness_ratio=0.3,
        bevel_force_per_pa=4.0e-6,
        bevel_cut_angle_rad=0.010,
        closure_length_m=0.0,
    ),
    "layered-phantom": TissuePreset(
        name="layered-phantom",
        description=(
            "layered phantom: soft 20 kPa / stiff 150 kPa / soft 30 kPa / stiff 120 kPa "
            "slabs (the load is far from linear in depth), bevel tip force ~0.1-0.6 N"
        ),
        layers=(
            TissueLayer("soft gel", 20e3, 0.030, 0.10, 0.05, 0.05),
            TissueLayer("stiff gel", 150e3, 0.025, 0.10, 0.05, 0.05),
            TissueLayer("soft gel", 30e3, 0.035, 0.10, 0.05, 0.05),
            TissueLayer("stiff gel", 120e3, math.inf, 0.0, 0.05, 0.05),
        ),
        pre_insertion_m=0.010,
        stiffness_ratio=0.3,
        bevel_force_per_pa=4.0e-6,
        bevel_cut_angle_rad=0.020,
        closure_length_m=0.0,
    ),
}

#: Offset of the contrast family's index in ``SeedSequence([seed, index])``, so
#: that its draws never coincide with the benchmark tissues'.
CONTRAST_SEED_OFFSET = 100


def tissue_seed_index(name: str) -> int:
    """The index ``simulate_log`` mixes into its seed for the preset ``name``.

    Position in :data:`TISSUES`, or :data:`CONTRAST_SEED_OFFSET` plus the
    position in :data:`CONTRAST_TISSUES`.
    """
    if name in TISSUES:
        return list(TISSUES).index(name)
    return CONTRAST_SEED_OFFSET + list(CONTRAST_TISSUES).index(name)


def known_tissues() -> dict[str, TissuePreset]:
    """Every named preset: :data:`TISSUES`, then :data:`CONTRAST_TISSUES`."""
    return {**TISSUES, **CONTRAST_TISSUES}


def resolve_tissue(tissue: str | TissuePreset) -> TissuePreset:
    """The preset named ``tissue`` in :data:`TISSUES` or :data:`CONTRAST_TISSUES`,
    or ``tissue`` itself if a preset.

    Raises
    ------
    ParameterError
        For an unknown name; the message lists the known ones.
    """
    if isinstance(tissue, TissuePreset):
        return tissue
    known = known_tissues()
    try:
        return known[tissue]
    except (KeyError, TypeError):
        raise ParameterError(
            f"unknown tissue {tissue!r}; known tissues: {', '.join(known)}"
        ) from None
