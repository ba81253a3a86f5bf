"""The package layout of the design: one namespaced package, layers pointing one way."""

import ast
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


def test_installed_package_is_namespaced():
    import needlefuse.cli
    import needlefuse.data
    import needlefuse.fusion
    import needlefuse.model

    for mod in (needlefuse.model, needlefuse.data, needlefuse.fusion, needlefuse.cli):
        assert mod.__all__, mod.__name__
        for name in mod.__all__:
            assert hasattr(mod, name), f"{mod.__name__}.{name}"
    import importlib.util

    assert importlib.util.find_spec("model") is None or "needlefuse" not in str(importlib.util.find_spec("model").origin)


def test_wheel_holds_only_the_needlefuse_package(tmp_path):
    pytest.importorskip("setuptools")
    pytest.importorskip("wheel")
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", ".venv*"))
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
    assert not any(n.startswith("needlefuse/__init__") for n in names)  # a namespace package
