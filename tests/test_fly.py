"""End to end: three `mlcs sitl` processes + `mlcs fly` over real UDP and a real zenoh session.

Also every failure the ground station must handle: a vehicle that never connects, a vehicle
killed mid-flight, the ground station killed mid-flight, SIGTERM, an invalid mission.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from foxglove_client import FoxgloveClient, Watcher
from mcap.reader import make_reader
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav
from scipy.spatial.transform import Rotation

from bridge.mavlink.frames import FleetFrame
from bridge.mavlink.px4 import Mode
from ground_station.outputs import foxglove_layout
from ground_station.outputs.run_log import read_timeseries
from vehicle_sitl.testing.sitl_fleet import MavClient, die_with_tests
from vehicle_sitl.testing.zenoh_helpers import ROOT

SPEED = 5.0
# The end-to-end flight also carries a monitor, a viewer and two Foxglove clients: at x5 a slower
# 2-core machine starved a vehicle's link until the ground station declared it lost; x3 does not.
E2E_SPEED = 3.0


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fly_cmd(fleet, tmp_path: Path, mission: str, *extra: str, urls: list[str] | None = None) -> list[str]:
    urls = urls or [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(3)]
    cmd = [sys.executable, "-m", "ground_station.cli.fly", mission, "--speed-factor", str(fleet.speed_factor),
           "--runs", str(tmp_path / "runs"), "--listen", f"tcp/127.0.0.1:{fleet.zenoh_port}"]
    for u in urls:
        cmd += ["--vehicle", u]
    return cmd + list(extra)


def quick_mission(tmp_path: Path, name: str = "circle-yaw", assembly_s: float = 6.0) -> Path:
    """A shipped mission file assembled in `assembly_s` instead of its own time (the suite's
    time): the formation's trajectory is the shipped mission's."""
    text = (ROOT / "ground_station" / "missions" / f"{name}.toml").read_text()
    line = re.search(r"^assembly_s = [0-9.]+", text, re.M)
    assert line is not None, name
    path = tmp_path / f"{name}.toml"
    path.write_text(text.replace(line.group(0), f"assembly_s = {assembly_s}", 1))
    return path


def _fleet3(fleet_factory, speed: float):
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=speed, extra=["--zenoh", f"tcp/127.0.0.1:{port}"])
    fleet.zenoh_port = port
    return fleet


@pytest.fixture
def fleet3(fleet_factory):
    """Three vehicles publishing their truth to the router `mlcs fly` will open (until it does,
    their publishers retry)."""
    return _fleet3(fleet_factory, SPEED)


@pytest.fixture
def fleet3_e2e(fleet_factory):
    """fleet3 at E2E_SPEED."""
    return _fleet3(fleet_factory, E2E_SPEED)


def run_folder(tmp_path: Path) -> Path:
    return (tmp_path / "runs" / "latest").resolve()


def gcs_states(fleet, seconds: float = 1.0) -> dict[int, dict]:
    """Mode, armed and altitude of every vehicle, read by a pymavlink GCS on the GCS port."""
    c = MavClient(fleet.gcs_remote_port, sysid=0)
    out: dict[int, dict] = {}
    deadline = time.monotonic() + seconds + 2.0
    while time.monotonic() < deadline and (len(out) < 3 or time.monotonic() < deadline - 2.0):
        m = c.conn.recv_match(blocking=True, timeout=0.1)
        if m is None:
            continue
        d = out.setdefault(m.get_srcSystem(), {})
        if m.get_type() == "HEARTBEAT":
            d["mode"] = Mode.from_custom_mode(m.custom_mode)
            d["armed"] = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        elif m.get_type() == "LOCAL_POSITION_NED":
            d["alt"] = -m.z
    c.close()
    return out


def gcs_states_when(fleet, cond, timeout: float = 30.0) -> dict[int, dict]:
    """gcs_states() again until all three vehicles' satisfy cond (or the timeout)."""
    deadline = time.monotonic() + timeout
    while True:
        states = gcs_states(fleet)
        if (len(states) == 3 and all(cond(s) for s in states.values())) or time.monotonic() > deadline:
            return states


@pytest.mark.serial
@pytest.mark.timeout(240)
def test_formation_flight_end_to_end(fleet3_e2e, tmp_path):
    """A shortened circle-yaw: exit 0, errors within the paper's bounds measured on the SITL
    vehicles' ground truth (what the ground station saw reported beside), a separate zenoh
    subscriber process sees every vehicle's state and truth and the formation error."""
    monitor = subprocess.Popen(
        [sys.executable, "-m", "ground_station.cli.monitor", "--json", "--connect", f"tcp/127.0.0.1:{fleet3_e2e.zenoh_port}",
         "--duration", "60"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, preexec_fn=_observer)
    keys: set[str] = set()
    reader = threading.Thread(target=_keys_of_json_lines, args=(monitor.stdout, keys), daemon=True)
    reader.start()                      # read as it comes: a full pipe would make the monitor drop lines
    view_port, live_port = free_tcp_port(), free_tcp_port()
    view = subprocess.Popen([sys.executable, "-m", "ground_station.cli.view", "--connect",
                             f"tcp/127.0.0.1:{fleet3_e2e.zenoh_port}", "--foxglove", f"127.0.0.1:{view_port}",
                             "--mission", "circle-yaw", "--duration", "150"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=_observer)
    viewer = Watcher(f"ws://127.0.0.1:{view_port}", ["/scene", "/tf", "/errors", "/log", "/location/*",
                                                     "mlcs/uav/1/state", "mlcs/uav/1/health"], 200)
    live = Watcher(f"ws://127.0.0.1:{live_port}", ["/scene", "/tf", "/location/uav2"], 200)
    viewer.start()
    live.start()
    try:
        cmd = fly_cmd(fleet3_e2e, tmp_path, "circle-yaw", "--duration", "40", "--foxglove", f"127.0.0.1:{live_port}")
        k = cmd.index("--speed-factor")            # auto: the speed factor the vehicles announce
        r = subprocess.run(cmd[:k] + cmd[k + 2:], capture_output=True, text=True, timeout=200)
    finally:
        monitor.send_signal(signal.SIGTERM)
        monitor.wait(timeout=20)
        reader.join(timeout=10)
        view.send_signal(signal.SIGTERM)
        view.wait(timeout=20)
        viewer.halt()
        live.halt()
    print(r.stdout)
    assert r.returncode == 0, r.stdout + r.stderr
    folder = run_folder(tmp_path)
    report = json.loads((folder / "report.json").read_text())
    assert report["mission"] == "circle-yaw" and report["ended"] == "completed"
    assert report["errors_source"] == "truth", report.get("performance")
    assert report["conditions"]["speed_factor"] == E2E_SPEED                       # --speed-factor auto
    assert report["conditions"]["speed_factor_source"] == "announced by the vehicles"
    # truth with congestion control DROP: a loaded fresh-clone CI run (setpoints at 43 Hz, the
    # machine saturated at x5 with a monitor and two Foxglove clients) kept 97.8 % of the ticks,
    # before truth went through zenoh's ring in bursts; since, every tick had its truth in five
    # runs, one with a CPU hog on each core (setpoints at 38 Hz)
    assert report["truth_samples"] >= 0.95 * report["samples"], report["performance"]
    assert report["passed"] == {"x_F.peak": True, "y_F.peak": True}, report["passed"]   # the paper's 250 mm
    for key in ("x_F", "y_F"):
        # what this flight does: peaks of 1.5-1.8 mm, 7.0-7.2 mm with a CPU hog (setpoints at 36
        # Hz, a third of the ticks late); the bound is three times the loaded figure
        assert report["errors"][key]["peak"] < 0.025, report["errors"][key]
    assert set(report["vehicles"]) == {"1", "2", "3"} == set(report["vehicles_estimated"])
    for key in ("x_F", "y_F", "z_F", "p_F", "q_F"):
        truth, seen = report["errors"][key]["rms"], report["errors_estimated"][key]["rms"]
        print(f"{key}: RMS {truth * 1000:.2f} mm from truth, {seen * 1000:.2f} mm as the ground station saw it")
    # Truth and what the ground station saw are the same vehicles in the same frame: apart by its
    # real errors (HOME_POSITION's rounding ~3 mm, latency and prediction: ~1-15 mm), not metres.
    series = read_timeseries(folder)
    apart = np.linalg.norm((series.xi - series.xi_meas).reshape(-1, 3, 3), axis=2)
    assert np.all(np.nanmedian(apart, axis=0) < 0.03), np.nanmedian(apart, axis=0)
    assert "as the ground station saw them" in (folder / "report.md").read_text()
    for name in ("vehicle1.tlog", "vehicle2.tlog", "vehicle3.tlog", "timeseries.csv", "report.md",
                 "path3d.png", "position_errors.png", "angle_errors.png"):
        assert (folder / name).stat().st_size > 0, name
    for i in (1, 2, 3):                 # vehicle i's tlog: only its frames, and ours (sysid 255)
        assert _tlog_sources(folder / f"vehicle{i}.tlog") == {i, 255}, i
    assert {"mlcs/uav/1/state", "mlcs/uav/2/state", "mlcs/uav/3/state", "mlcs/formation/error",
            "mlcs/sim/1/truth", "mlcs/sim/2/truth", "mlcs/sim/3/truth"} <= keys, keys
    _check_flight_mcap(folder, len(series.t))
    _check_live_view(viewer.stop(), "mlcs view", view.stderr.read())
    _check_live_view(live.stop(), "mlcs fly --foxglove")
    states = gcs_states(fleet3_e2e)
    assert all(not s.get("armed", True) for s in states.values()), states


def _observer() -> None:
    """preexec_fn of the flight's onlookers (monitor, viewer): on 2 saturated cores at x5 they
    must not take the CPU from the vehicles and the ground station (a vehicle's states stalled
    0.2 s, one second of its time, and it was lost mid-assembly: twice in a day of runs)."""
    os.nice(10)
    die_with_tests()


def _tlog_sources(path: Path) -> set[int]:
    log = mavutil.mavlink_connection(str(path))
    sources = set()
    while (m := log.recv_match()) is not None:
        sources.add(m.get_srcSystem())
    log.close()
    return sources


def _check_flight_mcap(folder: Path, ticks: int) -> None:
    """flight.mcap holds every zenoh topic of the flight (issue 12): what the flight made (one
    formation message per mission tick) and what it heard (state, health, truth), in time order."""
    with open(folder / "flight.mcap", "rb") as f:
        reader = make_reader(f)
        counts: dict[str, int] = {}
        last: dict[str, int] = {}
        for _, channel, msg in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            assert msg.log_time >= last.get(channel.topic, 0), channel.topic
            last[channel.topic] = msg.log_time
    assert counts["mlcs/formation/state"] == counts["mlcs/formation/error"] == ticks   # one per time-series row
    for i in (1, 2, 3):
        assert counts[f"mlcs/uav/{i}/state"] > ticks                        # 50 Hz all flight long
        assert counts[f"mlcs/sim/{i}/truth"] > ticks
        assert counts[f"mlcs/uav/{i}/health"] > 0 and counts[f"mlcs/uav/{i}/setpoint"] > ticks
    assert counts["/scene"] > 0 and counts["/tf"] == counts["/scene"] and counts["/log"] == counts["mlcs/events"]


def _check_live_view(client: FoxgloveClient, who: str, stderr: str = "") -> None:
    """What a Foxglove app connected during the flight got (issue 12): the advertised viewing
    channels with Foxglove's schemas, and a scene whose vehicles are where their states say."""
    ads = {t: c["schemaName"] for t, c in client.by_topic().items()}
    assert {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms", "/log": "foxglove.Log",
            "/errors": "mlcs.FormationErrors/1", **{f"/location/uav{i}": "foxglove.LocationFix" for i in (1, 2, 3)}
            }.items() <= ads.items(), (who, ads, stderr)
    assert foxglove_layout.topics(json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())) <= set(ads)
    got = client.received
    print(who, {k: len(v) for k, v in got.items()})
    assert len(got.get("/scene", [])) > 50 and len(got.get("/tf", [])) > 50, (who, {k: len(v) for k, v in got.items()})
    tfs = [(t, {f.child_frame_id: f for f in m.transforms}) for t, m in got["/tf"]]
    for _, frames in tfs:
        assert frames["uav1"].parent_frame_id == "formation" and frames["formation"].parent_frame_id == "world"
    fixes = got["/location/uav2" if "/location/uav2" in got else "/location/uav1"]
    assert len(fixes) > 50 and all(abs(m.latitude - 47.3977) < 0.01 and abs(m.longitude - 8.5456) < 0.01
                                   for _, m in fixes), fixes[-1]
    if "mlcs/uav/1/state" not in got:
        return
    # mlcs view: uav1's place in the tree (world -> formation -> uav1) is one of the states it just relayed
    states = [(t, np.array(m["position"])) for t, m in got["mlcs/uav/1/state"]]
    origin = next(m["fleet_origin"] for _, m in got["mlcs/uav/1/health"] if m.get("fleet_origin"))
    frame = FleetFrame(*origin)
    fixes_at = dict(got["/location/uav1"])            # by log time: fixes start once the origin is known
    matched = 0
    for t, frames in tfs:
        fix = fixes_at.get(t)
        f, u = frames["formation"], frames["uav1"].translation
        r_f = Rotation.from_quat([f.rotation.x, f.rotation.y, f.rotation.z, f.rotation.w])
        p = np.array([f.translation.x, f.translation.y, f.translation.z]) + r_f.apply([u.x, u.y, u.z])
        # relayed within half a second of the scene (a busy machine bunches zenoh's callbacks: the
        # newest state drawn can have 20 more behind it in the same few ms); the match stays exact
        recent = [q for ts, q in states if abs(ts - t) <= 5e8]
        if recent and fix is not None:
            assert min(np.linalg.norm(q - p) for q in recent) < 1e-6, (who, p, recent[-1])
            assert np.linalg.norm(np.array(frame.geodetic_to_enu(fix.latitude, fix.longitude, fix.altitude)) - p) < 1e-3
            matched += 1
    assert matched > 50, matched
    print(f"{who}: {matched} transforms matched the states relayed")
    errors = [m for _, m in got["/errors"]]
    # as the ground station saw them, after 15 s: 2.1 mm, 7.8 mm with a CPU hog (as report.json's)
    assert len(errors) > 500 and max(abs(m["x_F_mm"]) for m in errors if m["t"] > 15.0) < 25.0
    assert any("mission" in m.name for _, m in got["/log"]), [m.name for _, m in got["/log"]]


@pytest.mark.timeout(120)
def test_vehicle_that_never_connects_aborts_before_arming(fleet3, tmp_path):
    dead = f"udpin://127.0.0.1:{free_udp_port()}"
    urls = [f"udpin://127.0.0.1:{fleet3.api_remote_port(0)}", dead,
            f"udpin://127.0.0.1:{fleet3.api_remote_port(2)}"]
    r = subprocess.run(fly_cmd(fleet3, tmp_path, "circle-yaw", "--connect-timeout", "2", urls=urls),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    last = r.stdout.strip().splitlines()[-1]
    assert dead in last and "never connected" in last, last
    assert all(not s.get("armed", True) for s in gcs_states(fleet3).values())
    report = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert "never connected" in report["ended"]


@pytest.mark.serial
@pytest.mark.timeout(180)
def test_vehicle_killed_mid_flight_others_land(fleet3, tmp_path):
    proc = subprocess.Popen(fly_cmd(fleet3, tmp_path, "circle-yaw"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_phase(tmp_path, "mission", 120), "the mission never started"
        victim = _children(fleet3.proc.pid)[1]          # instance 1 = sysid 2
        killed_at = time.time()
        os.kill(victim, signal.SIGKILL)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "vehicle 2 lost" in out.strip().splitlines()[-1], out + err
    report = json.loads((run_folder(tmp_path) / "report.json").read_text())
    lost = report["vehicles_lost"]
    assert [d["sysid"] for d in lost] == [2]
    assert lost[0]["wall"] - killed_at < 1.0, "loss detected too late"
    states = gcs_states(fleet3)
    for sysid in (1, 3):
        assert states[sysid]["armed"] is False and states[sysid]["alt"] < 0.1, states


@pytest.mark.slow     # 18 s: make test-slow (suite time on this 2-core machine)
@pytest.mark.timeout(180)
def test_operator_takes_a_vehicle_out_of_offboard(fleet3, tmp_path):
    """Someone switches vehicle 3 to Hold from a GCS mid-mission: the ground station notices,
    stops the formation and lands everyone instead of flying on as if nothing happened."""
    proc = subprocess.Popen(fly_cmd(fleet3, tmp_path, "circle-yaw"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert _wait_phase(tmp_path, "mission", 120), "the mission never started"
        # A second GCS talking to vehicle 3's own GCS port (the shared 14550 mixes vehicles).
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{fleet3.gcs_port(2)}", source_system=250)
        try:
            acked = None
            for _ in range(20):
                gcs.mav.command_long_send(3, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                          mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0)
                ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
                if ack is not None and ack.command == mav.MAV_CMD_DO_SET_MODE:
                    acked = ack.result
                    break
            assert acked == mav.MAV_RESULT_ACCEPTED      # AUTO.LOITER
        finally:
            gcs.close()
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode != 0
    assert "vehicle 3 left offboard" in out.strip().splitlines()[-1], out + err
    assert all(not s["armed"] for s in gcs_states(fleet3).values())


@pytest.mark.timeout(180)
def test_ground_station_killed_vehicles_hold(fleet3, tmp_path):
    proc = subprocess.Popen(fly_cmd(fleet3, tmp_path, "circle-yaw"), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        assert _wait_phase(tmp_path, "mission", 120), "the mission never started"
        proc.kill()
        proc.wait(timeout=10)
        # the event: every vehicle reports AUTO.LOITER (its offboard-loss failsafe, COM_OF_LOSS_T
        # of vehicle time later), however long the host takes to get there
        states = gcs_states_when(fleet3, lambda s: s.get("mode") is Mode.LOITER)
        for sysid in (1, 2, 3):
            assert states[sysid]["mode"] is Mode.LOITER, states
            assert states[sysid]["armed"] and states[sysid]["alt"] > 1.0, states
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow     # 18 s: make test-slow (suite time on this 2-core machine)
@pytest.mark.timeout(180)
def test_sigterm_lands_everyone_and_says_so(fleet3, tmp_path):
    proc = subprocess.Popen(fly_cmd(fleet3, tmp_path, "circle-yaw"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert _wait_phase(tmp_path, "mission", 120), "the mission never started"
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert "interrupted by SIGTERM" in out.strip().splitlines()[-1]
    folder = run_folder(tmp_path)
    assert "interrupted by SIGTERM" in json.loads((folder / "report.json").read_text())["ended"]
    assert (folder / "report.md").exists() and (folder / "timeseries.csv").exists()
    assert all(not s["armed"] for s in gcs_states(fleet3).values())


@pytest.mark.slow     # 12 s: make test-slow (suite time on this 2-core machine)
@pytest.mark.timeout(120)
def test_vehicle_that_never_becomes_healthy_aborts_before_arming(fleet3, tmp_path):
    """GPS failure injected (PX4's MAV_CMD_INJECT_FAILURE) on vehicle 2: pre-arm checks fail."""
    c = MavClient(fleet3.api_remote_port(1), sysid=2)
    assert c.wait("HEARTBEAT", timeout=5)
    assert c.command(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_GPS,
                     mav.FAILURE_TYPE_OFF) == mav.MAV_RESULT_DENIED        # not enabled: PX4 refuses
    c.mav.param_set_send(2, 1, b"SYS_FAILURE_EN", struct.unpack("<f", struct.pack("<i", 1))[0],
                         mav.MAV_PARAM_TYPE_INT32)
    assert c.wait("PARAM_VALUE", lambda m: m.param_id == "SYS_FAILURE_EN", timeout=3)
    assert c.command(mav.MAV_CMD_INJECT_FAILURE, mav.FAILURE_UNIT_SENSOR_GPS, mav.FAILURE_TYPE_OFF) == 0
    c.close()
    r = subprocess.run(fly_cmd(fleet3, tmp_path, "circle-yaw"), capture_output=True, text=True, timeout=90)
    assert r.returncode != 0
    last = r.stdout.strip().splitlines()[-1]
    assert "vehicle 2" in last and "never became healthy" in last, last
    assert all(not s.get("armed", True) for s in gcs_states(fleet3).values())


@pytest.mark.timeout(120)
def test_gps_estimates_too_uncertain_refused_before_arming(fleet_factory, tmp_path):
    """Standalone GPS (σ ≈ 2 m in ESTIMATOR_STATUS) cannot keep circle-yaw's vehicles apart: the
    separation check, with its margin from the vehicles' own reported accuracy, refuses to arm."""
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=SPEED, extra=["--zenoh", f"tcp/127.0.0.1:{port}", "--sensors", "gps"])
    fleet.zenoh_port = port
    r = subprocess.run(fly_cmd(fleet, tmp_path, "circle-yaw"), capture_output=True, text=True, timeout=90)
    assert r.returncode != 0
    last = r.stdout.strip().splitlines()[-1]
    assert "position estimates too uncertain" in last, last
    assert all(not s.get("armed", True) for s in gcs_states(fleet).values())


MISSIONS = Path(__file__).resolve().parent.parent / "ground_station" / "missions"


@pytest.mark.parametrize("edit, message", [
    ((r"(?m)^duration_s = .*$", 'duration_s = "long"'), "duration_s"),            # invalid
    ((r"(?m)^\[formation\.p_F\]\noffset = .*$", "[formation.p_F]\noffset = 0.3"), "closer"),  # unsafe
])
def test_invalid_or_unsafe_mission_refused_before_arming(fleet3, tmp_path, edit, message):
    text = (MISSIONS / "circle-yaw.toml").read_text()
    bad_text = re.sub(edit[0], edit[1], text)
    assert bad_text != text
    bad = tmp_path / "bad.toml"
    bad.write_text(bad_text)
    r = subprocess.run(fly_cmd(fleet3, tmp_path, str(bad)), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "refused before anything was armed" in r.stderr and message in r.stderr, r.stderr
    assert all(not s.get("armed", True) for s in gcs_states(fleet3).values())


def _keys_of_json_lines(stream, keys: set[str]) -> None:
    for line in stream:
        try:
            keys.add(json.loads(line)["key"])
        except (ValueError, KeyError):
            continue


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_phase(tmp_path: Path, phase: str, timeout: float) -> bool:
    """Wait for the run's phase event, read from zenoh-independent evidence: the live events file."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        f = tmp_path / "runs" / "latest" / "phase"
        if f.exists() and f.read_text().strip() == phase:
            return True
        time.sleep(0.1)
    return False


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return sorted(int(p) for p in out.split())
