"""A 1 kHz client's send loop, shared by the stream benchmarks (one definition of the pacing)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable


def send_paced(
    msgs: Iterable[tuple[bool, bytes]],
    rate_hz: float,
    send: Callable[[bytes], object],
    drain: Callable[[], None],
    on_ft: Callable[[int, int], None] | None = None,
) -> int:
    """Send ``(is_ft, data)`` messages in order, each ft message at its slot of a steady clock.

    The k-th ft message is due ``k / rate_hz`` after a start 10 ms from now; a
    detection goes right after the ft message before it.  The loop sleeps most
    of a gap (on a small machine a spinning client starves the server) and
    spins the last 0.3 ms, calling ``drain`` (receive what has come) meanwhile.
    ``on_ft(k, late_ns)`` runs just before the k-th ft message is sent, with how
    late its send is against its slot.  Returns the number of ft messages sent.
    """
    period_ns = round(1e9 / rate_hz)
    t0 = time.perf_counter_ns() + 10_000_000
    k = 0
    for is_ft, data in msgs:
        if is_ft:
            target = t0 + k * period_ns
            drain()
            if target - time.perf_counter_ns() > 400_000:
                time.sleep((target - time.perf_counter_ns() - 300_000) / 1e9)
            while (now := time.perf_counter_ns()) < target:  # steady rate: spin, receiving meanwhile
                drain()
            if on_ft is not None:
                on_ft(k, now - target)
            k += 1
        send(data)
    return k
