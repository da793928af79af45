"""`make demo` / `mlcs demo`: the main job — a 3-vehicle SITL formation flight.

Starts `mlcs sitl --count 3` and flies the paper's circle-yaw mission with `mlcs fly` through
MAVLink and zenoh, at a speed factor so it takes about a minute; then stops the vehicles and
says where the run folder and its plots are.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
from pathlib import Path

from ground_station.cli import fly as fly_cli


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mlcs demo", description=__doc__)
    ap.add_argument("--speed-factor", type=float, default=5.0,
                    help="simulation speed (vehicles and ground station together)")
    ap.add_argument("--mission", default="circle-yaw")
    ap.add_argument("--runs", type=Path, default=Path("runs"))
    a = ap.parse_args(argv)
    k = a.speed_factor
    print(f"mlcs demo: 3 SITL vehicles + mlcs fly {a.mission}, speed factor x{k:g}: the simulation "
          f"runs {k:g}x faster than the wall clock (vehicle time is what the report shows)", flush=True)
    sitl = subprocess.Popen([sys.executable, "-m", "vehicle_sitl", "--count", "3", "--speed-factor", str(k)],
                            stderr=subprocess.DEVNULL)
    try:
        code = fly_cli.main([a.mission, "--speed-factor", str(k), "--runs", str(a.runs)])
    except KeyboardInterrupt:
        code = 130
    finally:
        sitl.send_signal(signal.SIGTERM)
        try:
            sitl.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sitl.kill()
    latest = (a.runs / "latest").resolve()
    if latest.is_dir():
        print(f"mlcs demo: run folder {latest}")
        print(f"mlcs demo: report {latest / 'report.md'}; plots "
              + ", ".join(str(p.name) for p in sorted(latest.glob("*.png"))))
    return code


if __name__ == "__main__":
    sys.exit(main())
