"""PX4 flight modes as they appear in HEARTBEAT.custom_mode: (main << 16) | (sub << 24).

Shared by the SITL vehicle (which reports them) and the ground-station link (which sets them).
"""

from __future__ import annotations

from enum import Enum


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
