"""The paper's missions on three real PX4 SITL (SIH) vehicles and on three `mlcs sitl` vehicles,
with and without the adaptive compensation: peak formation errors after T0, side by side.

PX4 navigates on SIH's GPS (PX4's default EKF2 set-up) or on motion capture made of SIH's truth
(`mlcs px4-sih --navigation mocap`), `mlcs sitl` on its ideal estimate or its mocap preset.
Both fleets start from the same homes (the positioning triangle, which that mission only translates) at the same speed
factor, and `mlcs fly` runs unchanged against each. Errors are on ground truth (SIH's
HIL_STATE_QUATERNION via `mlcs px4-sih --truth`; `mlcs sitl`'s own truth) and, beside them, on
what the ground station saw (PX4's EKF2 estimate; our vehicles' ideal estimate). With
`--imu-noise-scales 1,0.25` each PX4 row is flown again with SIH's IMU noise scaled (a build with
the SIH noise patch of docs/guide/real-drones.md): how much of PX4 SIH's error is its simulated IMU. Needs PX4_DIR.

    PX4_DIR=/path/to/PX4-Autopilot .venv/bin/python -m benchmarks.px4_vs_sitl [--missions ...]
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.sitl_flight import ROOT, fly
from ground_station.planner.mission import load_mission
from vehicle_sitl.px4.sih import Px4SihFleet, px4_dir
from vehicle_sitl.testing.sitl_fleet import free_tcp_port

HOMES = [(0.0, 0.0), (-2.0, 0.0), (-1.0, -1.732)]   # the positioning triangle: it only translates
SITL_POSITIONS = ";".join(f"{e:g},{n:g}" for e, n in HOMES)
LABELS = {"px4": "PX4 SIH, GPS", "px4-mocap": "PX4 SIH, mocap", "sitl": "mlcs sitl", "sitl-mocap": "mlcs sitl, mocap"}
VARS = ("x_F", "y_F", "z_F", "psi_F", "p_F", "q_F")


def fly_px4(mission: str, k: float, compensation: str, runs: Path, navigation: str = "gps",
            imu_noise_scale: float = 1.0) -> dict:
    """One flight of `mlcs fly` against three fresh PX4 SIH instances navigating on `navigation`
    (px4_sih.NAVIGATION_PARAMS), SIH's IMU noise scaled by `imu_noise_scale`; the report.json dict."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    runs.mkdir(parents=True, exist_ok=True)
    with Px4SihFleet(count=3, root=px4_dir(), positions=HOMES, speed_factor=k, truth=True,
                     truth_endpoint=endpoint, navigation=navigation, imu_noise_scale=imu_noise_scale) as fleet:
        cmd = [sys.executable, "-m", "ground_station.cli.fly", mission,
               *sum((["--vehicle", inst.vehicle_url] for inst in fleet.instances), []),
               "--speed-factor", f"{k:g}", "--listen", endpoint, "--runs", str(runs), "--no-mcap",
               "--compensation", compensation]
        with open(runs / "fly_cli.stderr", "w") as err:
            proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err)
            try:
                proc.wait(timeout=(load_mission(mission).duration_s + 150.0) / k)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGINT)          # fly_cli lands the fleet on SIGINT
                proc.wait(timeout=60.0)
    report = runs / "latest" / "report.json"
    if not report.exists():                             # refused before anything armed
        last = (runs / "fly_cli.stderr").read_text().strip().splitlines()[-1:] or ["no report"]
        return {"ended": last[0], "errors": None, "errors_estimated": None}
    return json.loads(report.read_text())


def _peaks(errors: dict | None) -> list[str]:
    out = []
    for v in VARS:
        peak = (errors or {}).get(v, {}).get("peak")
        out.append("—" if peak is None else (f"{peak * 57.29578:.1f}°" if v == "psi_F" else f"{peak * 1000:.0f}"))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.px4_vs_sitl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--missions", default="positioning,line-pitch,circle-yaw",
                    help="shipped mission names or TOML files (e.g. a copy with other [gains]), comma-separated")
    ap.add_argument("--vehicles", default="px4,px4-mocap,sitl,sitl-mocap",
                    help="px4 (EKF2 on SIH's GPS), px4-mocap (on motion capture), sitl (ideal estimate), "
                         "sitl-mocap (mlcs sitl --sensors mocap)")
    ap.add_argument("--compensation", default="none,adaptive")
    ap.add_argument("--speed-factor", type=float, default=1.0)
    ap.add_argument("--sitl-speed-factor", type=float, default=None,
                    help="mlcs sitl's speed factor (default: --speed-factor; its figures are in simulation time)")
    ap.add_argument("--imu-noise-scales", default="1",
                    help="PX4 rows for each of these scales of SIH's IMU noise (1: upstream SIH; others need "
                         "the SIH noise patch of docs/guide/real-drones.md)")
    ap.add_argument("--keep", type=Path,
                    help="keep each flight's run folders under this directory (default: discarded)")
    a = ap.parse_args(argv)
    px4_dir()                                            # refuse at once without a PX4 build
    scales = [float(x) for x in a.imu_noise_scales.split(",")]
    jobs = [(m, v, c, n) for m in a.missions.split(",") for v in a.vehicles.split(",")
            for n in (scales if v.startswith("px4") else [1.0]) for c in a.compensation.split(",")]
    k_sitl = a.sitl_speed_factor or a.speed_factor
    print(f"{len(jobs)} flights (PX4 at x{a.speed_factor:g}, mlcs sitl at x{k_sitl:g}), one at a time: "
          "peak errors after T0, mm (ψ_F in degrees); truth | what the ground station saw", flush=True)
    head = " | ".join(f"{v} truth | {v} seen" for v in VARS)
    print(f"| mission | vehicles | compensation | {head} | ended | wall s |")
    print("|" + "|".join("---" for _ in range(6 + 2 * len(VARS))) + "|", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        for i, (mission, vehicles, comp, noise) in enumerate(jobs):
            runs = (a.keep or Path(tmp)) / f"{i}-{Path(mission).stem}-{vehicles}-{comp}-imu{noise:g}"
            t0 = time.monotonic()
            label = LABELS[vehicles] + (f", IMU noise x{noise:g}" if noise != 1.0 else "")
            if vehicles.startswith("px4"):
                rep = fly_px4(mission, a.speed_factor, comp, runs, "mocap" if vehicles == "px4-mocap" else "gps", noise)
            else:
                sensors = ("--sensors", "mocap") if vehicles == "sitl-mocap" else ()
                rep = fly(mission, k_sitl, None, runs, sitl_flags=("--positions", SITL_POSITIONS, *sensors),
                          fly_flags=("--compensation", comp, "--no-mcap"), mission_s=load_mission(mission).duration_s)
            truth = rep["errors"] if rep.get("errors_source") == "truth" else None
            cells = [c for pair in zip(_peaks(truth), _peaks(rep.get("errors_estimated"))) for c in pair]
            print(f"| {mission} | {label} | {comp} | {' | '.join(cells)} "
                  f"| {rep['ended'][:48]} | {time.monotonic() - t0:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
