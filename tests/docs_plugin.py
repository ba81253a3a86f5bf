"""Runs every example in README.md and docs/*.md (loaded with ``-p docs_plugin``).

* ```python blocks run in one namespace per document (``>>>`` blocks as doctests),
  with NumPy's legacy print options so reprs read ``1.0``, not ``np.float64(1.0)``;
* ```console blocks: each ``$ command`` line runs in bash, in a temporary folder
  shared by the document, and must exit 0 (or the code named by a trailing
  ``# exit N``, optionally followed by a comment).  ``needlefuse`` is the installed console script; the
  benchmark cache is a per-session temporary folder.

The examples of :data:`SLOW_DOCS` (whole documents: their examples share a
folder and build on each other) are in the ``slow`` tier, which the default
run leaves out (``python -m pytest -m slow`` runs it; CI runs both).  The
tutorial stays in the default tier: ``python -m pytest docs/tutorial.md``
runs it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

from sybil import Sybil
from sybil.parsers.markdown import CodeBlockParser, PythonCodeBlockParser, SkipParser

ROOT = Path(__file__).resolve().parent.parent
_CACHE = tempfile.mkdtemp(prefix="needlefuse-doc-cache-")
_EXIT = re.compile(r"\s+#\s*exit\s+(\d+)\b.*$")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = os.path.dirname(sys.executable) + os.pathsep + env.get("PATH", "")
    env.setdefault("NEEDLEFUSE_CACHE_DIR", _CACHE)
    env["COLUMNS"] = "120"
    return env


def _console(example) -> None:
    cwd = example.namespace.setdefault("_cwd", tempfile.mkdtemp(prefix="needlefuse-doc-"))
    for line in example.parsed.splitlines():
        if not line.startswith("$ "):
            continue
        cmd = line[2:]
        want = 0
        m = _EXIT.search(cmd)
        if m:
            want = int(m.group(1))
            cmd = cmd[: m.start()]
        proc = subprocess.run(
            ["bash", "-c", cmd], cwd=cwd, env=_env(), capture_output=True, text=True, timeout=600
        )
        if proc.returncode != want:
            raise AssertionError(
                f"{example.path}:{example.line}: `{cmd}` exited {proc.returncode}, expected {want}\n"
                f"stdout:\n{proc.stdout[-2000:]}\nstderr:\n{proc.stderr[-2000:]}"
            )


def _setup(namespace: dict) -> None:
    import numpy as np

    np.set_printoptions(legacy="1.25")
    namespace["_cwd"] = tempfile.mkdtemp(prefix="needlefuse-doc-")
    namespace["_old_cwd"] = os.getcwd()
    os.environ.setdefault("NEEDLEFUSE_CACHE_DIR", _CACHE)
    os.chdir(namespace["_cwd"])


def _teardown(namespace: dict) -> None:
    import numpy as np

    os.chdir(namespace["_old_cwd"])
    np.set_printoptions(legacy=False)


_sybil = Sybil(
    parsers=[
        PythonCodeBlockParser(),
        CodeBlockParser(language="console", evaluator=_console),
        SkipParser(),
    ],
    path=str(ROOT),
    patterns=["README.md", "docs/*.md"],
    setup=_setup,
    teardown=_teardown,
)

pytest_collect_file = _sybil.pytest()

#: Documents whose examples take minutes in all (simulations, tuning runs, imports of whole
#: recordings; ``--durations`` of a full run): the ``slow`` tier.
SLOW_DOCS = frozenset({"README.md", "docs/cli.md", "docs/import.md", "docs/simulator.md", "docs/tuning.md"})


def pytest_collection_modifyitems(config, items) -> None:
    """Mark the examples of :data:`SLOW_DOCS` ``slow``."""
    import pytest

    for item in items:
        try:
            rel = Path(str(item.path)).resolve().relative_to(ROOT).as_posix()
        except ValueError:
            continue
        if rel in SLOW_DOCS:
            item.add_marker(pytest.mark.slow)
