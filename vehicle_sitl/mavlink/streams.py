"""Every message the vehicle sends, built from the commander's state in PX4's frames and units.

The telemetry streams, the replies the MAVLink server decides to send (COMMAND_ACK,
PARAM_VALUE, PING, ...), the mission's progress and the STATUSTEXT announcements are all built
here, so what the vehicle puts on the wire is in one module (the mission protocol's own
messages are vehicle_sitl.autopilot.mission_transfer's). Stream rates per link follow PX4's mavlink modes:
the API/offboard link gets position and attitude at 50 Hz ("onboard"), the GCS link the
lighter "normal" set; SET_MESSAGE_INTERVAL changes a rate on the link it arrived on. Every
time field is simulation time since boot. Positions and velocities are the vehicle's estimate,
as PX4 reports its EKF's output; the true state is never sent.
"""

from __future__ import annotations

import math
from typing import Callable

from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import (
    attitude_enu_to_ned,
    axes_enu_to_ned,
    body_rates_flu_to_frd,
    enu_to_ned,
    euler_to_quaternion,
    yaw_enu_to_ned,
    yaw_rate_enu_to_ned,
)
from bridge.mavlink.px4 import PX4_CAPABILITIES, TYPE_MASK_ALL, Mode, TypeMask, px4_sw_version
from vehicle_sitl.autopilot.commander import Commander
from vehicle_sitl.control.controller import VZ_LOOP_BANDWIDTH, Setpoint
from vehicle_sitl.dynamics.model import G

ONBOARD_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 5.0, "EXTENDED_SYS_STATE": 5.0, "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0, "LOCAL_POSITION_NED": 50.0, "GLOBAL_POSITION_INT": 50.0,
    "POSITION_TARGET_LOCAL_NED": 10.0, "ALTITUDE": 10.0, "BATTERY_STATUS": 1.0,
    "HOME_POSITION": 0.5, "GPS_RAW_INT": 1.0, "SYSTEM_TIME": 1.0, "ESTIMATOR_STATUS": 1.0,
    "MISSION_CURRENT": 1.0, "ATTITUDE_TARGET": 10.0,
}
NORMAL_RATES_HZ = {
    "HEARTBEAT": 1.0, "SYS_STATUS": 1.0, "EXTENDED_SYS_STATE": 1.0, "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 10.0, "LOCAL_POSITION_NED": 10.0, "GLOBAL_POSITION_INT": 5.0,
    "POSITION_TARGET_LOCAL_NED": 2.0, "ALTITUDE": 1.0, "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.5, "GPS_RAW_INT": 1.0, "SYSTEM_TIME": 1.0, "VFR_HUD": 4.0,
    "ESTIMATOR_STATUS": 0.5, "MISSION_CURRENT": 1.0, "ATTITUDE_TARGET": 2.0,
}
MAX_RATE_HZ = 250.0

# SYS_STATUS sensor bits PX4 reports for a healthy multicopter
_S = mav
SENSORS = (_S.MAV_SYS_STATUS_SENSOR_3D_GYRO | _S.MAV_SYS_STATUS_SENSOR_3D_ACCEL | _S.MAV_SYS_STATUS_SENSOR_3D_MAG
           | _S.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | _S.MAV_SYS_STATUS_SENSOR_GPS
           | _S.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | _S.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
           | _S.MAV_SYS_STATUS_SENSOR_YAW_POSITION | _S.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
           | _S.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | _S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | _S.MAV_SYS_STATUS_AHRS | _S.MAV_SYS_STATUS_SENSOR_BATTERY | _S.MAV_SYS_STATUS_PREARM_CHECK)
ENDURANCE_S = 900.0   # battery empties after this much armed time
CURRENT_ARMED_CA, CURRENT_IDLE_CA = 500, 10   # battery current flying / disarmed, cA
TIME_BOOT_MS_MASK = 0xFFFFFFFF                # time_boot_ms is a uint32: wraps after 49.7 days
STATUSTEXT_LEN = 50                           # STATUSTEXT.text bytes
UINT16_UNKNOWN = 65535                        # MAVLink's "not known" in a uint16 field
MISSION_MODE_UNKNOWN, MISSION_MODE_MISSION, MISSION_MODE_SUSPENDED = 0, 1, 2   # MAVLink's MISSION_CURRENT.mission_mode
FLIGHT_SW_VERSION = px4_sw_version(1, 15, 0)  # reported as PX4 v1.15.0, official release
USB_VENDOR_ID, USB_PRODUCT_ID = 0x26AC, 0x0011  # the ids a PX4 FMU v2 board reports
UID_BASE = 0x4D4C43530000                     # "MLCS" in the high bytes; + sysid: distinct per vehicle
HDOP_X100, VDOP_X100 = 70, 100                # GPS_RAW_INT eph/epv are dilutions of precision x 100
GNSS_FIX_TYPES = {"rtk": mav.GPS_FIX_TYPE_RTK_FIXED}   # by sensor preset; the others: a 3D fix
# what EKF2 sets in ESTIMATOR_STATUS.flags when its solution is good (attitude alone before)
ESTIMATOR_GOOD = (mav.ESTIMATOR_ATTITUDE | mav.ESTIMATOR_VELOCITY_HORIZ | mav.ESTIMATOR_VELOCITY_VERT
                  | mav.ESTIMATOR_POS_HORIZ_REL | mav.ESTIMATOR_POS_HORIZ_ABS | mav.ESTIMATOR_POS_VERT_ABS
                  | mav.ESTIMATOR_PRED_POS_HORIZ_REL | mav.ESTIMATOR_PRED_POS_HORIZ_ABS)


class Telemetry:
    """Builds every message the vehicle sends; the streamed ones also by MAVLink message id."""

    def __init__(self, commander: Commander, sysid: int) -> None:
        self.commander = commander
        self.sysid = sysid
        self._builders: dict[int, Callable[[], mav.MAVLink_message]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self.heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self.sys_status,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self.extended_sys_state,
            mav.MAVLINK_MSG_ID_ATTITUDE: self.attitude,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self.attitude_quaternion,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self.local_position_ned,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self.global_position_int,
            mav.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: self.position_target_local_ned,
            mav.MAVLINK_MSG_ID_ALTITUDE: self.altitude,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: self.battery_status,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self.home_position,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self.gps_raw_int,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: self.system_time,
            mav.MAVLINK_MSG_ID_VFR_HUD: self.vfr_hud,
            mav.MAVLINK_MSG_ID_ESTIMATOR_STATUS: self.estimator_status,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self.mission_current,
            mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: self.attitude_target,
        }
        self._mission_sent = (-1, -1)          # (current, reached) last announced
        self._armed_time = 0.0
        self._last_t = 0.0

    def can_build(self, msg_id: int) -> bool:
        """True for the messages a link can stream (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE)."""
        return msg_id in self._builders

    def build(self, msg_id: int) -> mav.MAVLink_message:
        return self._builders[msg_id]()

    @property
    def _boot_ms(self) -> int:
        return int(self.commander.now * 1000) & TIME_BOOT_MS_MASK

    def heartbeat(self) -> mav.MAVLink_heartbeat_message:
        c = self.commander
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED \
            | mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_AUTO_ENABLED
        if c.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        status = mav.MAV_STATE_ACTIVE if c.armed else mav.MAV_STATE_STANDBY
        return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                             c.mode.custom_mode, status, 3)

    def _current_ca(self) -> int:
        return CURRENT_ARMED_CA if self.commander.armed else CURRENT_IDLE_CA

    def _battery_fraction(self) -> float:
        dt = self.commander.now - self._last_t
        self._last_t = self.commander.now
        if self.commander.armed and dt > 0:
            self._armed_time += dt
        return max(0.0, 1.0 - self._armed_time / ENDURANCE_S)

    def sys_status(self) -> mav.MAVLink_sys_status_message:
        unhealthy = 0 if self.commander.healthy else mav.MAV_SYS_STATUS_PREARM_CHECK | mav.MAV_SYS_STATUS_SENSOR_GPS
        frac = self._battery_fraction()
        volts = 10.5 + 2.1 * frac   # 3S LiPo, 3.5 to 4.2 V a cell
        return mav.MAVLink_sys_status_message(SENSORS, SENSORS, SENSORS & ~unhealthy, 100, int(volts * 1000),
                                              self._current_ca(), int(round(frac * 100)), 0, 0, 0, 0, 0, 0)

    def extended_sys_state(self) -> mav.MAVLink_extended_sys_state_message:
        return mav.MAVLink_extended_sys_state_message(mav.MAV_VTOL_STATE_UNDEFINED, self.commander.landed_state())

    def _attitude_ned(self) -> tuple[float, float, float, float, float, float]:
        """Roll, pitch, yaw and body rates in NED/FRD (ENU/FLU: pitch and yaw flip)."""
        s = self.commander.vehicle.estimate
        return (*attitude_enu_to_ned(s.phi, s.theta, s.psi), *body_rates_flu_to_frd(s.p, s.q, s.r))

    def attitude(self) -> mav.MAVLink_attitude_message:
        r, p, y, rr, pr, yr = self._attitude_ned()
        return mav.MAVLink_attitude_message(self._boot_ms, r, p, y, rr, pr, yr)

    def attitude_quaternion(self) -> mav.MAVLink_attitude_quaternion_message:
        r, p, y, rr, pr, yr = self._attitude_ned()
        return mav.MAVLink_attitude_quaternion_message(self._boot_ms, *euler_to_quaternion(r, p, y), rr, pr, yr,
                                                       [0.0] * 4)

    def local_position_ned(self) -> mav.MAVLink_local_position_ned_message:
        s = self.commander.vehicle.estimate
        n, e, d = enu_to_ned(s.x, s.y, s.z)
        vn, ve, vd = enu_to_ned(s.vx, s.vy, s.vz)
        return mav.MAVLink_local_position_ned_message(self._boot_ms, n, e, d, vn, ve, vd)

    def global_position_int(self) -> mav.MAVLink_global_position_int_message:
        s = self.commander.vehicle.estimate
        lat, lon, alt = self.commander.geodetic()
        vn, ve, vd = enu_to_ned(s.vx, s.vy, s.vz)
        hdg = int(round(math.degrees(yaw_enu_to_ned(s.psi)) * 100)) % 36000
        return mav.MAVLink_global_position_int_message(
            self._boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round(s.z * 1000)), int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), hdg)

    def position_target_local_ned(self) -> mav.MAVLink_position_target_local_ned_message:
        sp = self.commander.active_setpoint()
        if not isinstance(sp, Setpoint):
            sp = None                                  # attitude offboard: no position target
        vals = [0.0] * 9
        yaw = yaw_rate = 0.0
        mask = TYPE_MASK_ALL
        if sp is not None:
            used: list[tuple[bool, bool, bool]] = []
            for base, vec in ((0, sp.position), (3, sp.velocity), (6, sp.acceleration)):
                ned = enu_to_ned(*(c if c is not None else 0.0 for c in vec))
                given = axes_enu_to_ned(*(c is not None for c in vec))
                used.append(given)
                for i in range(3):
                    if given[i]:
                        vals[base + i] = ned[i]
            if sp.yaw is not None:
                yaw = yaw_enu_to_ned(sp.yaw)
            if sp.yaw_rate is not None:
                yaw_rate = yaw_rate_enu_to_ned(sp.yaw_rate)
            mask = TypeMask(position=used[0], velocity=used[1], acceleration=used[2],
                            yaw=sp.yaw is not None, yaw_rate=sp.yaw_rate is not None).encode()
        return mav.MAVLink_position_target_local_ned_message(
            self._boot_ms, mav.MAV_FRAME_LOCAL_NED, mask, *vals, yaw, yaw_rate)

    def attitude_target(self) -> mav.MAVLink_attitude_target_message:
        """What the firmware is asked to hold, as PX4's attitude setpoint: the roll and pitch of
        its commands at the current heading, and the normalised thrust that gives the vertical
        acceleration they ask for (MPC_THR_HOVER when hovering; 0 with the motors idle)."""
        v = self.commander.vehicle
        s, pp = v.estimate, v.params
        u1, u2, u3, u4 = v.commands
        roll, pitch, yaw = attitude_enu_to_ned(u1 * pp.max_tilt, -u2 * pp.max_tilt, s.psi)
        q = euler_to_quaternion(roll, pitch, yaw)
        thrust = 0.0
        if v.armed and v.setpoint is not None:
            lift = G + VZ_LOOP_BANDWIDTH * (u3 * pp.max_vz - s.vz)
            thrust = self.commander.params["MPC_THR_HOVER"] * lift / (G * math.cos(s.phi) * math.cos(s.theta))
        yaw_rate_frd = u4 * pp.max_yaw_rate                    # the firmware's psi' is -Ud4 * max, FLU
        return mav.MAVLink_attitude_target_message(self._boot_ms, 0, list(q), 0.0, 0.0, yaw_rate_frd,
                                                   min(1.0, max(0.0, thrust)))

    def altitude(self) -> mav.MAVLink_altitude_message:
        s = self.commander.vehicle.estimate
        amsl = self.commander.home.alt_m + s.z
        return mav.MAVLink_altitude_message(int(self.commander.now * 1e6), amsl, amsl, s.z, s.z, -1000.0, s.z)

    def battery_status(self) -> mav.MAVLink_battery_status_message:
        frac = self._battery_fraction()
        cell_mv = int((3.5 + 0.7 * frac) * 1000)
        cells = [cell_mv] * 3 + [UINT16_UNKNOWN] * 7            # a 3S pack
        return mav.MAVLink_battery_status_message(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, cells,   # 25.00 degC
            self._current_ca(), -1, -1, int(round(frac * 100)))

    def gps_raw_int(self) -> mav.MAVLink_gps_raw_int_message:
        s = self.commander.vehicle.estimate
        lat, lon, alt = self.commander.geodetic()
        preset = self.commander.vehicle.sensors
        fix = GNSS_FIX_TYPES.get(preset.name, mav.GPS_FIX_TYPE_3D_FIX) if self.commander.healthy \
            else mav.GPS_FIX_TYPE_NO_FIX
        vel = int(round(math.hypot(s.vx, s.vy) * 100))
        # h_acc, v_acc: the position sources' accuracy (mm; horizontal as a radius, like PX4's eph)
        h_acc = 0 if preset.ideal else int(round(1000 * math.sqrt(2.0) * preset.horizontal.sigma_m))
        v_acc = 0 if preset.ideal else int(round(1000 * preset.vertical.sigma_m))
        return mav.MAVLink_gps_raw_int_message(int(self.commander.now * 1e6), fix, int(round(lat * 1e7)),
                                               int(round(lon * 1e7)), int(round(alt * 1000)),
                                               HDOP_X100, VDOP_X100, vel, UINT16_UNKNOWN, 12,
                                               h_acc=h_acc, v_acc=v_acc)

    def estimator_status(self) -> mav.MAVLink_estimator_status_message:
        """EKF2's accuracy as PX4 reports it: horizontal √(σ_N² + σ_E²), vertical σ_D, m (0: ideal).
        The innovation test ratios are not computed and stay 0."""
        sigma = self.commander.vehicle.estimate_sigma
        horizontal, vertical = (0.0, 0.0) if sigma is None else (math.sqrt(2.0) * sigma[0], sigma[1])
        flags = ESTIMATOR_GOOD if self.commander.healthy else mav.ESTIMATOR_ATTITUDE
        return mav.MAVLink_estimator_status_message(int(self.commander.now * 1e6), flags, 0.0, 0.0, 0.0, 0.0,
                                                    0.0, 0.0, horizontal, vertical)

    def system_time(self) -> mav.MAVLink_system_time_message:
        return mav.MAVLink_system_time_message(0, self._boot_ms)

    def vfr_hud(self) -> mav.MAVLink_vfr_hud_message:
        s = self.commander.vehicle.estimate
        speed = math.hypot(s.vx, s.vy)
        hdg = int(round(math.degrees(yaw_enu_to_ned(s.psi)))) % 360
        throttle = int(round(50 * sum(self.commander.vehicle.volts) / (4 * self.commander.vehicle.params.v0)))
        return mav.MAVLink_vfr_hud_message(speed, speed, hdg, max(0, min(100, throttle)),
                                           self.commander.home.alt_m + s.z, s.vz)

    def home_position(self) -> mav.MAVLink_home_position_message:
        h = self.commander.home
        return mav.MAVLink_home_position_message(
            int(round(h.lat_deg * 1e7)), int(round(h.lon_deg * 1e7)), int(round(h.alt_m * 1000)),
            0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.commander.now * 1e6))

    def mission_current(self) -> mav.MAVLink_mission_current_message:
        """PX4's 1 Hz MISSION_CURRENT: the item flown (or next), the count (65535: none), the state."""
        c, nav = self.commander, self.commander.navigator
        in_mission = c.mode is Mode.MISSION
        count = len(c.plans.mission)
        mode = MISSION_MODE_UNKNOWN if not count else MISSION_MODE_MISSION if in_mission else MISSION_MODE_SUSPENDED
        seq = min(nav.current, count - 1) if count else UINT16_UNKNOWN
        return mav.MAVLink_mission_current_message(seq, count or UINT16_UNKNOWN, nav.mission_state(in_mission), mode)

    def mission_news(self) -> list[mav.MAVLink_message]:
        """MISSION_CURRENT when the item changes and MISSION_ITEM_REACHED when one is reached,
        at once, as PX4's mission manager sends them."""
        nav = self.commander.navigator
        current, reached = nav.current, nav.reached
        out: list[mav.MAVLink_message] = []
        if reached != self._mission_sent[1] and reached >= 0:
            out.append(mav.MAVLink_mission_item_reached_message(reached))
        if current != self._mission_sent[0] and self.commander.plans.mission:
            out.append(self.mission_current())
        self._mission_sent = (current, reached)
        return out

    # ----- sent on request or on events, never streamed ----------------------------------------
    def autopilot_version(self) -> mav.MAVLink_autopilot_version_message:
        """What PX4 says of itself; MAVSDK and QGroundControl pick their protocol from it."""
        return mav.MAVLink_autopilot_version_message(
            PX4_CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, b"\x00" * 8, b"\x00" * 8, b"\x00" * 8,
            USB_VENDOR_ID, USB_PRODUCT_ID, UID_BASE + self.sysid, [self.sysid] + [0] * 17)

    def statustext(self, severity: int, text: str) -> mav.MAVLink_statustext_message:
        return mav.MAVLink_statustext_message(severity, text.encode()[:STATUSTEXT_LEN], 0, 0)

    def command_ack(self, command: int, result: int, target_system: int, target_component: int
                    ) -> mav.MAVLink_command_ack_message:
        return mav.MAVLink_command_ack_message(command, result, 0, 0, target_system, target_component)

    def param_value(self, name: str) -> mav.MAVLink_param_value_message:
        params = self.commander.params
        names = params.names()
        return mav.MAVLink_param_value_message(name.encode(), params.encode(name), params.kind(name),
                                               len(names), names.index(name))

    def ping(self, time_usec: int, seq: int, target_system: int, target_component: int
             ) -> mav.MAVLink_ping_message:
        """The answer to a PING request: its time and sequence back to the sender."""
        return mav.MAVLink_ping_message(time_usec, seq, target_system, target_component)

    def timesync(self, ts1: int, target_system: int, target_component: int) -> mav.MAVLink_timesync_message:
        """The answer to a TIMESYNC request: our time (ns since boot) in tc1, theirs echoed."""
        # TIMESYNC's target_system/component extension exists only in newer MAVLink definitions
        target = (target_system, target_component) \
            if "target_system" in mav.MAVLink_timesync_message.fieldnames else ()
        return mav.MAVLink_timesync_message(int(self.commander.now * 1e9), ts1, *target)


class StreamSchedule:
    """Which messages one link streams and when each is next due (simulation time)."""

    def __init__(self, telemetry: Telemetry, rates_hz: dict[str, float]) -> None:
        self.telemetry = telemetry
        self._interval: dict[int, float] = {}
        self._due: dict[int, float] = {}
        self._defaults: dict[int, float] = {}
        for name, hz in rates_hz.items():
            mid = getattr(mav, f"MAVLINK_MSG_ID_{name}")
            self._defaults[mid] = 1.0 / hz
            self._interval[mid] = 1.0 / hz
            self._due[mid] = 0.0
        self._next = 0.0                # the earliest due time (due() recomputes it)

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """SET_MESSAGE_INTERVAL semantics: -1 stops, 0 restores the default, else microseconds."""
        if not self.telemetry.can_build(msg_id):
            return False
        if interval_us < 0:
            self._interval.pop(msg_id, None)
            self._due.pop(msg_id, None)
            return True
        if interval_us == 0:
            if msg_id not in self._defaults:
                self._interval.pop(msg_id, None)
                self._due.pop(msg_id, None)
                return True
            interval = self._defaults[msg_id]
        else:
            interval = max(interval_us * 1e-6, 1.0 / MAX_RATE_HZ)
        self._interval[msg_id] = interval
        self._due.setdefault(msg_id, 0.0)
        self._next = self.next_due()
        return True

    def next_due(self) -> float:
        """Simulation time the next message is due at (inf when nothing streams)."""
        return min(self._due.values(), default=float("inf"))

    def due(self, t: float) -> list[mav.MAVLink_message]:
        """Messages whose time has come at simulation time t."""
        if t + 1e-9 < self._next:
            return []                   # most physics steps: nothing is due on this link
        out = []
        for mid, when in self._due.items():
            if t + 1e-9 >= when:
                out.append(self.telemetry.build(mid))
                interval = self._interval[mid]
                nxt = when + interval
                self._due[mid] = nxt if nxt > t else t + interval
        self._next = self.next_due()
        return out
