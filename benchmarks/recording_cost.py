"""What recording flight.mcap costs `mlcs fly`: the same flight with and without, side by side.

    .venv/bin/python -m benchmarks recording_cost [--speed-factor 1] [--duration 60] [--repeats 2] [--csv PATH]

Three `mlcs sitl` vehicles (truth on) flown by `mlcs fly circle-yaw`, alternately with and
without `--no-mcap`. Per flight: the ground station's CPU in the mission phase (% of one core,
report.json performance), the setpoint rate, flight.mcap's size. Issue 12's target
(TARGET_PERCENT): recording costs the ground station < 2 % of a core.
"""

from __future__ import annotations

import shutil
import statistics
import sys
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.sitl_flight import fly

TARGET_PERCENT = 2.0


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--speed-factor", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=60.0, help="mission seconds")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args(argv)
    cpu: dict[str, list[float]] = {"recording": [], "not recording": []}
    table = common.Table("flights", ["run", "#", "ended", "ground station CPU, mission (% of a core)",
                                     "setpoints (Hz, slowest vehicle)", "flight.mcap (MB)"], live=True,
                         title=f"mlcs fly circle-yaw, {a.duration:g} s of mission at x{a.speed_factor:g}, three "
                               "mlcs sitl vehicles (truth on), alternately with and without flight.mcap")
    with common.start(a) as run:
        work = Path(tempfile.mkdtemp(prefix="recording-cost-"))
        try:
            for k in range(a.repeats):
                for name, flags in (("recording", ()), ("not recording", ("--no-mcap",))):
                    print(f"{name} #{k + 1}: mlcs fly circle-yaw --duration {a.duration:g} at x{a.speed_factor:g} ...",
                          file=sys.stderr, flush=True)
                    rep = fly("circle-yaw", a.speed_factor, a.duration, work / f"{name.replace(' ', '-')}-{k}",
                              fly_flags=flags)
                    perf = rep["performance"]
                    mcap = Path(rep["_run_dir"]) / "flight.mcap"
                    cpu[name].append(perf["cpu_percent_of_one_core"])
                    table.add(name, k + 1, rep["ended"], f"{perf['cpu_percent_of_one_core']:.1f}",
                              f"{min(perf['setpoint_rate_hz'].values()):.1f}",
                              f"{mcap.stat().st_size / 1e6 if mcap.exists() else 0.0:.1f}")
        finally:
            shutil.rmtree(work, ignore_errors=True)
        run.show(table)
        with_, without = statistics.median(cpu["recording"]), statistics.median(cpu["not recording"])
        pairs = [r - n for r, n in zip(cpu["recording"], cpu["not recording"])]   # each flight beside the next
        print(f"\nmedian CPU: {with_:.1f} % recording, {without:.1f} % not: recording costs {with_ - without:+.1f} % "
              f"of a core at x{a.speed_factor:g} (target < {TARGET_PERCENT:g} %)")
        print(f"pair by pair: {', '.join(f'{d:+.1f}' for d in pairs)} % (mean {statistics.mean(pairs):+.1f} %)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
