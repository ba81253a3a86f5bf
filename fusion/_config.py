"""Tuning of the load-state Kalman filter, with the reasons for each default."""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from needlefuse.model import MIN_DEPTH_M, ParameterError

if TYPE_CHECKING:
    from ._layout import Layout

__all__ = ["FilterConfig", "VARIANT_CONFIGS", "FT_GATE_CHI2", "MAX_GATE_RUN_S"]

#: Default F/T innovation gate (NIS, chi-square 1 dof): a 10-sigma innovation.
FT_GATE_CHI2 = 100.0

#: Upper bound of ``ft_gate_max_run_s``.  The gate's look-back must stay
#: inside the samples an online buffer keeps before any replayed step
#: (0.5 s margin, ``fusion/_online.py``), so that online and batch decide alike.
MAX_GATE_RUN_S = 0.25


@dataclass(frozen=True)
class FilterConfig:
    """Everything that defines the filter; all values SI.

    The defaults come from sensor specifications and the mechanics, then were
    checked on the project's own simulator (never on test logs): see
    ``docs/fusion.md``.

    Parameters
    ----------
    order : int
        Polynomial order of the distributed load in the state (eq. 3).
    tip_load : bool
        Whether the tip load ``F_t`` is a state.  Force/torque pins two
        directions of the load state; ultrasound detections the rest.
    bias_states : bool
        Random-walk sensor biases of Fy (N) and Mx (N·m): the sensor is tared
        before insertion but drifts.
    use_ultrasound : bool
        Fuse detections (``kf-us``) or not (``kf``).
    prior_sigma_q_n_per_m, prior_sigma_tip_n : float
        Prior 1-sigma of the distributed-load magnitudes and the tip load.
        Loads start at zero with the needle outside tissue; these bound what
        an 18G needle sees (paper Fig. 3: |q| < 25 N/m, F_t < 0.5 N).
    rw_q_n_per_m_per_sqrt_m, rw_tip_n_per_sqrt_m : float
        Random-walk intensity of the loads per metre of insertion: the
        variance added is ``rw**2 * |db|``.  The loads build up from zero to
        their final size over ~0.13 m, i.e. ``rw ~ size / sqrt(0.13 m)``:
        60 N/m/sqrt(m) for |q| ~ 25 N/m; 0.7 N/sqrt(m) for the tip load, whose
        paper bound F_t < 0.5 N is read as 2 sigma (0.25 N at 0.13 m).
    rw_time_fraction : float
        Extra random walk per second of time, as a fraction of the per-metre
        intensity, so that loads can relax while the needle rests.
    prior_sigma_bias_fy_n, prior_sigma_bias_mx_nm : float
        1-sigma of the bias right after taring: the error of a tare averaged
        over a few hundred samples at rest (JR3 noise 0.007 N / 0.4 mN·m over
        256 samples: 0.4 mN / 25 µN·m), doubled for what changes between the
        tare and the start; not the sensor's full offset.
    rw_bias_fy_n_per_sqrt_s, rw_bias_mx_nm_per_sqrt_s : float
        Bias drift: a drift of ~0.01 N / 0.5 mN·m over a 26 s insertion.
    ft_sigma_fy_n, ft_sigma_mx_nm : float
        F/T white-noise 1-sigma used until ``noise_window`` samples have been
        seen; then the noise is measured from those samples (robust spread of
        detrended first differences) so that the filter uses the sensor's
        real noise, not a guess.
    noise_window : int
        Samples used to measure the F/T noise (0: keep the defaults).
    ft_noise_inflation : float
        Multiplies the measured F/T variance: 1 kHz samples are not truly
        independent given the simplified load model, so each sample is
        trusted a bit less than white noise would allow.
    us_sigma_m : float
        Detection 1-sigma when the log has no ``sigma_m`` (US pixel 0.064 mm,
        tracking jitter a few pixels).
    us_model_sigma_m : float
        Added in quadrature to every detection: the load model's own shape
        error near the tip.
    gate_chi2 : float
        Innovation gate: a detection with normalised innovation squared above
        this is rejected (10.83 = chi-square 1 dof at 99.9 %).  0 disables.
    ft_gate_chi2 : float
        Force/torque innovation gate: a sample whose normalised innovation
        squared (NIS) on Fy or on Mx, against the prediction, exceeds this is
        not used (the prediction still happens) and is counted as rejected.
        A sensor glitch (EMI, a saturated sample) must not poison the state
        and, through it, the detection gate.  100 is a 10-sigma innovation:
        Gaussian noise exceeds it once in ~6e22 samples, and the largest NIS
        on the project's clean simulated and committed logs is ~22
        (docs/fusion.md); a 10 mN spike on a 7 mN-noise sensor is already
        beyond it.  0 disables.
    ft_gate_max_run_s : float
        A glitch is short: when every sample of this long a window was beyond
        the gate, the change is taken as real (a puncture, a model error) and
        the gate opens (samples used) until one passes it again, so that the
        gate can never lock the filter out.  At most ``MAX_GATE_RUN_S``.
    ft_max_fy_n, ft_max_mx_nm : float
        Physical plausibility bound on |Fy| (N) and |Mx| (N·m): a sample
        beyond either is never used, even through an open gate (a saturated
        or corrupt reading, e.g. 1.7e308).  50 N and 10 N·m are ~30x the
        lateral load that already bends an 18G needle's tip by its own
        length (1.7 N as a cantilever, ~0.4 N·m about the sensor) and above
        the lateral range of the small 6-axis sensors used for insertion.
    history_s : float
        How late a detection may arrive and still be replayed.
    us_future_horizon_s : float
        How far after the newest force/torque sample a detection may be
        stamped (s).  A detection further ahead is a wrong clock (an epoch
        time by mistake): ``OnlineEstimator.add_us`` raises ``DataError``,
        ``filter_insertion`` ignores it.  Detections are at most a frame
        ahead of the F/T stream in practice (milliseconds).
    min_depth_m : float
        Below this depth force/torque samples do not update the loads (the
        base map is near singular); the state holds its prior.
    rw_tip_n_per_sqrt_rad : float
        Two planes only: extra random walk of the tip load per radian the
        needle rolls (variance ``rw**2 * |dtheta|``): the process noise that
        grows with the roll rate.  The needle-frame tip load turns with the
        bevel exactly; what a flip changes besides its direction (the cut's
        size in the newly faced tissue, and how much of it the tissue behind
        the tip takes up) is this.  A 180° flip adds ``0.45 * sqrt(pi) = 0.80 N``
        1-sigma: after a flip the tip load is re-learnt (0.3 still diverged on
        some version 3 trials; 0.6 doubled the error right after a flip where
        the tip load really stays the same, tests/fusion/test_3d.py).  With simulator
        version 2 (no lateral tip force) 0.03 was enough (0.053 N per flip);
        version 3's 0.27-0.36 N bevel force, taken up by the tissue behind the
        tip, made that filter diverge after the second flip (3D error
        1.2-1.4 mm against Model 3's 1.0-1.2, docs/fusion.md).
    rw_q_n_per_m_per_sqrt_rad : float
        Two planes only: the same for the distributed load (N/m per
        sqrt(rad)).  A flip reverses the bevel's load, and with it the tissue's
        reaction behind the tip, within the millimetre or two the flip takes:
        faster than the walk per metre can follow.  ``10 * sqrt(pi) = 18 N/m``
        per flip, about the prior's 20 N/m.
    tip_in_needle_frame : bool
        Two planes only: the tip load is the bevel's cutting load, fixed to the
        needle, and turns with the roll (``True``); ``False`` keeps it a
        world-frame load of each plane that must relearn its direction after a
        flip (with ``rw_tip_n_per_sqrt_rad``), kept for comparison.
    sigma_includes_tip_load, sigma_includes_bias : bool
        For a filter without the tip load or the bias states (``kf``): the
        reported sigma is that of its actual error in a world that has them
        (with this config's priors and random walks for them), not the
        filter's own covariance, which knows nothing of what it leaves out
        (``fusion/_errormodel.py``, docs/fusion.md).  The estimate itself is
        unchanged.  Only without ultrasound (a filter that fuses detections
        should carry the states instead).
    prior_sigma_template_nm : float
        Grid template (format 1.1, ``template_gap_m``): prior 1-sigma of the
        template state per plane, ``m = R z_g``: the moment of the template's
        lateral reaction ``R`` about the clamp tip (N·m).  ``m``, not ``R``:
        as the hole nears the clamp ``R`` grows like ``1 / z_g`` (a pin
        support near a fixed end, ``R z_g -> 3 M(0) / 2``) while ``m`` stays
        finite, so a random walk of ``m`` follows it (``R = m / z_g``) where
        one of ``R`` cannot (docs/fusion.md).  0.05 N·m: 0.5 N at
        ``z_g = 0.1 m``; 20 mm-gap insertions need up to ~0.3 N.
    rw_template_nm_per_sqrt_m : float
        Random walk of ``m`` per metre of insertion (variance
        ``rw**2 * |db|``; per second with ``rw_time_fraction`` as the loads).
        0.1 N·m/sqrt(m): 1 N/sqrt(m) of ``R`` at ``z_g = 0.1 m``, letting ``R``
        change by ~0.2 N over 40 mm, the scale of the tip load's 0.7.
    template_force_sigma_n : float
        1-sigma of a sensorised template's force reading (N) per sample and
        plane, white: a small strain-gauge load cell, like the base sensor's
        lateral force channels (``ft_sigma_fy_n`` is 0.01 N for the bigger
        range of the base sensor; 0.005 N for a cell of a few newtons).
        Not measured from the data (the template reading is one channel per
        plane with its own slow drift): set it from the cell's datasheet.
    template_hole_sigma_m : float
        Without a sensed force: 1-sigma of the hole constraint ``u(z_g) = 0``
        (m), the radial play of the needle in its hole.  A brachytherapy grid
        hole is 1.3-1.5 mm across for an 18G (1.27 mm) needle: up to ~0.1 mm
        of play each side.
    template_hole_interval_s : float
        The hole constraint carries the information of one reading per this
        interval (its noise variance per F/T sample is scaled by
        ``interval / dt``): the needle's position in the hole is a slowly
        varying offset, not white noise at the F/T rate, so a constraint
        repeated at 1 kHz must not count as a thousand independent ones.
    sigma_from_innovations : bool
        With detections: the reported sigma is the filter's own times
        ``sqrt(a)``, a variance scale measured from the detections'
        innovations (``fusion/_sigmascale.py``, docs/fusion.md "Honest
        uncertainty").  The gain depends only on the ratios of prior, process
        and measurement noise, so the estimate is untouched; their common
        size is what the world decides (how much loads and biases really
        wander compared with the random walks assumed): on the project's
        simulator the filter's own sigma covered 0.76-0.81 of the samples
        where the world matched it and 0.61 with 3x the drift.
    sigma_scale_pseudo_detections : float
        Weight of the prior ``a = 1`` (and of the stated detection noise),
        in detections: a few, so that the first second of detections already
        counts and one odd detection cannot swing the scale.
    """

    order: int = 1
    tip_load: bool = True
    bias_states: bool = True
    use_ultrasound: bool = True
    prior_sigma_q_n_per_m: float = 20.0
    prior_sigma_tip_n: float = 0.3
    rw_q_n_per_m_per_sqrt_m: float = 60.0
    rw_tip_n_per_sqrt_m: float = 0.7
    rw_time_fraction: float = 0.002
    prior_sigma_bias_fy_n: float = 0.001
    prior_sigma_bias_mx_nm: float = 0.00005
    rw_bias_fy_n_per_sqrt_s: float = 0.002
    rw_bias_mx_nm_per_sqrt_s: float = 0.0001
    ft_sigma_fy_n: float = 0.01
    ft_sigma_mx_nm: float = 0.0005
    noise_window: int = 256
    ft_noise_inflation: float = 1.0
    us_sigma_m: float = 0.2e-3
    us_model_sigma_m: float = 0.05e-3
    gate_chi2: float = 10.83
    ft_gate_chi2: float = FT_GATE_CHI2
    ft_gate_max_run_s: float = 0.05
    ft_max_fy_n: float = 50.0
    ft_max_mx_nm: float = 10.0
    history_s: float = 2.0
    us_future_horizon_s: float = 1.0
    min_depth_m: float = MIN_DEPTH_M
    sigma_includes_tip_load: bool = False
    sigma_includes_bias: bool = False
    rw_tip_n_per_sqrt_rad: float = 0.45
    rw_q_n_per_m_per_sqrt_rad: float = 10.0
    tip_in_needle_frame: bool = True
    prior_sigma_template_nm: float = 0.05
    rw_template_nm_per_sqrt_m: float = 0.1
    template_force_sigma_n: float = 0.005
    template_hole_sigma_m: float = 0.1e-3
    template_hole_interval_s: float = 0.1
    sigma_from_innovations: bool = True
    sigma_scale_pseudo_detections: float = 4.0

    def __post_init__(self) -> None:
        if isinstance(self.order, bool) or int(self.order) != self.order or self.order < 0:
            raise ValueError(f"order must be an integer >= 0, got {self.order!r}")
        if self.use_ultrasound and self.has_error_model:
            raise ParameterError(
                "sigma_includes_tip_load / sigma_includes_bias need use_ultrasound=False: "
                "a filter that fuses detections carries those states (tip_load, bias_states)"
            )
        for name in (
            "prior_sigma_q_n_per_m", "prior_sigma_tip_n", "prior_sigma_bias_fy_n",
            "prior_sigma_bias_mx_nm", "ft_sigma_fy_n", "ft_sigma_mx_nm", "us_sigma_m",
            "prior_sigma_template_nm", "template_force_sigma_n", "template_hole_sigma_m",
            "template_hole_interval_s",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in (
            "rw_q_n_per_m_per_sqrt_m", "rw_tip_n_per_sqrt_m", "rw_time_fraction",
            "rw_bias_fy_n_per_sqrt_s", "rw_bias_mx_nm_per_sqrt_s", "us_model_sigma_m",
            "gate_chi2", "history_s", "min_depth_m", "ft_gate_chi2", "ft_gate_max_run_s",
            "us_future_horizon_s", "rw_tip_n_per_sqrt_rad", "rw_q_n_per_m_per_sqrt_rad",
            "rw_template_nm_per_sqrt_m",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        for name in ("ft_max_fy_n", "ft_max_mx_nm"):
            v = getattr(self, name)
            if not (v > 0):  # inf allowed: no bound
                raise ValueError(f"{name} must be > 0, got {v!r}")
        v = self.sigma_scale_pseudo_detections
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"sigma_scale_pseudo_detections must be finite and > 0, got {v!r}")
        if self.ft_gate_max_run_s > MAX_GATE_RUN_S:
            raise ValueError(
                f"ft_gate_max_run_s must be <= {MAX_GATE_RUN_S} s, got {self.ft_gate_max_run_s!r}"
            )
        if self.noise_window < 0 or (0 < self.noise_window < 16):
            raise ValueError(f"noise_window must be 0 or >= 16, got {self.noise_window!r}")
        if not (np.isfinite(self.ft_noise_inflation) and self.ft_noise_inflation >= 1.0):
            raise ValueError(f"ft_noise_inflation must be >= 1, got {self.ft_noise_inflation!r}")

    def with_(self, **changes) -> FilterConfig:
        return replace(self, **changes)

    def to_toml(self, variant: str, **kwargs: Any) -> str:
        """This configuration as the TOML text ``needlefuse tune`` writes (docs/tuning.md).

        ``variant`` is the variant it is for (``"kf"``, ``"kf-us"``); keyword
        arguments as :func:`~needlefuse.fusion.config_to_toml`.
        """
        from ._configio import config_to_toml

        return config_to_toml(self, variant, **kwargs)

    @classmethod
    def from_toml(cls, path: str | os.PathLike, *, variant: str | None = None) -> FilterConfig:
        """Read a configuration file (``needlefuse tune``'s output, or written by hand).

        ``variant``, when given, must be the file's.  Raises
        :class:`~needlefuse.model.ParameterError` naming the file and the key
        for anything wrong (unknown key, negative noise, other variant).

        Examples
        --------
        >>> import pathlib, tempfile
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "tuned.toml"
        >>> _ = path.write_text(FilterConfig(rw_tip_n_per_sqrt_m=0.5).to_toml("kf-us"))
        >>> FilterConfig.from_toml(path, variant="kf-us").rw_tip_n_per_sqrt_m
        0.5
        """
        from ._configio import read_config

        return read_config(path, variant=variant)[0]

    # -- derived arrays --------------------------------------------------------
    @property
    def has_error_model(self) -> bool:
        """Whether the reported sigma comes from :meth:`world` (states left out of the filter)."""
        return (self.sigma_includes_tip_load and not self.tip_load) or (
            self.sigma_includes_bias and not self.bias_states
        )

    def world(self) -> FilterConfig:
        """The fuller layout whose error the reported sigma measures (``self`` if none)."""
        return replace(
            self,
            tip_load=self.tip_load or self.sigma_includes_tip_load,
            bias_states=self.bias_states or self.sigma_includes_bias,
            sigma_includes_tip_load=False,
            sigma_includes_bias=False,
        )

    @property
    def n_loads(self) -> int:
        return self.order + 1 + int(self.tip_load)

    @property
    def n_states(self) -> int:
        return self.n_loads + 2 * int(self.bias_states)

    def n_states_of(self, planes: int = 1, template: bool = False) -> int:
        """State size of the planar (1) or the two-plane (2) layout (``template``:
        with the template reaction of both planes, two planes only)."""
        return self.layout(planes, template).n

    def state_names(self, planes: int = 1, template: bool = False) -> tuple[str, ...]:
        """Names of the state columns; with two planes the loads of y (``*_y``),
        of x (``*_x``), then the sensor-frame biases of Fy, Mx, Fx, My."""
        return self.layout(planes, template).names

    def prior(self, planes: int = 1, template: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Prior mean and covariance (the same for both planes; biases by
        channel: the x pair of a sensor as its y pair; ``template``: the
        template reactions of y and x last, two planes only)."""
        return self.layout(planes, template).prior()

    def process_noise(self, planes: int = 1, template: bool = False) -> np.ndarray:
        """``(2, n)``: variance per metre of insertion, and per second; with two
        planes ``(3, n)``, the third row per radian of roll (loads and tip loads)."""
        return self.layout(planes, template).process_noise()

    def layout(self, planes: int = 1, template: bool = False) -> Layout:
        """The state layout of this tuning (``fusion/_layout.py``, its one owner); a
        template is in the state with two planes only."""
        from ._layout import layout_of  # (numba's kernels: not at the import of a config)

        return layout_of(self, planes, bool(template) and planes == 2)


#: The variants' configurations.  ``kf-us`` carries the tip load and the sensor
#: biases, which only the detections make observable.  ``kf`` has force/torque
#: alone, which pins two load directions: it keeps exactly those (order 1, no
#: tip load, no bias states, i.e. the load model of the paper's Model 3, now
#: filtered).  With the extra states but no detections, the unobservable
#: directions only drift: on the project's simulator with low F/T noise the
#: 5-state filter was up to 1.4x worse than Model 3, the 2-state one 0.94-0.99x
#: (docs/fusion.md).  What it leaves out still makes its error, so its sigma is
#: that of its error in the 5-state world (``sigma_includes_*``).  The
#: distributed loads' noise per radian of roll is kf-us's only (see its field).
VARIANT_CONFIGS: dict[str, FilterConfig] = {
    "kf": FilterConfig(
        use_ultrasound=False, tip_load=False, bias_states=False,
        sigma_includes_tip_load=True, sigma_includes_bias=True,
        # force/torque pin kf's two load directions directly: no detections to
        # re-learn from after a flip, so no extra load noise at one either
        rw_q_n_per_m_per_sqrt_rad=0.0,
    ),
    "kf-us": FilterConfig(),
}
