"""ENU <-> NED conversions and the fleet frame (bridge.mavlink.frames): every pair round-trips, has the
right signs, and vehicles with different homes share one fleet frame."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from bridge.mavlink.frames import (
    FleetFrame,
    attitude_enu_to_ned,
    attitude_ned_to_enu,
    axes_enu_to_ned,
    axes_ned_to_enu,
    body_rates_flu_to_frd,
    body_to_local_ned,
    enu_to_ned,
    euler_to_quaternion,
    ned_to_enu,
    ned_to_geodetic,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
    yaw_rate_enu_to_ned,
    yaw_rate_ned_to_enu,
)

HOME = (47.397742, 8.545594, 488.0)   # PX4 SITL's default home
finite = st.floats(-1e3, 1e3, allow_nan=False)
angle = st.floats(-math.pi, math.pi - 1e-9, allow_nan=False)


def _same_angle(a: float, b: float) -> bool:
    return abs(math.remainder(a - b, 2 * math.pi)) < 1e-9


@given(finite, finite, finite)
def test_vectors_round_trip(x, y, z):
    assert ned_to_enu(*enu_to_ned(x, y, z)) == (x, y, z)
    assert enu_to_ned(1.0, 2.0, 3.0) == (2.0, 1.0, -3.0)       # east 1, north 2, up 3


@given(angle, angle, angle)
def test_angles_round_trip(roll, pitch, yaw):
    back = attitude_ned_to_enu(*attitude_enu_to_ned(roll, pitch, yaw))
    assert all(_same_angle(a, b) for a, b in zip(back, (roll, pitch, yaw)))
    assert _same_angle(yaw_ned_to_enu(yaw_enu_to_ned(yaw)), yaw)
    assert yaw_rate_ned_to_enu(yaw_rate_enu_to_ned(roll)) == roll
    assert body_rates_flu_to_frd(*body_rates_flu_to_frd(roll, pitch, yaw)) == (roll, pitch, yaw)


@given(angle, st.floats(-1.5, 1.5), angle)
def test_euler_to_quaternion_is_scipys_zyx_in_mavlinks_order(roll, pitch, yaw):
    from scipy.spatial.transform import Rotation
    x, y, z, w = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()
    q = euler_to_quaternion(roll, pitch, yaw)
    sign = 1.0 if q[0] * w + q[1] * x + q[2] * y + q[3] * z >= 0 else -1.0     # q and -q are one rotation
    assert q == pytest.approx([sign * w, sign * x, sign * y, sign * z], abs=1e-12)


def test_headings_and_rates_have_px4_signs():
    assert _same_angle(yaw_enu_to_ned(math.pi / 2), 0.0)        # facing north
    assert _same_angle(yaw_enu_to_ned(0.0), math.pi / 2)        # facing east
    assert yaw_rate_enu_to_ned(0.3) == -0.3                      # CCW from above is negative in NED
    assert axes_enu_to_ned(True, False, True) == (False, True, True)
    assert axes_ned_to_enu(*axes_enu_to_ned(True, False, False)) == (True, False, False)


def test_body_frame_rotates_by_the_heading_only():
    east = body_to_local_ned((1.0, 0.0, 0.5), math.pi / 2)       # nose east: forward is east
    assert abs(east[0]) < 1e-12 and abs(east[1] - 1.0) < 1e-12 and east[2] == 0.5


# ----- the fleet frame ----------------------------------------------------------------------------
@pytest.mark.parametrize("east,north,up", [(0.0, 0.0, 0.0), (3.0, 0.0, 0.0), (0.0, 25.0, 0.0),
                                           (-40.0, 65.0, 1.5), (7.3, -2.1, -0.4)])
def test_fleet_frame_offsets_and_round_trip(east, north, up):
    fleet = FleetFrame(*HOME)
    lat, lon, alt = ned_to_geodetic(north, east, -up, *HOME)
    # SITL: home is the local origin
    off = fleet.vehicle_origin_offset_enu(lat, lon, alt)
    assert off == pytest.approx((east, north, up), abs=1e-6)
    # PX4 after arming elsewhere: home at local (x, y, z); the local origin is home - that
    home_local = (1.5, -2.0, -0.3)
    off2 = fleet.vehicle_origin_offset_enu(lat, lon, alt, home_local_ned=home_local)
    assert fleet.to_fleet_enu(home_local, off2) == pytest.approx((east, north, up), abs=1e-6)
    for p_ned in [(0.0, 0.0, 0.0), (4.0, -3.0, -2.0), (-30.0, 12.5, -10.0)]:
        enu = fleet.to_fleet_enu(p_ned, off)
        assert enu == pytest.approx((east + p_ned[1], north + p_ned[0], up - p_ned[2]), abs=1e-9)
        assert fleet.to_vehicle_ned(enu, off) == pytest.approx(p_ned, abs=1e-9)
    assert fleet.velocity_to_fleet_enu((1.0, 2.0, 3.0)) == (2.0, 1.0, -3.0)
    assert fleet.velocity_to_vehicle_ned(fleet.velocity_to_fleet_enu((1.0, 2.0, 3.0))) == (1.0, 2.0, 3.0)


def test_two_vehicles_one_frame():
    """The same fleet point, seen from two vehicles with homes 25 m apart, maps to one NED each."""
    fleet = FleetFrame(*HOME)
    off_a = fleet.vehicle_origin_offset_enu(*HOME)
    off_b = fleet.vehicle_origin_offset_enu(*ned_to_geodetic(25.0, 3.0, 0.0, *HOME))
    target = (1.0, 10.0, 2.0)
    a, b = fleet.to_vehicle_ned(target, off_a), fleet.to_vehicle_ned(target, off_b)
    assert a == pytest.approx((10.0, 1.0, -2.0), abs=1e-6)
    assert b == pytest.approx((-15.0, -2.0, -2.0), abs=1e-6)
    assert attitude_ned_to_enu(*attitude_ned_to_enu(0.1, 0.2, 0.3)) == pytest.approx((0.1, 0.2, 0.3))
    assert attitude_ned_to_enu(0.1, 0.2, 0.0) == pytest.approx((0.1, -0.2, math.pi / 2))


def test_local_enu_with_its_geodetic_origin_in_the_fleet_frame():
    """mlcs.Truth's local position + exact origin lands where the HOME_POSITION path puts it."""
    fleet = FleetFrame(*HOME)
    origin = ned_to_geodetic(25.0, 3.0, -1.0, *HOME)
    local = (0.4, -1.2, 2.0)
    via_home = fleet.to_fleet_enu(enu_to_ned(*local), fleet.vehicle_origin_offset_enu(*origin))
    assert fleet.local_enu_to_fleet(origin, local) == pytest.approx(via_home, abs=1e-12)
    assert fleet.local_enu_to_fleet(origin, local) == pytest.approx((3.4, 23.8, 3.0), abs=1e-6)
