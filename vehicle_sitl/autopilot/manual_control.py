"""POSCTL flown from MANUAL_CONTROL: QGroundControl's virtual joystick, or a gamepad through it.

PX4's mavlink_receiver scales the sticks to [-1, 1] (throttle 0..1000 around 500); in
position mode a stick moves the vehicle at up to MPC_VEL_MANUAL (forward/right in the heading
frame), throttle climbs or descends at up to MPC_Z_VEL_MAX_UP/DN and the yaw stick turns at up
to MPC_MAN_Y_MAX, each through PX4's expo curve. Inside MPC_HOLD_DZ a stick lets go: the
vehicle brakes and then locks where it stopped (position, altitude, heading), as PX4's
position mode does. When the sticks went silent for COM_RC_LOSS_T, the input is lost.
"""

from __future__ import annotations

import math

from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.controller import Setpoint
from vehicle_sitl.dynamics.model import State

BRAKED_MPS = 0.05         # horizontal speed below which a released stick locks the position ...
BRAKED_VZ_MPS = 0.05      # ... and vertical speed below which it locks the altitude


def expo(v: float, e: float) -> float:
    """PX4's math::expo: linear near the centre, cubic towards full deflection."""
    v = min(1.0, max(-1.0, v))
    return (1.0 - e) * v + e * v * v * v


class ManualControl:
    """The newest sticks and when they came; `setpoint()` turns them into POSCTL's setpoint."""

    def __init__(self, params: Params) -> None:
        self.params = params
        self.sticks = (0.0, 0.0, 0.0, 0.0)      # pitch (forward), roll (right), throttle, yaw (right), [-1, 1]
        self.received_at = -math.inf
        self.seen_since_arming = False
        self._lock_xy: tuple[float, float] | None = None
        self._lock_z: float | None = None
        self._lock_yaw: float | None = None

    def receive(self, x: int, y: int, z: int, r: int, now: float) -> bool:
        """One MANUAL_CONTROL; False when COM_RC_IN_MODE ignores MAVLink manual control."""
        if int(self.params["COM_RC_IN_MODE"]) in (0, 4):       # RC only, or manual control disabled
            return False
        old = self.sticks
        self.sticks = (x / 1000.0 if -1000 <= x <= 1000 else old[0], y / 1000.0 if -1000 <= y <= 1000 else old[1],
                       z / 500.0 - 1.0 if 0 <= z <= 1000 else old[2], r / 1000.0 if -1000 <= r <= 1000 else old[3])
        self.received_at = now
        self.seen_since_arming = True
        return True

    def available(self, now: float) -> bool:
        return now - self.received_at <= self.params["COM_RC_LOSS_T"]

    def start(self) -> None:
        """Entering POSCTL: nothing locked yet."""
        self._lock_xy = self._lock_z = self._lock_yaw = None

    def setpoint(self, s: State) -> Setpoint:
        """What the sticks ask of the position controller now (ENU; yaw stick right = clockwise)."""
        p = self.params
        dz = p["MPC_HOLD_DZ"]
        pitch, roll, throttle, yaw = self.sticks
        fwd, right = (expo(v, p["MPC_XY_MAN_EXPO"]) * p["MPC_VEL_MANUAL"] if abs(v) > dz else 0.0
                      for v in (pitch, roll))
        c, sn = math.cos(s.psi), math.sin(s.psi)
        position: list[float | None] = [None, None, None]
        velocity: list[float | None] = [fwd * c + right * sn, fwd * sn - right * c, 0.0]
        if fwd == 0.0 and right == 0.0:
            if self._lock_xy is None and math.hypot(s.vx, s.vy) < BRAKED_MPS:
                self._lock_xy = (s.x, s.y)
            if self._lock_xy is not None:
                position[0], position[1] = self._lock_xy
        else:
            self._lock_xy = None
        if abs(throttle) > dz:
            top = p["MPC_Z_VEL_MAX_UP"] if throttle > 0 else p["MPC_Z_VEL_MAX_DN"]
            velocity[2] = expo(throttle, p["MPC_Z_MAN_EXPO"]) * top
            self._lock_z = None
        else:
            if self._lock_z is None and abs(s.vz) < BRAKED_VZ_MPS:
                self._lock_z = s.z
            position[2] = self._lock_z
        if abs(yaw) > dz:
            self._lock_yaw = None
            return Setpoint(position=tuple(position), velocity=tuple(velocity),
                            yaw_rate=-math.radians(expo(yaw, p["MPC_YAW_EXPO"]) * p["MPC_MAN_Y_MAX"]))
        if self._lock_yaw is None:
            self._lock_yaw = s.psi
        return Setpoint(position=tuple(position), velocity=tuple(velocity), yaw=self._lock_yaw)
