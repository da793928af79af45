"""How fast this host runs Python right now: the CPU time of one fixed workload.

This 2-core host's speed moves by up to 2x from minute to minute (other tenants on its cores),
and a whole flight's CPU moves with it. A benchmark that gives CPU in % of a core prints this
reference beside it, taken just before and just after what it measured, so a row says which
mode the host was in: the same code costs more CPU in the rows where the reference is slower.
"""

from __future__ import annotations

import statistics
import time

WORKLOAD_ROUNDS = 3


def _workload() -> float:
    """Dictionary updates and float arithmetic: the kind of work mlcs fly's Python does per frame."""
    d: dict[int, float] = {}
    for i in range(100_000):
        d[i % 97] = d.get(i % 97, 0.0) + i * 0.5
    return d[0]


def reference_ms() -> float:
    """The workload's CPU time (ms, this thread), median of WORKLOAD_ROUNDS runs: lower is faster."""
    times = []
    for _ in range(WORKLOAD_ROUNDS):
        t0 = time.thread_time()
        _workload()
        times.append(1000.0 * (time.thread_time() - t0))
    return statistics.median(times)
