"""The examples in the public docstrings run (numpydoc ``Examples`` sections)."""

import doctest
import importlib
import pkgutil

import numpy as np
import pytest

import needlefuse.cli
import needlefuse.data
import needlefuse.fusion
import needlefuse.model

MODULES = sorted(
    name
    for pkg in (needlefuse.model, needlefuse.data, needlefuse.fusion, needlefuse.cli)
    for name in [pkg.__name__] + [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + ".")]
    if not name.endswith("__main__")
)


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    np.set_printoptions(legacy="1.25")
    try:
        module = importlib.import_module(name)
        finder = doctest.DocTestFinder(exclude_empty=True)
        runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
        for test in finder.find(module, name):
            runner.run(test)
        result = runner.summarize(verbose=False)
        assert result.failed == 0, f"{result.failed} docstring example(s) failed in {name}"
    finally:
        np.set_printoptions(legacy=False)


def test_main_entry_points_have_examples():
    from needlefuse.cli.evaluation import evaluate_logs
    from needlefuse.data import read_log, simulate_log
    from needlefuse.fusion import OnlineEstimator, filter_insertion
    from needlefuse.model import ClosedFormEstimator, LoadModel, Needle

    for obj in (Needle, LoadModel, ClosedFormEstimator, OnlineEstimator, filter_insertion,
                simulate_log, read_log, evaluate_logs):
        assert ">>>" in (obj.__doc__ or ""), obj.__qualname__
