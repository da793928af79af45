"""Mission, fence and rally items as PX4 v1.17 accepts them, and where each one is.

What QGroundControl, MAVSDK's MissionRaw and MAVProxy's `wp` upload arrives as MISSION_ITEM_INT
(or the float MISSION_ITEM); PX4's mavlink_mission.cpp decides per item which frames and
commands it takes and answers the others with a MAV_MISSION_RESULT. `check()` gives the same
answers, so a client learns what our vehicle flies exactly as it would from PX4. An accepted
item is kept as it came, and a download sends it back unchanged.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import geodetic_to_ned, ned_to_enu

MISSION, FENCE, RALLY = mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY
ALL_TYPES = mav.MAV_MISSION_TYPE_ALL
# PX4's storage (dataman.h; CONFIG_NUM_MISSION_ITMES_SUPPORTED of px4_sitl_default)
CAPACITY = {MISSION: 10000, FENCE: 64, RALLY: 32}

GLOBAL_FRAMES = {mav.MAV_FRAME_GLOBAL: False, mav.MAV_FRAME_GLOBAL_INT: False,
                 mav.MAV_FRAME_GLOBAL_RELATIVE_ALT: True, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: True}
_C = mav
# commands PX4 takes with a position (global frames) ...
POSITIONED = {
    _C.MAV_CMD_NAV_WAYPOINT, _C.MAV_CMD_NAV_LOITER_UNLIM, _C.MAV_CMD_NAV_LOITER_TIME, _C.MAV_CMD_NAV_LAND,
    _C.MAV_CMD_NAV_TAKEOFF, _C.MAV_CMD_NAV_LOITER_TO_ALT, _C.MAV_CMD_NAV_ROI, _C.MAV_CMD_DO_SET_ROI,
    _C.MAV_CMD_DO_SET_ROI_LOCATION, _C.MAV_CMD_NAV_VTOL_TAKEOFF, _C.MAV_CMD_NAV_VTOL_LAND,
    _C.MAV_CMD_CONDITION_GATE, _C.MAV_CMD_NAV_FENCE_RETURN_POINT, _C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    _C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, _C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
    _C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, _C.MAV_CMD_NAV_RALLY_POINT, _C.MAV_CMD_COMPONENT_ARM_DISARM,
    _C.MAV_CMD_DO_AUTOTUNE_ENABLE,
}
# ... and in MAV_FRAME_MISSION (no position): actions, and RTL
UNPOSITIONED = {
    _C.MAV_CMD_DO_JUMP, _C.MAV_CMD_NAV_ROI, _C.MAV_CMD_DO_SET_ROI, _C.MAV_CMD_DO_WINCH, _C.MAV_CMD_DO_GRIPPER,
    _C.MAV_CMD_DO_CHANGE_SPEED, _C.MAV_CMD_DO_SET_HOME, _C.MAV_CMD_DO_LAND_START, _C.MAV_CMD_DO_TRIGGER_CONTROL,
    _C.MAV_CMD_DO_DIGICAM_CONTROL, _C.MAV_CMD_DO_MOUNT_CONFIGURE, _C.MAV_CMD_DO_MOUNT_CONTROL,
    _C.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, _C.MAV_CMD_SET_CAMERA_FOCUS, _C.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    _C.MAV_CMD_IMAGE_START_CAPTURE, _C.MAV_CMD_IMAGE_STOP_CAPTURE, _C.MAV_CMD_VIDEO_START_CAPTURE,
    _C.MAV_CMD_VIDEO_STOP_CAPTURE, _C.MAV_CMD_DO_CONTROL_VIDEO, _C.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    _C.MAV_CMD_OBLIQUE_SURVEY, _C.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, _C.MAV_CMD_SET_CAMERA_MODE,
    _C.MAV_CMD_SET_CAMERA_SOURCE, _C.MAV_CMD_DO_VTOL_TRANSITION, _C.MAV_CMD_NAV_DELAY,
    _C.MAV_CMD_NAV_RETURN_TO_LAUNCH, _C.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, _C.MAV_CMD_DO_SET_ROI_NONE,
    _C.MAV_CMD_CONDITION_DELAY, _C.MAV_CMD_CONDITION_DISTANCE, _C.MAV_CMD_DO_SET_ACTUATOR,
    _C.MAV_CMD_DO_AUTOTUNE_ENABLE, _C.MAV_CMD_COMPONENT_ARM_DISARM,
}
FENCE_COMMANDS = {_C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, _C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                  _C.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, _C.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
POLYGON_VERTICES = {_C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, _C.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION}
ROI_MODES = {_C.MAV_ROI_NONE, _C.MAV_ROI_WPNEXT, _C.MAV_ROI_WPINDEX}


@dataclass(frozen=True)
class MissionItem:
    """One item as uploaded; lat/lon (degE7) in x and y of global frames, as MISSION_ITEM_INT has them."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    mission_type: int

    @classmethod
    def from_message(cls, m: mav.MAVLink_message) -> "MissionItem":
        """From MISSION_ITEM_INT, or MISSION_ITEM (float lat/lon in degrees, kept as degE7)."""
        x, y = (m.x, m.y) if m.get_type() == "MISSION_ITEM_INT" else _float_xy(m)
        return cls(m.seq, m.frame, m.command, m.current, m.autocontinue,
                   (m.param1, m.param2, m.param3, m.param4), x, y, m.z, getattr(m, "mission_type", MISSION))

    def message(self, target_system: int, target_component: int) -> mav.MAVLink_mission_item_int_message:
        return mav.MAVLink_mission_item_int_message(
            target_system, target_component, self.seq, self.frame, self.command, self.current, self.autocontinue,
            *self.params, self.x, self.y, self.z, self.mission_type)

    @property
    def positioned(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    def local_enu(self, home_lat: float, home_lon: float, home_alt: float) -> tuple[float, float, float]:
        """Where the item is in the vehicle's local ENU frame (origin at home)."""
        alt = home_alt + self.z if GLOBAL_FRAMES[self.frame] else self.z
        return ned_to_enu(*geodetic_to_ned(self.x * 1e-7, self.y * 1e-7, alt, home_lat, home_lon, home_alt))

    def crc(self, running: int) -> int:
        """The running checksum of a plan, PX4's opaque id: changes when any item does."""
        packed = struct.pack("<HHB4fiifB", self.seq, self.command, self.frame, *self.params, self.x, self.y,
                             self.z, self.mission_type)
        return zlib.crc32(packed, running)


def _float_xy(m: mav.MAVLink_message) -> tuple[int, int]:
    if m.frame in GLOBAL_FRAMES:
        return round(m.x * 1e7), round(m.y * 1e7)
    return int(m.x), int(m.y)


def check(item: MissionItem) -> int:
    """MAV_MISSION_RESULT for one item as PX4's parse_mavlink_mission_item and its per-type
    checks decide it (ACCEPTED, UNSUPPORTED_FRAME, UNSUPPORTED, INVALID_PARAM1 or ERROR)."""
    if item.positioned:
        if item.command not in POSITIONED:
            return mav.MAV_MISSION_UNSUPPORTED
        if item.command in (_C.MAV_CMD_NAV_ROI, _C.MAV_CMD_DO_SET_ROI) and \
                int(item.params[0]) not in (_C.MAV_ROI_LOCATION, _C.MAV_ROI_NONE):
            return mav.MAV_MISSION_INVALID_PARAM1
    elif item.frame == mav.MAV_FRAME_MISSION:
        if item.command not in UNPOSITIONED:
            return mav.MAV_MISSION_UNSUPPORTED
        if item.command in (_C.MAV_CMD_NAV_ROI, _C.MAV_CMD_DO_SET_ROI) and int(item.params[0]) not in ROI_MODES:
            return mav.MAV_MISSION_INVALID_PARAM1
    else:
        return mav.MAV_MISSION_UNSUPPORTED_FRAME
    if item.mission_type == MISSION and (item.command in FENCE_COMMANDS or item.command == _C.MAV_CMD_NAV_RALLY_POINT):
        return mav.MAV_MISSION_ERROR      # a fence or rally item in a mission: refused as PX4 refuses it
    if item.mission_type == FENCE and item.command in POLYGON_VERTICES and round(item.params[0]) < 3:
        return mav.MAV_MISSION_ERROR      # a polygon needs three vertices
    if any(math.isinf(p) for p in item.params) or (item.positioned and not math.isfinite(item.z)):
        return mav.MAV_MISSION_INVALID    # NaN means "unchanged"; infinity and a NaN altitude mean nothing
    return mav.MAV_MISSION_ACCEPTED
