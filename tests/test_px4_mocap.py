"""PX4 navigating on motion capture (`mlcs px4-sih --navigation mocap`): the relay turns SIH's
truth into the ODOMETRY a mocap bridge sends PX4, and EKF2 runs on it alone.

The unit tests need no PX4; the px4-marked ones start three PX4 SIH instances from $PX4_DIR
(`make test-px4`) and skip, saying why, where it is unset.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import geodetic_to_ned, ned_to_geodetic
from bridge.mavlink.px4 import SITL_HOME
from bridge.zenoh import keys, schemas, sessions
from vehicle_sitl.px4 import sih as px4_sih
from vehicle_sitl.px4.sih import NAVIGATION_PARAMS, Px4SihError, Px4SihFleet, home_of, px4_dir
from vehicle_sitl.px4.sih_relay import ORIGIN_S, Mocap
from vehicle_sitl.testing.sitl_fleet import MavClient

ROOT = Path(__file__).resolve().parents[1]
needs_px4 = pytest.mark.skipif(
    not __import__("os").environ.get(px4_sih.PX4_DIR_ENV),
    reason="PX4_DIR is unset: build PX4 SITL (docs/guide/real-drones.md) and set PX4_DIR to run it")
TRIANGLE = [(0.0, 0.0), (-2.0, 0.0), (-1.0, -1.732)]   # the shipped positioning mission's 2 m triangle


def _hil(home, north: float, east: float, up: float) -> mav.MAVLink_hil_state_quaternion_message:
    lat, lon, alt = ned_to_geodetic(north, east, -up, *home)
    return mav.MAVLink_hil_state_quaternion_message(0, (1.0, 0.0, 0.0, 0.0), 0, 0, 0, round(lat * 1e7),
                                                    round(lon * 1e7), round(alt * 1e3), 50, -20, 10, 0, 0, 0, 0, 0)


def test_mocap_sets_the_ekf_origin_then_sends_truth_as_vision_odometry():
    home = home_of(SITL_HOME, 2.0, 0.0)
    mocap = Mocap(2, home, noise_m=0.001)
    parser = mav.MAVLink(None)
    first = [parser.parse_buffer(b) for b in (mocap.answer(_hil(home, 0, 0, 0), t) for t in np.arange(0, ORIGIN_S, 0.04))
             if b is not None]
    origins = [m for ms in first for m in ms]
    assert 4 <= len(origins) <= 6 and all(m.get_type() == "SET_GPS_GLOBAL_ORIGIN" for m in origins)   # 5 Hz
    o = origins[0]
    assert (o.target_system, o.latitude, o.longitude, o.altitude) == (2, round(home[0] * 1e7), round(home[1] * 1e7),
                                                                      round(home[2] * 1000))
    odo = [parser.parse_buffer(mocap.answer(_hil(home, 1.0, -2.0, 3.0), ORIGIN_S + 0.04 * k))[0] for k in range(200)]
    m = odo[0]
    assert m.get_type() == "ODOMETRY" and m.get_srcSystem() == 2
    assert (m.frame_id, m.child_frame_id) == (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED)
    assert m.estimator_type == mav.MAV_ESTIMATOR_TYPE_VISION       # MOCAP-typed odometry never reaches EKF2
    xyz = np.array([[o.x, o.y, o.z] for o in odo])
    # north and east of home; z is minus the altitude AMSL (PX4 v1.17's EV height reference)
    assert xyz.mean(0) == pytest.approx([1.0, -2.0, -(home[2] + 3.0)], abs=0.01)
    assert 0.0005 < xyz[:, 0].std() < 0.002                        # the mocap's 1 mm of white noise
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.5, -0.2, 0.1), abs=0.05)
    assert m.pose_covariance[0] == pytest.approx(1e-6) and mocap.sent == 200


def test_a_navigation_px4_sih_does_not_know_is_refused(tmp_path):
    with pytest.raises(Px4SihError, match="navigation must be one of gps, mocap"):
        Px4SihFleet(count=1, root=tmp_path, navigation="vicon").check()
    assert NAVIGATION_PARAMS["mocap"]["EKF2_GPS_CTRL"] == "0" and NAVIGATION_PARAMS["gps"] == {}


@pytest.fixture(scope="module")
def mocap_fleet(router):
    """Three PX4 SIH instances on the shipped 2 m positioning triangle, navigating on mocap."""
    with Px4SihFleet(count=3, root=px4_dir(), positions=TRIANGLE, truth=True, truth_endpoint=router,
                     navigation="mocap") as fleet:
        yield fleet


@pytest.mark.px4
@needs_px4
def test_px4_on_mocap_knows_where_it_is_to_centimetres(mocap_fleet, router):
    """Home where it was put, and EKF2's position within 3 cm of SIH's truth on the ground (on
    SIH's GPS, 0.2-0.35 m), with an accuracy that lets the 2 m triangle pass the audit."""
    session = zenoh.open(sessions.client_config(router))
    truth: dict[int, schemas.Truth] = {}
    sub = session.declare_subscriber(keys.SIM_TRUTH_ALL, lambda s: truth.__setitem__(
        int(str(s.key_expr).split("/")[2]), schemas.decode(s.payload.to_bytes(), str(s.encoding))))
    try:
        for inst in mocap_fleet.instances:
            c = MavClient(inst.api_port, sysid=inst.sysid)
            try:
                c.mav.command_long_send(inst.sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                        mav.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
                home = c.wait("HOME_POSITION", timeout=5.0)
                assert home is not None
                n, e, d = geodetic_to_ned(home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3,
                                          *inst.home)
                assert math.hypot(n, e) < 0.03 and abs(d) < 0.03, (inst.sysid, n, e, d)
                lp = c.fresh("LOCAL_POSITION_NED", timeout=3.0)
                est = c.fresh("ESTIMATOR_STATUS", timeout=5.0)
                t = truth[inst.sysid].local_position                   # ENU of its home
                assert math.dist((lp.y, lp.x, -lp.z), t) < 0.03, (inst.sysid, lp, t)
                assert est.pos_horiz_accuracy < 0.05, est
            finally:
                c.close()
    finally:
        sub.undeclare()
        session.close()


@pytest.mark.px4
@needs_px4
def test_mlcs_fly_flies_the_shipped_positioning_on_px4_navigating_on_mocap(mocap_fleet, router, tmp_path):
    """The shipped 2 m triangle, which on GPS the separation margin aborts in about half the
    take-offs, completes and lands; its errors on SIH's truth stay under GPS's (x_F 727 mm,
    p_F 826 mm): what is left, 0.2-0.3 m at the peak from run to run, is PX4 SIH's own position
    hold wandering about 0.1 m (benchmarks.px4_hover)."""
    urls = [a for inst in mocap_fleet.instances for a in ("--vehicle", inst.vehicle_url)]
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "fly", "positioning", *urls, "--connect",
                        router, "--runs", str(tmp_path), "--no-mcap", "--compensation", "adaptive"], cwd=ROOT,
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    report = json.loads((tmp_path / "latest" / "report.json").read_text())
    assert report["ended"] == "completed" and report["errors_source"] == "truth"
    assert report["truth_samples"] >= 0.95 * report["samples"]
    assert report["min_separation"]["distance_m"] >= report["min_separation"]["limit_m"]
    for key in ("x_F", "y_F", "z_F", "p_F", "q_F"):
        assert report["errors"][key]["peak"] < 0.45, report["errors"]
