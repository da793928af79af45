"""What recording flight.mcap costs `mlcs fly`: the same flight with and without, side by side.

    .venv/bin/python -m benchmarks.recording_cost [--speed-factor 1] [--duration 60] [--repeats 2]

Three `mlcs sitl` vehicles (truth on) flown by `mlcs fly circle-yaw`, alternately with and
without `--no-mcap`. Per flight: the ground station's CPU in the mission phase (% of one core,
report.json performance), the setpoint rate, flight.mcap's size. Issue 12's target: recording
costs the ground station < 2 % of a core.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

from benchmarks.sitl_flight import fly


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.recording_cost", description=__doc__.split("\n")[0])
    ap.add_argument("--speed-factor", type=float, default=1.0)
    ap.add_argument("--duration", type=float, default=60.0, help="mission seconds")
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="recording-cost-"))
    cpu: dict[str, list[float]] = {"recording": [], "not recording": []}
    rows = []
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
                rates = perf["setpoint_rate_hz"].values()
                rows.append((name, k + 1, rep["ended"], perf["cpu_percent_of_one_core"], min(rates),
                             mcap.stat().st_size / 1e6 if mcap.exists() else 0.0))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"\nmlcs fly circle-yaw, {a.duration:g} s of mission at x{a.speed_factor:g}, three mlcs sitl vehicles "
          "(truth on), alternately with and without flight.mcap\n")
    print("| run | # | ended | ground station CPU, mission (% of a core) | setpoints (Hz, slowest vehicle) "
          "| flight.mcap (MB) |")
    print("|---|---|---|---|---|---|")
    for name, k, ended, c, rate, mb in rows:
        print(f"| {name} | {k} | {ended} | {c:.1f} | {rate:.1f} | {mb:.1f} |")
    with_, without = statistics.median(cpu["recording"]), statistics.median(cpu["not recording"])
    pairs = [r - n for r, n in zip(cpu["recording"], cpu["not recording"])]   # each flight beside the next
    print(f"\nmedian CPU: {with_:.1f} % recording, {without:.1f} % not: recording costs {with_ - without:+.1f} % "
          f"of a core at x{a.speed_factor:g} (target < 2 %)")
    print(f"pair by pair: {', '.join(f'{d:+.1f}' for d in pairs)} % (mean {statistics.mean(pairs):+.1f} %); "
          f"identical flights differ by about a point")
    return 0


if __name__ == "__main__":
    sys.exit(main())
