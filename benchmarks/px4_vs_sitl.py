"""The paper's missions on three PX4 SITL (SIH) vehicles and on three `mlcs sitl`, side by side.

With and without the adaptive compensation: peak formation errors after T0. PX4 navigates on
SIH's GPS (PX4's default EKF2 set-up) or on motion capture made of SIH's truth (`mlcs px4-sih
--navigation mocap`), `mlcs sitl` on its ideal estimate or its mocap preset. Both fleets start
from the same homes (the positioning triangle, which that mission only translates) at the same
speed factor, and `mlcs fly` runs unchanged against each (benchmarks.sitl_flight). Errors are on
ground truth (SIH's HIL_STATE_QUATERNION via `mlcs px4-sih --truth`; `mlcs sitl`'s own truth)
and, beside them, on what the ground station saw (PX4's EKF2 estimate; our vehicles' ideal
estimate). With `--imu-noise-scales 1,0.25` each PX4 row is flown again with SIH's IMU noise
scaled (a build with the SIH noise patch of docs/guide/real-drones.md): how much of PX4 SIH's error is its simulated
IMU. Needs PX4_DIR.

    PX4_DIR=/path/to/PX4-Autopilot .venv/bin/python -m benchmarks px4_vs_sitl [--missions ...] [--csv PATH]
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks import common
from benchmarks.sitl_flight import fly, run_fly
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
    with Px4SihFleet(count=3, root=px4_dir(), positions=HOMES, speed_factor=k, truth=True,
                     truth_endpoint=endpoint, navigation=navigation, imu_noise_scale=imu_noise_scale) as fleet:
        args = [mission, *sum((["--vehicle", inst.vehicle_url] for inst in fleet.instances), []),
                "--speed-factor", f"{k:g}", "--listen", endpoint, "--runs", str(runs), "--no-mcap",
                "--compensation", compensation]
        return run_fly(args, runs, (load_mission(mission).duration_s + 150.0) / k, grace_s=60.0)


def _peaks(errors: dict | None) -> list[str]:
    out = []
    for v in VARS:
        peak = (errors or {}).get(v, {}).get("peak")
        out.append("—" if peak is None else (f"{peak * 57.29578:.1f}°" if v == "psi_F" else f"{peak * 1000:.0f}"))
    return out


def _jobs(a) -> list[tuple[str, str, str, float]]:
    scales = [float(x) for x in a.imu_noise_scales.split(",")]
    return [(m, v, c, n) for m in a.missions.split(",") for v in a.vehicles.split(",")
            for n in (scales if v.startswith("px4") else [1.0]) for c in a.compensation.split(",")]


def _flight(a, mission: str, vehicles: str, comp: str, noise: float, runs: Path) -> dict:
    if vehicles.startswith("px4"):
        return fly_px4(mission, a.speed_factor, comp, runs, "mocap" if vehicles == "px4-mocap" else "gps", noise)
    sensors = ("--sensors", "mocap") if vehicles == "sitl-mocap" else ()
    return fly(mission, a.sitl_speed_factor or a.speed_factor, None, runs,
               sitl_flags=("--positions", SITL_POSITIONS, *sensors),
               fly_flags=("--compensation", comp, "--no-mcap"), mission_s=load_mission(mission).duration_s)


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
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
    jobs = _jobs(a)
    head = [c for v in VARS for c in (f"{v} truth", f"{v} seen")]
    table = common.Table("flights", ["mission", "vehicles", "compensation", *head, "ended", "wall s"], live=True,
                         title=f"{len(jobs)} flights (PX4 at x{a.speed_factor:g}, mlcs sitl at "
                               f"x{a.sitl_speed_factor or a.speed_factor:g}), one at a time: peak errors after T0, "
                               "mm (ψ_F in degrees); truth | what the ground station saw")
    with common.start(a) as run, tempfile.TemporaryDirectory() as tmp:
        for i, (mission, vehicles, comp, noise) in enumerate(jobs):
            runs = (a.keep or Path(tmp)) / f"{i}-{Path(mission).stem}-{vehicles}-{comp}-imu{noise:g}"
            t0 = time.monotonic()
            label = LABELS[vehicles] + (f", IMU noise x{noise:g}" if noise != 1.0 else "")
            rep = _flight(a, mission, vehicles, comp, noise, runs)
            truth = rep["errors"] if rep.get("errors_source") == "truth" else None
            cells = [c for pair in zip(_peaks(truth), _peaks(rep.get("errors_estimated"))) for c in pair]
            table.add(mission, label, comp, *cells, rep["ended"][:48], f"{time.monotonic() - t0:.0f}")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
