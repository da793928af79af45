"""Flying through bad links and crashes (issue 9), real processes on loopback:
- every vehicle's link losing 30 % both ways: arming, take-off, the mission and landing of every
  vehicle still succeed, and each vehicle receives all the setpoints such a link lets through
  (its own count: the ground station kept its rate); x1 is tests/test_lossy_radio.py;
- the ground station SIGKILLed in each airborne phase: every vehicle ends up holding or landed,
  and no two come closer than the mission's safety radius while they do;
- the zenoh router gone mid-mission: the ground station stops flying on stale state and brings
  the vehicles to a safe state."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys

import pytest
from test_fly import SPEED, _children, _wait_phase, fly_cmd, gcs_states, gcs_states_when, run_folder
from test_lossy_radio import assert_received_rate

from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import die_with_tests, free_tcp_port, gcs_messages, offboard_received

SAFETY_RADIUS_M = 0.5          # min_separation_m of the shipped missions' check: vehicles never closer
# The lossy flight at x2: at x5 on two cores the ground station's threads and three vehicles leave
# PX4's 1 s offboard timeout 0.2 wall s, which a busy machine misses with or without loss.
LOSSY_SPEED = 2.0


@pytest.mark.slow     # 47 s; benchmarks/lossy_links.py measures the same flight at 10-40 % loss
@pytest.mark.timeout(240)
def test_a_fleet_behind_30_percent_loss_flies_and_lands(fleet_factory, tmp_path):
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=LOSSY_SPEED, extra=["--zenoh", f"tcp/127.0.0.1:{port}", "--link-loss",
                                                             "0.3", "--seed", "4"])
    fleet.zenoh_port = port
    cmd = fly_cmd(fleet, tmp_path, "circle-yaw", "--duration", "12")
    cmd[cmd.index("--speed-factor") + 1] = str(LOSSY_SPEED)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=200)
    assert r.returncode == 0, r.stdout[-1000:] + r.stderr[-3000:]        # stderr: the events, and why
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert rep["ended"] == "completed" and rep["errors_source"] == "truth"
    assert sum(rep["performance"]["commands_retried"].values()) > 0          # the loss was real...
    assert all(0.2 < loss < 0.4 for loss in rep["performance"]["link_loss"].values()), rep["performance"]
    sitl = rep["conditions"]["vehicles"]                                  # what the vehicles said they simulate
    assert sorted(sitl) == ["1", "2", "3"] and all(c["link"]["loss"] == 0.3 and c["seed"] == 4
                                                   for c in sitl.values()), sitl
    for key in ("x_F", "y_F", "z_F"):
        assert rep["errors"][key]["peak"] < 0.05, rep["errors"]            # ...and the formation held
    states = gcs_states_when(fleet, lambda s: s.get("armed") is False and s.get("alt", 1.0) < 0.1)
    assert len(states) == 3 and all(s.get("armed") is False and s.get("alt", 1.0) < 0.1
                                    for s in states.values()), states
    assert_received_rate(offboard_received(fleet.stopped_lines()), 0.3)     # what reached each vehicle


def _watch(fleet, seconds: float) -> tuple[dict[int, dict], float]:
    """What the vehicles do for `seconds` (wall): their last mode/armed/altitude, and the closest
    any two came (from LOCAL_POSITION_NED and each one's start offset, PX4 SITL's layout)."""
    pos: dict[int, tuple[float, float, float]] = {}
    last: dict[int, dict] = {}
    closest = math.inf
    for m in gcs_messages(fleet, seconds):
        s = m.get_srcSystem()
        d = last.setdefault(s, {})
        if m.get_type() == "HEARTBEAT":
            d["mode"], d["armed"] = Mode.from_custom_mode(m.custom_mode), bool(m.base_mode & 128)
        elif m.get_type() == "LOCAL_POSITION_NED":
            d["alt"] = -m.z
            pos[s] = (m.y + 3.0 * (s - 1), m.x, -m.z)        # fleet ENU: instance i starts 3 m east
            if len(pos) == 3:
                closest = min(closest, min(math.dist(a, b) for a, b in itertools.combinations(pos.values(), 2)))
    return last, closest


@pytest.mark.timeout(200)
@pytest.mark.parametrize("phase", [pytest.param("takeoff", marks=pytest.mark.slow),
                                   pytest.param("assemble", marks=pytest.mark.slow),
                                   pytest.param("mission", marks=pytest.mark.slow),   # test_fly kills it mid-flight
                                   pytest.param("return", marks=pytest.mark.slow),
                                   pytest.param("land", marks=pytest.mark.slow)])
def test_ground_station_killed_in_each_phase_leaves_every_vehicle_safe(fleet_factory, tmp_path, phase):
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=SPEED, extra=["--zenoh", f"tcp/127.0.0.1:{port}"])
    fleet.zenoh_port = port
    fly = subprocess.Popen(fly_cmd(fleet, tmp_path, "circle-yaw", "--duration", "10"), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, start_new_session=True, preexec_fn=die_with_tests)
    try:
        assert _wait_phase(tmp_path, phase, 120.0), f"never reached {phase}"
        os.killpg(fly.pid, signal.SIGKILL)
        fly.wait(10)
        last, closest = _watch(fleet, 12.0 / SPEED + 1.0)        # past COM_OF_LOSS_T and a landing
    finally:
        if fly.poll() is None:
            os.killpg(fly.pid, signal.SIGKILL)
    assert set(last) == {1, 2, 3}, last
    for s, d in last.items():
        holding = d["armed"] and d["mode"] is Mode.LOITER and d["alt"] > 0.3
        landed = not d["armed"] and d["alt"] < 0.1
        assert holding or landed or (phase == "land" and d["mode"] is Mode.LAND), (phase, s, d)
    assert closest > SAFETY_RADIUS_M, (phase, closest)


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_router_killed_mid_mission_stops_the_flight_safely(fleet_factory, tmp_path):
    """mlcs fly hosts its router; here a separate `mlcs router` carries the state, and it dies."""
    port = free_tcp_port()
    router = subprocess.Popen([sys.executable, "-m", "ground_station.cli", "router", "--listen",
                               f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True, preexec_fn=die_with_tests)
    fleet = fleet_factory(3, speed_factor=SPEED, extra=["--no-truth"])
    fleet.zenoh_port = port
    cmd = fly_cmd(fleet, tmp_path, "circle-yaw", "--duration", "40")
    i = cmd.index("--listen")
    cmd[i:i + 2] = ["--connect", f"tcp/127.0.0.1:{port}"]
    fly = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                           preexec_fn=die_with_tests)
    try:
        assert _wait_phase(tmp_path, "mission", 120.0)
        os.killpg(router.pid, signal.SIGKILL)
        out, _ = fly.communicate(timeout=120)
    finally:
        for p in (fly, router):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    assert fly.returncode != 0, out[-2000:]
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert "lost" in rep["ended"] and rep["ended"] != "completed", rep["ended"]
    last, closest = _watch(fleet, 2.0)
    assert all((d["armed"] and d["mode"] is Mode.LOITER) or not d["armed"] for d in last.values()), last
    assert closest > SAFETY_RADIUS_M


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_a_vehicle_restarted_mid_mission_is_never_flown_as_the_old_one(fleet_factory, tmp_path):
    """Vehicle 2's process killed and started again on its ports (same sysid, a new boot on its
    pad): lost (at x5 its silence shows before its new clock does), never commanded again, the
    others landed. The clock check itself is tests/test_fleet_view.py's."""
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=SPEED, extra=["--zenoh", f"tcp/127.0.0.1:{port}", "--no-truth"])
    fleet.zenoh_port = port
    fly = subprocess.Popen(fly_cmd(fleet, tmp_path, "circle-yaw", "--duration", "40"), stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=die_with_tests)
    again = None
    try:
        assert _wait_phase(tmp_path, "mission", 120.0)
        victim = _children(fleet.proc.pid)[1]                    # instance 1 = sysid 2
        os.kill(victim, signal.SIGKILL)
        again = subprocess.Popen([sys.executable, "-m", "vehicle_sitl", "--instance", "1",
                                  "--api-port", str(fleet.api_port(0)), "--api-remote-port", str(fleet.api_remote_port(0)),
                                  "--gcs-port", str(fleet.gcs_port(0)), "--gcs-remote-port", str(fleet.gcs_remote_port),
                                  "--speed-factor", str(SPEED), "--no-truth"], stderr=subprocess.DEVNULL,
                                 start_new_session=True, preexec_fn=die_with_tests)
        out, _ = fly.communicate(timeout=120)
    finally:
        for p in (fly, again):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
    assert fly.returncode != 0
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert rep["ended"].startswith("vehicle 2 lost during mission"), rep["ended"]
    lost = [e["message"] for e in rep["events"] if e["kind"] == "vehicle_lost"]
    assert len(lost) == 1 and "vehicle 2" in lost[0], lost
    states = gcs_states(fleet)
    assert all(not s["armed"] and s["alt"] < 0.1 for s in states.values()), states   # 2 never armed again
