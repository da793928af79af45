"""PX4 parameters of the SITL vehicle, with PX4's MAVLink encoding.

PX4 sends int32 parameters bytewise inside PARAM_VALUE's float field
(MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), so MAVSDK and QGroundControl decode them that way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.px4 import OBL_HOLD, encode_param

INT32 = mav.MAV_PARAM_TYPE_INT32
REAL32 = mav.MAV_PARAM_TYPE_REAL32


@dataclass
class Param:
    value: float
    kind: int           # INT32 or REAL32
    low: float
    high: float


def _defaults(sysid: int) -> dict[str, Param]:
    i, f = INT32, REAL32
    return {
        "MAV_SYS_ID": Param(sysid, i, 1, 254),
        "MAV_TYPE": Param(mav.MAV_TYPE_QUADROTOR, i, 0, 50),
        "MIS_TAKEOFF_ALT": Param(2.0, f, 0.2, 20.0),
        "MPC_TKO_SPEED": Param(0.8, f, 0.1, 1.0),
        "MPC_LAND_SPEED": Param(0.5, f, 0.1, 1.0),
        "RTL_RETURN_ALT": Param(3.0, f, 0.5, 50.0),
        "MPC_THR_HOVER": Param(0.5, f, 0.1, 0.8),       # the thrust of attitude offboard that holds altitude
        "MPC_XY_CRUISE": Param(1.0, f, 0.2, 10.0),       # AUTO.MISSION's leg speed (PX4: 5 m/s)
        "MPC_ACC_HOR": Param(0.5, f, 0.2, 15.0),        # ... accelerating and braking at this (PX4: 3 m/s2)
        "NAV_ACC_RAD": Param(2.0, f, 0.05, 200.0),       # a waypoint is reached this close ...
        "NAV_MC_ALT_RAD": Param(0.8, f, 0.05, 200.0),    # ... and within this of its altitude
        "COM_OF_LOSS_T": Param(1.0, f, 0.2, 60.0),
        "COM_OBL_RC_ACT": Param(OBL_HOLD, i, 0, 7),
        "NAV_DLL_ACT": Param(0, i, 0, 6),
        "NAV_RCL_ACT": Param(2, i, 0, 6),               # manual control lost (after COM_FAIL_ACT_T): 2 = return
        "COM_RC_IN_MODE": Param(3, i, 0, 4),            # 0 RC only and 4 disabled ignore MAVLink joysticks
        "COM_RC_LOSS_T": Param(0.5, f, 0.0, 35.0),
        "COM_FAIL_ACT_T": Param(5.0, f, 0.0, 25.0),     # the hold before a failsafe's action
        "MPC_VEL_MANUAL": Param(2.0, f, 0.5, 10.0),     # POSCTL: full stick (PX4: 10 m/s)
        "MPC_Z_VEL_MAX_UP": Param(1.0, f, 0.5, 8.0),
        "MPC_Z_VEL_MAX_DN": Param(1.0, f, 0.5, 4.0),
        "MPC_MAN_Y_MAX": Param(100.0, f, 0.0, 400.0),   # deg/s at full yaw stick (PX4: 150)
        "MPC_XY_MAN_EXPO": Param(0.6, f, 0.0, 1.0),
        "MPC_Z_MAN_EXPO": Param(0.6, f, 0.0, 1.0),
        "MPC_YAW_EXPO": Param(0.6, f, 0.0, 1.0),
        "MPC_HOLD_DZ": Param(0.1, f, 0.0, 1.0),         # a stick inside this is let go
        "COM_DL_LOSS_T": Param(10, i, 5, 300),
        "COM_DISARM_LAND": Param(2.0, f, -1.0, 20.0),
        "COM_DISARM_PRFLT": Param(10.0, f, -1.0, 60.0),
        "GF_MAX_HOR_DIST": Param(100.0, f, 0.0, 10000.0),
        "GF_MAX_VER_DIST": Param(20.0, f, 0.0, 1000.0),
        "GF_ACTION": Param(1, i, 0, 5),
        "COM_LOW_BAT_ACT": Param(0, i, 0, 3),           # kept and reported; the SITL battery never runs low
        "SYS_HAS_MAG": Param(1, i, 0, 2),
        "SYS_FAILURE_EN": Param(0, i, 0, 1),
    }


class ParamError(ValueError):
    """A parameter name, value or file line the vehicle cannot accept."""


class Params:
    """Named parameters with bounds; the order of insertion is the PARAM_VALUE index order."""

    def __init__(self, sysid: int) -> None:
        self._p = _defaults(sysid)

    def __getitem__(self, name: str) -> float:
        return self._p[name].value

    def __contains__(self, name: str) -> bool:
        return name in self._p

    def names(self) -> list[str]:
        return list(self._p)

    def index(self, name: str) -> int:
        return self.names().index(name)

    def kind(self, name: str) -> int:
        return self._p[name].kind

    def set(self, name: str, value: float) -> None:
        """Set a parameter; raises ParamError for unknown names, non-finite or out-of-range values."""
        if name not in self._p:
            raise ParamError(f"unknown parameter {name!r}")
        p = self._p[name]
        if not math.isfinite(value):
            raise ParamError(f"{name}: value {value} is not finite")
        if p.kind == INT32:
            value = int(round(value))
        if not p.low <= value <= p.high:
            raise ParamError(f"{name}: {value} outside [{p.low}, {p.high}]")
        p.value = value

    def encode(self, name: str) -> float:
        """PARAM_VALUE.param_value for name (int32 packed bytewise, as PX4 does)."""
        p = self._p[name]
        return encode_param(int(p.value) if p.kind == INT32 else p.value, p.kind)

    def load_file(self, path: Path) -> None:
        """Load `NAME VALUE` lines or QGroundControl .params lines (`sys comp NAME VALUE TYPE`)."""
        for n, line in enumerate(Path(path).read_text().splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(",", " ").split()
            if len(parts) == 2:
                name, raw = parts
            elif len(parts) == 5:
                name, raw = parts[2], parts[3]
            else:
                raise ParamError(f"{path}:{n}: expected 'NAME VALUE' or 'SYS COMP NAME VALUE TYPE', got {line!r}")
            try:
                self.set(name, float(raw))
            except ValueError as e:
                raise ParamError(f"{path}:{n}: {e}") from None
