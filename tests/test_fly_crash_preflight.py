"""The crash matrix's ground phases (issue 9): `mlcs fly` SIGKILLed while it waits for health
(vehicle 2's GPS failed, PX4's MAV_CMD_INJECT_FAILURE) and while it arms (vehicle 2 behind an
`mlcs relay` with 1.5 s of delay, so its arming takes seconds while the others are armed):
nothing takes off, and every vehicle armed is disarmed by PX4's own pre-flight auto-disarm
(COM_DISARM_PRFLT, 10 s). Real processes on loopback; slow (`make test-slow`)."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time

import pytest
from pymavlink import mavutil
from test_fly import SPEED, _wait_phase, fleet3, fly_cmd  # noqa: F401

from vehicle_sitl.testing.sitl_fleet import MavClient, die_with_tests, free_udp_port, gcs_messages

mav = mavutil.mavlink
PREFLIGHT_DISARM_S = 10.0      # COM_DISARM_PRFLT: an armed vehicle that never takes off is disarmed


def _watch(fleet, seconds: float, until_disarmed_s: float = 0.0) -> dict[int, dict]:
    """Per vehicle over `seconds` (wall) and then, up to `until_disarmed_s` more, until all
    three were heard disarmed (the event, however slow the host): ever armed, the highest
    altitude seen, armed at the end."""
    seen: dict[int, dict] = {}
    end = time.monotonic() + seconds
    for m in gcs_messages(fleet, seconds + until_disarmed_s):
        d = seen.setdefault(m.get_srcSystem(), {"ever_armed": False, "max_alt": 0.0, "armed": None})
        if m.get_type() == "HEARTBEAT":
            d["armed"] = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            d["ever_armed"] |= d["armed"]
        elif m.get_type() == "LOCAL_POSITION_NED":
            d["max_alt"] = max(d["max_alt"], -m.z)
        if time.monotonic() > end and len(seen) == 3 and all(d["armed"] is False for d in seen.values()):
            break
    return seen


def _kill_in(fly: subprocess.Popen, tmp_path, phase: str, after_s: float) -> None:
    try:
        assert _wait_phase(tmp_path, phase, 60.0), f"never reached {phase}"
        time.sleep(after_s)
        assert (tmp_path / "runs" / "latest" / "phase").read_text().strip() == phase, "left the phase too soon"
        os.killpg(fly.pid, signal.SIGKILL)
        fly.wait(10)
    finally:
        if fly.poll() is None:
            os.killpg(fly.pid, signal.SIGKILL)
            fly.wait()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ground_station_killed_while_waiting_for_health_arms_nothing(fleet3, tmp_path):  # noqa: F811
    c = MavClient(fleet3.api_remote_port(1), sysid=2)
    assert c.wait("HEARTBEAT", timeout=5)
    c.mav.param_set_send(2, 1, b"SYS_FAILURE_EN", struct.unpack("<f", struct.pack("<i", 1))[0],
                         mav.MAV_PARAM_TYPE_INT32)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN", timeout=3)
    assert c.command(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_GPS, mav.FAILURE_TYPE_OFF) == 0
    c.close()
    fly = subprocess.Popen(fly_cmd(fleet3, tmp_path, "circle-yaw"), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True, preexec_fn=die_with_tests)
    _kill_in(fly, tmp_path, "health", 1.0)
    seen = _watch(fleet3, 2.0)
    assert set(seen) == {1, 2, 3}, seen
    assert all(not d["ever_armed"] and d["max_alt"] < 0.1 for d in seen.values()), seen


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_ground_station_killed_while_arming_leaves_nothing_armed_for_long(fleet3, tmp_path):  # noqa: F811
    port = free_udp_port()
    relay = subprocess.Popen([sys.executable, "-m", "bridge.relay", f"udpin://127.0.0.1:{fleet3.api_remote_port(1)}",
                              f"udpout://127.0.0.1:{port}", "--link-delay", "1500"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                             start_new_session=True, preexec_fn=die_with_tests)
    try:
        assert "mlcs relay:" in relay.stderr.readline()
        urls = [f"udpin://127.0.0.1:{fleet3.api_remote_port(0)}", f"udpin://127.0.0.1:{port}",
                f"udpin://127.0.0.1:{fleet3.api_remote_port(2)}"]
        fly = subprocess.Popen(fly_cmd(fleet3, tmp_path, "circle-yaw", urls=urls), stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True, preexec_fn=die_with_tests)
        _kill_in(fly, tmp_path, "arm", 1.0)                  # vehicles 1 and 3 armed, 2 on its way
        seen = _watch(fleet3, PREFLIGHT_DISARM_S / SPEED + 2.0, until_disarmed_s=30.0)
    finally:
        os.killpg(relay.pid, signal.SIGKILL)
        relay.wait()
    assert set(seen) == {1, 2, 3}, seen
    assert any(d["ever_armed"] for d in seen.values()), seen              # it was killed mid-arming ...
    assert all(d["armed"] is False and d["max_alt"] < 0.1 for d in seen.values()), seen   # ... none flew
