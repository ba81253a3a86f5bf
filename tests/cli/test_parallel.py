"""Runners for many filter passes: serial, process pool and Dask give identical results in task order."""

from __future__ import annotations

import math

import pytest

from needlefuse.cli.evaluation._parallel import (
    DaskRunner,
    PoolRunner,
    SchedulerError,
    SerialRunner,
    make_runner,
)


def _task(item, arg):
    # floating-point work whose result depends on the exact inputs and their order
    return math.fsum(math.sin(item * k + arg) for k in range(1, 200)), item


ITEMS = [0.1 * i for i in range(7)]


def test_serial_and_pool_agree_exactly():
    serial = SerialRunner(ITEMS).map(_task, 0.3)
    pool = PoolRunner(ITEMS, 2)
    try:
        assert pool.map(_task, 0.3) == serial
        assert pool.map(_task, 0.7) == SerialRunner(ITEMS).map(_task, 0.7)  # workers reused
    finally:
        pool.close()
    assert [r[1] for r in serial] == ITEMS  # task order kept


def test_make_runner_choices():
    assert isinstance(make_runner(ITEMS, jobs=1), SerialRunner)
    assert isinstance(make_runner(ITEMS[:1], jobs=4), SerialRunner)
    with pytest.raises(ValueError, match="jobs must be"):
        make_runner(ITEMS, jobs=0)


def test_unreachable_scheduler_is_a_usage_error():
    pytest.importorskip("dask.distributed")
    with pytest.raises(SchedulerError, match="cannot reach the Dask scheduler at tcp://127.0.0.1:9"):
        DaskRunner(ITEMS, "tcp://127.0.0.1:9", timeout_s=1.0)


@pytest.mark.slow
def test_dask_local_cluster_agrees_exactly():
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        runner = DaskRunner(ITEMS, cluster.scheduler_address)
        try:
            assert runner.map(_task, 0.3) == SerialRunner(ITEMS).map(_task, 0.3)
        finally:
            runner.close()
