"""Shared fixtures: small simulated logs, simulated once per session.

``simulated_log(tissue, n_trials, seed, **kwargs)`` returns a cached
:func:`needlefuse.data.simulate_log` result (treat it as read-only);
``short_log``/``short_log_path`` are the common 50 mm, two-trial gelatin log
in memory and as a file.
"""

from __future__ import annotations

import os
import types
from collections.abc import Callable
from pathlib import Path

import pytest

from needlefuse.data import ExperimentLog, InsertionProtocol, simulate_log, write_log

#: A short insertion (50 mm, short rests): a few thousand samples per trial.
SHORT = InsertionProtocol(final_depth_m=0.05, rest_before_s=0.2, rest_after_s=0.2)


@pytest.fixture(scope="session")
def short_protocol() -> InsertionProtocol:
    """The short insertion protocol of most command-line tests."""
    return SHORT


@pytest.fixture(scope="session")
def simulated_log() -> Callable[..., ExperimentLog]:
    """A factory of simulated logs, each simulated once per session (``protocol`` defaults to SHORT)."""
    cache: dict[tuple, ExperimentLog] = {}

    def make(tissue: str, n_trials: int, seed: int, **kwargs) -> ExperimentLog:
        kwargs.setdefault("protocol", SHORT)
        key = (tissue, n_trials, seed, tuple(sorted((k, repr(v)) for k, v in kwargs.items())))
        if key not in cache:
            cache[key] = simulate_log(tissue, n_trials=n_trials, seed=seed, **kwargs)
        return cache[key]

    return make


@pytest.fixture(scope="session")
def short_log(simulated_log) -> ExperimentLog:
    """gelatin-160, two trials, seed 1, the short protocol."""
    return simulated_log("gelatin-160", 2, 1)


@pytest.fixture(scope="session")
def short_log_path(short_log, tmp_path_factory) -> Path:
    """:func:`short_log` written to a file (do not modify it: copy it first)."""
    path = tmp_path_factory.mktemp("shared-logs") / "gelatin-160.h5"
    write_log(short_log, path)
    return path


@pytest.fixture
def fail_replace(monkeypatch) -> Callable[[object, Callable[..., object]], None]:
    """Make one module's final rename fail, and only that module's.

    Patching ``os.replace`` itself (the module object is shared) also broke numba's cache
    writes whenever a kernel compiled during the test: on a fresh machine (CI) the command then
    died of the injected fault inside numba (exit 1) instead of in our writer (exit 4).
    """

    def apply(module: object, fault: Callable[..., object]) -> None:
        proxy = types.SimpleNamespace(**{k: getattr(os, k) for k in dir(os) if not k.startswith("__")})
        proxy.replace = fault
        monkeypatch.setattr(module, "os", proxy)

    return apply
