"""AUTO.MISSION: PX4's navigator flying the stored mission, one item after the other.

Take-off climbs at MPC_TKO_SPEED where the vehicle is; a waypoint is a straight leg whose
reference accelerates at MPC_ACC_HOR to the cruise speed (MPC_XY_CRUISE, or what
DO_CHANGE_SPEED set) and brakes to stop on it, its velocity the feed-forward; it is reached once the reference has arrived and the estimate is within
the item's acceptance radius (NAV_ACC_RAD when 0) and NAV_MC_ALT_RAD, and left after its hold
time. Land flies over its point and descends at MPC_LAND_SPEED. RTL hands over to AUTO.RTL,
as PX4's navigator does. Actions complete at once. A finished (or empty) mission holds where it
ended, airborne or landed. The same position controller flies all of it; only setpoints come from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import yaw_ned_to_enu
from vehicle_sitl.autopilot.mission_items import MissionItem
from vehicle_sitl.autopilot.mission_transfer import Plans
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.controller import Setpoint

Point = tuple[float, float, float]
TAKEOFFS = (mav.MAV_CMD_NAV_TAKEOFF, mav.MAV_CMD_NAV_VTOL_TAKEOFF)
LANDINGS = (mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_NAV_VTOL_LAND)
FLOWN_TO = (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME, mav.MAV_CMD_NAV_LOITER_UNLIM,
            mav.MAV_CMD_NAV_LOITER_TO_ALT, *TAKEOFFS, *LANDINGS)
GROUND_M = 0.1            # below this the vehicle still needs a take-off


@dataclass(frozen=True)
class Leg:
    """A straight line flown from rest to rest: accelerate at `accel`, cruise at `speed`,
    brake at `accel` (a trapezoid, or a triangle on a short leg), as PX4's trajectory does."""

    start: Point
    end: Point
    t0: float
    speed: float
    accel: float

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    def _along(self, t: float) -> tuple[float, float, float]:
        """Distance along the leg, speed and acceleration, t seconds after it started."""
        length, a = self.length, self.accel
        v = min(self.speed, math.sqrt(a * length))          # the peak speed a short leg reaches
        ta, da = v / a, v * v / (2.0 * a)
        tc = (length - 2.0 * da) / v if v > 0 else 0.0     # time at cruise speed
        if t <= ta:
            return 0.5 * a * t * t, a * t, a
        if t <= ta + tc:
            return da + v * (t - ta), v, 0.0
        tb = min(t - ta - tc, ta)
        return min(length, da + v * tc + v * tb - 0.5 * a * tb * tb), max(0.0, v - a * tb), -a

    def reference(self, now: float) -> Setpoint:
        """The setpoint now: position, velocity and acceleration along the leg (at rest at its
        end once arrived; `arrived(now)` says when)."""
        if self.arrived(now):
            return Setpoint(position=self.end, velocity=(0.0, 0.0, 0.0))
        length = self.length
        s, v, a = self._along(max(0.0, now - self.t0))
        u = tuple((e - b) / length for b, e in zip(self.start, self.end))
        return Setpoint(position=tuple(b + s * k for b, k in zip(self.start, u)),
                        velocity=tuple(v * k for k in u), acceleration=tuple(a * k for k in u))

    def arrived(self, now: float) -> bool:
        return self.length < 1e-9 or self._along(max(0.0, now - self.t0))[0] >= self.length - 1e-9


@dataclass
class Step:
    """What the navigator wants now: a setpoint (None: motors idle), or to hand over to RTL."""

    setpoint: Setpoint | None
    rtl: bool = False


class MissionFlight:
    """The mission's progress: `current` item (MISSION_CURRENT.seq), `reached` (the newest
    MISSION_ITEM_REACHED, -1 for none), `complete`; `step()` at the commander rate."""

    def __init__(self, plans: Plans, params: Params, home: tuple[float, float, float]) -> None:
        self.plans = plans
        self.params = params
        self.home = home
        self.speed: float | None = None       # DO_CHANGE_SPEED's, until reset
        self._version = -1
        self._restart()

    def _restart(self) -> None:
        self._version = self.plans.version
        self.current = self.plans.start_seq if 0 <= self.plans.start_seq < len(self.plans.mission) else 0
        self.reached = -1
        self.complete = False
        self.started = False                  # flown in AUTO.MISSION since it was uploaded
        self._leg: Leg | None = None
        self._arrived_at: float | None = None
        self._yaw: float | None = None
        self._end: Setpoint | None = None

    def resume(self) -> None:
        """Entering AUTO.MISSION: the current item starts again from where the vehicle is; a
        finished mission starts over."""
        if self.complete:
            self.plans.version += 1
        self._leg, self._arrived_at, self._yaw, self._end = None, None, None, None

    @property
    def landing(self) -> bool:
        """Descending on a land item (EXTENDED_SYS_STATE says LANDING)."""
        item = self._item()
        return item is not None and item.command in LANDINGS and self._arrived_at is not None

    @property
    def cruise_speed(self) -> float:
        return self.speed if self.speed is not None else self.params["MPC_XY_CRUISE"]

    def change_speed(self, speed: float, now: float) -> None:
        """DO_CHANGE_SPEED (ground speed, m/s; <= 0 restores MPC_XY_CRUISE): the leg flown now
        continues from its reference at the new speed."""
        self.speed = speed if math.isfinite(speed) and speed > 0 else None
        if self._leg is not None and self._leg.speed != self.cruise_speed and not self._is_vertical():
            self._leg = self._new_leg(self._leg.reference(now).position, self._leg.end, now, self.cruise_speed)

    def _is_vertical(self) -> bool:
        item = self._item()
        return item is not None and item.command in TAKEOFFS

    def _item(self) -> MissionItem | None:
        items = self.plans.mission
        return items[self.current] if self.current < len(items) else None

    def mission_state(self, in_mission_mode: bool) -> int:
        """MISSION_CURRENT.mission_state as PX4 reports it."""
        if self._version != self.plans.version:
            self._restart()
        if not self.plans.mission:
            return mav.MISSION_STATE_NO_MISSION
        if self.complete:
            return mav.MISSION_STATE_COMPLETE
        if in_mission_mode:
            return mav.MISSION_STATE_ACTIVE
        return mav.MISSION_STATE_PAUSED if self.started else mav.MISSION_STATE_NOT_STARTED

    def step(self, now: float, here: Point, yaw: float, landed: bool) -> Step:
        """Fly the current item from `here` (ENU estimate) heading `yaw`; advance when it is done."""
        if self._version != self.plans.version:
            self._restart()
        self.started = True
        self._yaw = yaw if self._yaw is None else self._yaw
        while (item := self._item()) is not None and item.command not in FLOWN_TO:
            if item.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._advance()
                return Step(None, rtl=True)
            if item.command == mav.MAV_CMD_DO_CHANGE_SPEED:
                self.change_speed(item.params[1], now)
            self._advance()
        if item is None:
            self.complete = True
            if landed:
                return Step(None)
            if self._end is None:
                self._end = Setpoint(position=here, yaw=self._yaw)
            return Step(self._end)
        return Step(self._fly(item, now, here, landed))

    def _advance(self) -> None:
        self.reached = self.current
        self.current += 1
        self._leg, self._arrived_at = None, None

    def _target(self, item: MissionItem, here: Point) -> Point:
        x, y, z = item.local_enu(*self.home)
        if item.x == 0 and item.y == 0:       # no position given: where it is now
            x, y = here[0], here[1]
        return x, y, z

    def _fly(self, item: MissionItem, now: float, here: Point, landed: bool) -> Setpoint | None:
        if math.isfinite(item.params[3]) and item.command not in TAKEOFFS:
            self._yaw = yaw_ned_to_enu(math.radians(item.params[3]))
        target = self._target(item, here)
        if item.command in TAKEOFFS:
            return self._climb(item, now, here, target[2], done=lambda: self._advance())
        if here[2] < GROUND_M and item.command not in LANDINGS:
            # landed in AUTO.MISSION with no take-off item: PX4 climbs first, then flies the item
            alt = max(self.params["MIS_TAKEOFF_ALT"], target[2])
            return self._climb(item, now, here, alt, done=lambda: setattr(self, "_leg", None))
        if item.command in LANDINGS:
            return self._land(item, now, here, target, landed)
        if self._leg is None:
            self._leg = self._new_leg(here, target, now, self.cruise_speed)
        sp = self._along_leg(now)
        if self._leg.arrived(now) and self._within(item, here, target):
            self._arrived_at = now if self._arrived_at is None else self._arrived_at
            hold = item.params[0] if item.command in (mav.MAV_CMD_NAV_WAYPOINT, mav.MAV_CMD_NAV_LOITER_TIME) else 0.0
            if item.command == mav.MAV_CMD_NAV_LOITER_UNLIM:
                self.reached = self.current          # there, and staying
            elif now - self._arrived_at >= (hold if math.isfinite(hold) else 0.0):
                self._advance()
        return sp

    def _along_leg(self, now: float) -> Setpoint:
        sp = self._leg.reference(now)
        return Setpoint(position=sp.position, velocity=sp.velocity, acceleration=sp.acceleration, yaw=self._yaw)

    def _new_leg(self, start: Point, end: Point, now: float, speed: float) -> Leg:
        return Leg(start, end, now, speed, self.params["MPC_ACC_HOR"])

    def _within(self, item: MissionItem, here: Point, target: Point) -> bool:
        radius = item.params[1] if item.command == mav.MAV_CMD_NAV_WAYPOINT and item.params[1] > 0 \
            else self.params["NAV_ACC_RAD"]
        return (math.hypot(here[0] - target[0], here[1] - target[1]) <= radius
                and abs(here[2] - target[2]) <= self.params["NAV_MC_ALT_RAD"])

    def _climb(self, item: MissionItem, now: float, here: Point, alt: float, done) -> Setpoint:
        if self._leg is None:
            self._leg = self._new_leg(here, (here[0], here[1], alt), now, self.params["MPC_TKO_SPEED"])
        sp = self._along_leg(now)
        if self._leg.arrived(now) and abs(here[2] - alt) <= min(self.params["NAV_MC_ALT_RAD"], alt / 2.0):
            done()
        return sp

    def _land(self, item: MissionItem, now: float, here: Point, target: Point, landed: bool) -> Setpoint | None:
        if landed and self._arrived_at is not None:
            self._advance()
            return None
        over = (target[0], target[1], here[2] if self._leg is None else self._leg.end[2])
        if self._leg is None:
            self._leg = self._new_leg(here, over, now, self.cruise_speed)
        if not (self._leg.arrived(now) and math.hypot(here[0] - over[0], here[1] - over[1]) <= self.params["NAV_ACC_RAD"]):
            return self._along_leg(now)
        self._arrived_at = now if self._arrived_at is None else self._arrived_at
        return Setpoint(position=(over[0], over[1], None), velocity=(None, None, -self.params["MPC_LAND_SPEED"]),
                        yaw=self._yaw)
