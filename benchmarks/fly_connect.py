"""How long `mlcs fly` takes to connect to three `mlcs sitl` vehicles: its connect phase, wall s.

    .venv/bin/python -m benchmarks fly_connect [--speeds 1,5] [--flights N] [--csv PATH]

The connect phase (the run folder's events.json, from `phase connect` to `phase health`) opens
every link, attaches the bridge, waits for every vehicle's state on zenoh and settles the fleet's
speed factor on what the vehicles announce (ground_station/fleets/mavlink/clock.py), so this is
where announcements that come late show. Each flight flies `positioning` for 1 s of mission at
speed factor K (given) against a fresh fleet (benchmarks.sitl_flight).
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.sitl_flight import fly

MISSION = "positioning"


def connect_wall_s(run_dir: Path) -> float:
    """Wall seconds from the `connect` phase event to the `health` one."""
    events = json.loads((run_dir / "events.json").read_text())
    walls = {e["message"].split()[-1]: e["wall"] for e in events if e["kind"] == "phase"}
    return walls["health"] - walls["connect"]


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--speeds", default="1,5", help="speed factors, comma-separated (default 1,5)")
    p.add_argument("--flights", type=int, default=3, help="flights per speed factor (default 3)")
    a = p.parse_args(argv)
    speeds = [float(s) for s in a.speeds.split(",")]
    table = common.Table("connect", ["speed factor", "flights", "completed", "connect min s", "median s", "max s"],
                         title=f"mlcs fly {MISSION} --duration 1 against three mlcs sitl: the connect phase, wall s",
                         live=True)
    with common.start(a) as run, tempfile.TemporaryDirectory(prefix="mlcs-connect-") as tmp:
        for k in speeds:
            times, completed = [], 0
            for n in range(a.flights):
                runs = Path(tmp) / f"x{k:g}-{n}"
                rep = fly(MISSION, k, 1.0, runs)
                completed += rep.get("ended") == "completed"
                times.append(connect_wall_s((runs / "latest").resolve()))
            table.add(f"{k:g}", a.flights, completed, f"{min(times):.2f}", f"{statistics.median(times):.2f}",
                      f"{max(times):.2f}")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
