"""Load-shape identification (the paper's Table I), as evaluation.md defines it.

Per trial: the last reference shape snapshot, the depth at its time, and every
non-NaN ``(z, deflection)`` point of it.  For each order ``m = 0..max_order``,
with and without the tip load, the load magnitudes minimising the squared
deflection residuals.  ``u(z) = G(z; b) p`` is linear in ``p`` at fixed depth,
so this is linear least squares: exact and global (the paper used MATLAB's
GlobalSearch on the same cost, eq. 12).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from needlefuse.data import ExperimentLog
from needlefuse.model import LoadModel, ParameterError

__all__ = ["IdentificationReport", "identify_logs"]


@dataclass
class IdentificationReport:
    """What ``identify`` prints; :meth:`to_json` is the spec's JSON report.

    Attributes
    ----------
    results : list of dict
        Table I rows, one per tissue x order x tip load.
    fits : list of dict
        One fit per trial x order x tip load.
    warnings : list of str
        One line per skipped trial or fit.
    """

    results: list[dict[str, Any]] = field(default_factory=list)
    fits: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The JSON report (``report: needlefuse-identification``, version 1)."""
        return {
            "report": "needlefuse-identification",
            "version": 1,
            "results": self.results,
            "fits": self.fits,
            "warnings": self.warnings,
        }


def identify_logs(logs: Iterable[ExperimentLog], max_order: int = 2) -> IdentificationReport:
    """Fit every load model of order ``0..max_order``, with and without tip load.

    Per tissue, ``mae_mm`` and ``std_mm`` are the mean and the (population)
    standard deviation of the absolute residuals pooled over the trials.

    Parameters
    ----------
    logs : iterable of ExperimentLog
    max_order : int
        Highest load polynomial order.

    Returns
    -------
    IdentificationReport

    Raises
    ------
    ParameterError
        ``max_order`` is not an integer >= 0.
    """
    try:
        bad = isinstance(max_order, bool) or int(max_order) != max_order or max_order < 0
    except (TypeError, ValueError):
        bad = True
    if bad:
        raise ParameterError(f"max_order must be an integer >= 0, got {max_order!r}")
    report = IdentificationReport()
    variants = [(m, tip) for tip in (True, False) for m in range(int(max_order) + 1)]
    pooled: dict[tuple[str, int, bool], list[np.ndarray]] = {}
    tissues: list[str] = []
    for log in logs:
        for trial in log.trials.values():
            shape = trial.reference.shape if trial.reference is not None else None
            if shape is None or shape.time_s.size == 0:
                report.warnings.append(f"{log.path}: /trials/{trial.name}: no reference shape; skipped")
                continue
            t = float(shape.time_s[-1])
            z = shape.z_m[-1]
            u = shape.deflection_m[-1]
            ok = np.isfinite(z) & np.isfinite(u)
            z, u = z[ok], u[ok]
            depth = float(np.interp(t, trial.ft.time_s, trial.ft.depth_m))
            if trial.tissue not in tissues:
                tissues.append(trial.tissue)
            for order, tip in variants:
                model = LoadModel.polynomial(order, tip_load=tip)
                if z.size < model.n_params:
                    report.warnings.append(
                        f"{log.path}: /trials/{trial.name}: {z.size} shape points cannot fit "
                        f"{model.n_params} parameters (order {order}); skipped"
                    )
                    continue
                g = model.shape_map(log.needle, depth, z)
                p, *_ = np.linalg.lstsq(g, u, rcond=None)
                resid = g @ p - u
                pooled.setdefault((trial.tissue, order, tip), []).append(np.abs(resid))
                report.fits.append(
                    {
                        "file": str(log.path),
                        "trial": trial.name,
                        "tissue": trial.tissue,
                        "order": order,
                        "tip_load": tip,
                        "depth_mm": depth * 1e3,
                        "time_s": t,
                        "n_points": int(z.size),
                        "params": dict(zip(model.parameter_names, map(float, p))),
                        "mae_mm": float(np.mean(np.abs(resid)) * 1e3),
                    }
                )
    for tissue in tissues:
        for order, tip in variants:
            res = pooled.get((tissue, order, tip))
            if not res:
                continue
            a = np.concatenate(res) * 1e3
            report.results.append(
                {
                    "tissue": tissue,
                    "order": order,
                    "tip_load": tip,
                    "n_trials": len(res),
                    "n_points": int(a.size),
                    "mae_mm": float(a.mean()),
                    "std_mm": float(a.std()),
                    "parameters": list(LoadModel.polynomial(order, tip_load=tip).parameter_names),
                }
            )
    return report
