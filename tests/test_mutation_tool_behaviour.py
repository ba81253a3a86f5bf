"""benchmarks/mutation.py's own logic on tiny sources (no test run of a mutant: fast)."""

import ast
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("nf_mutation", ROOT / "benchmarks" / "mutation.py")
mut = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("nf_mutation", mut)  # dataclasses look their module up there
_spec.loader.exec_module(mut)

SOURCE = '''"""Module docstring: never mutated."""

__all__ = ["f"]


def f(x: int, y: int = 2) -> bool:
    """Docstring."""
    if x < y and not x == 0:
        raise ValueError(f"bad {x}")
    return x + 3
'''


def _kinds(sites):
    return sorted((s.lineno, s.kind, s.after) for s in sites)


def test_finds_exactly_the_known_sites_of_a_tiny_source():
    got = _kinds(mut.find_sites(SOURCE))
    expected = sorted([
        (6, "constant", "2 -> 3"),  # the default of y (behaviour; the annotations are not)
        (8, "negation", "negate the condition"),  # the if
        (8, "remove", "remove the statement"),  # the if, removed
        (8, "boolean", "and -> or"),
        (8, "compare", "< -> <="),
        (8, "negation", "drop the not"),
        (8, "compare", "== -> !="),
        (8, "constant", "0 -> 1"),
        (9, "remove", "remove the statement"),  # the raise (its message is wording: not mutated)
        (10, "remove", "remove the statement"),  # the return
        (10, "operator", "+ -> -"),
        (10, "constant", "3 -> 4"),
    ])
    assert got == expected


@pytest.mark.parametrize(
    ("kind", "after", "check"),
    [
        ("compare", "< -> <=", lambda f: f(2, 2) is None and f(3, 2) == 6),  # x <= y: raises at 2, 2
        ("operator", "+ -> -", lambda f: f(5, 2) == 2),
        ("constant", "3 -> 4", lambda f: f(5, 2) == 9),
        ("boolean", "and -> or", lambda f: f(5, 2) is None),  # x < y or not x == 0: raises at 5
        ("negation", "drop the not", lambda f: f(0, 2) is None),  # x < y and x == 0: raises at 0
    ],
)
def test_each_mutation_changes_exactly_what_it_says(kind, after, check):
    site = next(s for s in mut.find_sites(SOURCE) if s.kind == kind and s.after == after)
    ns: dict = {}
    exec(compile(mut.mutate(SOURCE, site), "<mutant>", "exec"), ns)

    def call(x, y):
        try:
            return ns["f"](x, y)
        except ValueError:
            return None

    assert check(call)
    # the original, for contrast
    orig: dict = {}
    exec(compile(SOURCE, "<orig>", "exec"), orig)
    assert orig["f"](5, 2) == 8


def test_removing_a_statement_leaves_valid_code_and_removes_only_it():
    site = next(s for s in mut.find_sites(SOURCE) if s.kind == "remove" and s.lineno == 9)
    text = mut.mutate(SOURCE, site)
    ns: dict = {}
    exec(compile(text, "<mutant>", "exec"), ns)
    assert ns["f"](1, 2) == 4  # no raise any more
    assert ast.dump(ast.parse(text)).count("Raise") == 0


def test_sample_is_seeded_sorted_and_without_repeats():
    sites = mut.find_sites(SOURCE)
    a, b = mut.sample(sites, 5, seed=7), mut.sample(sites, 5, seed=7)
    assert a == b and len(set(a)) == 5
    assert [sites.index(s) for s in a] == sorted(sites.index(s) for s in a)
    assert mut.sample(sites, 5, seed=8) != a
    assert mut.sample(sites, 100, seed=7) == sites


def test_overlay_holds_the_mutant_and_leaves_the_repository_untouched(tmp_path):
    root = tmp_path / "repo"
    for folder in mut.LAYOUT.values():
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / "__init__.py").write_text("")
    (root / "model" / "_m.py").write_text(SOURCE)
    before = {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
    overlay = mut.build_overlay(root, tmp_path / "ov", "model/_m.py", "X = 1\n")
    assert (overlay / "needlefuse" / "model" / "_m.py").read_text() == "X = 1\n"
    assert not (overlay / "needlefuse" / "model" / "_m.py").is_symlink()
    assert (overlay / "needlefuse" / "model" / "__init__.py").resolve() == root / "model" / "__init__.py"
    assert (overlay / "needlefuse" / "fusion").is_dir() and (overlay / "needlefuse" / "__init__.py").exists()
    # rebuilt for the next mutant: the previous one is gone
    mut.build_overlay(root, tmp_path / "ov", "model/_m.py", None)
    assert (overlay / "needlefuse" / "model" / "_m.py").is_symlink()
    assert {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} == before


def test_the_import_name_follows_the_package_layout():
    assert mut._import_name("fusion/_kernels.py") == "needlefuse.fusion._kernels"
    assert mut._import_name("cli/evaluation/_metrics.py") == "needlefuse.cli.evaluation._metrics"
    assert mut._import_name("model/_loads.py") == "needlefuse.model._loads"


def test_every_module_and_test_of_the_selection_is_in_the_tree():
    """A renamed test file would make a module's mutants "survive" (pytest exits 5 only when
    nothing at all is collected); the issue's critical modules all have an entry."""
    for module, tests in mut.TESTS.items():
        assert (ROOT / module).is_file(), module
        for target in tests:
            path, _, node = target.partition("::")
            assert (ROOT / path).is_file(), (module, target)
            if node:  # a test function of that file
                assert f"def {node}(" in (ROOT / path).read_text(encoding="utf-8"), (module, target)
    for module in ("model/_loads.py", "data/_logformat.py", "fusion/_kernels.py", "fusion/_online.py",
                   "cli/_streaming.py"):
        assert module in mut.TESTS, module


def test_a_second_run_of_the_same_module_stops_while_the_first_holds_its_overlays(tmp_path):
    """Two runs of one module share the overlay folders (a fixed path): the second would
    rebuild the first's mutant under it (seen once: a killed mutant reported as a survivor)."""
    with mut.module_lock(tmp_path, "cli/_streaming.py"):
        with pytest.raises(SystemExit, match="another run of cli/_streaming.py is under way"):
            mut.module_lock(tmp_path, "cli/_streaming.py")
        with mut.module_lock(tmp_path, "fusion/_kernels.py"):  # another module: its own folders
            pass
    with mut.module_lock(tmp_path, "cli/_streaming.py"):  # released at the end of the run
        pass


def test_the_killing_test_is_read_from_the_end_of_the_run(tmp_path):
    """A real ``pytest -q -x`` run: its last three lines (what the tool keeps) name the test."""
    import subprocess

    (tmp_path / "test_k.py").write_text("def test_ok():\n    pass\n\n\ndef test_bad():\n    assert 1 == 2\n")
    res = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "test_k.py"],
                         cwd=tmp_path, capture_output=True, text=True)
    tail = "\n".join(res.stdout.strip().splitlines()[-3:])
    assert mut.killed_by(tail) == "test_k.py::test_bad", res.stdout
    assert mut.killed_by("5 passed in 0.1s") == ""
