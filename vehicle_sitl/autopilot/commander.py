"""PX4's commander and navigator for one simulated vehicle: modes, arming, failsafes, flight tasks.

This is the behaviour a MAVLink client observes of PX4 (docs/design.md §7): which requests are
accepted and with which MAV_RESULT, which mode the vehicle is in, when it leaves OFFBOARD and
what it does then. It knows no MAVLink messages: the MAVLink server decodes them into these
calls (setpoints already in ENU) and the streams report the state kept here. Take-off, hold,
land and return are flown by the same position controller as offboard setpoints. Like PX4 it
decides on the vehicle's estimate (`SimVehicle.estimate`), never on the true state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import enu_to_ned, ned_to_geodetic
from bridge.mavlink.px4 import DATALINK_LOSS_MODES, OFFBOARD_ENTRY_MAX_AGE_S, OFFBOARD_LOSS_MODES, Mode
from vehicle_sitl.autopilot.manual_control import ManualControl
from vehicle_sitl.autopilot.mission_transfer import Plans
from vehicle_sitl.autopilot.navigator import MissionFlight
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.controller import AttitudeSetpoint, Axis3, Setpoint
from vehicle_sitl.vehicle import SimVehicle

ACCEPTED = mav.MAV_RESULT_ACCEPTED
TEMPORARILY_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mav.MAV_RESULT_DENIED

HEALTH_WARMUP_S = 1.0        # the estimator "converges" after this much simulated time
LANDED_DWELL_S = 0.5         # ground contact this long counts as landed
AIRBORNE_ALT_M = 0.1         # above this the vehicle has left the ground
TAKEOFF_MIN_ALT_M = 0.2      # a NAV_TAKEOFF lower than this is refused
TAKEOFF_REACHED_M = 0.05     # take-off is done within this of its altitude
RTL_ALT_REACHED_M = 0.1      # RTL's climb is done within this of the return altitude
RTL_HOME_REACHED_M = 0.1     # RTL descends once this close to home ...
RTL_STOPPED_MPS = 0.1        # ... and slower than this (there, not passing through)
GEOFENCE_FLOOR_M = -0.5      # a position setpoint below ground is outside the fence
MAX_SPEED_MPS = 10.0         # |velocity setpoint| above this is out of range
MAX_ACCEL_MPS2 = 20.0        # |acceleration setpoint| above this is out of range


@dataclass(frozen=True)
class Home:
    """Where the vehicle started: origin of its local frame, and its geodetic position."""

    lat_deg: float
    lon_deg: float
    alt_m: float


class RtlPhase(Enum):
    """PX4's RTL: climb to the return altitude where it is, fly home at it, land at home."""

    CLIMB = 1
    RETURN = 2
    LAND = 3


def _norm(components: Axis3) -> float:
    """Length of the given components of a vector (NaN if one is NaN)."""
    return math.sqrt(sum(c * c for c in components if c is not None))


class Commander:
    """Mode state machine, arming, failsafes and flight tasks of one vehicle (PX4's commander
    and navigator). Requests return a MAV_RESULT; `update()` runs the tasks at the commander rate.

    What the streams report: `mode`, `armed`, `healthy`, `landed_state()`, `active_setpoint()`,
    `home`, `geodetic()`; `changed` asks for a HEARTBEAT now and `statustexts` queues
    (MAV_SEVERITY, text) announcements, both consumed by the runner.
    """

    def __init__(self, vehicle: SimVehicle, params: Params, home: Home) -> None:
        self.vehicle = vehicle
        self.params = params
        self.home = home
        self.mode = Mode.LOITER
        self.changed = True                 # arm or mode change: send a HEARTBEAT now
        self.statustexts: list[tuple[int, str]] = []
        self.gps_failed = False             # MAV_CMD_INJECT_FAILURE (SITL testing, like PX4)
        self._offboard_sp: Setpoint | AttitudeSetpoint | None = None
        self.offboard_setpoints = 0          # accepted while in OFFBOARD: what a lossy link let through
        self.offboard_s = 0.0                # sim time spent in OFFBOARD
        self._updated_at: float | None = None
        self._last_setpoint_at = -math.inf  # sim time of the newest accepted offboard setpoint
        self._hold: Setpoint | None = None  # where the current task holds (or starts from)
        self._task_t0 = 0.0
        self._task_z0 = 0.0
        self._takeoff_alt = 0.0             # 0: not chosen yet (MIS_TAKEOFF_ALT on entry)
        self._rtl_phase = RtlPhase.CLIMB
        self._rtl_alt = 0.0
        self._armed_at = 0.0
        self._airborne_since_arm = False
        self._ground_since: float | None = 0.0
        self._last_gcs_heartbeat: float | None = None
        self._dll_triggered = False
        self.manual = ManualControl(params)  # MANUAL_CONTROL's sticks, for POSCTL
        self._wants_posctl = False          # asked for POSCTL, flying AUTO.LOITER until manual control comes
        self._rcl_action_at: float | None = None   # manual control lost: NAV_RCL_ACT after the hold
        self.plans = Plans()                # what the mission protocol stores
        self.navigator = MissionFlight(self.plans, params, (home.lat_deg, home.lon_deg, home.alt_m))

    # ----- state the streams report ---------------------------------------------------------
    @property
    def now(self) -> float:
        """Simulation time, s: the only clock the vehicle has."""
        return self.vehicle.time

    @property
    def armed(self) -> bool:
        return self.vehicle.armed

    @property
    def healthy(self) -> bool:
        """Pre-arm checks pass: sensors calibrated, position estimate converged, attitude
        levelled and headed, GPS not failed."""
        return self.now >= HEALTH_WARMUP_S and self.vehicle.attitude_ready and not self.gps_failed

    @property
    def landed(self) -> bool:
        """Touched down (the vehicle's land detector, or its contact with ideal sensing) for at
        least LANDED_DWELL_S (a bounce is not a landing)."""
        return self._ground_since is not None and self.now - self._ground_since >= LANDED_DWELL_S

    def landed_state(self) -> int:
        """MAV_LANDED_STATE_* as PX4's land detector reports it."""
        if self.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode is Mode.TAKEOFF:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode is Mode.LAND or (self.mode is Mode.RTL and self._rtl_phase is RtlPhase.LAND) \
                or (self.mode is Mode.MISSION and self.navigator.landing):
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def active_setpoint(self) -> Setpoint | None:
        """What the position controller flies now (None: motors idle or off)."""
        return self.vehicle.setpoint

    def geodetic(self) -> tuple[float, float, float]:
        """Current latitude, longitude (deg) and altitude AMSL (m)."""
        s = self.vehicle.estimate
        return ned_to_geodetic(*enu_to_ned(s.x, s.y, s.z), self.home.lat_deg, self.home.lon_deg, self.home.alt_m)

    @property
    def offboard_available(self) -> bool:
        """PX4's offboard availability: an accepted setpoint younger than OFFBOARD_ENTRY_MAX_AGE_S."""
        return self.now - self._last_setpoint_at <= OFFBOARD_ENTRY_MAX_AGE_S

    @property
    def failure_injection_enabled(self) -> bool:
        """PX4 refuses MAV_CMD_INJECT_FAILURE unless SYS_FAILURE_EN = 1."""
        return int(self.params["SYS_FAILURE_EN"]) == 1

    def announce(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT (MAV_SEVERITY_*, text) for every link."""
        self.statustexts.append((severity, text))

    # ----- requests -------------------------------------------------------------------------
    def arm(self) -> int:
        """Arm on the ground once the pre-arm checks pass (PX4 refuses with a STATUSTEXT)."""
        if self.armed:
            return ACCEPTED
        if not self.healthy:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "Arming denied: preflight checks not passed")
            return TEMPORARILY_REJECTED
        if not self.vehicle.touched_down:
            return TEMPORARILY_REJECTED
        self.vehicle.arm(True)
        self._armed_at = self.now
        self.manual.seen_since_arming = self.manual.available(self.now)
        self._airborne_since_arm = False
        self._dll_triggered = False
        self._hold = self._hold_here()
        self.changed = True
        return ACCEPTED

    def disarm(self, force: bool = False) -> int:
        """Disarm when landed; in the air only when forced (PX4's force-disarm magic)."""
        return self._disarm("commanded", force)

    def request_mode(self, mode: Mode) -> int:
        """A mode change asked for by a client (DO_SET_MODE, NAV_LAND, ...), with PX4's rules."""
        self._rcl_action_at = None
        self._wants_posctl = mode is Mode.POSCTL
        if mode is Mode.POSCTL:
            # PX4 accepts it, and holds in AUTO.LOITER until there is manual control to fly it with
            self._set_mode(mode if self.manual.available(self.now) else Mode.LOITER, keep_hold=self.mode is Mode.LOITER)
            return ACCEPTED
        if mode is Mode.OFFBOARD:
            if not self.offboard_available:
                self.announce(mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard denied: no setpoint stream")
                return TEMPORARILY_REJECTED
            self._set_mode(mode, keep_hold=False)
            return ACCEPTED
        if mode is Mode.TAKEOFF:
            if not self.armed:
                return TEMPORARILY_REJECTED
            if self._takeoff_alt <= 0.0:
                self._takeoff_alt = self.params["MIS_TAKEOFF_ALT"]
            self._set_mode(mode, keep_hold=False)
            return ACCEPTED
        if mode is Mode.MISSION:              # PX4 v1.17 enters it with no mission too, and holds
            self.navigator.resume()
        if mode is Mode.RTL and not self.armed:
            return TEMPORARILY_REJECTED
        if mode is Mode.LAND and not self.armed:
            return ACCEPTED   # already down: nothing to land
        self._set_mode(mode, keep_hold=mode is self.mode)
        return ACCEPTED

    def reposition(self, position: tuple[float | None, float | None, float | None], yaw: float | None) -> int:
        """DO_REPOSITION (QGroundControl's "go to location"): AUTO.LOITER, flying to `position`
        (local ENU; None keeps that axis) facing `yaw` (None: the current heading) once airborne,
        as PX4's navigator does; on the ground only the mode changes."""
        result = self.request_mode(Mode.LOITER)
        if result == ACCEPTED and not self.landed:
            here = self._hold_here()
            self._hold = Setpoint(position=tuple(h if p is None else p for h, p in zip(here.position, position)),
                                  yaw=here.yaw if yaw is None else yaw)
        return result

    def start_mission(self, first: int | None) -> int:
        """MAV_CMD_MISSION_START: AUTO.MISSION from item `first` (None: where it stands)."""
        if first is not None and 0 <= first < len(self.plans.mission):
            self.plans.start_seq = first
            self.plans.version += 1
        return self.request_mode(Mode.MISSION)

    def change_speed(self, ground_speed: float) -> int:
        """DO_CHANGE_SPEED: the cruise speed of AUTO.MISSION's legs (<= 0: MPC_XY_CRUISE again)."""
        self.navigator.change_speed(ground_speed, self.now)
        return ACCEPTED

    def takeoff(self, altitude: float | None = None, yaw: float | None = None) -> int:
        """Climb to `altitude` m above home (None: MIS_TAKEOFF_ALT), facing `yaw` (ENU rad; None:
        the current heading), then hold in AUTO.LOITER. Must be armed and below the fence."""
        if not self.armed:
            return TEMPORARILY_REJECTED
        alt = self.params["MIS_TAKEOFF_ALT"] if altitude is None else altitude
        fence = self.params["GF_MAX_VER_DIST"]
        if alt < TAKEOFF_MIN_ALT_M or (fence > 0 and alt > fence):
            return DENIED
        self._takeoff_alt = alt
        result = self.request_mode(Mode.TAKEOFF)
        if result == ACCEPTED and yaw is not None:
            self._hold = Setpoint(position=self._hold.position, yaw=yaw)
        return result

    def accept_setpoint(self, sp: Setpoint) -> str | None:
        """Take an offboard setpoint (local ENU): None if accepted, else why it is never flown.

        An accepted one is flown in OFFBOARD and keeps the offboard stream alive.
        """
        if _norm(sp.velocity) > MAX_SPEED_MPS:
            return "velocity out of range"
        if _norm(sp.acceleration) > MAX_ACCEL_MPS2:
            return "acceleration out of range"
        # NaN in an ignored field is fine (MAVSDK sends them); in a used one it is never flown.
        if not sp.is_finite():
            return "non-finite value"
        if any(p is not None for p in sp.position) and not self._inside_geofence(sp.position):
            return "outside geofence"
        self._take_offboard(sp)
        return None

    def accept_attitude_setpoint(self, sp: AttitudeSetpoint) -> str | None:
        """Take an attitude or body-rate setpoint (SET_ATTITUDE_TARGET): None if accepted, else
        why it is never flown. Like a position setpoint it keeps the offboard stream alive."""
        if not sp.is_finite():
            return "non-finite value"
        if not 0.0 <= sp.thrust <= 1.0:
            return "thrust out of range"
        self.vehicle.hover_thrust = self.params["MPC_THR_HOVER"]
        self._take_offboard(sp)
        return None

    def _take_offboard(self, sp: Setpoint | AttitudeSetpoint) -> None:
        """An accepted offboard setpoint: flown in OFFBOARD, and the stream's keep-alive."""
        self._offboard_sp = sp
        self._last_setpoint_at = self.now
        if self.mode is Mode.OFFBOARD:
            self.offboard_setpoints += 1

    def manual_input(self, x: int, y: int, z: int, r: int) -> None:
        """MANUAL_CONTROL (QGroundControl's virtual joystick): POSCTL's sticks."""
        self.manual.receive(x, y, z, r, self.now)

    def gcs_heartbeat(self) -> None:
        """A ground station is alive: restarts the data-link loss timer (NAV_DLL_ACT)."""
        self._last_gcs_heartbeat = self.now

    def inject_gps_failure(self, failed: bool) -> int:
        """GPS off (or back on): pre-arm checks then fail. Needs SYS_FAILURE_EN = 1, like PX4."""
        if not self.failure_injection_enabled:
            return DENIED
        self.gps_failed = failed
        return ACCEPTED

    # ----- periodic -------------------------------------------------------------------------
    def update(self) -> None:
        """Run the mode logic and failsafes; called at the commander rate (50 Hz sim time)."""
        v = self.vehicle
        if self.mode is Mode.OFFBOARD and self._updated_at is not None:
            self.offboard_s += self.now - self._updated_at
        self._updated_at = self.now
        if v.touched_down:
            if self._ground_since is None:
                self._ground_since = self.now
        elif v.estimate.z > AIRBORNE_ALT_M:
            self._ground_since = None
        if not v.armed:
            return
        if v.estimate.z > AIRBORNE_ALT_M:
            self._airborne_since_arm = True
        self._check_failsafes()
        task = {Mode.OFFBOARD: self._fly_offboard, Mode.TAKEOFF: self._fly_takeoff,
                Mode.LOITER: self._fly_hold, Mode.POSCTL: self._fly_posctl,
                Mode.LAND: self._fly_land, Mode.RTL: self._fly_rtl, Mode.MISSION: self._fly_mission}[self.mode]
        task()
        self._auto_disarm()

    def _check_failsafes(self) -> None:
        if self.mode is Mode.OFFBOARD and self.now - self._last_setpoint_at > self.params["COM_OF_LOSS_T"]:
            target = OFFBOARD_LOSS_MODES.get(int(self.params["COM_OBL_RC_ACT"]), Mode.LOITER)
            if target is Mode.POSCTL and not self.manual.available(self.now):   # PX4: then NAV_RCL_ACT's
                target = DATALINK_LOSS_MODES.get(int(self.params["NAV_RCL_ACT"]), Mode.LOITER)
            self._failsafe(target, "offboard setpoints lost")
        self._check_manual_control()
        dll = int(self.params["NAV_DLL_ACT"])
        if (dll in DATALINK_LOSS_MODES and self._last_gcs_heartbeat is not None and not self._dll_triggered
                and self.now - self._last_gcs_heartbeat > self.params["COM_DL_LOSS_T"]):
            self._dll_triggered = True
            self._failsafe(DATALINK_LOSS_MODES[dll], "data link lost")

    def _check_manual_control(self) -> None:
        """POSCTL without manual control holds; losing manual control that was there since
        arming is PX4's failsafe: hold for COM_FAIL_ACT_T, then NAV_RCL_ACT."""
        available = self.manual.available(self.now)
        if self._wants_posctl and self.mode is Mode.LOITER and available:
            self._set_mode(Mode.POSCTL, keep_hold=False)
        elif self.mode is Mode.POSCTL and not available:
            if self.manual.seen_since_arming:
                self._wants_posctl = False
                self._rcl_action_at = self.now + self.params["COM_FAIL_ACT_T"]
                self._failsafe(Mode.LOITER, "manual control lost")
            else:
                self._set_mode(Mode.LOITER, keep_hold=False)
        if self._rcl_action_at is not None and self.now >= self._rcl_action_at:
            self._rcl_action_at = None
            target = DATALINK_LOSS_MODES.get(int(self.params["NAV_RCL_ACT"]))
            if target is not None and target is not Mode.LOITER:
                self._failsafe(target, "manual control lost")

    def _failsafe(self, target: Mode, reason: str) -> None:
        self.announce(mav.MAV_SEVERITY_WARNING, f"Failsafe: {reason}, {target.label}")
        self._set_mode(target, keep_hold=False)

    def _auto_disarm(self) -> None:
        if not self.landed:
            return
        if self._airborne_since_arm:
            delay = self.params["COM_DISARM_LAND"]
            if delay >= 0 and self.now - self._ground_since >= max(delay, LANDED_DWELL_S):
                self._disarm("landed")
        else:
            delay = self.params["COM_DISARM_PRFLT"]
            climbing = self.mode in (Mode.TAKEOFF, Mode.OFFBOARD, Mode.MISSION)
            if delay > 0 and not climbing and self.now - self._armed_at > delay:
                self._disarm("no take-off after arming")

    # ----- flight tasks (all produce setpoints for the one controller) ------------------------
    def _fly_offboard(self) -> None:
        self.vehicle.setpoint = self._offboard_sp

    def _fly_takeoff(self) -> None:
        s = self.vehicle.estimate
        speed = self.params["MPC_TKO_SPEED"]
        hold = self._hold
        z_ref = min(self._takeoff_alt, self._task_z0 + speed * (self.now - self._task_t0))
        climbing = z_ref < self._takeoff_alt
        self.vehicle.setpoint = Setpoint(position=(hold.position[0], hold.position[1], z_ref),
                                         velocity=(0.0, 0.0, speed if climbing else 0.0),
                                         yaw=hold.yaw)
        if not climbing and abs(s.z - self._takeoff_alt) < TAKEOFF_REACHED_M:
            self._hold = self.vehicle.setpoint
            self._set_mode(Mode.LOITER, keep_hold=True)

    def _fly_posctl(self) -> None:
        throttle = self.manual.sticks[2]
        if self.landed and throttle <= self.params["MPC_HOLD_DZ"]:
            self.vehicle.setpoint = None   # on the ground, throttle not up: stays there
        else:
            self.vehicle.setpoint = self.manual.setpoint(self.vehicle.estimate)

    def _fly_hold(self) -> None:
        hold = self._hold
        if self.landed and (hold is None or (hold.position[2] or 0.0) <= AIRBORNE_ALT_M):
            self.vehicle.setpoint = None   # armed on the ground: idle
        else:
            self.vehicle.setpoint = hold

    def _fly_land(self) -> None:
        hold = self._hold
        if self.landed:
            self.vehicle.setpoint = None
            return
        self.vehicle.setpoint = Setpoint(position=(hold.position[0], hold.position[1], None),
                                         velocity=(None, None, -self.params["MPC_LAND_SPEED"]),
                                         yaw=hold.yaw)

    def _fly_mission(self) -> None:
        s = self.vehicle.estimate
        step = self.navigator.step(self.now, (s.x, s.y, s.z), s.psi, self.landed)
        if step.rtl:                               # an RTL item: PX4's navigator switches to AUTO.RTL
            self._set_mode(Mode.RTL, keep_hold=False)
            self._fly_rtl()
        else:
            self.vehicle.setpoint = step.setpoint

    def _fly_rtl(self) -> None:
        s = self.vehicle.estimate
        alt = self._rtl_alt
        hold = self._hold
        if self._rtl_phase is RtlPhase.CLIMB:      # climb (or keep altitude) where we are
            self.vehicle.setpoint = Setpoint(position=(hold.position[0], hold.position[1], alt), yaw=hold.yaw)
            if abs(s.z - alt) < RTL_ALT_REACHED_M:
                self._rtl_phase = RtlPhase.RETURN
        elif self._rtl_phase is RtlPhase.RETURN:   # fly home at the return altitude
            self.vehicle.setpoint = Setpoint(position=(0.0, 0.0, alt), yaw=hold.yaw)
            # descend only once stopped over home (PX4: setpoint reached), not while overshooting it
            if math.hypot(s.x, s.y) < RTL_HOME_REACHED_M and math.hypot(s.vx, s.vy) < RTL_STOPPED_MPS:
                self._rtl_phase = RtlPhase.LAND
                self._hold = Setpoint(position=(0.0, 0.0, alt), yaw=hold.yaw)
        else:                                      # land at home
            self._fly_land()

    # ----- transitions ----------------------------------------------------------------------
    def _hold_here(self) -> Setpoint:
        s = self.vehicle.estimate
        return Setpoint(position=(s.x, s.y, s.z), yaw=s.psi)

    def _set_mode(self, mode: Mode, keep_hold: bool) -> None:
        """Enter `mode`: its task starts now, holding here unless keep_hold."""
        if not keep_hold:
            self._hold = self._hold_here()
        self._task_t0 = self.now
        self._task_z0 = self.vehicle.estimate.z
        if mode is Mode.RTL:
            self._rtl_phase = RtlPhase.CLIMB
            self._rtl_alt = max(self.vehicle.estimate.z, self.params["RTL_RETURN_ALT"])
        if mode is Mode.TAKEOFF and self._takeoff_alt <= 0.0:
            self._takeoff_alt = self.params["MIS_TAKEOFF_ALT"]
        if mode is Mode.POSCTL and mode is not self.mode:
            self.manual.start()
        if mode is not self.mode:
            self.mode = mode
            self.changed = True

    def _disarm(self, reason: str, force: bool = False) -> int:
        if not self.armed:
            return ACCEPTED
        if not (self.landed or self.vehicle.touched_down or force):
            self.announce(mav.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return TEMPORARILY_REJECTED
        self.vehicle.arm(False)
        self.announce(mav.MAV_SEVERITY_INFO, f"Disarmed: {reason}")
        self._takeoff_alt = 0.0
        if self.mode in (Mode.LAND, Mode.RTL, Mode.TAKEOFF):
            self._set_mode(Mode.LOITER, keep_hold=False)
        self.changed = True
        return ACCEPTED

    def _inside_geofence(self, pos: Axis3) -> bool:
        hor, ver = self.params["GF_MAX_HOR_DIST"], self.params["GF_MAX_VER_DIST"]
        x, y, z = pos
        if hor > 0 and x is not None and y is not None and math.hypot(x, y) > hor:
            return False
        if z is not None and (z < GEOFENCE_FLOOR_M or (ver > 0 and z > ver)):
            return False
        return True
