"""The before/after table of ``needlefuse tune`` (rich)."""

from __future__ import annotations

from typing import Any

from rich.table import Table

from ._text import printable


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return printable(str(x))


def tuning_table(result: Any, before: Any, after: Any) -> Table:
    """Tuned fields before and after, then the objective and, per tissue, MAE and coverage
    on the tuning logs (where they have references)."""
    table = Table(title=f"tune {result.variant} ({result.objective})", title_justify="left")
    table.add_column("")
    table.add_column("default", justify="right")
    table.add_column("tuned", justify="right")
    for name, a, b in result.changes():
        table.add_row(name, _fmt(a), _fmt(b))
    unit = "per detection" if result.objective == "innovations" else "m"
    table.add_row(f"objective ({unit}, n={result.n_terms})", _fmt(result.initial_value),
                  _fmt(result.value), end_section=True)
    rows_after = {(r["tissue"], r["model"]): r for r in after.results}
    for r in before.results:
        ra = rows_after.get((r["tissue"], r["model"]), {})
        for key, label in (
            ("mae_mm", "MAE (mm)"), ("coverage_1sigma", "coverage 1-sigma"), ("nis_mean", "mean NIS"),
        ):
            if r.get(key) is not None or ra.get(key) is not None:
                table.add_row(f"{printable(r['tissue'])}: {label}", _fmt(r.get(key)), _fmt(ra.get(key)))
    return table
