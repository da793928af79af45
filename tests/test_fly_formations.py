"""`mlcs fly` with formations of N > 3 against `mlcs sitl --count N` (docs/design.md §5.8):
judged on the SITL vehicles' ground truth, every vehicle landed and disarmed."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from ground_station.formation.batch import inverse_many
from ground_station.planner.mission import load_mission
from sitl_fleet import MavClient
from test_fly import free_tcp_port, run_folder
from zenoh_helpers import ROOT

pytestmark = pytest.mark.sitl

GOAL_M = 0.010
ANGLES = ("phi_F", "theta_F", "psi_F", "beta_F")


def _fleet(fleet_factory, count: int, speed: float):
    port = free_tcp_port()
    fleet = fleet_factory(count, speed_factor=speed, extra=["--zenoh", f"tcp/127.0.0.1:{port}"])
    fleet.zenoh_port = port
    return fleet


def _fly(fleet, tmp_path: Path, mission: str, *extra: str, timeout: float) -> subprocess.CompletedProcess:
    """`mlcs fly` with its default vehicle URLs replaced by the fleet's ports, one per vehicle."""
    cmd = [sys.executable, "-m", "ground_station.fly_cli", mission, "--speed-factor", str(fleet.speed_factor),
           "--runs", str(tmp_path / "runs"), "--listen", f"tcp/127.0.0.1:{fleet.zenoh_port}", "--no-mcap"]
    for i in range(fleet.count):
        cmd += ["--vehicle", f"udpin://127.0.0.1:{fleet.api_remote_port(i)}"]
    return subprocess.run(cmd + list(extra), capture_output=True, text=True, timeout=timeout)


def armed_states(fleet, seconds: float = 1.5) -> dict[int, bool]:
    """Whether each vehicle says it is armed, from the heartbeats a GCS hears on the GCS port."""
    c = MavClient(fleet.gcs_remote_port, sysid=0)
    out: dict[int, bool] = {}
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline or (len(out) < fleet.count and time.monotonic() < deadline + 3.0):
        m = c.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
        if m is not None:
            out[m.get_srcSystem()] = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    c.close()
    return out


def assert_within_goal(report: dict, mission_name: str) -> None:
    """Every length variable within GOAL_M peak on truth, every angle within GOAL_M at the
    formation's largest lever arm (the offsets of its desired positions from x_F, y_F, z_F)."""
    m = load_mission(mission_name)
    q_d, _, _ = m.desired_many(np.linspace(0.0, m.duration_s, 400))
    offsets = (inverse_many(q_d) - np.tile(q_d[:, 0:3], m.vehicles)).reshape(len(q_d), m.vehicles, 3)
    arm = float(np.linalg.norm(offsets, axis=2).max())
    for v in m.variables:
        bound = GOAL_M / arm if v in ANGLES else GOAL_M
        assert report["errors"][v]["peak"] < bound, (v, report["errors"][v], bound)


def check_flight(r: subprocess.CompletedProcess, fleet, tmp_path: Path, mission: str) -> dict:
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    folder = run_folder(tmp_path)
    report = json.loads((folder / "report.json").read_text())
    assert report["ended"] == "completed" and report["errors_source"] == "truth", report.get("performance")
    assert set(report["vehicles"]) == {str(i) for i in range(1, fleet.count + 1)}
    rates = report["performance"]["setpoint_rate_hz"]
    assert len(rates) == fleet.count and min(rates.values()) > 45.0, rates
    for i in range(1, fleet.count + 1):
        assert (folder / f"vehicle{i}.tlog").stat().st_size > 0
    states = armed_states(fleet)
    assert len(states) == fleet.count and not any(states.values()), states
    return report


@pytest.mark.timeout(240)
def test_tetrahedron_flies_over_mavlink_within_10_mm(fleet_factory, tmp_path):
    """The first 30 s (one pitch period, judged after T0 = 7.5 s), assembled in 8 s instead of 20
    to save the suite's time: the formation's trajectory is the shipped mission's."""
    fleet = _fleet(fleet_factory, 4, 2.0)
    text = (ROOT / "ground_station" / "missions" / "tetrahedron.toml").read_text()
    assert "assembly_s = 20.0" in text
    (tmp_path / "tetrahedron.toml").write_text(text.replace("assembly_s = 20.0", "assembly_s = 8.0"))
    r = _fly(fleet, tmp_path, str(tmp_path / "tetrahedron.toml"), "--duration", "30", timeout=200)
    report = check_flight(r, fleet, tmp_path, "tetrahedron")
    assert_within_goal(report, "tetrahedron")
    assert report["errors"]["z4_F"]["peak"] > 0.0                      # the apex is judged too


def test_more_vehicles_than_the_mission_names_are_refused(tmp_path):
    cmd = [sys.executable, "-m", "ground_station.fly_cli", "circle-yaw", "--runs", str(tmp_path / "runs")]
    for _ in range(4):
        cmd += ["--vehicle", f"udpin://127.0.0.1:{free_tcp_port()}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "circle-yaw flies 3 vehicles, got 4 URLs" in r.stderr, r.stderr
    assert not (tmp_path / "runs").exists()                              # refused before anything started


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("name, count", [("hexagon", 6), ("grid-9", 9)])
def test_hexagon_and_grid_fly_over_mavlink_within_10_mm(fleet_factory, tmp_path, name, count):
    fleet = _fleet(fleet_factory, count, 1.0)
    r = _fly(fleet, tmp_path, name, "--duration", "60", timeout=500)
    assert_within_goal(check_flight(r, fleet, tmp_path, name), name)
