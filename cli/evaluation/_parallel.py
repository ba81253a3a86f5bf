"""Where many filter passes run: in this process, on a process pool, or on a Dask cluster.

Tuning and cross-validation evaluate one objective many times, each time
over the same trials with a new configuration.  The trials are sent to the
workers once (pool initializer / ``Client.scatter``), then each evaluation
sends only the configuration.  Results come back in task order and are
summed in that order by the caller, so the numbers are identical whichever
runner did the work (each task is a pure function of its inputs).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Protocol

from needlefuse.model import ParameterError

__all__ = ["Runner", "SerialRunner", "PoolRunner", "DaskRunner", "make_runner", "SchedulerError"]

#: A task: ``fn(item, arg) -> result`` for each item of the runner's items.
TaskFn = Callable[[Any, Any], Any]


class SchedulerError(ParameterError):
    """The Dask scheduler cannot be used (not installed, unreachable): a usage error (exit 2)."""


class Runner(Protocol):
    def map(self, fn: TaskFn, arg: Any, indices: Sequence[int] | None = None) -> list[Any]: ...

    def close(self) -> None: ...


class SerialRunner:
    """Everything in this process."""

    def __init__(self, items: Sequence[Any]) -> None:
        self.items = list(items)

    def map(self, fn: TaskFn, arg: Any, indices: Sequence[int] | None = None) -> list[Any]:
        """``[fn(items[i], arg) for i in indices]`` (default: every item), in that order."""
        idx = range(len(self.items)) if indices is None else indices
        return [fn(self.items[i], arg) for i in idx]

    def close(self) -> None:
        pass


_WORKER_ITEMS: list[Any] = []


def _init_worker(items: list[Any]) -> None:
    global _WORKER_ITEMS
    _WORKER_ITEMS = items


def _pool_task(fn: TaskFn, index: int, arg: Any) -> Any:
    return fn(_WORKER_ITEMS[index], arg)


class PoolRunner:
    """A process pool; the items are pickled to each worker once, at its start."""

    def __init__(self, items: Sequence[Any], jobs: int) -> None:
        self.items = list(items)
        self._pool = ProcessPoolExecutor(
            max_workers=max(1, min(jobs, len(self.items))), initializer=_init_worker, initargs=(self.items,)
        )

    def map(self, fn: TaskFn, arg: Any, indices: Sequence[int] | None = None) -> list[Any]:
        idx = range(len(self.items)) if indices is None else indices
        futures = [self._pool.submit(_pool_task, fn, i, arg) for i in idx]
        return [f.result() for f in futures]

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)


class DaskRunner:
    """A ``dask.distributed`` cluster at ``address`` (``tcp://host:8786``), or a given ``Client``."""

    def __init__(self, items: Sequence[Any], address: str | None = None, *, client: Any = None,
                 timeout_s: float = 10.0) -> None:
        try:
            from dask.distributed import Client
        except ImportError:
            raise SchedulerError(
                "--scheduler needs dask.distributed, which is not installed: "
                "pip install 'needlefuse[dask]'"
            ) from None
        self._own = client is None
        if client is None:
            try:
                client = Client(address, timeout=timeout_s, set_as_default=False)
            except (OSError, TimeoutError) as err:
                raise SchedulerError(f"cannot reach the Dask scheduler at {address}: {err}") from None
            except ValueError as err:  # a malformed address
                raise SchedulerError(f"not a Dask scheduler address: {address!r} ({err})") from None
        self.client = client
        self.items = list(items)
        # each trial travels to the cluster once; tasks then refer to it
        self._futures = client.scatter(self.items, broadcast=False)

    def map(self, fn: TaskFn, arg: Any, indices: Sequence[int] | None = None) -> list[Any]:
        idx = range(len(self.items)) if indices is None else indices
        # pure=False: the same (fn, item, arg) may legitimately be asked twice
        futures = [self.client.submit(fn, self._futures[i], arg, pure=False) for i in idx]
        return self.client.gather(futures)

    def close(self) -> None:
        if self._own:
            self.client.close()


def make_runner(items: Sequence[Any], *, jobs: int | None = None, scheduler: str | None = None) -> Runner:
    """The runner for ``--jobs`` / ``--scheduler``: Dask if a scheduler is given, else a pool of
    ``jobs`` processes (default: the CPU count), serial for one job or one item."""
    if scheduler:
        return DaskRunner(items, scheduler)
    n = jobs if jobs is not None else (os.cpu_count() or 1)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError(f"jobs must be an integer >= 1, got {n!r}")
    if n == 1 or len(items) <= 1:
        return SerialRunner(items)
    return PoolRunner(items, n)
