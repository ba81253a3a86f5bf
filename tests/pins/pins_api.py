"""The one place where the pins reach into needlefuse's API (kept small, so an
API move changes one import here and not the pins)."""

from __future__ import annotations

from needlefuse.cli.evaluation import VARIANTS, benchmark_logs
from needlefuse.data import read_log


def variant_names() -> list[str]:
    return list(VARIANTS)


def run_variant(name, needle, trial):
    return VARIANTS[name].run(needle, trial)


def benchmark_logs_read():
    return [read_log(p) for p in benchmark_logs()]
