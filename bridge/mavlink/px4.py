"""PX4's MAVLink conventions in one place: what PX4 puts on the wire and what it expects back.

The SITL vehicle (which behaves like PX4) and the ground-station link (which flies PX4) both
use this module, so the two sides cannot drift apart. Sources: PX4's px4_custom_mode.h
(modes), commander (force-arm magic, offboard availability), mavlink_receiver (type_mask
semantics), the parameter protocol's MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, and the
PX4 parameter reference (failsafe action numbering). See docs/design.md §7.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import Enum
from typing import Any

from pymavlink.dialects.v20 import common as mav

SITL_HOME = (47.397742, 8.545594, 488.0)
"""PX4 SITL's default home (lat deg, lon deg, alt m AMSL): our SITL vehicles' too, and where the
in-process simulator's fleet frame is put on a map."""


def message_interval_us(hz: float) -> float:
    """SET_MESSAGE_INTERVAL's interval for a rate: 1e6 / hz µs, and -1 (stop) for 0 Hz (its 0
    would restore the default rate instead). hz must be finite and >= 0."""
    if not (math.isfinite(hz) and hz >= 0):
        raise ValueError(f"message rate must be >= 0 Hz, got {hz}")
    return -1.0 if hz == 0 else 1e6 / hz


def sitl_api_urls(count: int = 3) -> list[str]:
    """Where PX4 SITL instances 0..count−1 send their API link (14540 + instance): the ground
    station's default vehicles for a formation of `count`."""
    return [f"udpin://0.0.0.0:{14540 + i}" for i in range(count)]


SITL_API_URLS = sitl_api_urls(3)
"""The paper's three: PX4 SITL instances 0..2."""

RESULT_UNSUPPORTED_MAV_FRAME = 9
"""MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME (newer MAVLink than pymavlink's dialect): PX4's answer
to a COMMAND_INT in a frame it does not take."""

AUTOPILOT_COMPID = mav.MAV_COMP_ID_AUTOPILOT1
"""PX4 answers commands from component 1."""

FORCE_ARM_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces arming or disarming (disarm in the air)."""

PX4_CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | mav.MAV_PROTOCOL_CAPABILITY_FTP
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
"""AUTOPILOT_VERSION.capabilities of a PX4 multicopter (0xE8FF; FLIGHT_TERMINATION is the bit
older MAVLink definitions call SET_ACTUATOR_TARGET)."""


def px4_sw_version(major: int, minor: int, patch: int,
                   release_type: int = mav.FIRMWARE_VERSION_TYPE_OFFICIAL) -> int:
    """AUTOPILOT_VERSION.flight_sw_version as PX4 packs it: one byte each, 0xMMmmppTT."""
    return (major << 24) | (minor << 16) | (patch << 8) | release_type


# ----- flight modes: HEARTBEAT.custom_mode = (main << 16) | (sub << 24) -------------------------
class Mode(Enum):
    """Main and sub mode of each PX4 mode we fly (px4_custom_mode.h)."""

    POSCTL = (3, 0)
    OFFBOARD = (6, 0)
    TAKEOFF = (4, 2)
    LOITER = (4, 3)
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def label(self) -> str:
        return {"TAKEOFF": "AUTO.TAKEOFF", "LOITER": "AUTO.LOITER", "MISSION": "AUTO.MISSION", "RTL": "AUTO.RTL",
                "LAND": "AUTO.LAND"}.get(self.name, self.name)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> "Mode | None":
        """The mode for DO_SET_MODE's (param2, param3); None if it is not one of ours."""
        for m in cls:
            # PX4 ignores the sub mode outside AUTO (main 4)
            if m.value == (main, sub) or (main != 4 and m.value[0] == main):
                return m
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> "Mode | None":
        return cls.from_main_sub((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


# Every PX4 main mode and AUTO sub mode, for labelling what a real vehicle reports.
_PX4_MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
             7: "STABILIZED", 8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
_PX4_AUTO = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
             7: "RTGS", 8: "FOLLOW_TARGET", 9: "PRECLAND", 10: "VTOL_TAKEOFF"}


def px4_mode_label(custom_mode: int, base_mode: int = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                   autopilot: int = mav.MAV_AUTOPILOT_PX4) -> str:
    """"OFFBOARD", "AUTO.LOITER", ... from HEARTBEAT fields; "custom:<n>" when not PX4-style."""
    if autopilot != mav.MAV_AUTOPILOT_PX4 or not base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"custom:{custom_mode}"
    main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    name = _PX4_MAIN.get(main)
    if name is None:
        return f"custom:{custom_mode}"
    if main == 4:
        return f"AUTO.{_PX4_AUTO.get(sub, str(sub))}"
    return name


# ----- offboard ------------------------------------------------------------------------------------
OFFBOARD_MIN_RATE_HZ = 2.0
"""PX4 refuses (and leaves) OFFBOARD unless setpoints arrive faster than this."""

OFFBOARD_ENTRY_MAX_AGE_S = 1.0 / OFFBOARD_MIN_RATE_HZ
"""Entering OFFBOARD needs a setpoint younger than this (MAVSDK calls start() 1 ms after its
first setpoint, so "younger than one period" is the rule PX4 applies in practice)."""

# SET_POSITION_TARGET_LOCAL_NED / POSITION_TARGET_LOCAL_NED type_mask: a set bit IGNORES a field.
# Bits 0-2 position, 3-5 velocity, 6-8 acceleration (each x, y, z = N, E, D), 9 "accelerations
# are forces", 10 yaw, 11 yaw rate.
IGNORE_POSITION = 0b111
IGNORE_VELOCITY = 0b111 << 3
IGNORE_ACCELERATION = 0b111 << 6
FORCE_SETPOINT = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11
TYPE_MASK_ALL = IGNORE_POSITION | IGNORE_VELOCITY | IGNORE_ACCELERATION | FORCE_SETPOINT \
    | IGNORE_YAW | IGNORE_YAW_RATE
"""Every bit set: nothing commanded (what POSITION_TARGET_LOCAL_NED reports without a setpoint)."""

Used3 = tuple[bool, bool, bool]


@dataclass(frozen=True)
class TypeMask:
    """Which fields of a position target are used, per NED axis (the inverse of the bits)."""

    position: Used3 = (False, False, False)
    velocity: Used3 = (False, False, False)
    acceleration: Used3 = (False, False, False)
    yaw: bool = False
    yaw_rate: bool = False
    force: bool = False

    @classmethod
    def decode(cls, mask: int) -> "TypeMask":
        def used(base: int) -> Used3:
            return (not mask & (1 << base), not mask & (1 << (base + 1)), not mask & (1 << (base + 2)))
        return cls(position=used(0), velocity=used(3), acceleration=used(6),
                   yaw=not mask & IGNORE_YAW, yaw_rate=not mask & IGNORE_YAW_RATE,
                   force=bool(mask & FORCE_SETPOINT))

    def encode(self) -> int:
        mask = 0
        for base, used in ((0, self.position), (3, self.velocity), (6, self.acceleration)):
            for i, u in enumerate(used):
                if not u:
                    mask |= 1 << (base + i)
        if self.force:
            mask |= FORCE_SETPOINT
        if not self.yaw:
            mask |= IGNORE_YAW
        if not self.yaw_rate:
            mask |= IGNORE_YAW_RATE
        return mask

    def any_used(self) -> bool:
        return any(self.position) or any(self.velocity) or any(self.acceleration) or self.yaw or self.yaw_rate


# ----- failsafe actions (PX4 parameter reference) ----------------------------------------------------
# COM_OBL_RC_ACT: what to do when the offboard setpoint stream is lost.
OBL_POSITION, OBL_RETURN, OBL_LAND, OBL_HOLD = 0, 3, 4, 5
OFFBOARD_LOSS_MODES = {OBL_POSITION: Mode.POSCTL, OBL_RETURN: Mode.RTL, OBL_LAND: Mode.LAND,
                       OBL_HOLD: Mode.LOITER}
# NAV_DLL_ACT: what to do when the GCS data link is lost (0 = disabled).
DATALINK_LOSS_MODES = {1: Mode.LOITER, 2: Mode.RTL, 3: Mode.LAND}


# ----- parameters: PX4 packs integers bytewise into PARAM_VALUE's float ------------------------------
_INT_FORMATS = {
    mav.MAV_PARAM_TYPE_UINT8: ("<B", 1), mav.MAV_PARAM_TYPE_INT8: ("<b", 1),
    mav.MAV_PARAM_TYPE_UINT16: ("<H", 2), mav.MAV_PARAM_TYPE_INT16: ("<h", 2),
    mav.MAV_PARAM_TYPE_UINT32: ("<I", 4), mav.MAV_PARAM_TYPE_INT32: ("<i", 4),
}


def decode_param(raw4: bytes, param_type: int) -> float:
    """Value of a param_value field's 4 bytes: integers are packed bytewise (PX4)."""
    if param_type in _INT_FORMATS:
        fmt, n = _INT_FORMATS[param_type]
        return float(struct.unpack(fmt, raw4[:n])[0])
    return float(struct.unpack("<f", raw4)[0])


def encode_param(value: float, param_type: int) -> float:
    """The float to put in param_value for this value and type (integers bytewise)."""
    if param_type in _INT_FORMATS:
        if not float(value).is_integer():
            raise ValueError(f"integer parameter cannot hold {value}")
        fmt, _ = _INT_FORMATS[param_type]
        raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
        return struct.unpack("<f", raw)[0]
    return float(value)


def param_value_bytes(m: Any) -> bytes:
    """The exact 4 bytes of a PARAM_VALUE's or PARAM_SET's param_value (the first payload
    field of both): a round trip through a Python float could alter a NaN's bits."""
    buf = bytes(m.get_msgbuf())
    header = 10 if buf[:1] == b"\xfd" else 6
    raw = buf[header:header + 4]
    return raw.ljust(4, b"\x00") if len(raw) >= 1 else struct.pack("<f", m.param_value)
