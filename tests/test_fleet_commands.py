"""`mlcs land | hold | rtl | disarm | kill` against real `mlcs sitl` vehicles on loopback UDP,
above all after the ground station was killed mid-mission (docs/design.md §10).

The commands bind the vehicles' API ports, so the MavClients that arm and launch the vehicles
are closed before a command runs, and what the vehicles report is read on the GCS port.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from test_fly import SPEED, _wait_phase, fly_cmd, free_tcp_port

from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import MavClient, free_udp_port, mav, streaming_client

ON_GROUND = mav.MAV_LANDED_STATE_ON_GROUND


def mlcs(name: str, urls: list[str], *extra: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    """Run `mlcs NAME --vehicle URL ...` through the `mlcs` entry point; its result."""
    cmd = [sys.executable, "-m", "ground_station.cli", name, *extra]
    for u in urls:
        cmd += ["--vehicle", u]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    print(f"$ mlcs {name} -> {r.returncode}\n{r.stdout}{r.stderr}")
    return r


def api_urls(fleet, count: int) -> list[str]:
    return [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(count)]


def states(fleet, count: int, timeout: float = 5.0) -> dict[int, dict]:
    """Mode, armed, altitude and landed state of vehicles 1..count, all reported after now
    (a fresh GCS socket has nothing queued)."""
    c = MavClient(fleet.gcs_remote_port, sysid=0)
    out: dict[int, dict] = {s: {} for s in range(1, count + 1)}
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and not all(len(d) == 4 for d in out.values()):
            m = c.conn.recv_match(blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() not in out:
                continue
            d = out[m.get_srcSystem()]
            if m.get_type() == "HEARTBEAT":
                d["mode"] = Mode.from_custom_mode(m.custom_mode)
                d["armed"] = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            elif m.get_type() == "LOCAL_POSITION_NED":
                d["alt"] = -m.z
            elif m.get_type() == "EXTENDED_SYS_STATE":
                d["landed"] = m.landed_state
    finally:
        c.close()
    return out


def take_off(fleet, count: int, params: dict[str, float] | None = None) -> None:
    """Set `params`, arm and take off vehicles 0..count-1 to MIS_TAKEOFF_ALT (AUTO.LOITER), then
    free their ports."""
    for i in range(count):
        c = streaming_client(fleet, i)
        try:
            for name, value in (params or {}).items():
                assert c.param_set(name, value).param_value == value
            assert c.take_off(), f"vehicle {i + 1} did not take off"
        finally:
            c.close()


def assert_lines(stdout: str, urls: list[str], text: str) -> None:
    """One line per vehicle, each saying `text`."""
    lines = stdout.strip().splitlines()
    assert len(lines) == len(urls), stdout
    for k, url in enumerate(urls):
        assert f"vehicle {k + 1} ({url}): {text}" in lines, stdout


def states_when(fleet, count: int, cond, timeout: float = 20.0) -> dict[int, dict]:
    """states() again until every vehicle's satisfies cond (or the timeout): the event waited
    for, not a fixed delay after the command."""
    deadline = time.monotonic() + timeout
    while True:
        got = states(fleet, count)
        if all(cond(d) for d in got.values()) or time.monotonic() > deadline:
            return got


def _down(d: dict) -> bool:
    return d.get("armed") is False and d.get("landed") == ON_GROUND and d.get("alt", 9.0) < 0.1


def assert_down(fleet, count: int) -> None:
    got = states_when(fleet, count, _down)
    assert all(_down(d) for d in got.values()), got


@pytest.mark.slow     # 15 s: make test-slow (suite time on this 2-core machine)
@pytest.mark.timeout(120)
def test_land_after_the_ground_station_was_killed_mid_mission(fleet_factory, tmp_path):
    """The must-hold one: mlcs fly SIGKILLed in the mission phase, then mlcs land brings all three down."""
    fleet = fleet_factory(3, speed_factor=SPEED)
    fleet.zenoh_port = free_tcp_port()
    fly = subprocess.Popen(fly_cmd(fleet, tmp_path, "circle-yaw"), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert _wait_phase(tmp_path, "mission", 90), "the mission never started"
        os.killpg(fly.pid, signal.SIGKILL)
        fly.wait(timeout=10)
    finally:
        if fly.poll() is None:
            os.killpg(fly.pid, signal.SIGKILL)
            fly.wait(timeout=10)
    up = states(fleet, 3)
    assert all(d.get("armed") and d.get("alt", 0.0) > 1.0 for d in up.values()), up
    urls = api_urls(fleet, 3)
    r = mlcs("land", urls)
    assert r.returncode == 0
    assert_lines(r.stdout, urls, "landed and disarmed")
    assert_down(fleet, 3)


@pytest.mark.timeout(90)
def test_rtl_then_hold_on_airborne_vehicles(fleet_factory):
    fleet = fleet_factory(2, speed_factor=SPEED)
    urls = api_urls(fleet, 2)
    # They hold in AUTO.LOITER at 2 m after the take-off: rtl first, so that hold changes something.
    # RTL climbs to RTL_RETURN_ALT over home before it descends: 15 m keeps it returning for ~6 wall s.
    take_off(fleet, 2, {"RTL_RETURN_ALT": 15.0})
    r = mlcs("rtl", urls)
    assert r.returncode == 0
    assert_lines(r.stdout, urls, f"returning to launch ({Mode.RTL.label})")
    got = states(fleet, 2)
    assert all(d.get("mode") is Mode.RTL and d.get("armed") for d in got.values()), got
    r = mlcs("hold", urls)
    assert r.returncode == 0
    assert_lines(r.stdout, urls, f"holding ({Mode.LOITER.label})")
    got = states(fleet, 2)            # held where RTL's climb had taken them, above the take-off altitude
    assert all(d.get("mode") is Mode.LOITER and d.get("armed") and d.get("alt", 0.0) > 2.5
               for d in got.values()), got


@pytest.mark.timeout(90)
def test_disarm_on_the_ground_kill_only_with_yes(fleet_factory):
    fleet = fleet_factory(2, speed_factor=SPEED)
    urls = api_urls(fleet, 2)
    for i in range(2):                 # armed on the ground; no preflight auto-disarm to do our job
        c = streaming_client(fleet, i)
        try:
            assert c.wait_healthy(10)
            assert c.param_set("COM_DISARM_PRFLT", 0.0) is not None
            assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        finally:
            c.close()
    r = mlcs("disarm", urls)
    assert r.returncode == 0
    assert_lines(r.stdout, urls, "disarmed")
    assert all(d.get("armed") is False for d in states(fleet, 2).values())

    take_off(fleet, 2)
    r = mlcs("kill", urls)
    assert r.returncode == 2 and r.stdout == "" and "--yes" in r.stderr
    r = mlcs("disarm", urls)           # a normal disarm: PX4 refuses it in the air
    assert r.returncode == 1 and r.stdout.count("FAILED: ARM_DISARM refused: TEMPORARILY_REJECTED") == 2
    got = states(fleet, 2)
    assert all(d.get("armed") and d.get("alt", 0.0) > 1.0 for d in got.values()), got

    r = mlcs("kill", urls, "--yes")
    assert r.returncode == 0
    assert_lines(r.stdout, urls, "killed (force-disarmed)")
    assert_down(fleet, 2)              # 2 m of free fall: 0.64 s of vehicle time later


@pytest.mark.slow     # 13 s: make test-slow (suite time on this 2-core machine)
@pytest.mark.timeout(90)
def test_a_vehicle_that_never_answers_fails_alone(fleet_factory):
    fleet = fleet_factory(2, speed_factor=SPEED)
    take_off(fleet, 2)
    live = api_urls(fleet, 2)
    dead = f"udpin://127.0.0.1:{free_udp_port()}"
    urls = [live[0], dead, live[1]]
    r = mlcs("land", urls, "--timeout", "20")
    assert r.returncode == 1
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 3, r.stdout
    assert f"vehicle 1 ({live[0]}): landed and disarmed" in lines
    assert f"vehicle 3 ({live[1]}): landed and disarmed" in lines
    assert any(ln.startswith(f"vehicle 2 ({dead}): FAILED: no heartbeat") for ln in lines), r.stdout
    assert_down(fleet, 2)
