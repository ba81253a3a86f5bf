"""A seeded mutation sample of one module: which behaviour changes go unnoticed by the tests.

Usage::

    python benchmarks/mutation.py --module fusion/_kernels.py --n 30 --seed 7 [--tests ...] [--jobs 1]

Each mutant is one small change of the module's code (a flipped comparison, a
swapped operator, a changed constant, a negated condition, a removed
statement).  The mutation sites are found by walking the module's ``ast``; a
seeded sample of ``--n`` of them is drawn, and each is applied alone and the
matching fast tests (``TESTS`` below, or ``--tests``) are run against it.  A
mutant is *killed* when a test fails (or the package stops importing), *timed
out* when the tests run past ``--timeout`` (counted as killed, reported
separately) and *survived* when every test passes: then either the change is
equivalent (no input can tell it from the original) or a behaviour is
untested.  docs/testing.md records the runs and judges every survivor.

The repository's files are never modified: a mutant is written into an
overlay, a folder per job under the system temp dir that mirrors the
installed layout (``needlefuse/`` = ``cli/_root``, ``needlefuse/model`` =
``model``, ...) with symlinks to the real files except the mutated one, and
is put first on ``PYTHONPATH`` (the editable install's finder comes after
the path finder, so the overlay wins; checked before the first mutant).  The
overlay's path is the same from run to run, so numba's cache of the
unmutated kernels stays warm; the fusion kernels run with
``NUMBA_DISABLE_JIT=1`` (a mutant of a kernel would otherwise cost a cold
compile, and pure Python reaches every line).

The mutated module is written back with :func:`ast.unparse` (comments go,
the code does not change); a run starts with the unmutated round trip, which
must pass the selected tests, so a failure is the mutant's.  Not run in CI:
30 mutants take minutes to an hour on 2 cores.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from filelock import FileLock, Timeout

ROOT = Path(__file__).resolve().parent.parent

#: the installed package layout (pyproject.toml's package-dir): package -> folder
LAYOUT = {
    "needlefuse": "cli/_root",
    "needlefuse/model": "model",
    "needlefuse/data": "data",
    "needlefuse/fusion": "fusion",
    "needlefuse/cli": "cli",
}

#: the fast tests that judge each module's mutants (those that exercise it
#: directly; pytest node ids or files, relative to the repository root)
TESTS: dict[str, list[str]] = {
    "model/_loads.py": ["tests/model/test_loads.py", "tests/model/test_loads_behaviour.py",
                        "tests/model/test_estimators.py"],
    "model/_estimators.py": ["tests/model/test_estimators.py", "tests/model/test_estimators_behaviour.py",
                             "tests/model/test_frames.py", "tests/model/test_template.py"],
    "model/_needle.py": ["tests/model/test_needle.py", "tests/model/test_loads.py"],
    "model/_template.py": ["tests/model/test_template.py"],
    # test_hostile_round2: data from outside the file and 1.1 objects in a 1.0 file (seed 2412's
    # survivors 10 and 15 were killed by it once it was in the selection)
    "data/_logformat.py": ["tests/data/test_logformat_behaviour.py", "tests/data/test_logformat.py",
                           "tests/data/test_format11.py", "tests/data/test_robustness.py",
                           "tests/data/test_hostile_round2.py"],
    # (fast and sharp first: with -x a killed mutant stops at its first failure)
    # (test_online_behaviour: the held detections' history rule, a survivor of seed 2112 until
    # it was in the selection)
    "fusion/_kernels.py": ["tests/fusion/test_kernels_behaviour.py", "tests/fusion/test_robust.py",
                           "tests/fusion/test_online_behaviour.py",
                           "tests/fusion/test_filter.py", "tests/fusion/test_3d.py",
                           "tests/fusion/test_template.py"],
    # the shared packing, the online step's arena and its trims (test_step: batch = online rows,
    # the trims' moves and counts, the slot ranges)
    # (the variance scale by hand: one test of test_sigmascale.py, whose whole-insertion runs
    # take minutes each without the JIT)
    "fusion/_step.py": ["tests/fusion/test_step.py", "tests/fusion/test_kernels_behaviour.py",
                        "tests/fusion/test_online_behaviour.py",
                        "tests/fusion/test_sigmascale.py::test_sigma_scale_by_hand",
                        "tests/fusion/test_online.py", "tests/fusion/test_filter.py"],
    # (test_online: the estimator's refusals, its lock and the depth tolerance, ~10 s without the JIT;
    # test_template: the online replay with a template's force, ~50 s)
    "fusion/_online.py": ["tests/fusion/test_kernels_behaviour.py", "tests/fusion/test_online_behaviour.py",
                          "tests/fusion/test_online.py", "tests/fusion/test_robust.py",
                          "tests/fusion/test_filter.py", "tests/fusion/test_3d.py",
                          "tests/fusion/test_template.py"],
    # the stream's message handling: the bridge in process (behaviour and contract first: sharp
    # and fast), then one stdin/stdout subprocess and the needle source's bad input; ~30 s warm
    "cli/_streaming.py": ["tests/cli/test_streaming_behaviour.py", "tests/cli/test_stream_contract.py",
                          "tests/cli/test_stream.py",
                          "tests/cli/test_new_command_faults.py::test_bad_mapping_needle_or_encoding_is_bad_input"],
}

#: modules whose code numba compiles: their mutants run as pure Python
JIT_MODULES = ("fusion/",)

# -- mutation sites -------------------------------------------------------------------------

_CMP_FLIP = {
    ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt,
    ast.Eq: ast.NotEq, ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is,
    ast.In: ast.NotIn, ast.NotIn: ast.In,
}
_BIN_SWAP = {
    ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult,
    ast.FloorDiv: ast.Div, ast.Mod: ast.Mult, ast.Pow: ast.Mult,
    ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd,
}
_BOOL_SWAP = {ast.And: ast.Or, ast.Or: ast.And}
_OP_TEXT = {
    ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!=",
    ast.Is: "is", ast.IsNot: "is not", ast.In: "in", ast.NotIn: "not in",
    ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.FloorDiv: "//", ast.Mod: "%",
    ast.Pow: "**", ast.BitAnd: "&", ast.BitOr: "|", ast.And: "and", ast.Or: "or",
}
#: statements whose removal is a mutant (an assignment's removal mostly raises a
#: NameError at once: a cheap kill that says nothing, so only side effects count)
_REMOVABLE = (ast.Expr, ast.Raise, ast.Return, ast.AugAssign, ast.If, ast.Continue, ast.Break)


@dataclasses.dataclass(frozen=True)
class Site:
    """One mutation: the ``index``-th node of the module's walk, changed by ``kind``.

    ``op`` selects among a node's mutations (the i-th comparison of a chain,
    the replacement constant); ``before`` / ``after`` are source text for the report.
    """

    index: int
    kind: str
    op: int
    lineno: int
    before: str
    after: str


def _skipped_nodes(tree: ast.AST) -> set[int]:
    """ids of nodes never mutated: docstrings, annotations, decorators, ``__all__``,
    f-string parts and the messages of raised exceptions (wording, not behaviour)."""
    skip: set[int] = set()

    def drop(node: ast.AST | None) -> None:
        if node is not None:
            skip.update(id(n) for n in ast.walk(node))

    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                drop(body[0])
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for d in node.decorator_list:
                drop(d)
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            drop(node.returns)
            for a in (*node.args.posonlyargs, *node.args.args, *node.args.kwonlyargs,
                      node.args.vararg, node.args.kwarg):
                if a is not None:
                    drop(a.annotation)
        if isinstance(node, ast.AnnAssign):
            drop(node.annotation)
        if isinstance(node, ast.JoinedStr):
            drop(node)
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call):
            for a in node.exc.args:
                if isinstance(a, (ast.Constant, ast.JoinedStr, ast.BinOp)):
                    drop(a)
        if isinstance(node, ast.Assign) and any(
            isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets
        ):
            drop(node)
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            drop(node)
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            drop(node)
    return skip


def _constant_mutations(value: object) -> list[object]:
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [1] if value == 0 else [0] if value == 1 else [value + 1]
    if isinstance(value, float):
        return [1.0] if value == 0.0 else [0.0] if value == 1.0 else [value * 2.0]
    return []  # strings, None, bytes: wording or sentinels


def _mutations(node: ast.AST) -> list[tuple[str, int, str]]:
    """``(kind, op, after-text)`` of each mutation of ``node`` (empty: none)."""
    out: list[tuple[str, int, str]] = []
    if isinstance(node, ast.Compare):
        for i, o in enumerate(node.ops):
            if type(o) in _CMP_FLIP:
                out.append(("compare", i, f"{_OP_TEXT[type(o)]} -> {_OP_TEXT[_CMP_FLIP[type(o)]]}"))
    elif isinstance(node, (ast.BinOp, ast.AugAssign)) and type(node.op) in _BIN_SWAP:
        out.append(("operator", 0, f"{_OP_TEXT[type(node.op)]} -> {_OP_TEXT[_BIN_SWAP[type(node.op)]]}"))
    elif isinstance(node, ast.BoolOp):
        out.append(("boolean", 0, f"{_OP_TEXT[type(node.op)]} -> {_OP_TEXT[_BOOL_SWAP[type(node.op)]]}"))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.Not, ast.USub)):
        out.append(("negation", 0, "drop the " + ("not" if isinstance(node.op, ast.Not) else "minus")))
    elif isinstance(node, ast.Constant):
        for i, v in enumerate(_constant_mutations(node.value)):
            out.append(("constant", i, f"{node.value!r} -> {v!r}"))
    elif isinstance(node, (ast.If, ast.While)):
        out.append(("negation", 1, "negate the condition"))
    if isinstance(node, _REMOVABLE) and not isinstance(node, ast.While):
        out.append(("remove", 2, "remove the statement"))
    return out


def _walk(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node, in a fixed order (``ast.walk`` is breadth-first and deterministic)."""
    return ast.walk(tree)


def find_sites(source: str) -> list[Site]:
    """Every mutation site of ``source``, in a fixed order."""
    tree = ast.parse(source)
    skip = _skipped_nodes(tree)
    lines = source.splitlines()
    sites = []
    for index, node in enumerate(_walk(tree)):
        if id(node) in skip:
            continue
        for kind, op, after in _mutations(node):
            lineno = getattr(node, "lineno", 0)
            line = lines[lineno - 1].strip() if 0 < lineno <= len(lines) else ""
            sites.append(Site(index, kind, op, lineno, line[:100], after))
    return sites


def _remove(tree: ast.AST, target: ast.AST) -> None:
    for parent in ast.walk(tree):
        for field in ("body", "orelse", "finalbody"):
            stmts = getattr(parent, field, None)
            if isinstance(stmts, list) and any(s is target for s in stmts):
                i = next(i for i, s in enumerate(stmts) if s is target)
                # keep a body non-empty (and a function that returns None where it returned)
                stmts[i] = ast.Pass()
                return
    raise ValueError("statement to remove not found")


def mutate(source: str, site: Site) -> str:
    """``source`` with ``site``'s mutation applied, as :func:`ast.unparse` writes it."""
    tree = ast.parse(source)
    node = next(n for i, n in enumerate(_walk(tree)) if i == site.index)
    if site.kind == "compare":
        node.ops[site.op] = _CMP_FLIP[type(node.ops[site.op])]()
    elif site.kind == "operator":
        node.op = _BIN_SWAP[type(node.op)]()
    elif site.kind == "boolean":
        node.op = _BOOL_SWAP[type(node.op)]()
    elif site.kind == "negation" and site.op == 1:
        node.test = ast.UnaryOp(ast.Not(), node.test)
    elif site.kind == "negation":
        _replace(tree, node, node.operand)
    elif site.kind == "constant":
        node.value = _constant_mutations(node.value)[site.op]
    elif site.kind == "remove":
        _remove(tree, node)
    else:
        raise ValueError(f"unknown mutation kind {site.kind!r}")
    ast.fix_missing_locations(tree)
    return ast.unparse(tree) + "\n"


def _replace(tree: ast.AST, old: ast.AST, new: ast.AST) -> None:
    for parent in ast.walk(tree):
        for field, value in ast.iter_fields(parent):
            if value is old:
                setattr(parent, field, new)
                return
            if isinstance(value, list):
                for i, v in enumerate(value):
                    if v is old:
                        value[i] = new
                        return
    raise ValueError("node to replace not found")


def sample(sites: Sequence[Site], n: int, seed: int) -> list[Site]:
    """``n`` sites drawn without replacement by a ``random.Random(seed)`` (all if fewer)."""
    if n >= len(sites):
        return list(sites)
    picked = random.Random(seed).sample(range(len(sites)), n)
    return [sites[i] for i in sorted(picked)]


def diff_line(site: Site) -> str:
    """One line for the report: where, what, and the original code."""
    return f"L{site.lineno} {site.kind}: {site.after}   | {site.before}"


# -- the overlay ----------------------------------------------------------------------------


def build_overlay(root: Path, dest: Path, module: str, text: str | None) -> Path:
    """Mirror the installed package of ``root`` under ``dest`` (symlinks), with
    ``module`` (a path relative to ``root``) replaced by ``text`` (None: the
    original).  Rebuilt from scratch; ``root`` itself is never written."""
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    module = module.replace(os.sep, "/")
    # longest package folders first: needlefuse/cli before needlefuse
    for pkg, folder in sorted(LAYOUT.items(), key=lambda kv: -len(kv[0])):
        src = root / folder
        out = dest / pkg
        out.mkdir(parents=True, exist_ok=True)
        for entry in sorted(src.iterdir()):
            if entry.name == "__pycache__" or (out / entry.name).exists():
                continue
            rel = f"{folder}/{entry.name}"
            if text is not None and rel == module:
                (out / entry.name).write_text(text)
            elif text is not None and entry.is_dir() and module.startswith(rel + "/"):
                # the mutated module lies deeper (cli/evaluation/...): copy that folder as links
                build_overlay_dir(entry, out / entry.name, module[len(rel) + 1:], text)
            else:
                (out / entry.name).symlink_to(entry)
    return dest


def build_overlay_dir(src: Path, out: Path, module: str, text: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for entry in sorted(src.iterdir()):
        if entry.name == "__pycache__":
            continue
        if entry.name == module:
            (out / entry.name).write_text(text)
        elif entry.is_dir() and module.startswith(entry.name + "/"):
            build_overlay_dir(entry, out / entry.name, module[len(entry.name) + 1:], text)
        else:
            (out / entry.name).symlink_to(entry)


def _env(overlay: Path, module: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(overlay), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    env.setdefault("MPLBACKEND", "Agg")
    if module.startswith(JIT_MODULES):
        env["NUMBA_DISABLE_JIT"] = "1"
    return env


def _import_name(module: str) -> str:
    for pkg, folder in sorted(LAYOUT.items(), key=lambda kv: -len(kv[1])):
        if module.startswith(folder + "/"):
            return (pkg + "/" + module[len(folder) + 1:]).removesuffix(".py").replace("/", ".")
    raise ValueError(f"{module} is not inside the package")


def check_overlay(overlay: Path, module: str) -> None:
    """The overlay's copy of ``module`` is the one Python imports (else stop)."""
    name = _import_name(module)
    res = subprocess.run(
        [sys.executable, "-c", f"import {name} as m; print(m.__file__)"],
        env=_env(overlay, module), capture_output=True, text=True, cwd=ROOT, timeout=300,
    )
    path = res.stdout.strip()
    if res.returncode != 0 or not path.startswith(str(overlay)):
        raise SystemExit(f"mutation: the overlay is not imported ({name} from {path!r}): {res.stderr[-500:]}")


# -- running --------------------------------------------------------------------------------


@dataclasses.dataclass
class Outcome:
    site: Site | None
    status: str  # "killed", "timeout", "survived" (or, for the baseline, "passed"/"failed")
    seconds: float
    detail: str = ""
    number: int = 0  # the mutant's place in the sample (1-based)


def run_tests(overlay: Path, module: str, tests: Sequence[str], timeout_s: float) -> tuple[str, float, str]:
    """Run ``tests`` against the overlay: ``("passed" | "failed" | "timeout", seconds, tail)``."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-m", "not slow", "-p", "no:cacheprovider", *tests]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=_env(overlay, module), cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)  # the test run's own process group (started above)
        proc.communicate()
        return "timeout", time.perf_counter() - t0, ""
    except BaseException:
        # stopped (Ctrl-C, SIGTERM): take the test run down with us
        os.killpg(proc.pid, 9)
        raise
    dt = time.perf_counter() - t0
    tail = "\n".join(out.strip().splitlines()[-3:])
    if proc.returncode == 5:
        raise SystemExit(f"mutation: no tests collected from {tests}")
    return ("passed" if proc.returncode == 0 else "failed"), dt, tail



def killed_by(tail: str) -> str:
    """The first failing test named in the end of a ``pytest -q -x`` run (``""`` if none is):
    which test caught a mutant (a late one means the fast first files missed it)."""
    for line in tail.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            return line.split(" ", 2)[1]
    return ""


def module_lock(base_dir: Path, module: str) -> FileLock:
    """Hold the lock of ``module``'s overlays, or stop: two runs of one module would write the
    same overlay folders (their path is fixed, for numba's cache) and judge each other's mutants.

    Parameters
    ----------
    base_dir : Path
        The folder of the overlays.
    module : str
        The module, relative to the repository (e.g. ``cli/_streaming.py``).

    Returns
    -------
    FileLock
        Acquired; use it as a context manager to release it.
    """
    base_dir.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(base_dir / (module.replace("/", "_").removesuffix(".py") + ".lock")))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        raise SystemExit(f"mutation: another run of {module} is under way (its overlays are "
                         f"{base_dir}); wait for it or stop it") from None
    return lock


def run(module: str, n: int, seed: int, tests: Sequence[str], jobs: int = 1,
        timeout_s: float | None = None, root: Path = ROOT,
        pick: Sequence[int] | None = None) -> tuple[Outcome, list[Outcome], int]:
    """Baseline then the sampled mutants; ``(baseline, outcomes, number of sites)``.

    ``pick``: only these mutants of the sample (1-based, as the report numbers
    them), e.g. to rerun the survivors after adding tests.
    """
    source = (root / module).read_text()
    sites = find_sites(source)
    numbered = list(enumerate(sample(sites, n, seed), start=1))
    if pick:
        numbered = [numbered[i - 1] for i in pick]
    base_dir = Path(tempfile.gettempdir()) / f"needlefuse-mutation-{os.getuid()}"
    tag = module.replace("/", "_").removesuffix(".py")
    with module_lock(base_dir, module):
        first = build_overlay(root, base_dir / f"{tag}-0", module, ast.unparse(ast.parse(source)) + "\n")
        check_overlay(first, module)
        status, dt, tail = run_tests(first, module, tests, timeout_s=3600.0)
        baseline = Outcome(None, status, dt, tail)
        if status != "passed":
            raise SystemExit(f"mutation: the unmutated module fails the selected tests:\n{tail}")
        limit = timeout_s if timeout_s is not None else max(60.0, 3.0 * dt)

        def one(pos: int) -> Outcome:
            number, site = numbered[pos]
            slot = base_dir / f"{tag}-{pos % jobs}"
            text = mutate(source, site)
            build_overlay(root, slot, module, text)
            st, sec, tl = run_tests(slot, module, tests, limit)
            verdict = {"failed": "killed", "timeout": "timeout", "passed": "survived"}[st]
            by = killed_by(tl) if verdict == "killed" else ""
            print(f"  [{number}/{n}] {verdict:8s} {sec:6.1f} s  {diff_line(site)}"
                  + (f"\n             by {by}" if by else ""), flush=True)
            return Outcome(site, verdict, sec, tl, number)

        if jobs <= 1:
            outcomes = [one(pos) for pos in range(len(numbered))]
        else:
            # one overlay per worker thread: mutants i, i + jobs, ... share slot i % jobs in turn
            outcomes = []
            for start in range(0, len(numbered), jobs):
                with ThreadPoolExecutor(max_workers=jobs) as ex:
                    outcomes.extend(ex.map(one, range(start, min(start + jobs, len(numbered)))))
        for i in range(jobs):
            shutil.rmtree(base_dir / f"{tag}-{i}", ignore_errors=True)
        return baseline, outcomes, len(sites)


def report(module: str, seed: int, n_sites: int, baseline: Outcome, outcomes: Sequence[Outcome]) -> str:
    """The Markdown table of a run (docs/testing.md takes it as is)."""
    killed = sum(o.status == "killed" for o in outcomes)
    timeout = sum(o.status == "timeout" for o in outcomes)
    survived = [o for o in outcomes if o.status == "survived"]
    total = len(outcomes)
    score = (killed + timeout) / total if total else float("nan")
    lines = [
        f"{module}: seed {seed}, {total} of {n_sites} sites; baseline {baseline.seconds:.1f} s",
        "",
        "| module | mutants | killed | timed out | survived | score |",
        "|---|---|---|---|---|---|",
        f"| {module} | {total} | {killed} | {timeout} | {len(survived)} | {100 * score:.0f} % |",
        "",
    ]
    if survived:
        lines.append("Survivors:")
        lines.extend(f"- [{o.number}] `{diff_line(o.site)}`" for o in survived if o.site is not None)
    return "\n".join(lines)


def _stop(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def main(argv: Sequence[str] | None = None) -> int:
    signal.signal(signal.SIGTERM, _stop)  # so that a stopped run also stops its test process
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--module", required=True,
                    help="path relative to the repository, e.g. fusion/_kernels.py")
    ap.add_argument("--n", type=int, default=30, help="mutants to sample (default 30)")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--tests", nargs="+", help="pytest targets (default: the module's entry in TESTS)")
    ap.add_argument("--jobs", type=int, default=1, help="mutants run at once (default 1: a shared machine)")
    ap.add_argument("--timeout", type=float, default=None,
                    help="seconds per mutant (default: 3 x the baseline, at least 60)")
    ap.add_argument("--list", action="store_true", help="list the sampled sites and stop")
    ap.add_argument("--pick", type=lambda v: [int(i) for i in v.split(",")],
                    help="run only these of the sample, 1-based, comma-separated (e.g. survivors: 1,5,10)")
    args = ap.parse_args(argv)
    module = args.module.replace(os.sep, "/")
    if not (ROOT / module).is_file():
        ap.error(f"no such module: {module}")
    tests = args.tests or TESTS.get(module)
    if not tests:
        ap.error(f"no tests mapped to {module}: pass --tests")
    tests = [t for t in tests if (ROOT / t.split("::")[0]).exists()]
    if args.list:
        sites = find_sites((ROOT / module).read_text())
        for i, s in enumerate(sample(sites, args.n, args.seed), start=1):
            print(f"[{i}] {diff_line(s)}")
        print(f"{len(sites)} sites")
        return 0
    print(f"mutation: {module}, seed {args.seed}, n {args.n}, tests {' '.join(tests)}", flush=True)
    baseline, outcomes, n_sites = run(module, args.n, args.seed, tests, max(1, args.jobs), args.timeout,
                                      pick=args.pick)
    print()
    print(report(module, args.seed, n_sites, baseline, outcomes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
