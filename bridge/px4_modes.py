"""PX4 flight modes as they appear in HEARTBEAT.custom_mode: (main << 16) | (sub << 24).

Shared by the SITL vehicle (which reports them) and the ground-station link (which sets them).
"""

from __future__ import annotations

from enum import Enum

from pymavlink.dialects.v20 import common as mav


class Mode(Enum):
    """Main and sub mode of each PX4 mode this vehicle flies (px4_custom_mode.h)."""

    POSCTL = (3, 0)
    OFFBOARD = (6, 0)
    TAKEOFF = (4, 2)
    LOITER = (4, 3)
    RTL = (4, 5)
    LAND = (4, 6)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @property
    def label(self) -> str:
        return {"TAKEOFF": "AUTO.TAKEOFF", "LOITER": "AUTO.LOITER", "RTL": "AUTO.RTL",
                "LAND": "AUTO.LAND"}.get(self.name, self.name)

    @classmethod
    def from_main_sub(cls, main: int, sub: int) -> "Mode | None":
        """The mode for DO_SET_MODE's (param2, param3); None if this vehicle has no such mode."""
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
