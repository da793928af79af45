"""`mlcs fly` against `mlcs sitl` beside `mlcs sim`, in issue 8's lab and field conditions, on truth.

    .venv/bin/python -m benchmarks fly_vs_sim [--conditions lab,field] [--missions circle-yaw,line-pitch]
        [--speed-factor 2] [--duration S] [--seeds 1,2,3] [--keep DIR] [--csv PATH]

For each condition and mission: `mlcs sim MISSION FLAGS --seed S --jacobian desired` (the
feed-forward split `mlcs fly` always uses, docs/design.md §5.2), then three `mlcs sitl` vehicles
with the same FLAGS and seed (vehicle i draws the sensor errors and gusts of the simulator's
vehicle i) flown by `mlcs fly` over loopback MAVLink + zenoh, its errors taken from the
vehicles' published truth; errors on ground truth in both, same seed, side by side in one run.
The flags are benchmarks.conditions'. Target (issue 8, TARGET_RATIO): the flight's worst
x/y/z_F peak after T0 within 1.5× of the simulator's, compared as the median over the seeds:
the same seed gives the same wind and sensor errors as functions of vehicle time, but the SITL
vehicles' clocks have run for a few seconds more than the simulator's when the mission starts
(they wait for `mlcs fly`, PX4's take-off is not the simulator's), so a flight meets another
stretch of the same turbulence, and one peak of one realisation says little.

The default speed factor is 2: at x5 on a 2-core machine the three vehicle processes and the
ground station share the cores so tightly that a hiccup of the machine makes the vehicles fall
behind the wall clock by different amounts (each resyncs, vehicle_sitl.clock); the vehicles
then live apart in time and the formation shows it.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.common import peaks_mm
from benchmarks.conditions import CONDITIONS
from benchmarks.sitl_flight import fly

TARGET_RATIO = 1.5
COLUMNS = ["cond", "mission", "seed", "run", "x_F", "y_F", "z_F", "worst", "fly / sim", "errors on", "ended"]


def sim(mission: str, flags: tuple[str, ...], duration: float | None, out: Path) -> dict:
    return common.sim_report(mission, (*flags, "--jacobian", "desired"), out, duration)


def _row(cond: str, mission: str, seed: int, source: str, rep: dict, ratio: str) -> list[str]:
    peaks = peaks_mm(rep)
    return [cond, mission, seed, source, *(f"{p:.1f}" for p in peaks), f"{max(peaks):.1f}", ratio,
            rep.get("errors_source", "telemetry"), rep.get("ended", "?")[:48]]


def _compare(cond: str, mission: str, a: argparse.Namespace, work: Path, rows: common.Table) -> str:
    """Sim and fly for each seed (their rows added to `rows`); the verdict on the medians."""
    worst: dict[str, list[float]] = {"sim": [], "fly": []}
    ok_truth = True
    for seed in (int(x) for x in a.seeds.split(",")):
        flags = (*CONDITIONS[cond], "--seed", str(seed))
        print(f"{cond} {mission} seed {seed}: mlcs sim, then mlcs fly against mlcs sitl at x{a.speed_factor:g} ...",
              file=sys.stderr, flush=True)
        tag = f"{cond}-{mission}-{seed}"
        srep = sim(mission, flags, a.duration, work / f"{tag}-sim")
        frep = fly(mission, a.speed_factor, a.duration, work / f"{tag}-fly",
                   sitl_flags=flags, mission_s=float(srep.get("duration_s") or 200.0))
        worst["sim"].append(max(peaks_mm(srep)))
        worst["fly"].append(max(peaks_mm(frep)))
        ok_truth &= frep.get("errors_source") == "truth"
        rows.add(*_row(cond, mission, seed, "mlcs sim", srep, "—"))
        rows.add(*_row(cond, mission, seed, f"mlcs fly + mlcs sitl x{a.speed_factor:g}", frep,
                       f"{worst['fly'][-1] / worst['sim'][-1]:.2f}× of sim"))
    f_med, s_med = statistics.median(worst["fly"]), statistics.median(worst["sim"])
    ok = f_med / s_med <= TARGET_RATIO and ok_truth
    return (f"{cond} {mission}: median worst peak {f_med:.1f} mm vs {s_med:.1f} mm = {f_med / s_med:.2f}× "
            f"{'ok' if ok else 'MISSED'}")


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--conditions", default="lab,field")
    ap.add_argument("--missions", default="circle-yaw,line-pitch")
    ap.add_argument("--speed-factor", type=float, default=2.0, help="of the SITL vehicles and mlcs fly")
    ap.add_argument("--duration", type=float, default=None, help="mission seconds (default: the whole mission)")
    ap.add_argument("--seeds", default="1,2,3", help="comma-separated; the target compares medians over them")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run folders here (default: a temp dir)")
    a = ap.parse_args(argv)
    flags_note = "; ".join(f"{c}: {' '.join(CONDITIONS[c])}" for c in a.conditions.split(","))
    rows = common.Table("flights", COLUMNS, live=True, title=f"peak errors after T0 on truth, mm ({flags_note})")
    verdicts = []
    with common.start(a) as run:
        work = a.keep or Path(tempfile.mkdtemp(prefix="fly-vs-sim-"))
        try:
            for cond in a.conditions.split(","):
                for mission in a.missions.split(","):
                    verdicts.append(_compare(cond, mission, a, work, rows))
        finally:
            if a.keep is None:
                shutil.rmtree(work, ignore_errors=True)
        run.show(rows)
        print(f"\nTarget (issue 8): fly within {TARGET_RATIO:g}× of sim, medians over seeds {a.seeds}:")
        print("\n".join(f"- {v}" for v in verdicts))
        if a.keep is not None:
            print(f"run folders in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
