"""The pre-flight audit, `mlcs check` (issue 10): PX4's failsafe parameters and each vehicle's
state read over MAVLink, one table, and a refusal (exit 2, vehicle and reason named) for what
would hurt a formation; against `mlcs sitl` processes, and its rules on readings made here."""

from __future__ import annotations

import struct
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from ground_station.fleets.mavlink.preflight import Reading, audit, homes_enu
from ground_station.planner.mission import load_mission
from vehicle_sitl.testing.sitl_fleet import MavClient, free_tcp_port, free_udp_port
from vehicle_sitl.testing.zenoh_helpers import ROOT

SAFE = {"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 1.0, "NAV_DLL_ACT": 0, "GF_ACTION": 1, "GF_MAX_HOR_DIST": 100.0,
        "GF_MAX_VER_DIST": 20.0, "MIS_TAKEOFF_ALT": 2.0, "COM_LOW_BAT_ACT": 0}


def _reading(**params) -> Reading:
    return Reading("udpin://x", sysid=1, params={**SAFE, **params}, home=(47.397742, 8.545594, 488.0),
                   position=True, gps_fix=3, satellites=12, battery=0.9)


def _refusals(r: Reading, mission=None) -> list[str]:
    return [f.refusal for f in audit(r, mission, np.zeros(3)) if f.refusal]


@pytest.mark.parametrize("action, refused", [(0, True), (1, True), (3, True), (4, False), (5, False), (6, True)])
def test_offboard_loss_must_hold_or_land(action, refused):
    got = _refusals(_reading(COM_OBL_RC_ACT=action))
    assert bool(got) == refused, got
    if refused:
        assert "COM_OBL_RC_ACT" in got[0] and f"{action} (" in got[0]


def test_mission_checks():
    circle = load_mission("circle-yaw")
    assert _refusals(_reading(), circle) == []
    low = _refusals(_reading(MIS_TAKEOFF_ALT=0.3), circle)
    assert len(low) == 1 and "below the mission's floor" in low[0]
    fence = _refusals(_reading(GF_ACTION=2, GF_MAX_HOR_DIST=3.0), circle)      # circle-yaw flies ~4 m out
    assert len(fence) == 1 and "GF_MAX_HOR_DIST 3 m < the mission's" in fence[0] and "(Hold)" in fence[0]
    assert _refusals(_reading(GF_ACTION=1, GF_MAX_HOR_DIST=3.0), circle) == []   # Warning never takes it away
    assert _refusals(_reading(GF_ACTION=3, GF_MAX_HOR_DIST=0.0), circle) == []   # 0: no horizontal limit
    vertical = _refusals(_reading(GF_ACTION=5, GF_MAX_VER_DIST=1.0), circle)
    assert len(vertical) == 1 and "GF_MAX_VER_DIST 1 m" in vertical[0]


def test_state_checks_and_homes():
    r = _reading()
    r.position = False
    assert any("no position estimate" in x for x in _refusals(r))
    far = Reading("b", sysid=2, home=(47.397742 + 10 / 111195.0, 8.545594, 488.0))   # 10 m north
    homes = homes_enu([_reading(), far], None)
    assert np.allclose(homes[0], 0.0) and homes[1] == pytest.approx((0.0, 10.0, 0.0), abs=0.01)


def _check(fleet, *args: str) -> subprocess.CompletedProcess:
    urls = [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(3)]
    cmd = [sys.executable, "-m", "ground_station.cli", "check", *args]
    for u in urls:
        cmd += ["--vehicle", u]
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=60)


def test_check_against_sitl_vehicles(fleet_factory, tmp_path):
    fleet = fleet_factory(3, speed_factor=5.0)
    ok = _check(fleet, "circle-yaw")
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "5 (Hold)" in ok.stdout and "fix type 3" in ok.stdout and "every vehicle passes" in ok.stdout
    for sysid, name, value in ((2, "COM_OBL_RC_ACT", 3), (3, "GF_ACTION", 2), (3, "GF_MAX_HOR_DIST", 2.0)):
        c = MavClient(fleet.api_remote_port(sysid - 1), sysid=sysid)
        assert c.wait("HEARTBEAT", timeout=5)
        if isinstance(value, float):
            c.mav.param_set_send(sysid, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
        else:                                          # PX4's bytewise encoding of an INT32
            c.mav.param_set_send(sysid, 1, name.encode(), struct.unpack("<f", struct.pack("<i", value))[0],
                                 mav.MAV_PARAM_TYPE_INT32)
        assert c.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout=3), name
        c.close()
    bad = _check(fleet, "circle-yaw")
    assert bad.returncode == 2, bad.stdout + bad.stderr
    assert "REFUSED: vehicle 2: COM_OBL_RC_ACT is 3 (Return)" in bad.stderr, bad.stderr
    assert "REFUSED: vehicle 3: the geofence (Hold) is smaller than the mission: GF_MAX_HOR_DIST 2 m" in bad.stderr
    assert "vehicle 1" not in bad.stderr.replace("REFUSED: vehicle 2", "").replace("REFUSED: vehicle 3", "")
    forced = _check(fleet, "circle-yaw", "--force")
    assert forced.returncode == 0 and "--force" in forced.stdout, forced.stdout + forced.stderr
    # mlcs fly runs the same audit on its own links once the vehicles are healthy, and arms nothing
    fly = subprocess.run([sys.executable, "-m", "ground_station.cli", "fly", "circle-yaw", "--speed-factor", "5",
                          *[a for i in range(3) for a in ("--vehicle", f"udpin://127.0.0.1:{fleet.api_remote_port(i)}")],
                          "--listen", f"tcp/127.0.0.1:{free_tcp_port()}", "--runs", str(tmp_path), "--no-mcap"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert fly.returncode == 2, fly.stdout + fly.stderr
    assert "pre-flight audit refused" in fly.stderr and "REFUSED: vehicle 2: COM_OBL_RC_ACT is 3" in fly.stderr
    assert "REFUSED: vehicle 3: the geofence (Hold)" in (tmp_path / "latest" / "preflight.txt").read_text()
    for i in range(3):
        c = MavClient(fleet.api_remote_port(i), sysid=i + 1)
        assert c.armed(timeout=5) is False
        c.close()
    dead = subprocess.run([sys.executable, "-m", "ground_station.cli", "check", "--timeout", "1", "--vehicle",
                           f"udpin://127.0.0.1:{free_udp_port()}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert dead.returncode == 1 and "could not be read" in dead.stderr, dead.stderr
