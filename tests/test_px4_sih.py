"""`mlcs px4-sih`: real PX4 SITL with SIH as a development peer (vehicle_sitl/px4/sih.py).

The tests marked px4 start real PX4 processes from $PX4_DIR (`make test-px4`; docs/guide/real-drones.md,
real PX4 SITL) and skip, saying why, where it is unset. The rest check, without PX4, what the launcher
decides before it starts anything and how it converts SIH's truth.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import geodetic_to_ned, ned_to_enu, ned_to_geodetic
from bridge.mavlink.px4 import SITL_HOME
from bridge.zenoh import keys, schemas, sessions
from vehicle_sitl.peer import udp_binds
from vehicle_sitl.px4 import sih as px4_sih
from vehicle_sitl.px4.sih import Px4SihError, Px4SihFleet, home_of, px4_dir
from vehicle_sitl.px4.sih_relay import truth_from_hil
from vehicle_sitl.testing.sitl_fleet import MavClient

ROOT = Path(__file__).resolve().parents[1]
HAVE_PX4 = bool(os.environ.get(px4_sih.PX4_DIR_ENV))
needs_px4 = pytest.mark.skipif(
    not HAVE_PX4, reason="PX4_DIR is unset: build PX4 SITL (docs/guide/real-drones.md) and set PX4_DIR to run it")
TRIANGLE = [(0.0, 0.0), (-3.0, 0.0), (-1.5, -2.598)]   # homes: the 3 m positioning triangle, translated


def test_without_a_px4_build_it_says_what_to_do(tmp_path, monkeypatch):
    monkeypatch.delenv(px4_sih.PX4_DIR_ENV, raising=False)
    with pytest.raises(Px4SihError, match="set PX4_DIR"):
        px4_dir()
    with pytest.raises(Px4SihError, match="make px4_sitl_default"):
        px4_dir(tmp_path)
    env = {k: v for k, v in os.environ.items() if k != px4_sih.PX4_DIR_ENV}
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "px4-sih", "--count", "3"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "set PX4_DIR" in r.stderr


def test_bad_counts_positions_and_taken_ports_are_refused_before_anything_starts(tmp_path):
    with pytest.raises(Px4SihError, match="--count"):
        Px4SihFleet(count=11, root=tmp_path).check()
    with pytest.raises(Px4SihError, match="--positions has 2 entries for 3"):
        Px4SihFleet(count=3, root=tmp_path, positions=TRIANGLE[:2]).check()
    with pytest.raises(Px4SihError, match="--speed-factor"):
        Px4SihFleet(count=1, root=tmp_path, speed_factor=math.nan).check()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", px4_sih.GCS_LOCAL_BASE + 1))
        except OSError:
            pytest.skip("PX4's GCS port of instance 1 is in use on this machine")
        fleet = Px4SihFleet(count=2, root=tmp_path)
        with pytest.raises(Px4SihError, match=f"UDP port {px4_sih.GCS_LOCAL_BASE + 1} .PX4 instance 1"):
            fleet.start()
        assert fleet.instances == []


def test_an_imu_noise_scale_is_refused_unless_the_build_can_apply_it(tmp_path):
    binary = tmp_path / px4_sih.BINARY
    binary.parent.mkdir(parents=True)
    binary.write_bytes(b"\x7fELF upstream px4, no patch")
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(Px4SihError, match="--imu-noise-scale must be a positive number"):
            Px4SihFleet(count=1, root=tmp_path, imu_noise_scale=bad).check()
    with pytest.raises(Px4SihError, match=f"does not read {px4_sih.IMU_NOISE_ENV}"):
        Px4SihFleet(count=1, root=tmp_path, imu_noise_scale=0.25).check()
    _passes_unless_ports_are_taken(Px4SihFleet(count=1, root=tmp_path))      # upstream noise: any build
    binary.write_bytes(b"\x7fELF ... getenv(" + px4_sih.IMU_NOISE_ENV.encode() + b") ...")
    _passes_unless_ports_are_taken(Px4SihFleet(count=1, root=tmp_path, imu_noise_scale=0.25))


def _passes_unless_ports_are_taken(fleet: Px4SihFleet) -> None:
    """fleet.check() passes, but for a PX4 already running on this machine (its last check)."""
    try:
        fleet.check()
    except Px4SihError as e:
        assert "is in use: another PX4" in str(e), e


def test_homes_are_float32_like_sihs_own_parameters():
    h = home_of(SITL_HOME, 3.0, 0.0)
    assert h == tuple(float(np.float32(v)) for v in ned_to_geodetic(0.0, 3.0, 0.0, *SITL_HOME))
    n, e, _ = geodetic_to_ned(*h, *SITL_HOME)
    assert abs(e - 3.0) < 0.5 and abs(n) < 0.5     # float32 degrees: ~0.4 m at this latitude


def test_sih_truth_becomes_mlcs_truth_in_the_homes_enu_frame():
    home = home_of(SITL_HOME, 0.0, 0.0)
    lat, lon, alt = ned_to_geodetic(1.0, 2.0, -3.0, *home)          # 1 m north, 2 m east, 3 m up
    half = math.radians(90.0) / 2                                     # yaw 90 deg in NED: facing east
    msg = mav.MAVLink_hil_state_quaternion_message(
        0, (math.cos(half), 0.0, 0.0, math.sin(half)), 0.1, 0.2, 0.3, round(lat * 1e7), round(lon * 1e7),
        round(alt * 1e3), 100, 200, -50, 0, 0, 0, 0, 0)
    t = truth_from_hil(msg, 2, home, t=12.5, wall=1000.0)
    assert t.sysid == 2 and t.t == 12.5 and t.wall == 1000.0 and t.origin == home
    assert t.local_position == pytest.approx((2.0, 1.0, 3.0), abs=0.01)   # 1e-7 deg: ~1 cm
    assert t.velocity == pytest.approx((2.0, 1.0, 0.5))
    assert t.attitude == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)         # facing east is ENU yaw 0
    assert t.body_rates == pytest.approx((0.1, -0.2, -0.3))               # FRD -> FLU
    assert t.wind is None and t.motor_speeds is None
    assert schemas.decode(schemas.encode(t)[0], schemas.encode(t)[1]) == t


@pytest.mark.px4
@needs_px4
def test_stop_ends_every_process_and_leaves_nothing_behind(tmp_path):
    fleet = Px4SihFleet(count=1, root=px4_dir(), positions=TRIANGLE).start()
    inst = fleet.instances[0]
    base = inst.workdir.parent
    assert inst.process.poll() is None and base.is_dir()
    fleet.stop()
    assert inst.process.poll() is not None and not base.exists()
    with pytest.raises(ProcessLookupError):
        os.killpg(inst.process.pid, 0)
    fleet.stop()                                    # twice is harmless


def _imu_noise_on_the_ground(scale: float) -> float:
    """Std of PX4's HIGHRES_IMU z acceleration over 3 s, disarmed, one instance with SIH's IMU noise × scale."""
    with Px4SihFleet(count=1, root=px4_dir(), imu_noise_scale=scale) as fleet:
        c = MavClient(fleet.instances[0].api_port)
        try:
            acc, deadline = [], time.monotonic() + 3.0
            while time.monotonic() < deadline:
                m = c.wait("HIGHRES_IMU", timeout=0.5)
                if m is not None:
                    acc.append(m.zacc)
        finally:
            c.close()
    assert len(acc) > 50, "PX4 streamed no HIGHRES_IMU on its API link"
    return float(np.std(acc))


@needs_px4
@pytest.mark.px4
def test_sihs_imu_noise_is_scaled_in_a_patched_build():
    if not px4_sih.scales_imu_noise(px4_dir()):
        pytest.skip("this PX4 build has no SIH noise patch (docs/guide/real-drones.md: SIH's IMU noise)")
    upstream, quiet = _imu_noise_on_the_ground(1.0), _imu_noise_on_the_ground(0.25)
    assert 0.15 < quiet / upstream < 0.4, (upstream, quiet)


# The tests below share one fleet (module scope): PX4's ports are fixed, so nothing else can
# start a PX4 until it stops at the module's end; test_stop_... above runs before it.
@pytest.fixture(scope="module")
def px4_fleet(router):
    """Three PX4 SIH instances on a 3 m triangle, SIH's truth on the router."""
    with Px4SihFleet(count=3, root=px4_dir(), positions=TRIANGLE, truth=True, truth_endpoint=router) as fleet:
        yield fleet


@pytest.mark.px4
@needs_px4
def test_px4_sih_lays_out_ports_sysids_and_homes_on_loopback(px4_fleet):
    for inst in px4_fleet.instances:
        c = MavClient(inst.api_port, sysid=inst.sysid)
        try:
            hb = c.wait("HEARTBEAT", timeout=5.0)
            assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_PX4, f"no PX4 heartbeat from sysid {inst.sysid}"
            c.mav.command_long_send(inst.sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                    mav.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
            home = c.wait("HOME_POSITION", timeout=5.0)
            assert home is not None
            n, e, _ = geodetic_to_ned(home.latitude * 1e-7, home.longitude * 1e-7, 0.0, *px4_fleet.home)
            east, north = TRIANGLE[inst.instance]
            assert math.hypot(e - east, n - north) < 2.0, (inst.sysid, e, n)   # GPS: 0.2 m noise
        finally:
            c.close()
        binds = udp_binds(inst.process.pid)
        assert binds and all(a.startswith("127.") for a, _ in binds), binds


@pytest.mark.px4
@needs_px4
def test_sih_truth_is_published_on_the_vehicles_clock(router, px4_fleet):
    got: dict[int, list[schemas.Truth]] = {}
    session = zenoh.open(sessions.client_config(router))
    sub = session.declare_subscriber(keys.SIM_TRUTH_ALL, lambda s: got.setdefault((m := schemas.decode(s)).sysid, []).append(m))
    c = MavClient(px4_fleet.instances[1].api_port, sysid=2)
    try:
        time.sleep(2.0)
        lp = c.fresh("LOCAL_POSITION_NED", timeout=3.0)
        wall = time.time()
        assert lp is not None
    finally:
        c.close()
        sub.undeclare()
        session.close()
    assert sorted(got) == [1, 2, 3]
    assert all(len(v) >= 25 for v in got.values()), {k: len(v) for k, v in got.items()}   # 25 Hz
    last = got[2][-1]
    assert abs(last.t - (lp.time_boot_ms * 1e-3 + (last.wall - wall))) < 0.1   # PX4's boot clock
    assert last.origin == px4_fleet.instances[1].home
    east, north, up = ned_to_enu(lp.x, lp.y, lp.z)
    assert math.hypot(last.local_position[0] - east, last.local_position[1] - north) < 1.5   # on the ground


def _set_int_param(port: int, sysid: int, name: str, value: int) -> None:
    c = MavClient(port, sysid=sysid)
    try:
        assert c.wait("HEARTBEAT", timeout=5)
        c.mav.param_set_send(sysid, 1, name.encode(), struct.unpack("<f", struct.pack("<i", value))[0],
                             mav.MAV_PARAM_TYPE_INT32)                 # PX4's bytewise INT32
        assert c.wait("PARAM_VALUE", lambda m: m.param_id == name, timeout=5), name
    finally:
        c.close()


@pytest.mark.px4
@needs_px4
def test_mlcs_check_reads_px4s_own_parameters_and_refuses_its_default_offboard_loss(px4_fleet):
    """On each API link, then on the GCS port where all three PX4s send (one URL, three vehicles)."""
    def check(urls: list[str] | None = None) -> subprocess.CompletedProcess:
        urls = urls or [inst.vehicle_url for inst in px4_fleet.instances]
        return subprocess.run([sys.executable, "-m", "ground_station.cli", "check", "positioning",
                               *[a for u in urls for a in ("--vehicle", u)]],
                              cwd=ROOT, capture_output=True, text=True, timeout=120)
    ok = check()
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert ok.stdout.count("5 (Hold)") == 3 and "every vehicle passes" in ok.stdout   # mlcs px4-sih sets it
    second = px4_fleet.instances[1]
    _set_int_param(second.api_port, second.sysid, "COM_OBL_RC_ACT", 0)                # PX4's own default
    try:
        bad = check(["udpin://127.0.0.1:14550"])
        assert bad.returncode == 2, bad.stdout + bad.stderr
        assert [c.strip() for c in bad.stdout.splitlines()[0].split("|")[1:]] == ["vehicle 1", "vehicle 2", "vehicle 3"]
        assert "REFUSED: vehicle 2: COM_OBL_RC_ACT is 0 (Position)" in bad.stderr, bad.stderr
    finally:
        _set_int_param(second.api_port, second.sysid, "COM_OBL_RC_ACT", 5)


@pytest.mark.px4
@needs_px4
def test_mlcs_fly_flies_positioning_on_three_px4_sih_and_lands_them(px4_fleet, router, tmp_path):
    """The ground station unchanged against real PX4: the mission completes, PX4 itself reports
    every vehicle on the ground and disarmed, and the report is judged on SIH's truth.
    The positioning mission at 3 m sides, not 2: on SIH's GPS (eph 0.9 m) the separation margin is
    0.86 m and the robots' errors reach 0.4 m, so the 2 m triangle is aborted for separation in
    some runs (benchmarks.px4_vs_sitl flies the shipped one)."""
    text = (ROOT / "ground_station" / "missions" / "positioning.toml").read_text()
    wide = text.replace("[formation.p_F]\noffset = 2.0", "[formation.p_F]\noffset = 3.0").replace(
        "[formation.q_F]\noffset = 2.0", "[formation.q_F]\noffset = 3.0")
    assert wide.count("offset = 3.0") == 2
    mission = tmp_path / "positioning-3m.toml"
    mission.write_text(wide)
    urls = [a for inst in px4_fleet.instances for a in ("--vehicle", inst.vehicle_url)]
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "fly", str(mission), *urls, "--connect",
                        router, "--runs", str(tmp_path), "--no-mcap"], cwd=ROOT, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    report = json.loads((tmp_path / "latest" / "report.json").read_text())
    assert report["ok"] and report["landed"] and report["ended"] == "completed"
    assert report["errors_source"] == "truth" and report["truth_samples"] >= 0.95 * report["samples"]
    assert report["min_separation"]["distance_m"] >= report["min_separation"]["limit_m"]
    for inst in px4_fleet.instances:
        c = MavClient(inst.api_port, sysid=inst.sysid)
        try:
            hb = c.fresh("HEARTBEAT", timeout=3.0)
            ext = c.fresh("EXTENDED_SYS_STATE", timeout=3.0)
            assert hb is not None and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
            assert ext is not None and ext.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        finally:
            c.close()


def test_the_relays_clock_takes_the_least_delayed_system_time_and_never_goes_back():
    from vehicle_sitl.px4.sih_relay import _VehicleClock
    c = _VehicleClock(speed_factor=2.0)
    assert c.at(100.0) is None
    c.heard(10_000, 100.003)                 # boot 10 s, heard 3 ms late
    c.heard(10_200, 100.100)                 # boot 10.2 s, heard on time: the better offset
    assert c.at(100.1) == pytest.approx(10.2)
    t1 = c.at(100.2)
    assert t1 == pytest.approx(10.4)
    c.heard(10_390, 100.2)                   # a later, more delayed SYSTEM_TIME changes nothing
    assert c.at(100.2) > t1 and c.at(100.2) - t1 < 1e-5   # never back, never a jump
