"""`mlcs fly` with formations of N > 3 against `mlcs sitl --count N` (docs/design.md §5.8):
judged on the SITL vehicles' ground truth, every vehicle landed and disarmed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from test_fly import _children, free_tcp_port, quick_mission, run_folder

from ground_station.formation.batch import inverse_many
from ground_station.outputs.run_log import read_timeseries
from ground_station.planner.mission import load_mission
from vehicle_sitl.testing.sitl_fleet import MavClient
from vehicle_sitl.testing.zenoh_helpers import ROOT

GOAL_M = 0.010
ANGLES = ("phi_F", "theta_F", "psi_F", "beta_F")


def _fleet(fleet_factory, count: int, speed: float):
    port = free_tcp_port()
    fleet = fleet_factory(count, speed_factor=speed, extra=["--zenoh", f"tcp/127.0.0.1:{port}"])
    fleet.zenoh_port = port
    return fleet


def _fly(fleet, tmp_path: Path, mission: str, *extra: str, timeout: float) -> subprocess.CompletedProcess:
    """`mlcs fly` with its default vehicle URLs replaced by the fleet's ports, one per vehicle."""
    return subprocess.run(_fly_cmd(fleet, tmp_path, mission, *extra), capture_output=True, text=True,
                          timeout=timeout)


def _fly_cmd(fleet, tmp_path: Path, mission: str, *extra: str) -> list[str]:
    cmd = [sys.executable, "-m", "ground_station.cli.fly", mission, "--speed-factor", str(fleet.speed_factor),
           "--runs", str(tmp_path / "runs"), "--listen", f"tcp/127.0.0.1:{fleet.zenoh_port}", "--no-mcap"]
    for i in range(fleet.count):
        cmd += ["--vehicle", f"udpin://127.0.0.1:{fleet.api_remote_port(i)}"]
    return cmd + list(extra)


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


@pytest.mark.serial
@pytest.mark.sitl
@pytest.mark.timeout(240)
def test_tetrahedron_flies_over_mavlink_within_10_mm(fleet_factory, tmp_path):
    """The first 20 s (two thirds of a pitch period, judged after T0 = 5 s), assembled in 6 s
    instead of 20 to save the suite's time: the formation's trajectory is the shipped mission's."""
    fleet = _fleet(fleet_factory, 4, 2.0)
    r = _fly(fleet, tmp_path, str(quick_mission(tmp_path, "tetrahedron")), "--duration", "20", timeout=200)
    report = check_flight(r, fleet, tmp_path, "tetrahedron")
    assert_within_goal(report, "tetrahedron")
    # the apex is judged too, on its own truth: z4_F's peak measured 0.76 mm, 0.95 mm with a CPU
    # hog (x4_F, y4_F: 2.8-3.5 mm); a third of the one and three times the other
    assert 0.00025 < report["errors"]["z4_F"]["peak"] < 0.003, report["errors"]["z4_F"]


def test_more_vehicles_than_the_mission_names_are_refused(tmp_path):
    cmd = [sys.executable, "-m", "ground_station.cli.fly", "circle-yaw", "--runs", str(tmp_path / "runs")]
    for _ in range(4):
        cmd += ["--vehicle", f"udpin://127.0.0.1:{free_tcp_port()}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "circle-yaw flies 3 vehicles, got 4 URLs" in r.stderr, r.stderr
    assert not (tmp_path / "runs").exists()                              # refused before anything started


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("name, count", [("hexagon", 6), ("grid-9", 9)])
def test_hexagon_and_grid_fly_over_mavlink_within_10_mm(fleet_factory, tmp_path, name, count):
    fleet = _fleet(fleet_factory, count, 1.0)
    r = _fly(fleet, tmp_path, name, "--duration", "60", timeout=500)
    assert_within_goal(check_flight(r, fleet, tmp_path, name), name)


def _fly_and_kill(fleet, tmp_path: Path, mission: Path, robot: int, after_s: float
                  ) -> tuple[subprocess.CompletedProcess, int]:
    """`mlcs fly MISSION`, and SIGKILL the process of the vehicle flying `robot` `after_s` into
    the mission (the assignment, on the status lines before arming, says which); returns its
    sysid too."""
    cmd = _fly_cmd(fleet, tmp_path, str(mission), "--duration", "60")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("[mission] phase mission" in ln for ln in lines):
            time.sleep(0.1)
        assigned = next(ln for ln in lines if "robots flown by vehicles:" in ln)
        pairs = dict(p.split(" <- ") for p in assigned.split("vehicles: ", 1)[1].strip().split(", "))
        sysid = int(pairs[str(robot)])
        time.sleep(after_s / fleet.speed_factor)
        os.kill(_children(fleet.proc.pid)[sysid - 1], signal.SIGKILL)     # instance sysid - 1
        out = proc.stdout.read()
        proc.wait(timeout=400)
        reader.join(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    return subprocess.CompletedProcess(cmd, proc.returncode, out, "".join(lines)), sysid


def _check_flown_on(r, fleet, tmp_path: Path, lost: int, flown: int) -> dict:
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert report["ended"] == "completed" and report["landed"] and report["errors_source"] == "truth"
    assert [d["sysid"] for d in report["vehicles_lost"]] == [lost]
    (reshape,) = report["reshapes"]
    assert reshape["lost"] == [lost]
    series = read_timeseries(run_folder(tmp_path))
    end = series.t > series.t[-1] - 5.0
    assert sum(np.isfinite(series.xi_d[end, 3 * k]).all() for k in range(series.robots)) == flown
    states = armed_states(fleet)
    assert lost not in states and len(states) == fleet.count - 1 and not any(states.values()), states
    for v, e in report["errors"].items():
        if v not in ANGLES and v != "rot":
            assert e["peak"] < GOAL_M, (v, e)
    return report


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_hexagon_flies_on_with_five_when_a_vehicle_is_killed(fleet_factory, tmp_path):
    """on_loss = "reshape": the vehicle flying robot 2 (a corner of the paper's triangle)
    SIGKILLed mid-mission; the other five fly on and land, judged on truth."""
    fleet = _fleet(fleet_factory, 6, 1.0)
    text = (ROOT / "ground_station" / "missions" / "hexagon.toml").read_text()
    (tmp_path / "hexagon.toml").write_text(text.replace("vehicles = 6\n", 'vehicles = 6\non_loss = "reshape"\n'))
    r, lost = _fly_and_kill(fleet, tmp_path, tmp_path / "hexagon.toml", 2, 12.0)
    report = _check_flown_on(r, fleet, tmp_path, lost, 5)
    assert report["reshapes"][0]["robots_left"] == [2]
    assert report["reshapes"][0]["spares"] == []


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_the_spare_takes_a_killed_vehicles_vertex(fleet_factory, tmp_path):
    """hexagon-spare (7 vehicles): the vehicle flying robot 3 SIGKILLed mid-mission, the spare
    (robot 7's vehicle) takes its vertex. (Robot 3: a corner whose neighbours' paths keep clear of
    where it was lost; robots 1, 4 and 6 of the turning hexagon sweep through theirs, which the
    flight refuses: tests/test_reshape.py.)"""
    fleet = _fleet(fleet_factory, 7, 1.0)
    r, lost = _fly_and_kill(fleet, tmp_path, ROOT / "ground_station" / "missions" / "hexagon-spare.toml", 3, 12.0)
    report = _check_flown_on(r, fleet, tmp_path, lost, 6)
    (spare,) = report["reshapes"][0]["spares"]
    assert spare["robot"] == 3 and spare["vehicle"] == report["assignment"]["7"]
    assert spare["until_mission_time_s"] < 60.0
