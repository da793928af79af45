"""PX4's MAVLink conventions (bridge.mavlink.px4): modes, type_mask, parameter encoding."""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import common as mav

from bridge.link.offboard import NedSetpoint
from bridge.mavlink.px4 import TYPE_MASK_ALL, Mode, TypeMask, decode_param, encode_param, px4_mode_label

INT32, REAL32, INT8 = mav.MAV_PARAM_TYPE_INT32, mav.MAV_PARAM_TYPE_REAL32, mav.MAV_PARAM_TYPE_INT8


def test_type_mask_round_trips_every_mask():
    for mask in range(1 << 12):
        assert TypeMask.decode(mask).encode() == mask
    assert TypeMask.decode(TYPE_MASK_ALL) == TypeMask(force=True)
    assert not TypeMask.decode(TYPE_MASK_ALL).any_used()


def test_type_mask_meaning_matches_px4():
    # DroneKit's documented position-only mask: bits 0-2 clear, bit 9 set, everything else ignored.
    dk = TypeMask.decode(0b0000111111111000)
    assert dk.position == (True, True, True) and dk.velocity == (False,) * 3 and dk.acceleration == (False,) * 3
    assert dk.force and not dk.yaw and not dk.yaw_rate
    only_east_velocity = TypeMask(velocity=(False, True, False), yaw=True).encode()
    assert only_east_velocity == TYPE_MASK_ALL & ~(1 << 4) & ~(1 << 10) & ~(1 << 9)
    assert NedSetpoint(position=(1, 2, 3), yaw=0.0).type_mask() == 0x9F8   # velocity, acceleration, yaw rate ignored


def test_modes_are_px4_custom_modes():
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.LOITER.custom_mode == (4 << 16) | (3 << 24)
    for m in Mode:
        assert Mode.from_custom_mode(m.custom_mode) is m
    assert Mode.from_main_sub(3, 7) is Mode.POSCTL             # PX4 ignores sub modes outside AUTO
    assert Mode.from_main_sub(4, 8) is None                    # AUTO.FOLLOW_TARGET: not one we fly
    assert Mode.MISSION.label == "AUTO.MISSION"
    assert px4_mode_label(Mode.RTL.custom_mode) == "AUTO.RTL"
    assert px4_mode_label(4 << 16 | 4 << 24) == "AUTO.MISSION"
    assert px4_mode_label(7, autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA) == "custom:7"


def test_mode_labels():
    assert px4_mode_label(6 << 16) == "OFFBOARD"
    assert px4_mode_label((4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert px4_mode_label(3 << 16) == "POSCTL"
    assert px4_mode_label(5, autopilot=mav.MAV_AUTOPILOT_ARDUPILOTMEGA) == "custom:5"


def test_param_codec_is_px4_bytewise():
    for v in (0, 1, 5, -1, 123456, -2**31):
        wire = encode_param(v, INT32)
        assert struct.pack("<f", wire) == struct.pack("<i", v)
        assert decode_param(struct.pack("<f", wire), INT32) == v
    assert decode_param(struct.pack("<f", encode_param(-3, INT8)), INT8) == -3
    assert encode_param(1.5, REAL32) == 1.5
    with pytest.raises(ValueError):
        encode_param(4.5, INT32)


def test_force_bit_is_refused_only_with_accelerations_as_px4_does():
    """PX4's mavlink_receiver drops a setpoint with bit 9 only when it uses an acceleration."""
    from vehicle_sitl.mavlink.server import decode_setpoint

    def sp(mask: int):
        return decode_setpoint(mav.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mav.MAV_FRAME_LOCAL_NED, mask, 1.0, 2.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0), yaw_enu=0.0)
    dronekit = sp(0b0000111111111000)
    assert not isinstance(dronekit, str)
    assert dronekit.position == (2.0, 1.0, 3.0) and dronekit.velocity == (None,) * 3 and dronekit.acceleration == (None,) * 3
    assert sp(0b111000111111) == "force setpoints unsupported"          # accelerations used, bit 9 set
    assert not isinstance(sp(0b110000111111), str)                     # the same without bit 9: flown


def test_global_setpoints_become_local_ones_as_px4_makes_them():
    from bridge.mavlink.frames import ned_to_geodetic
    from vehicle_sitl.autopilot.commander import Home
    from vehicle_sitl.mavlink.server import global_to_local
    home = Home(47.397742, 8.545594, 488.0)
    lat, lon, _ = ned_to_geodetic(3.0, -2.0, 0.0, home.lat_deg, home.lon_deg, home.alt_m)

    def msg(frame: int, alt: float, mask: int = 0b110111111000):
        return mav.MAVLink_set_position_target_global_int_message(
            0, 1, 1, frame, mask, round(lat * 1e7), round(lon * 1e7), alt, 0.5, 0, 0, 0, 0, 0, 0.3, 0)
    rel = global_to_local(msg(mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 2.5), home)
    amsl = global_to_local(msg(mav.MAV_FRAME_GLOBAL_INT, 490.5), home)
    for m in (rel, amsl):
        assert m.coordinate_frame == mav.MAV_FRAME_LOCAL_NED and m.type_mask == 0b110111111000 and m.yaw == 0.3
        assert (m.x, m.y, m.z) == pytest.approx((3.0, -2.0, -2.5), abs=0.01)      # 1e-7 deg: ~1 cm
    partial = global_to_local(msg(mav.MAV_FRAME_GLOBAL_INT, 490.5, mask=0b110111111100), home)   # z ignored
    assert partial.type_mask & 0b111 == 0b111                  # PX4: a position needs all three axes
    assert global_to_local(msg(mav.MAV_FRAME_LOCAL_NED, 2.0), home) == "coordinate frame unsupported"
