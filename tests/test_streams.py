"""What the SITL vehicle says of itself (vehicle_sitl.mavlink.streams), built in-process without sockets."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import enu_to_ned
from vehicle_sitl.autopilot.commander import Commander, Home
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.sensors import PRESETS
from vehicle_sitl.mavlink.streams import Telemetry
from vehicle_sitl.vehicle import SimVehicle


def telemetry(sysid: int = 1) -> Telemetry:
    vehicle = SimVehicle()
    return Telemetry(Commander(vehicle, Params(sysid), Home(47.397742, 8.545594, 488.0)), sysid)


def wire(m: mav.MAVLink_message) -> mav.MAVLink_message:
    """The message as a client receives it (packed and parsed)."""
    buf = m.pack(mav.MAVLink(None, srcSystem=1, srcComponent=1))
    return mav.MAVLink(None).parse_char(buf)


def test_autopilot_version_is_px4_1_15_with_px4s_capabilities():
    av = wire(telemetry(1).autopilot_version())
    assert av.capabilities == 0xE8FF                       # what a PX4 multicopter advertises
    v = av.flight_sw_version
    assert (v >> 24, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF) == (1, 15, 0, mav.FIRMWARE_VERSION_TYPE_OFFICIAL)
    assert (av.vendor_id, av.product_id) == (0x26AC, 0x0011)
    other = wire(telemetry(2).autopilot_version())
    assert av.uid != other.uid and list(other.uid2)[0] == 2  # distinct per vehicle


def test_statustext_is_cut_to_its_field():
    st = wire(telemetry().statustext(mav.MAV_SEVERITY_WARNING, "x" * 49 + "yz and more"))
    assert st.severity == mav.MAV_SEVERITY_WARNING
    assert st.text == "x" * 49 + "y"


def test_time_boot_ms_wraps_like_a_uint32():
    t = telemetry()
    t.commander.vehicle.time = 2 ** 32 / 1000 + 1.5        # 49.7 days and 1.5 s after boot
    assert wire(t.attitude()).time_boot_ms == 1500


def _rtk_vehicle_after(seconds: float) -> Telemetry:
    """A vehicle with RTK sensors, idle on the ground at its home (the truth is 0, 0, 0)."""
    vehicle = SimVehicle(sensors=PRESETS["rtk"], sensor_seed=3)
    t = Telemetry(Commander(vehicle, Params(1), Home(47.397742, 8.545594, 488.0)), 1)
    while vehicle.time < seconds:
        vehicle.step()
    return t


def test_position_streams_report_the_estimate_never_the_truth():
    t = _rtk_vehicle_after(3.0)
    v = t.commander.vehicle
    assert v.state[:6] == (0.0,) * 6
    lpos = wire(t.local_position_ned())
    n, e, d = enu_to_ned(*v.estimate[:3])
    assert (lpos.x, lpos.y, lpos.z) == pytest.approx((n, e, d), abs=1e-6)
    assert 1e-4 < abs(lpos.x) + abs(lpos.y) + abs(lpos.z) < 0.1
    gpos = wire(t.global_position_int())
    assert gpos.relative_alt == round(1000 * v.estimate.z)
    assert wire(t.altitude()).altitude_local == pytest.approx(v.estimate.z, abs=1e-6)


def test_estimator_status_and_gps_accuracy_follow_the_preset():
    """ESTIMATOR_STATUS as EKF2: horizontal √(σ_N² + σ_E²), vertical σ_D; GPS_RAW_INT an RTK fix
    with the receiver's accuracy (h_acc as a radius too)."""
    t = _rtk_vehicle_after(3.0)
    sx, sz = t.commander.vehicle.estimate_sigma
    status = wire(t.estimator_status())
    assert status.pos_horiz_accuracy == pytest.approx(math.sqrt(2) * sx, rel=1e-6)
    assert status.pos_vert_accuracy == pytest.approx(sz, rel=1e-6)
    rtk = PRESETS["rtk"]
    assert math.sqrt(2) * rtk.horizontal.bias_m < status.pos_horiz_accuracy < math.sqrt(2) * rtk.horizontal.sigma_m
    assert status.flags & mav.ESTIMATOR_POS_HORIZ_ABS and status.flags & mav.ESTIMATOR_PRED_POS_HORIZ_REL
    gps = wire(t.gps_raw_int())
    assert gps.fix_type == mav.GPS_FIX_TYPE_RTK_FIXED
    assert gps.h_acc == round(1000 * math.sqrt(2) * rtk.horizontal.sigma_m) == 16
    assert gps.v_acc == round(1000 * rtk.vertical.sigma_m) == 22


def test_ideal_sensors_report_the_truth_with_zero_uncertainty():
    t = telemetry()
    while t.commander.vehicle.time < 1.5:
        t.commander.vehicle.step()
    status = wire(t.estimator_status())
    assert (status.pos_horiz_accuracy, status.pos_vert_accuracy) == (0.0, 0.0)
    assert status.flags & mav.ESTIMATOR_POS_HORIZ_ABS
    lpos = wire(t.local_position_ned())
    assert (lpos.x, lpos.y, lpos.z) == (0.0, 0.0, 0.0)
    gps = wire(t.gps_raw_int())
    assert gps.fix_type == mav.GPS_FIX_TYPE_3D_FIX and (gps.h_acc, gps.v_acc) == (0, 0)
