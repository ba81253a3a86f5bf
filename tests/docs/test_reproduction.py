"""docs/reproduction.md is benchmarks/reproduction.py's output (it cannot go stale)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _generator():
    spec = importlib.util.spec_from_file_location("reproduction", ROOT / "benchmarks" / "reproduction.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


gen = _generator()


def _numbers(t3, t2, t1):
    n = gen.Numbers(provenance={"simulator_version": 0, "seed": 1, "trials": 6})
    n.table_iii, n.table_ii, n.table_i = t3, t2, t1
    n.contrast_iii, n.contrast_ii, n.contrast_i = {}, {}, {}
    n.whatif_ii, n.whatif_i, n.whatif_contrast_i = t2, t1, {}
    return n


def test_table_ii_agreement_is_counted_cell_by_cell():
    # nothing rejected anywhere: agrees with the paper exactly where the paper does
    # not reject.  The paper rejects 3 + 1, 2 + 1, 2 + 1 cells (tissues 1-3), so 26 of 36.
    none = {t: {m: (False,) * 4 for m in gen.PAPER_MODELS} for t in gen.PAPER_TISSUE}
    lines, agree, total = gen._table_ii(none, gen.PAPER_TABLE_II)
    assert (agree, total) == (26, 36)
    assert "| gelatin-160 | model1 | - | - | - | - | - r r r | 1/4 |" in lines
    # the paper itself agrees 36 of 36; a missing depth (None) never counts
    same = {t: {m: gen.PAPER_TABLE_II[t][m] for m in gen.PAPER_MODELS} for t in gen.PAPER_TISSUE}
    assert gen._table_ii(same, gen.PAPER_TABLE_II)[1] == 36
    same["gelatin-194"]["model3"] = (None, False, False, False)
    assert gen._table_ii(same, gen.PAPER_TABLE_II)[1] == 35


def test_table_i_factor_of_two_by_hand():
    # gelatin-160 at 1.6x the paper (inside), gelatin-194 at 2.5x (outside): 6 of 12
    t1 = {"gelatin-160": {k: (1.6 * v[0], v[1]) for k, v in gen.PAPER_TABLE_I["gelatin-160"].items()},
          "gelatin-194": {k: (2.5 * v[0], v[1]) for k, v in gen.PAPER_TABLE_I["gelatin-194"].items()},
          "porcine-loin": {(0, True): (9.0, 9.0)}}
    lines, within, total = gen._table_i(t1, gen.PAPER_TABLE_I)
    assert (within, total) == (6, 12)
    assert lines[6] == ("| 1 | q0, q1 | 0.248 (0.169) | 0.155 (0.169) | 1.60 "
                        "| 0.355 (0.160) | 0.142 (0.160) | 2.50 ✗ |")
    assert "porcine" not in lines[0]   # the paper's Table I is gelatin only


def test_table_iii_rows_and_ratios():
    rows = {"gelatin-160": {"model1": {"mae_mm": 0.9}, "model2": {"mae_mm": 0.45},
                            "model3": {"mae_mm": 0.3},
                            "kf-us": {"mae_mm": 0.12, "coverage_1sigma": 0.684}}}
    lines = gen._table_iii(rows, gen.PAPER_TABLE_III)
    assert lines[2] == "| gelatin-160 | 0.900 | 0.450 | 0.300 | 3.0 | 1.5 | - | 0.120 (0.68) | 0.40 |"
    # 1.90 / 0.40 is 4.7499... in binary floating point
    assert lines[3] == "| paper, Tissue 1 | 1.90 | 0.68 | 0.40 | 4.7 | 1.7 | | | |"


def test_render_splices_between_the_markers():
    block = gen.render(_numbers({}, {}, {}))
    assert block.startswith(gen.BEGIN) and block.rstrip().endswith(gen.END)
    doc = f"# t\n\nbefore\n\n{gen.BEGIN}\nold\n{gen.END}\n\nafter\n"
    new = gen.splice(doc, block)
    assert new.startswith("# t\n\nbefore\n\n") and new.endswith("\nafter\n")
    assert gen.generated_block(new) == block
    with pytest.raises(ValueError, match="markers"):
        gen.splice("no markers", block)


@pytest.mark.slow
def test_the_cheap_setting_runs_end_to_end():
    nums = gen.compute(n_trials=2, final_depth_m=0.05, models=gen.PAPER_MODELS)
    block = gen.render(nums)
    for name in ("gelatin-160", "porcine-loin", "stiff-phantom", "layered-phantom"):
        assert name in block
    # depths the 50 mm insertions never reach (69 mm and deeper) are not t-tested
    assert nums.table_ii["gelatin-160"]["model3"][1:] == (None, None, None)
    assert "| gelatin-160 | model3 | - | n/a | n/a | n/a |" in block
    row = next(line for line in block.splitlines() if line.startswith("| gelatin-160 | 0"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    for col, model in ((1, "model1"), (2, "model2"), (3, "model3")):
        assert cells[col] == f"{nums.table_iii['gelatin-160'][model]['mae_mm']:.3f}"


@pytest.fixture(scope="module")
def benchmark_numbers():
    return gen.compute()


@pytest.mark.slow
def test_the_committed_doc_is_the_scripts_output_on_the_cached_benchmark(benchmark_numbers):
    """Regenerate on the built-in benchmark (about 40 s): the doc must match."""
    committed = gen.generated_block((ROOT / "docs" / "reproduction.md").read_text(encoding="utf-8"))
    assert committed == gen.render(benchmark_numbers), (
        "docs/reproduction.md is stale: run python benchmarks/reproduction.py --write")


@pytest.mark.slow
def test_the_benchmark_shows_the_papers_findings(benchmark_numbers):
    """Issue 14's targets on the built-in benchmark (default seed); Table I is 11 of 12
    (docs/reproduction.md says which value is out of reach and why)."""
    nums = benchmark_numbers
    for tissue, rows in nums.table_iii.items():
        m1, m2, m3 = (rows[m]["mae_mm"] for m in gen.PAPER_MODELS)
        assert m1 > m2 > m3 and m1 / m3 >= 3 and m2 / m3 >= 1.5, tissue
        assert 0.15 <= m3 <= 0.60, tissue
        assert rows["kf-us"]["mae_mm"] <= 0.8 * m3, tissue
    assert gen._table_ii(nums.table_ii, gen.PAPER_TABLE_II)[1] >= 30
    assert gen._table_i(nums.table_i, gen.PAPER_TABLE_I)[1] >= 11
    for m in gen.PAPER_MODELS[2:]:   # Model 3 is never rejected, as in the paper
        assert not any(nums.table_ii[t][m][i] for t in nums.table_ii for i in range(4))
    # honest kf-us against truth (a noise-free camera), in both preset families
    for tissue, rows in nums.truth_iii.items():
        assert 0.62 <= rows["kf-us"]["coverage_1sigma"] <= 0.82, tissue
