"""Rich tables for the human output (results in mm, as in the paper).

Names from the input files (tissues, models) go into the tables as plain
:class:`rich.text.Text` with control characters escaped
(:func:`~needlefuse.cli._text.printable`): never rich markup, never raw
terminal escapes.
"""

from __future__ import annotations

from rich.table import Table
from rich.text import Text

from ._text import printable
from .evaluation import EvaluationReport, IdentificationReport


def _name(x: object) -> Text:
    """A table cell from a name in a file: escaped, no markup."""
    return Text(printable(x))


def _fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def evaluation_tables(report: EvaluationReport) -> list[Table]:
    """Table III (tip-path errors) and Table II (t-tests) in the paper's spirit."""
    has_cov = any("coverage_1sigma" in r for r in report.results)
    has_x = any("mae_x_mm" in r for r in report.results)
    has_status = any(r.get("status", "ok") != "ok" for r in report.results)
    t3 = Table(
        title="Table III: tip-path error, estimated vs measured tip, in mm",
        caption="MAE, RMSE and max of |estimated − measured| tip deflection, pooled over trials, in mm"
        + (" (y plane, world frame)" if has_x else "")
        + ("; 1σ coverage: fraction of samples with |error| ≤ the reported σ" if has_cov else "")
        + ("; MAE x: the same in the x plane; MAE 3D: mean Euclidean tip error" if has_x else "")
        + ("; n/a: the variant cannot estimate this data (reason given)" if has_status else ""),
    )
    for col in ("tissue", "model", "trials", "samples"):
        t3.add_column(col, justify="left" if col in ("tissue", "model") else "right", no_wrap=True)
    for col in ("MAE [mm]", "RMSE [mm]", "max [mm]"):
        t3.add_column(col, justify="right")
    if has_cov:
        t3.add_column("1σ coverage", justify="right")
    if has_x:
        t3.add_column("MAE x [mm]", justify="right")
        t3.add_column("MAE 3D [mm]", justify="right")
    if has_status:
        t3.add_column("note")
    last = None
    for r in report.results:
        ok = r.get("status", "ok") == "ok"
        na = "" if ok else "n/a"
        row: list[Text | str] = [
            _name(r["tissue"] if r["tissue"] != last else ""),
            _name(r["model"]),
            str(r["n_trials"]),
            str(r["n_samples"]) if r["n_samples"] is not None else "–",
            _fmt(r["mae_mm"]) if ok else na,
            _fmt(r["rmse_mm"]) if ok else na,
            _fmt(r["max_abs_mm"]) if ok else na,
        ]
        if has_cov:
            row.append(_fmt(r.get("coverage_1sigma"), 2) if ok else na)
        if has_x:
            row.append(_fmt(r.get("mae_x_mm")) if ok else na)
            row.append(_fmt(r.get("mae_3d_mm")) if ok else na)
        if has_status:
            row.append(_name(r.get("reason", "")) if not ok else "")
        if last is not None and r["tissue"] != last:
            t3.add_section()
        last = r["tissue"]
        t3.add_row(*row)
    tables = [t3]
    if report.ttests:
        depths = sorted({r["depth_mm"] for r in report.ttests})
        t2 = Table(
            title="Table II: two-sample t-test, measured vs estimated tip",
            caption="r: null hypothesis of equal means rejected at the 5 % level; "
            "·: not rejected; p-values in brackets",
        )
        t2.add_column("tissue")
        t2.add_column("model")
        for d in depths:
            t2.add_column(f"{d:g} mm", justify="center")
        cells: dict[tuple[str, str], dict[float, str]] = {}
        for r in report.ttests:
            mark = "–" if r["p_value"] is None else ("r" if r["reject"] else "·")
            p = "" if r["p_value"] is None else f" ({r['p_value']:.2f})"
            cells.setdefault((r["tissue"], r["model"]), {})[r["depth_mm"]] = mark + p
        last = None
        for (tissue, model), by_depth in cells.items():
            if last is not None and tissue != last:
                t2.add_section()
            t2.add_row(
                _name(tissue if tissue != last else ""), _name(model),
                *[by_depth.get(d, "–") for d in depths],
            )
            last = tissue
        tables.append(t2)
    return tables


def identification_table(report: IdentificationReport) -> Table:
    """Table I: MAE and sigma of the shape fit per order, with and without the tip load."""
    tissues = list(dict.fromkeys(r["tissue"] for r in report.results))
    t = Table(
        title="Table I: load-shape identification on the final shape",
        caption="MAE and σ of |measured − fitted| deflection, pooled over trials, in mm",
    )
    t.add_column("m", justify="right")
    t.add_column("F_t", justify="center")
    for tissue in tissues:
        t.add_column(Text(printable(tissue) + "\nMAE"), justify="right", no_wrap=True)
        t.add_column("\nσ", justify="right")
    rows: dict[tuple[int, bool], dict[str, dict]] = {}
    for r in report.results:
        rows.setdefault((r["order"], r["tip_load"]), {})[r["tissue"]] = r
    last_tip = None
    for (order, tip), by_t in rows.items():
        if last_tip is not None and tip != last_tip:
            t.add_section()
        last_tip = tip
        cells = [str(order), "yes" if tip else "no"]
        for tissue in tissues:
            cell = by_t.get(tissue)
            cells += [_fmt(cell["mae_mm"]) if cell else "–", _fmt(cell["std_mm"]) if cell else "–"]
        t.add_row(*cells)
    return t
