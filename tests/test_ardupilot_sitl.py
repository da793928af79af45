"""`mlcs ardupilot-sitl`: real ArduCopter SITL instances from $AP_DIR as a development peer.

The tests marked ardupilot start real ArduCopter processes (`make test-ardupilot`,
docs/guide/real-drones.md) and are skipped where AP_DIR is unset; the others check what is
refused before anything starts."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bridge.mavlink.dialect import mavlink, mavutil
from bridge.mavlink.frames import geodetic_to_ned
from vehicle_sitl.ardupilot.sitl import RC_IN_BASE, ArduCopterSitlFleet, ArduPilotSitlError, ap_dir
from vehicle_sitl.peer import udp_binds
from vehicle_sitl.testing.zenoh_helpers import ROOT

HAVE_AP = bool(os.environ.get("AP_DIR"))
needs_ap = pytest.mark.skipif(
    not HAVE_AP, reason="AP_DIR is unset: build ArduCopter SITL (docs/guide/real-drones.md) and set AP_DIR to run it")


def test_a_missing_build_is_refused_with_what_to_do(tmp_path, monkeypatch):
    monkeypatch.delenv("AP_DIR", raising=False)
    with pytest.raises(ArduPilotSitlError, match="set AP_DIR"):
        ap_dir()
    with pytest.raises(ArduPilotSitlError, match="build/sitl/bin/arducopter not found"):
        ap_dir(tmp_path)
    with pytest.raises(ArduPilotSitlError, match="--count must be"):
        ArduCopterSitlFleet(count=0, root=tmp_path).check()
    env = {k: v for k, v in os.environ.items() if k != "AP_DIR"}
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "ardupilot-sitl", "--count", "3"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "set AP_DIR" in r.stderr, r.stderr


def _heartbeat_and_param(port: int, sysid: int, name: str) -> tuple[object, float | None, object]:
    """(HEARTBEAT, the value of parameter `name`, HOME_POSITION or GPS_GLOBAL_ORIGIN) of the
    instance sending to `port`, asked as a GCS asks."""
    c = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=254)
    try:
        hb = c.recv_match(type="HEARTBEAT", blocking=True, timeout=10)
        value = None
        for _ in range(5):
            c.mav.param_request_read_send(sysid, 1, name.encode(), -1)
            m = c.recv_match(type="PARAM_VALUE", blocking=True, timeout=2)
            if m is not None and m.param_id.rstrip("\x00") == name:
                value = m.param_value
                break
        c.mav.command_long_send(sysid, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
        home = c.recv_match(type="HOME_POSITION", blocking=True, timeout=5)
        return hb, value, home
    finally:
        c.close()


@pytest.mark.ardupilot
@needs_ap
def test_three_instances_on_loopback_ready_spaced_and_stopped():
    fleet = ArduCopterSitlFleet(count=3, root=ap_dir(), params={"FS_GCS_ENABLE": "1"})
    with fleet:
        assert all(inst.ready for inst in fleet.instances)
        homes = []
        for inst in fleet.instances:
            hb, fs_gcs, home = _heartbeat_and_param(inst.api_port, inst.sysid, "FS_GCS_ENABLE")
            assert hb is not None and hb.get_srcSystem() == inst.sysid
            assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == mavlink.MAV_TYPE_QUADROTOR
            assert fs_gcs == 1.0                                        # --param reached the vehicle
            assert home is not None
            homes.append((home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1e3))
            outside = [(a, p) for a, p in udp_binds(inst.process.pid)
                       if not a.startswith("127.") and p != RC_IN_BASE + 10 * inst.instance]
            assert outside == []
        for k in (1, 2):                                                 # 3 m east of the one before
            north, east, _ = geodetic_to_ned(*homes[k], *homes[k - 1])
            assert abs(east - 3.0) < 0.05 and abs(north) < 0.05, (north, east)
        pids = [inst.process.pid for inst in fleet.instances]
    for pid in pids:
        assert not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"
