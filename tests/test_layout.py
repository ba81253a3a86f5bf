"""The package layout of the design: one namespaced package, layers pointing one way."""

import ast
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LAYERS = {"model": set(), "data": {"model"}, "fusion": {"model"}, "cli": {"model", "data", "fusion"}}


def _needlefuse_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        for name in names:
            parts = name.split(".")
            if parts[0] == "needlefuse" and len(parts) > 1:
                found.add(parts[1])
            elif parts[0] in LAYERS:
                found.add("bare:" + parts[0])
    return found


@pytest.mark.parametrize("layer", sorted(LAYERS))
def test_layers_point_one_way(layer):
    files = sorted((ROOT / layer).rglob("*.py"))
    assert files, f"{layer}/ has no modules"
    for f in files:
        used = _needlefuse_imports(f) - {layer}
        assert not any(u.startswith("bare:") for u in used), f"{f}: imports a top-level folder as a module"
        assert used <= LAYERS[layer], f"{f.relative_to(ROOT)} imports {sorted(used - LAYERS[layer])}"


_NAMESPACED = """
import importlib, importlib.util, sys
for sub in ("model", "data", "fusion", "cli", "cli.evaluation"):
    mod = importlib.import_module("needlefuse." + sub)
    assert mod.__all__, mod.__name__
    for name in mod.__all__:
        assert hasattr(mod, name), f"{mod.__name__}.{name}"
for bare in ("model", "data", "fusion", "cli"):
    assert importlib.util.find_spec(bare) is None, f"a top-level {bare!r} is importable"
import needlefuse
assert isinstance(needlefuse.__version__, str) and needlefuse.__version__, needlefuse.__version__
print("ok")
"""


@pytest.mark.slow
def test_installed_package_is_namespaced(tmp_path):
    """Only ``needlefuse.*`` is importable, whatever the clone folder is called.

    Run with ``-P`` from an empty folder, so neither the repository root nor
    the current folder is on ``sys.path`` (a clone named ``needlefuse`` would
    otherwise expose its ``model/`` folder as a top-level package).
    """
    proc = subprocess.run(
        [sys.executable, "-P", "-c", _NAMESPACED], cwd=tmp_path, capture_output=True, text=True,
        timeout=120, env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


@pytest.mark.slow
def test_wheel_holds_only_the_needlefuse_package(tmp_path):
    pytest.importorskip("setuptools")
    pytest.importorskip("wheel")
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", ".venv*")
    shutil.copytree(ROOT, src, ignore=ignore)
    out = tmp_path / "wheel"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation",
         "-w", str(out), "-q"],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    (wheel,) = out.glob("needlefuse-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert tops == {"needlefuse", next(t for t in tops if t.endswith(".dist-info"))}
    for sub in ("model", "data", "fusion", "cli"):
        assert f"needlefuse/{sub}/__init__.py" in names
        assert f"needlefuse/{sub}/py.typed" in names  # PEP 561: typed packages
    assert "needlefuse/cli/evaluation/__init__.py" in names
    # the package itself: only __version__ (from cli/_root, the top level gains no folder)
    assert "needlefuse/__init__.py" in names
    root_init = zipfile.ZipFile(wheel).read("needlefuse/__init__.py").decode()
    assert "__version__" in root_init and "import numpy" not in root_init
    assert not any(n.startswith("needlefuse/_root") or "/_root/" in n for n in names)
    assert not any(n.startswith(("needlefuse/tests", "tests/", "benchmarks/")) for n in names)
    licenses = [n for n in names if n.endswith("/LICENSE") and ".dist-info/" in n]
    assert licenses, "LICENSE not shipped in the wheel's metadata"
    assert "MIT License" in zipfile.ZipFile(wheel).read(licenses[0]).decode()
