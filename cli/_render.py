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


#: The t-tests' significance level (the ``reject`` field of evaluation.md).
_ALPHA = 0.05


def p_text(p: float, alpha: float = _ALPHA) -> str:
    """A p-value with enough digits that its side of ``alpha`` shows.

    Three decimals, more when the rounded value would sit on ``alpha`` or the
    other side of it (up to 8); below 0.001 in scientific notation.

    Examples
    --------
    >>> p_text(0.0497), p_text(0.0526), p_text(0.31416), p_text(2.5e-05)
    ('0.0497', '0.053', '0.314', '2.5e-05')
    >>> p_text(0.04999996)
    '0.04999996'
    """
    if p < 1e-3:
        return f"{p:.1e}"
    for digits in range(3, 9):
        shown = round(p, digits)
        if (shown < alpha) == (p < alpha) and shown != alpha:
            return f"{p:.{digits}f}"
    return f"{p:.8f}"


def evaluation_tables(report: EvaluationReport) -> list[Table]:
    """Table III (tip-path errors) and Table II (t-tests) in the paper's spirit."""
    has_cov = any("coverage_1sigma" in r for r in report.results)
    has_x = any("mae_x_mm" in r for r in report.results)
    has_status = any(r.get("status", "ok") != "ok" for r in report.results)
    bound = any(r.get("sigma") == "default bound" for r in report.results)
    held_out = report.held_out is not None
    t3 = Table(
        title="Table III: tip-path error, estimated vs measured tip, in mm"
        + (" (held-out: leave-one-trial-out)" if held_out else ""),
        caption="MAE, RMSE and max of |estimated − measured| tip deflection, pooled over trials, in mm"
        + (" (y plane, world frame)" if has_x else "")
        + ("; 1σ coverage: fraction of samples with |error| ≤ the reported σ" if has_cov else "")
        + ("; MAE x: the same in the x plane; MAE 3D: mean Euclidean tip error" if has_x else "")
        + ("; n/a: the variant cannot estimate this data (reason given)" if has_status else "")
        + ("; held-out: each trial evaluated with the filter tuned on the other trials of its tissue "
           "(" + ", ".join(report.held_out.get("variants", [])) + ")" if report.held_out is not None else "")
        + ("; *: kf's σ from its default noises, a conservative bound (its 1σ band covers nearly "
           "every sample on the built-in simulator), not calibrated for your sensors until tuned with "
           "your detections (needlefuse tune)" if bound else "")
        + (f"; {report.duplicates} duplicate trial(s) counted once (see the warnings)"
           if report.duplicates else ""),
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
            cov = _fmt(r.get("coverage_1sigma"), 2) if ok else na
            row.append(cov + "*" if ok and r.get("sigma") == "default bound" else cov)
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
        tables.append(_ttest_table(report))
    return tables


_FRACTION_LABELS = {0.25: "1/4", 0.5: "1/2", 0.75: "3/4", 1.0: "1"}


def _ttest_table(report: EvaluationReport) -> Table:
    """Table II; columns by fraction of each tissue's final depth (the default) or by depth in mm."""
    by_fraction = all("depth_fraction" in r for r in report.ttests)
    caption = (
        f"r: null hypothesis of equal means rejected at the {_ALPHA:.0%} level (p < {_ALPHA:g}); "
        "·: not rejected; p-values in brackets"
    )
    if by_fraction:
        caption += (
            "; depths: 1/4, 1/2, 3/4 and all of each tissue's common final depth (the deepest depth "
            "every trial reaches; the paper's 34.5, 69, 103.5 and 138 mm of 138 mm); --depths sets "
            "depths in mm"
        )
    t2 = Table(title="Table II: two-sample t-test, measured vs estimated tip", caption=caption)
    t2.add_column("tissue")
    t2.add_column("model")
    key = "depth_fraction" if by_fraction else "depth_mm"
    columns = sorted({r[key] for r in report.ttests})
    if by_fraction:
        t2.add_column("final depth", justify="right")
    for c in columns:
        label = f"{_FRACTION_LABELS.get(c, f'{c:g}')} × final" if by_fraction else f"{c:g} mm"
        t2.add_column(label, justify="center")
    cells: dict[tuple[str, str], dict[float, str]] = {}
    finals: dict[tuple[str, str], float] = {}
    for r in report.ttests:
        mark = "–" if r["p_value"] is None else ("r" if r["reject"] else "·")
        p = "" if r["p_value"] is None else f" ({p_text(r['p_value'])})"
        if by_fraction:  # the depth is the column's fraction of the row's final depth
            finals[(r["tissue"], r["model"])] = r["final_depth_mm"]
        cells.setdefault((r["tissue"], r["model"]), {})[r[key]] = mark + p
    last = None
    for (tissue, model), by_depth in cells.items():
        if last is not None and tissue != last:
            t2.add_section()
        final = [f"{finals[(tissue, model)]:.1f} mm"] if by_fraction else []
        t2.add_row(
            _name(tissue if tissue != last else ""), _name(model), *final,
            *[by_depth.get(c, "–") for c in columns],
        )
        last = tissue
    return t2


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
