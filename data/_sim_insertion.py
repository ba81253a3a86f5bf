"""The simulated insertion: protocol, quasi-static FE loop, truth and the public entry points.

The simulator is the *truth* that the estimators are tested against, so its
physics is deliberately not the estimator's (the seed paper's polynomial load
model, :mod:`needlefuse.model`): the needle is a finite-element
Euler-Bernoulli cantilever (:mod:`._sim_beam`), the tissue is a bed of lateral
springs anchored on the path that the bevel tip cut (:mod:`._sim_tissue`), and
the tissue load is whatever the springs push back with -- its shape along the
needle is an outcome, not a polynomial.  The sensor streams are drawn by
:mod:`._sim_sensors`.  See ``docs/simulator.md``.

Frames and signs are those of ``log-format-v1``: ``z`` from the clamp tip
(``0``) to the needle tip (``L``), deflection ``u`` along ``+y``, inserted
length ``b`` and ``a = L - b`` outside the tissue; tissue depth of a needle
point is ``s = z - a``.  The wrench is what the needle exerts on the sensor,
moments about the sensor centre a distance ``c`` behind the clamp tip:
``Fy = V(0)``, ``Mx = M(0) - c V(0)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import PchipInterpolator
from scipy.signal import lfilter

from needlefuse.model import Needle, ParameterError

from ._params import check_range
from ._sim_beam import PAPER_NEEDLE_GEOMETRY, BeamFE, Foundation, eval_field, paper_needle
from ._sim_sensors import (
    SensedTruth,
    SensorModel,
    camera_arrays,
    ft_arrays,
    template_force_array,
    us_arrays,
)
from ._sim_template import DEFAULT_TEMPLATE_GAP_M, GridTemplate, solve_with_template
from ._sim_tissue import (
    TISSUES,
    TissuePreset,
    TissueRealization,
    known_tissues,
    resolve_tissue,
    tissue_seed_index,
)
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
    "DEFAULT_ROLL_OFFSET_RAD",
    "ROTATION_BENCHMARK_FLIPS_M",
    "SIMULATOR_VERSION",
    "InsertionProtocol",
    "RollSchedule",
    "SimulationTruth",
    "simulate_benchmark",
    "simulate_log",
    "simulate_rotation_benchmark",
    "simulate_template_benchmark",
    "simulate_trial",
]

#: Bumped whenever the simulated physics or sensors change, so that cached
#: benchmark logs are never reused across versions.
SIMULATOR_VERSION = "3"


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

    def __post_init__(self) -> None:
        # the reach (final depth <= needle length) is checked by simulate_trial,
        # which knows the needle and the tissue's pre-insertion
        check_range("final_depth_m", self.final_depth_m, 0.0, low_open=True, unit="m")
        check_range("speed_m_per_s", self.speed_m_per_s, 0.0, low_open=True, unit="m/s")
        check_range("rest_before_s", self.rest_before_s, 0.0, unit="s")
        check_range("rest_after_s", self.rest_after_s, 0.0, unit="s")
        if self.pre_insertion_m is not None:
            check_range("pre_insertion_m", self.pre_insertion_m, 0.0, low_open=True, unit="m")
        check_range("depth_step_m", self.depth_step_m, 0.0, low_open=True, unit="m")
        check_range("element_length_m", self.element_length_m, 0.0, low_open=True, unit="m")


#: 3D mode's default roll offset: the bevel is never mounted exactly in the
#: y plane; 4 degrees puts a few tenths of a millimetre of a ~5 mm deflection
#: out of the plane (docs/simulator.md).
DEFAULT_ROLL_OFFSET_RAD = math.radians(4.0)
#: Flip depths of the small rotation benchmark (``simulate --flip-at 70 --flip-at 105``).
ROTATION_BENCHMARK_FLIPS_M: tuple[float, ...] = (0.070, 0.105)


@dataclass(frozen=True)
class RollSchedule:
    """The needle's roll about its axis during an insertion (3D mode).

    The roll ``theta`` turns the bevel, and with it the F/T sensor on the
    rotation stage, about ``z``; at ``theta = 0`` the bevel cuts towards
    ``+y`` of the world frame, at ``theta`` towards ``(-sin theta, cos theta)``
    in ``(x, y)`` (``R(theta)`` of log-format-v1, "Format 1.1").

    Parameters
    ----------
    offset_rad : float
        Roll before the first flip (the bevel's misalignment, or a deliberate
        offset).  Default :data:`DEFAULT_ROLL_OFFSET_RAD` (4 degrees).
    flips_m : tuple of float
        Inserted lengths ``b`` at the *middle* of each 180-degree flip,
        increasing.  Each flip turns by ``+pi``.
    flip_duration_s : float
        How long a flip takes.  The needle keeps advancing during it, so a flip
        spans ``flip_duration_s * speed`` of depth (1.5 mm at 0.3 s and
        5 mm/s); the roll follows a cosine ramp (zero rate at both ends).

    Examples
    --------
    >>> r = RollSchedule(offset_rad=0.0, flips_m=(0.07,), flip_duration_s=0.2)
    >>> [round(float(v), 6) for v in r.roll_rad([0.05, 0.07, 0.09], speed_m_per_s=0.005)]
    [0.0, 1.570796, 3.141593]
    """

    offset_rad: float = DEFAULT_ROLL_OFFSET_RAD
    flips_m: tuple[float, ...] = ()
    flip_duration_s: float = 0.3

    def __post_init__(self) -> None:
        check_range("offset_rad", self.offset_rad, unit="rad")
        if not math.isfinite(float(self.offset_rad)):
            raise ParameterError(f"offset_rad must be finite, got {self.offset_rad!r}")
        check_range("flip_duration_s", self.flip_duration_s, 0.0, low_open=True, unit="s")
        try:
            flips = tuple(float(f) for f in self.flips_m)
        except (TypeError, ValueError):
            raise ParameterError(f"flips_m must be a sequence of depths in m, got {self.flips_m!r}") from None
        for f in flips:
            check_range("flips_m", f, 0.0, low_open=True, unit="m")
        if any(b <= a for a, b in zip(flips, flips[1:])):
            raise ParameterError(f"flips_m must be strictly increasing, got {list(flips)!r}")
        object.__setattr__(self, "flips_m", flips)

    def flip_width_m(self, speed_m_per_s: float) -> float:
        """Depth travelled during one flip."""
        return self.flip_duration_s * speed_m_per_s

    def roll_rad(self, depth_m: ArrayLike, *, speed_m_per_s: float) -> NDArray:
        """Roll ``theta`` at inserted length ``depth_m`` (the roll only changes while advancing)."""
        b = np.asarray(depth_m, float)
        w = self.flip_width_m(speed_m_per_s)
        theta = np.full(b.shape, float(self.offset_rad))
        for f in self.flips_m:
            x = np.clip((b - f) / w + 0.5, 0.0, 1.0)
            theta = theta + math.pi * 0.5 * (1.0 - np.cos(math.pi * x))
        return theta

    def check_protocol(self, pre_m: float, final_m: float, speed_m_per_s: float) -> None:
        """Every flip must happen while the logged insertion advances, one after the other."""
        w = self.flip_width_m(speed_m_per_s)
        for f in self.flips_m:
            if not (pre_m + w / 2 <= f <= final_m - w / 2):
                raise ParameterError(
                    f"flips_m: a flip at {f * 1e3:g} mm must lie within "
                    f"[{(pre_m + w / 2) * 1e3:g}, {(final_m - w / 2) * 1e3:g}] mm (the logged "
                    f"insertion from {pre_m * 1e3:g} to {final_m * 1e3:g} mm, less half a flip "
                    f"of {w * 1e3:g} mm)"
                )
        for a, b in zip(self.flips_m, self.flips_m[1:]):
            if b - a < w:
                raise ParameterError(
                    f"flips_m: flips at {a * 1e3:g} and {b * 1e3:g} mm overlap (a flip spans "
                    f"{w * 1e3:g} mm of depth)"
                )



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

    In 3D mode (a :class:`RollSchedule`) every one of these means the world
    frame's y plane, except ``wrench``, which is in the sensor frame as
    logged (``wrench_world`` is the world frame's); the x plane adds
    ``roll_rad`` (per F/T sample), ``tip_deflection_x_m``,
    ``base_force_x_n``, ``base_moment_x_nm`` (``V(0)``, ``M(0)`` of plane x),
    ``grid_roll_rad``, ``grid_dofs_x``, ``grid_base_force_x_n``,
    ``grid_base_moment_x_nm``, ``grid_bevel_force_x_n`` (the bevel force's
    world components are ``grid_bevel_force_x_n``, ``grid_bevel_force_n``),
    ``path_x_m`` and ``final_deflection_x_m``.  In planar mode they are ``None``.

    With a grid template (:class:`GridTemplate`): ``template_gap_m``,
    ``template_force_n`` (per F/T sample, ``(N, 2)``: ``[Fx, Fy]`` in the
    world frame, the force the template exerts on the needle, noise-free),
    ``grid_template_z_m`` (``z_g`` on the depth grid; it acts while ``> 0``)
    and ``grid_template_force_n`` (``(D, 2)``); otherwise ``None``.  The
    base loads (``base_force_n``, ...) include the template's reaction.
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
    roll_rad: NDArray | None = None
    wrench_world: NDArray | None = None
    tip_deflection_x_m: NDArray | None = None
    base_force_x_n: NDArray | None = None
    base_moment_x_nm: NDArray | None = None
    grid_roll_rad: NDArray | None = None
    grid_dofs_x: NDArray | None = None
    grid_base_force_x_n: NDArray | None = None
    grid_base_moment_x_nm: NDArray | None = None
    grid_bevel_force_x_n: NDArray | None = None
    path_x_m: NDArray | None = None
    final_deflection_x_m: NDArray | None = None
    template_gap_m: float | None = None
    template_force_n: NDArray | None = None
    grid_template_z_m: NDArray | None = None
    grid_template_force_n: NDArray | None = None

    @property
    def three_d(self) -> bool:
        """Whether this is a 3D (rolled) simulation with an x plane."""
        return self.grid_dofs_x is not None

    def path(self, s_m: ArrayLike) -> NDArray:
        """Spring anchor ``y_path(s)`` at tissue depth ``s``."""
        return np.interp(np.asarray(s_m, float), self.path_depth_m, self.path_m)

    def path_x(self, s_m: ArrayLike) -> NDArray:
        """3D mode: spring anchor ``x_path(s)``."""
        px = self._need_3d("path_x", self.path_x_m)
        return np.interp(np.asarray(s_m, float), self.path_depth_m, px)

    def deflection(self, depth_m: ArrayLike, z_m: ArrayLike) -> NDArray:
        """True ``u(z)`` at inserted length ``depth_m`` (broadcast together;
        linear in depth between FE solves, Hermite in ``z``)."""
        return self._field(self.grid_dofs, depth_m, z_m)

    def deflection_x(self, depth_m: ArrayLike, z_m: ArrayLike) -> NDArray:
        """3D mode: the true x deflection, like :meth:`deflection`."""
        return self._field(self._need_3d("deflection_x", self.grid_dofs_x), depth_m, z_m)

    @staticmethod
    def _need_3d(what: str, value: NDArray | None) -> NDArray:
        if value is None:
            raise ParameterError(f"{what}: a planar simulation has no x plane (give a RollSchedule)")
        return value

    def _field(self, dofs: NDArray, depth_m: ArrayLike, z_m: ArrayLike) -> NDArray:
        b, z = np.broadcast_arrays(np.asarray(depth_m, float), np.asarray(z_m, float))
        g = self.grid_depth_m
        i = np.clip(np.searchsorted(g, b, side="right") - 1, 0, g.size - 2)
        w = np.clip((b - g[i]) / (g[i + 1] - g[i]), 0.0, 1.0)
        u0 = eval_field(self.nodes_m, dofs[i], z, slope=False)
        u1 = eval_field(self.nodes_m, dofs[i + 1], z, slope=False)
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
    template_force: NDArray | None = None  # the template's force on the needle (this plane)


def _insert(
    fe: BeamFE,
    tissue: TissueRealization,
    final_depth: float,
    step: float,
    template: GridTemplate | None = None,
) -> _Insertion:
    """Quasi-static insertion from ``b = 0`` to ``final_depth``.

    At each depth step the needle advances by ``db``; the tip cuts the new
    stretch of path along its tangent (slope extrapolated to the middle of the
    step, second order) turned by the bevel cut angle; springs on the whole
    inserted length are anchored on the cut path; the bevel force acts at the
    tip; the static FE problem is solved (with the grid template at
    ``z_g = L - b - gap`` if one is given, :func:`._sim_template.solve_with_template`).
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
    closing = tissue.preset.closure_length_m > 0
    tf = None if template is None else np.zeros(n_steps + 1)
    for k in range(1, n_steps + 1):
        b = depths[k]
        ps[k] = b
        slope = th + 0.5 * (th - th_prev) if k > 1 else th
        py[k] = py[k - 1] + (b - depths[k - 1]) * (slope + phi)
        s_knots, y_knots = ps[: k + 1], py[: k + 1]
        fnd = Foundation(L - b, tissue.support(b) if closing else kfun,
                         lambda s, sk=s_knots, yk=y_knots: np.interp(s, sk, yk))
        ke, ff = fe.foundation_terms(fnd)
        if template is None:
            sol = fe.solve_assembled(ke, ff, float(bevel[k]))
            dofs[k] = sol.dofs
            vb[k], mb[k] = sol.base_force_n, sol.base_moment_nm
            th_prev, th = th, sol.tip_slope_rad
            continue
        st = solve_with_template(fe, ke, ff[..., None], [float(bevel[k])],
                                 float(template.position_m(L, b)), template)
        dofs[k] = st.dofs[..., 0]
        vb[k], mb[k] = st.base_force_n[0], st.base_moment_nm[0]
        tf[k] = st.template_force_n[0]
        th_prev, th = th, float(st.dofs[-1, 1, 0])
    return _Insertion(depths, dofs, vb, mb, bevel, ps, py, tf)


@dataclass(frozen=True, eq=False)
class _Insertion3D:
    """Both planes of a rolled insertion; ``x``/``y`` are :class:`_Insertion` of
    each world plane (``bevel`` the bevel force's world component)."""

    x: _Insertion
    y: _Insertion
    roll: NDArray


def _bevel_direction(theta: ArrayLike) -> NDArray:
    """World ``(x, y)`` direction the bevel cuts towards at roll ``theta``:
    ``R(theta) [0, 1]`` (log-format-v1, "Format 1.1")."""
    th = np.asarray(theta, float)
    return np.stack([-np.sin(th), np.cos(th)], axis=-1)


#: Depth steps are this many times finer during a flip (the bevel turns by up
#: to ~45 degrees per regular 0.25 mm step otherwise).
_FLIP_REFINEMENT = 8


def _depth_grid(final_depth: float, step: float, fine: tuple[tuple[float, float], ...] = ()) -> NDArray:
    """The FE depth grid: uniform ``step`` (exactly :func:`_insert`'s), plus
    ``step / _FLIP_REFINEMENT`` within each ``(lo, hi)`` of ``fine``."""
    n_steps = max(1, int(math.ceil(final_depth / step - 1e-9)))
    depths = np.linspace(0.0, final_depth, n_steps + 1)
    if not fine:
        return depths
    h = step / _FLIP_REFINEMENT
    # fine points on one lattice (multiples of h), so overlapping windows coincide
    extra = np.unique(np.concatenate(
        [h * np.arange(math.ceil(lo / h), math.floor(hi / h) + 1) for lo, hi in fine]))
    extra = extra[(extra > 0.0) & (extra < final_depth)]
    # drop those on (or within 1 % of a fine step of) a regular grid point
    du = depths[1] - depths[0]
    off = np.abs(extra - np.round(extra / du) * du)
    return np.union1d(depths, extra[off > 0.01 * h])


def _insert_planes(
    fe: BeamFE,
    tissue: TissueRealization,
    depths: NDArray,
    roll_at: Callable[[NDArray], NDArray],
    template: GridTemplate | None = None,
) -> _Insertion3D:
    """:func:`_insert` in both lateral planes with the bevel rolled by ``roll_at(b)``,
    on the depth grid ``depths`` (from 0, increasing; see :func:`_depth_grid`).

    The round tube and isotropic springs decouple the planes (one system
    matrix, two load vectors); they couple only through the bevel, whose
    force acts at the tip towards its current orientation and whose cut
    direction turns with it: the next stretch of path is cut along the tip's
    (extrapolated) slope in each plane plus ``phi`` times the bevel direction
    at the middle of the step.  The grid template (if any) is a round hole:
    its clearance couples the planes (radially).
    """
    n_steps = depths.size - 1
    L = fe.needle.length_m
    n_nodes = fe.nodes_m.size
    dofs = np.zeros((2, n_steps + 1, n_nodes, 2))
    vb = np.zeros((2, n_steps + 1))
    mb = np.zeros((2, n_steps + 1))
    roll = np.asarray(roll_at(depths), float)
    mid = np.concatenate([[roll[0]], np.asarray(roll_at(0.5 * (depths[1:] + depths[:-1])), float)])
    bevel = tissue.bevel_force_n(depths)[:, None] * _bevel_direction(roll)  # (D, 2) world
    cut = tissue.bevel_cut_angle_rad * _bevel_direction(mid)
    ps = depths.copy()
    pxy = np.zeros((n_steps + 1, 2))
    th, th_prev = np.zeros(2), np.zeros(2)
    kfun = tissue.stiffness_n_per_m2
    closing = tissue.preset.closure_length_m > 0
    tf = None if template is None else np.zeros((2, n_steps + 1))
    for k in range(1, n_steps + 1):
        b = depths[k]
        # slope extrapolated to the middle of this step (steps may differ in length)
        r = (b - depths[k - 1]) / (depths[k - 1] - depths[k - 2]) if k > 1 else 0.0
        slope = th + 0.5 * r * (th - th_prev)
        pxy[k] = pxy[k - 1] + (b - depths[k - 1]) * (slope + cut[k])
        s_knots, p_knots = ps[: k + 1], pxy[: k + 1]

        def anchor(s, sk=s_knots, pk=p_knots):
            return np.stack([np.interp(s, sk, pk[:, 0]), np.interp(s, sk, pk[:, 1])], axis=-1)

        ke, ff = fe.foundation_terms(Foundation(L - b, tissue.support(b) if closing else kfun, anchor))
        if template is not None:
            if ff.ndim == 2:  # nothing inserted yet: no plane axis
                ff = np.repeat(ff[..., None], 2, axis=-1)
            st = solve_with_template(fe, ke, ff, bevel[k], float(template.position_m(L, b)), template)
            for j in range(2):
                dofs[j, k] = st.dofs[..., j]
                vb[j, k], mb[j, k] = st.base_force_n[j], st.base_moment_nm[j]
                tf[:, k] = st.template_force_n
            th_prev, th = th, st.dofs[-1, 1, :].copy()
            continue
        sx, sy = fe.solve_planes(ke, ff, bevel[k])
        for j, sol in enumerate((sx, sy)):
            dofs[j, k] = sol.dofs
            vb[j, k], mb[j, k] = sol.base_force_n, sol.base_moment_nm
        th_prev, th = th, np.array([sx.tip_slope_rad, sy.tip_slope_rad])
    planes = [_Insertion(depths, dofs[j], vb[j], mb[j], bevel[:, j].copy(), ps, pxy[:, j].copy(),
                         None if tf is None else tf[j].copy())
              for j in range(2)]
    return _Insertion3D(planes[0], planes[1], roll)


def _world_to_sensor(wrench_world: NDArray, roll: NDArray) -> NDArray:
    """The sensor-frame wrench: ``[Fx, Fy]_S = R(-theta) [Fx, Fy]_W``, same for
    ``[Mx, My]``; ``Fz``, ``Mz`` are along the roll axis."""
    c, s = np.cos(roll), np.sin(roll)
    w = wrench_world.copy()
    for i in (0, 3):
        xw, yw = wrench_world[:, i], wrench_world[:, i + 1]
        w[:, i] = c * xw + s * yw
        w[:, i + 1] = -s * xw + c * yw
    return w


def _timeline(protocol: InsertionProtocol, pre: float, t: NDArray) -> tuple[NDArray, NDArray]:
    """Depth ``b(t)`` and speed fraction (1 while moving) at times ``t``."""
    t1 = protocol.rest_before_s
    t2 = t1 + (protocol.final_depth_m - pre) / protocol.speed_m_per_s
    b = np.interp(t, [0.0, t1, t2], [pre, pre, protocol.final_depth_m])
    moving = ((t >= t1) & (t < t2)).astype(float)
    return b, moving


def _check_n_trials(n_trials: int) -> None:
    try:
        ok = not isinstance(n_trials, bool) and int(n_trials) == n_trials and n_trials >= 1
    except (TypeError, ValueError, OverflowError):  # None, "3", nan, inf
        ok = False
    if not ok:
        raise ParameterError(f"n_trials must be an integer >= 1, got {n_trials!r}")


@dataclass(frozen=True, eq=False)
class _Simulated:
    """One simulated trial as plain arrays: the keyword arguments of the typed
    streams (``ft``, ``us``, ``ref``; in 3D mode with the format-1.1 fields
    ``roll_rad`` and ``deflection_x_m``), the truth and the description."""

    tissue: str
    ft: dict
    us: dict | None
    ref: dict | None
    truth: SimulationTruth
    description: str
    template_gap_m: float | None = None

    def trial(self, name: str) -> Trial:
        """The typed :class:`Trial` (3D mode needs the format-1.1 stream types)."""
        ref = None
        if self.ref is not None:
            ref = Reference(source=self.ref["source"], tip=TipReference(**self.ref["tip"]),
                            shape=ShapeReference(**self.ref["shape"]))
        return Trial(name=name, tissue=self.tissue, ft=ForceTorqueStream(**self.ft),
                     us=None if self.us is None else UltrasoundStream(**self.us),
                     reference=ref, description=self.description,
                     template_gap_m=self.template_gap_m)


def simulate_trial(
    tissue: str | TissuePreset,
    *,
    rng: np.random.Generator,
    name: str,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    needle: Needle | None = None,
    roll: RollSchedule | None = None,
    template: GridTemplate | None = None,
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
    roll : RollSchedule, optional
        3D mode: the needle rolls (offset and flips), both lateral planes are
        simulated, the F/T wrench is in the rolling sensor frame with
        ``roll_rad``, ultrasound and camera see x too (a format-1.1 trial).
        ``None`` (default): the planar simulation, unchanged.
    template : GridTemplate, optional
        The needle passes through a grid template (a format-1.1 trial with
        ``template_gap_m``, and ``ft.template_force`` if it is sensed); planar
        or 3D.  ``None`` (default): no template, unchanged.
    return_truth : bool
        Also return the :class:`SimulationTruth`.

    Returns
    -------
    Trial or (Trial, SimulationTruth)

    Raises
    ------
    ParameterError
        For an unknown tissue name, a final depth outside [pre-insertion
        depth, needle length] (the pre-insertion is the protocol's or the
        preset's), or a flip outside the logged insertion.
    """
    sim = _simulate(tissue, rng=rng, protocol=protocol, sensors=sensors, needle=needle, roll=roll,
                    template=template)
    trial = sim.trial(name)
    if return_truth:
        return trial, sim.truth
    return trial


def _simulate(
    tissue: str | TissuePreset,
    *,
    rng: np.random.Generator,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    needle: Needle | None = None,
    roll: RollSchedule | None = None,
    template: GridTemplate | None = None,
) -> _Simulated:
    """:func:`simulate_trial` up to the typed objects (see :class:`_Simulated`)."""
    preset = resolve_tissue(tissue)
    protocol = protocol or InsertionProtocol()
    sensors = sensors or SensorModel()
    needle = needle or paper_needle()
    if roll is not None and not isinstance(roll, RollSchedule):
        raise ParameterError(f"roll must be a RollSchedule or None, got {roll!r}")
    if template is not None and not isinstance(template, GridTemplate):
        raise ParameterError(f"template must be a GridTemplate or None, got {template!r}")
    L, c = needle.length_m, needle.clamp_offset_m
    pre = preset.pre_insertion_m if protocol.pre_insertion_m is None else protocol.pre_insertion_m
    # InsertionProtocol checked its own fields; the reach depends on the needle and preset
    check_range("pre_insertion_m", pre, 0.0, L, low_open=True, unit="m",
                why="up to the needle length")
    check_range("final_depth_m", protocol.final_depth_m, pre, L, unit="m",
                why="from the pre-insertion depth to the needle length")
    if roll is not None:
        roll.check_protocol(pre, protocol.final_depth_m, protocol.speed_m_per_s)
    if template is not None:
        # the template sits on the needle between the clamp and the tissue: a gap
        # as long as the needle's outside part at the start would never touch it
        check_range("template gap_m", template.gap_m, 0.0, L - pre, high_open=True, unit="m",
                    why="up to the needle's length outside the tissue at the start")
    r_tissue, r_ft, r_us, r_cam = rng.spawn(4)

    real = preset.realize(r_tissue, max_depth_m=max(L, protocol.final_depth_m) + 0.01)
    fe = BeamFE(needle, protocol.element_length_m, quadrature_step_m=protocol.depth_step_m)
    ins3 = None
    if roll is None:
        ins = _insert(fe, real, protocol.final_depth_m, protocol.depth_step_m, template)
    else:
        speed = protocol.speed_m_per_s
        w = roll.flip_width_m(speed)
        step = protocol.depth_step_m
        grid = _depth_grid(protocol.final_depth_m, step,
                           tuple((f - w / 2 - step, f + w / 2 + step) for f in roll.flips_m))
        ins3 = _insert_planes(fe, real, grid, lambda b: roll.roll_rad(b, speed_m_per_s=speed),
                              template)
        ins = ins3.y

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

    extra: dict = {}
    seen_extra: dict = {}
    if ins3 is not None and roll is not None:
        # world-frame loads of plane x; the sensor turns with the needle
        theta = roll.roll_rad(b, speed_m_per_s=protocol.speed_m_per_s)
        fx = PchipInterpolator(ins.depth, ins3.x.base_force)(b)
        m0x = PchipInterpolator(ins.depth, ins3.x.base_moment)(b)
        tipx_i = PchipInterpolator(ins.depth, ins3.x.dofs[:, -1, 0])
        world = true_w
        world[:, 0] = fx
        world[:, 4] = c * fx - m0x  # plane x: M_b = -My_W + c Fx_W
        true_w = _world_to_sensor(world, theta)
        extra = dict(
            roll_rad=theta, wrench_world=world, tip_deflection_x_m=tipx_i(b),
            base_force_x_n=fx, base_moment_x_nm=m0x, grid_roll_rad=ins3.roll,
            grid_dofs_x=ins3.x.dofs, grid_base_force_x_n=ins3.x.base_force,
            grid_base_moment_x_nm=ins3.x.base_moment, grid_bevel_force_x_n=ins3.x.bevel,
            path_x_m=ins3.x.path_y, final_deflection_x_m=ins3.x.dofs[-1, :, 0].copy(),
        )

    if template is not None:
        # the template is fixed in the world: its force is world-frame [Fx, Fy]
        assert ins.template_force is not None
        g_tf = np.zeros((ins.depth.size, 2))
        g_tf[:, 1] = ins.template_force
        if ins3 is not None:
            assert ins3.x.template_force is not None
            g_tf[:, 0] = ins3.x.template_force
        tf_t = np.stack([PchipInterpolator(ins.depth, g_tf[:, j])(b) for j in range(2)], axis=-1)
        extra.update(template_gap_m=template.gap_m, template_force_n=tf_t,
                     grid_template_z_m=template.position_m(L, ins.depth),
                     grid_template_force_n=g_tf)

    truth = SimulationTruth(
        needle=needle, tissue=real, time_s=t, depth_m=b, tip_deflection_m=tip,
        base_force_n=fy, base_moment_nm=m0, wrench=true_w, nodes_m=fe.nodes_m,
        grid_depth_m=ins.depth, grid_dofs=ins.dofs, grid_base_force_n=ins.base_force,
        grid_base_moment_nm=ins.base_moment, grid_bevel_force_n=ins.bevel,
        path_depth_m=ins.path_s, path_m=ins.path_y,
        final_depth_m=float(ins.depth[-1]), final_z_m=fe.nodes_m.copy(),
        final_deflection_m=ins.dofs[-1, :, 0].copy(), **extra,
    )
    if ins3 is not None:
        seen_extra = dict(roll_rad=truth.roll_rad, tip_x_at_depth=tipx_i,
                          deflection_x=truth.deflection_x)

    # the sensors see the truth through its interpolants, never the FE model
    seen = SensedTruth(time_s=t, depth_m=b, wrench=true_w, duration_s=duration, length_m=L,
                       tip_at_depth=tip_i, deflection=truth.deflection, **seen_extra)
    ft = ft_arrays(sensors, r_ft, seen)
    us = us_arrays(sensors, r_us, seen)
    ref = camera_arrays(sensors, r_cam, seen)
    if template is not None and template.sensed:
        # a fifth generator, spawned after the other four: they stay as without a template
        assert truth.template_force_n is not None
        ft["template_force"] = template_force_array(sensors, rng.spawn(1)[0], t,
                                                    truth.template_force_n)

    desc = (
        f"simulated insertion into {preset.name} ({preset.description}); "
        f"bevel {real.bevel_force_per_pa * 1e6:.3f} N/MPa, cut angle "
        f"{math.degrees(real.bevel_cut_angle_rad):.3f} deg; layers at "
        + (", ".join(f"{x * 1e3:.1f}" for x in real.boundaries_m) or "none")
        + " mm"
    )
    if roll is not None:
        desc += (
            f"; 3D: roll offset {math.degrees(roll.offset_rad):.2f} deg, 180-degree flips at "
            + (", ".join(f"{f * 1e3:g}" for f in roll.flips_m) or "none")
            + f" mm ({roll.flip_duration_s:g} s each, advancing)"
        )
    if template is not None:
        desc += (
            f"; grid template {template.gap_m * 1e3:g} mm in front of the entry "
            f"({'sensed' if template.sensed else 'not sensed'}; {template.stiffness_n_per_m:g} N/m, "
            f"clearance {template.clearance_m * 1e6:g} um)"
        )
    return _Simulated(tissue=preset.name, ft=ft, us=us, ref=ref, truth=truth, description=desc,
                      template_gap_m=None if template is None else template.gap_m)


def simulate_log(
    tissue: str,
    *,
    n_trials: int = 6,
    seed: int = 0,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    roll: RollSchedule | None = None,
    template: GridTemplate | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> ExperimentLog:
    """Simulate ``n_trials`` insertions (``"t1"``, ``"t2"``, ...) into one tissue.

    ``progress``, if given, is called as ``progress(done, n_trials)`` after
    every trial.  ``roll`` (a :class:`RollSchedule`) switches on 3D mode for
    every trial and makes a format-1.1 log; without it the planar simulation
    runs unchanged.  ``template`` (a :class:`GridTemplate`) puts a grid
    template in front of the tissue in every trial (a format-1.1 log).

    Deterministic for a given ``(seed, tissue)``: trial ``i`` draws from the
    ``i``-th child of ``np.random.SeedSequence([seed, tissue_index])``, with
    ``tissue_index`` the tissue's position in :data:`TISSUES` (for a preset of
    :data:`CONTRAST_TISSUES`, 100 plus its position there).

    Examples
    --------
    >>> from needlefuse.data import InsertionProtocol, simulate_log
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
    preset = resolve_tissue(tissue)
    known = known_tissues()
    if preset.name not in known or known[preset.name] is not preset:
        raise ParameterError(
            f"simulate_log takes a tissue name; known tissues: {', '.join(known)} "
            "(use simulate_trial for a custom TissuePreset)"
        )
    _check_n_trials(n_trials)
    index = tissue_seed_index(preset.name)
    children = np.random.SeedSequence([int(seed), index]).spawn(int(n_trials))
    trials = {}
    for i, child in enumerate(children):
        name = f"t{i + 1}"
        trials[name] = simulate_trial(
            preset, rng=np.random.default_rng(child), name=name,
            protocol=protocol, sensors=sensors, roll=roll, template=template,
        )
        if progress is not None:
            progress(i + 1, int(n_trials))
    if roll is None and template is None:
        return ExperimentLog(
            needle=paper_needle(), trials=trials, needle_geometry=dict(PAPER_NEEDLE_GEOMETRY)
        )
    return ExperimentLog(
        needle=paper_needle(), trials=trials, format_version="1.1",
        needle_geometry=dict(PAPER_NEEDLE_GEOMETRY),
    )


def simulate_benchmark(
    *,
    seed: int = 0,
    tissues: list[str] | tuple[str, ...] | None = None,
    n_trials: int = 6,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    roll: RollSchedule | None = None,
    template: GridTemplate | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, ExperimentLog]:
    """The paper's benchmark: ``n_trials`` insertions into each tissue.

    Returns ``{tissue name: ExperimentLog}``, each log identical to
    ``simulate_log(name, n_trials=n_trials, seed=seed, ...)``.  ``progress``,
    if given, is called as ``progress(done, total)`` after every trial.
    ``roll`` and ``template`` as in :func:`simulate_log` (3D mode, a grid
    template; format-1.1 logs); :func:`simulate_rotation_benchmark` and
    :func:`simulate_template_benchmark` are the small rotation and template
    benchmarks.
    """
    names = list(TISSUES) if tissues is None else [resolve_tissue(t).name for t in tissues]
    known = known_tissues()
    for nm in names:
        if nm not in known:
            raise ParameterError(f"unknown tissue {nm!r}; known tissues: {', '.join(known)}")
    _check_n_trials(n_trials)
    total = len(names) * int(n_trials)
    out: dict[str, ExperimentLog] = {}
    for k, nm in enumerate(names):
        step = None
        if progress is not None:
            def step(done: int, _n: int, _base: int = k * int(n_trials)) -> None:
                progress(_base + done, total)
        out[nm] = simulate_log(
            nm, n_trials=n_trials, seed=seed, protocol=protocol, sensors=sensors, roll=roll,
            template=template, progress=step,
        )
    return out


def simulate_rotation_benchmark(
    *,
    seed: int = 0,
    tissues: list[str] | tuple[str, ...] | None = None,
    n_trials: int = 6,
    flips_m: tuple[float, ...] = ROTATION_BENCHMARK_FLIPS_M,
    roll_offset_rad: float = DEFAULT_ROLL_OFFSET_RAD,
    flip_duration_s: float = 0.3,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, ExperimentLog]:
    """A 3D benchmark with needle rotation: format-1.1 logs, ``{tissue: log}``.

    :func:`simulate_benchmark` with ``roll=RollSchedule(roll_offset_rad,
    flips_m, flip_duration_s)``: by default two 180-degree flips at 70 and
    105 mm and the 4-degree bevel misalignment, in every tissue.
    """
    roll = RollSchedule(offset_rad=roll_offset_rad, flips_m=tuple(flips_m),
                        flip_duration_s=flip_duration_s)
    return simulate_benchmark(seed=seed, tissues=tissues, n_trials=n_trials, protocol=protocol,
                              sensors=sensors, roll=roll, progress=progress)


def simulate_template_benchmark(
    seed: int = 0,
    tissues: list[str] | tuple[str, ...] | None = ("gelatin-160",),
    n_trials: int = 6,
    gap_m: float = DEFAULT_TEMPLATE_GAP_M,
    sensed: bool = True,
    *,
    roll: RollSchedule | None = None,
    protocol: InsertionProtocol | None = None,
    sensors: SensorModel | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, ExperimentLog]:
    """A small benchmark with a grid template: format-1.1 logs, ``{tissue: log}``.

    :func:`simulate_benchmark` with ``template=GridTemplate(gap_m, sensed)``
    (default: gelatin 160, six trials, the template 20 mm in front of the
    tissue, sensorised).  ``sensed=False`` gives the same trials without
    ``ft/template_force`` (every other stream is identical); ``roll`` makes
    it 3D.  ``tissues=None`` means every preset.

    Examples
    --------
    >>> from needlefuse.data import InsertionProtocol, simulate_template_benchmark
    >>> logs = simulate_template_benchmark(1, n_trials=1, protocol=InsertionProtocol(final_depth_m=0.03))
    >>> t = logs["gelatin-160"].trials["t1"]
    >>> t.template_gap_m, t.ft.template_force.shape == (len(t.ft), 2)
    (0.02, True)
    """
    template = GridTemplate(gap_m=gap_m, sensed=sensed)
    return simulate_benchmark(seed=seed, tissues=tissues, n_trials=n_trials, protocol=protocol,
                              sensors=sensors, roll=roll, template=template, progress=progress)
