"""What the benchmarks read of their own process (shared: one definition, one unit)."""

from __future__ import annotations

import os


def rss_mb() -> float:
    """This process's resident set size now, in MB (10**6 bytes), from ``/proc/self/statm``."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
