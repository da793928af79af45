"""How fast this host runs Python right now: the CPU time of one fixed workload.

The speed of a shared host moves from minute to minute (other tenants on its cores), and a whole
flight's CPU moves with it. Every benchmark prints this reference at its start and at its end
(benchmarks.common), and the ones that give CPU in % of a core also beside their rows, so a row
says which mode the host was in: the same code costs more CPU where the reference is slower.
Run alone it prints `--samples` references `--every` seconds apart.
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


def main(argv: list[str] | None = None) -> int:
    from benchmarks import common
    p = common.parser(__file__, __doc__)
    p.add_argument("--samples", type=int, default=5, help="references measured (default 5)")
    p.add_argument("--every", type=float, default=1.0, help="wall seconds between them (default 1)")
    a = p.parse_args(argv)
    with common.start(a) as run:
        table = common.Table("host", ["sample", "wall s", "reference (ms)"])
        t0 = time.monotonic()
        for k in range(a.samples):
            if k:
                time.sleep(a.every)
            table.add(k + 1, f"{time.monotonic() - t0:.1f}", f"{reference_ms():.1f}")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
