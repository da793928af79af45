"""What `mlcs fly` costs as the formation grows: 3, 6 and 9 SITL vehicles at x1, side by side.

    .venv/bin/python -m benchmarks fly_scaling [--counts 3,6,9] [--duration S] [--repeats K] [--keep DIR]
        [--csv PATH]

For each size it starts `mlcs sitl --count N` on free loopback ports and flies the shipped
mission of that size (3 circle-yaw, 4 tetrahedron, 6 hexagon, 9 grid-9) with `mlcs fly` for
`--duration` seconds of mission, the vehicles publishing their ground truth. From report.json:
the lowest setpoint rate any vehicle got (vehicle-time Hz), the median and 99th-percentile
state → setpoint latency (wall ms), the ground station's CPU (% of one core, over the mission phase) and
per vehicle, and the largest peak formation error after T0 on truth (lengths, mm), beside the
host's speed just before and after the flight (benchmarks.host_speed: the CPU time of a fixed
Python workload, ms; the same code costs more CPU where it is slower).
Targets from the issue for 9 vehicles at x1: >= 48 Hz to every vehicle, <= 5 ms median latency,
<= 3 % of a core per vehicle. --repeats K flies each size K times in turn (3, 6, 9, 3, 6, 9, ...),
a row each, so one run shows how far the host moves the same flight's CPU.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.host_speed import reference_ms
from benchmarks.sim_scaling import MISSIONS
from benchmarks.sitl_flight import fly
from ground_station.outputs.report import ANGLE_KEYS


COLUMNS = ["N", "mission", "ended", "min setpoint rate (Hz)", "latency median / p99 (ms)", "CPU (% of a core)",
           "per vehicle", "peak error (mm)", "judged on", "host reference before / after (ms)"]


def _f(v: float | None, digits: int = 2) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _row(n: int, rep: dict, host: tuple[float, float]) -> list[str]:
    perf = rep.get("performance", {})
    rates = perf.get("setpoint_rate_hz") or {}
    cpu = perf.get("cpu_percent_of_one_core")
    peak = max((v["peak"] for k, v in (rep.get("errors") or {}).items()
                if k not in ANGLE_KEYS and v.get("peak") is not None), default=float("nan"))
    return [n, MISSIONS[n], rep.get("ended"), _f(min(rates.values()) if rates else None),
            f"{_f(perf.get('latency_ms_median'))} / {_f(perf.get('latency_ms_p99'))}", _f(cpu, 1),
            "" if cpu is None else f"{cpu / n:.1f}", f"{1000.0 * peak:.1f}", rep.get("errors_source"),
            f"{host[0]:.1f} / {host[1]:.1f}"]


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--counts", default="3,6,9", help="formation sizes (3, 4, 6 or 9), comma-separated")
    p.add_argument("--duration", type=float, default=40.0, help="seconds of mission flown (default 40)")
    p.add_argument("--repeats", type=int, default=1, help="flights of each size, taken in turn (default 1)")
    p.add_argument("--keep", type=Path, default=None, help="keep the run folders here")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats must be at least 1, got {a.repeats}")
    table = common.Table("sizes", COLUMNS, live=True)
    with common.start(a) as run:
        tmp = Path(tempfile.mkdtemp(prefix="fly-scaling-"))
        try:
            for k, n in ((k, int(c)) for k in range(a.repeats) for c in a.counts.split(",")):
                before = reference_ms()
                rep = fly(MISSIONS[n], 1.0, a.duration, tmp / (f"n{n}-{k + 1}" if k else f"n{n}"), count=n)
                table.add(*_row(n, rep, (before, reference_ms())))
            if a.keep is not None:
                shutil.copytree(tmp, a.keep, dirs_exist_ok=True)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
