"""Are two runs the same flight? Compares two run folders' report.json errors and time series.

    .venv/bin/python -m benchmarks compare_runs RUN_A RUN_B [--tol 1e-9] [--csv PATH]

For checking that a restructuring changed nothing: fly the same mission with two versions of
the code (e.g. `git worktree add /tmp/old <commit>` and, there, `python -m ground_station.cli
sim circle-yaw --out /tmp/old-run`) and compare. Prints one row per report metric group and per
time-series column group with the largest absolute difference; exits 1 above --tol.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from benchmarks import common
from ground_station.outputs.run_log import read_timeseries


def _report_differences(a: dict, b: dict) -> dict[str, float]:
    out: dict[str, float] = {}
    for group, pick in (("errors", lambda r, k, s: r["errors"][k][s]),
                        ("vehicles", lambda r, k, s: r["vehicles"][k]["position"][s])):
        worst = 0.0
        for key in a[group]:
            for stat in ("rms", "peak"):
                x, y = pick(a, key, stat), pick(b, key, stat)
                if x is None or y is None:
                    worst = worst if x == y else math.inf
                else:
                    worst = max(worst, abs(x - y))
        out[f"report.json {group} (rms, peak)"] = worst
    out["report.json samples"] = abs(a["samples"] - b["samples"])
    return out


def _series_differences(a: Path, b: Path) -> dict[str, float]:
    ca, cb = read_timeseries(a).columns(), read_timeseries(b).columns()
    if len(ca["t"]) != len(cb["t"]):
        return {"timeseries rows": math.inf}
    groups: dict[str, float] = {}
    for name in sorted(set(ca) | set(cb)):
        group = name.split("_")[0].rstrip("0123456789")
        if name not in ca or name not in cb:
            groups[f"timeseries {group}*"] = math.inf
            continue
        d = np.abs(ca[name] - cb[name])
        d = np.where(np.isnan(ca[name]) & np.isnan(cb[name]), 0.0, d)
        groups[f"timeseries {group}*"] = max(groups.get(f"timeseries {group}*", 0.0), float(np.nanmax(d, initial=0.0)))
    return groups


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--tol", type=float, default=1e-9)
    args = ap.parse_args(argv)
    with common.start(args) as run:
        ra = json.loads((args.a / "report.json").read_text())
        rb = json.loads((args.b / "report.json").read_text())
        rows = {**_report_differences(ra, rb), **_series_differences(args.a, args.b)}
        table = common.Table("differences", ["compared", "max abs difference"],
                             title=f"{ra['mission']}: {args.a} vs {args.b}")
        for name, d in rows.items():
            table.add(name, f"{d:.3e}")
        run.show(table)
        worst = max(rows.values())
        print(f"largest difference {worst:.3e}: {'the same flight' if worst <= args.tol else 'NOT the same'} "
              f"(tolerance {args.tol:g})")
    return 0 if worst <= args.tol else 1


if __name__ == "__main__":
    raise SystemExit(main())
