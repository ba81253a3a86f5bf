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
    camera_reference,
    force_torque_stream,
    ultrasound_stream,
)
from ._sim_tissue import TISSUES, TissuePreset, TissueRealization, resolve_tissue
from ._types import ExperimentLog, Trial

__all__ = [
    "SIMULATOR_VERSION",
    "InsertionProtocol",
    "SimulationTruth",
    "simulate_benchmark",
    "simulate_log",
    "simulate_trial",
]

#: Bumped whenever the simulated physics or sensors change, so that cached
#: benchmark logs are never reused across versions.
SIMULATOR_VERSION = "1"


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
        u0 = eval_field(self.nodes_m, self.grid_dofs[i], z, slope=False)
        u1 = eval_field(self.nodes_m, self.grid_dofs[i + 1], z, slope=False)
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
        ke, ff = fe.foundation_terms(fnd)
        sol = fe.solve_assembled(ke, ff, float(bevel[k]))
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


def _check_n_trials(n_trials: int) -> None:
    try:
        ok = not isinstance(n_trials, bool) and int(n_trials) == n_trials and n_trials >= 1
    except (TypeError, ValueError, OverflowError):  # None, "3", nan, inf
        ok = False
    if not ok:
        raise ParameterError(f"n_trials must be an integer >= 1, got {n_trials!r}")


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

    Raises
    ------
    ParameterError
        For an unknown tissue name, or a final depth outside [pre-insertion
        depth, needle length] (the pre-insertion is the protocol's or the
        preset's).
    """
    preset = resolve_tissue(tissue)
    protocol = protocol or InsertionProtocol()
    sensors = sensors or SensorModel()
    needle = needle or paper_needle()
    L, c = needle.length_m, needle.clamp_offset_m
    pre = preset.pre_insertion_m if protocol.pre_insertion_m is None else protocol.pre_insertion_m
    # InsertionProtocol checked its own fields; the reach depends on the needle and preset
    check_range("pre_insertion_m", pre, 0.0, L, low_open=True, unit="m",
                why="up to the needle length")
    check_range("final_depth_m", protocol.final_depth_m, pre, L, unit="m",
                why="from the pre-insertion depth to the needle length")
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

    truth = SimulationTruth(
        needle=needle, tissue=real, time_s=t, depth_m=b, tip_deflection_m=tip,
        base_force_n=fy, base_moment_nm=m0, wrench=true_w, nodes_m=fe.nodes_m,
        grid_depth_m=ins.depth, grid_dofs=ins.dofs, grid_base_force_n=ins.base_force,
        grid_base_moment_nm=ins.base_moment, grid_bevel_force_n=ins.bevel,
        path_depth_m=ins.path_s, path_m=ins.path_y,
        final_depth_m=float(ins.depth[-1]), final_z_m=fe.nodes_m.copy(),
        final_deflection_m=ins.dofs[-1, :, 0].copy(),
    )

    # the sensors see the truth through its interpolants, never the FE model
    seen = SensedTruth(time_s=t, depth_m=b, wrench=true_w, duration_s=duration, length_m=L,
                       tip_at_depth=tip_i, deflection=truth.deflection)
    ft = force_torque_stream(sensors, r_ft, seen)
    us = ultrasound_stream(sensors, r_us, seen)
    ref = camera_reference(sensors, r_cam, seen)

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
    if preset.name not in TISSUES or TISSUES[preset.name] is not preset:
        raise ParameterError(
            f"simulate_log takes a tissue name; known tissues: {', '.join(TISSUES)} "
            "(use simulate_trial for a custom TissuePreset)"
        )
    _check_n_trials(n_trials)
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
    names = list(TISSUES) if tissues is None else [resolve_tissue(t).name for t in tissues]
    for nm in names:
        if nm not in TISSUES:
            raise ParameterError(f"unknown tissue {nm!r}; known tissues: {', '.join(TISSUES)}")
    _check_n_trials(n_trials)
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
