"""The vehicle's MAVLink side: incoming messages become commander calls, and replies go back.

What PX4's mavlink module does (docs/design.md §7): messages for another system or component
are dropped, commands are executed and answered with one COMMAND_ACK carrying PX4's
MAV_RESULT, the parameter protocol echoes what the vehicle now holds, setpoints are decoded
from NED and their type_mask into ENU `Setpoint`s. What it refuses is counted for the operator.
No sockets here: the runner feeds messages in and sends the replies on the link they came from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

from pymavlink.dialects.v20 import common as mav
from scipy.spatial.transform import Rotation

from bridge.mavlink.frames import (
    attitude_ned_to_enu,
    axes_ned_to_enu,
    body_rates_flu_to_frd,
    body_to_local_ned,
    geodetic_to_ned,
    ned_to_enu,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
    yaw_rate_ned_to_enu,
)
from bridge.mavlink.px4 import (
    AUTOPILOT_COMPID,
    FORCE_ARM_MAGIC,
    RESULT_UNSUPPORTED_MAV_FRAME,
    Mode,
    TypeMask,
    decode_param,
    param_value_bytes,
)
from vehicle_sitl.autopilot.commander import Commander, Home
from vehicle_sitl.autopilot.mission_transfer import MissionTransfer
from vehicle_sitl.autopilot.params import ParamError
from vehicle_sitl.control.controller import AttitudeSetpoint, Axis3, Setpoint
from vehicle_sitl.mavlink.streams import StreamSchedule, Telemetry

Replies = list[mav.MAVLink_message]
MISSION_PROTOCOL = {"MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST", "MISSION_REQUEST",
                    "MISSION_REQUEST_INT", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT"}


@dataclass
class Counters:
    """Things the vehicle refused, for the operator (printed on exit, tested)."""

    setpoints_rejected: int = 0
    wrong_target: int = 0
    unknown_messages: int = 0
    commands_refused: int = 0
    setpoint_reasons: dict[str, int] = field(default_factory=dict)


def decode_setpoint(m: mav.MAVLink_set_position_target_local_ned_message, yaw_enu: float) -> Setpoint | str:
    """SET_POSITION_TARGET_LOCAL_NED as a local ENU Setpoint, or why it cannot be flown.

    `yaw_enu` is the vehicle's heading, which rotates MAV_FRAME_BODY_NED vectors.
    """
    used = TypeMask.decode(m.type_mask)
    if used.force and any(used.acceleration):     # PX4: bit 9 only matters when accelerations are used
        return "force setpoints unsupported"
    frame = m.coordinate_frame
    if frame not in (mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED):
        return "coordinate frame unsupported"
    if not used.any_used():
        return "every field ignored"
    vel = (m.vx, m.vy, m.vz)
    acc = (m.afx, m.afy, m.afz)
    if frame == mav.MAV_FRAME_BODY_NED:
        if any(used.position):
            return "position in body frame unsupported"
        yaw_ned = yaw_enu_to_ned(yaw_enu)
        vel = body_to_local_ned(vel, yaw_ned)
        acc = body_to_local_ned(acc, yaw_ned)

    def given(vec_ned: tuple[float, float, float], used_ned: tuple[bool, bool, bool]) -> Axis3:
        vec, on = ned_to_enu(*vec_ned), axes_ned_to_enu(*used_ned)
        return tuple(vec[i] if on[i] else None for i in range(3))

    return Setpoint(
        position=given((m.x, m.y, m.z), used.position),
        velocity=given(vel, used.velocity),
        acceleration=given(acc, used.acceleration),
        yaw=yaw_ned_to_enu(m.yaw) if used.yaw else None,
        yaw_rate=yaw_rate_ned_to_enu(m.yaw_rate) if used.yaw_rate else None,
    )


ATTITUDE_IGNORE, THROTTLE_IGNORE, THRUST_BODY_SET = 128, 64, 32   # SET_ATTITUDE_TARGET type_mask bits
ROLL_RATE_IGNORE, PITCH_RATE_IGNORE, YAW_RATE_IGNORE = 1, 2, 4


def decode_attitude(m: mav.MAVLink_set_attitude_target_message) -> AttitudeSetpoint | str | None:
    """SET_ATTITUDE_TARGET as PX4's mavlink_receiver reads it, in ENU/FLU: the attitude unless
    ignored, else body rates when roll and pitch rates are both given (else nothing: None);
    thrust from `thrust`, or the body thrust vector's -z with bit 5, or 0 when ignored."""
    mask = m.type_mask
    attitude = not mask & ATTITUDE_IGNORE
    rates = not mask & ROLL_RATE_IGNORE and not mask & PITCH_RATE_IGNORE
    if not (attitude or rates):
        return None
    if mask & THRUST_BODY_SET:
        thrust = -m.thrust_body[2] if hasattr(m, "thrust_body") else 0.0
    else:
        thrust = 0.0 if mask & THROTTLE_IGNORE else m.thrust
    yaw_rate = None if mask & YAW_RATE_IGNORE else -m.body_yaw_rate          # FRD -> FLU
    if attitude:
        w, x, y, z = m.q
        if not all(math.isfinite(c) for c in m.q) or abs(w * w + x * x + y * y + z * z - 1.0) > 0.05:
            return "attitude quaternion invalid"
        yaw, pitch, roll = Rotation.from_quat([x, y, z, w]).as_euler("ZYX")
        roll, pitch, yaw = attitude_ned_to_enu(roll, pitch, yaw)
        return AttitudeSetpoint(roll=roll, pitch=pitch, yaw=yaw, rates=(0.0, 0.0, yaw_rate), thrust=thrust)
    p, q, _ = body_rates_flu_to_frd(m.body_roll_rate, m.body_pitch_rate, 0.0)
    return AttitudeSetpoint(rates=(p, q, yaw_rate), thrust=thrust)


GLOBAL_FRAMES = (mav.MAV_FRAME_GLOBAL_INT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)


def global_to_local(m: mav.MAVLink_set_position_target_global_int_message, home: Home
                    ) -> mav.MAVLink_set_position_target_local_ned_message | str:
    """SET_POSITION_TARGET_GLOBAL_INT (MAVSDK's set_position_global) as the LOCAL_NED setpoint
    PX4 makes of it: the position projected into the local frame (whose origin is home), used
    only when all three axes are; altitude AMSL, above home, or above terrain (flat here, at
    home's altitude); velocity and acceleration are NED already."""
    if m.coordinate_frame not in GLOBAL_FRAMES:
        return "coordinate frame unsupported"
    mask, (n, e, d) = m.type_mask, (0.0, 0.0, 0.0)
    if all(TypeMask.decode(mask).position):
        alt = m.alt if m.coordinate_frame == mav.MAV_FRAME_GLOBAL_INT else home.alt_m + m.alt
        n, e, d = geodetic_to_ned(m.lat_int * 1e-7, m.lon_int * 1e-7, alt, home.lat_deg, home.lon_deg, home.alt_m)
    else:
        mask |= 0b111
    return mav.MAVLink_set_position_target_local_ned_message(
        m.time_boot_ms, m.target_system, m.target_component, mav.MAV_FRAME_LOCAL_NED, mask, n, e, d,
        m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw, m.yaw_rate)


class MavlinkServer:
    """Answers one vehicle's MAVLink traffic on behalf of its commander and telemetry."""

    def __init__(self, commander: Commander, telemetry: Telemetry, sysid: int) -> None:
        self.commander = commander
        self.telemetry = telemetry
        self.params = commander.params     # the parameter protocol reads and sets the commander's
        self.sysid = sysid
        self.counters = Counters()
        self.mission = MissionTransfer(commander.plans, sysid, commander.announce)

    def handle(self, m: mav.MAVLink_message, streams: StreamSchedule) -> Replies:
        """React to one message from a client; returns the replies for the link it came on.

        `streams` is that link's stream schedule: SET_MESSAGE_INTERVAL applies per link, as in PX4.
        """
        kind = m.get_type()
        if kind == "HEARTBEAT":
            if m.type == mav.MAV_TYPE_GCS:
                self.commander.gcs_heartbeat()
            return []
        target = getattr(m, "target_system", None)
        component = getattr(m, "target_component", None)
        components = (0, AUTOPILOT_COMPID, mav.MAV_COMP_ID_MISSIONPLANNER) if kind in MISSION_PROTOCOL \
            else (0, AUTOPILOT_COMPID)
        if (target is not None and target not in (0, self.sysid)) or \
                (component is not None and component not in components):
            self.counters.wrong_target += 1
            return []
        if kind in MISSION_PROTOCOL:
            return self.mission.handle(m, self.commander.now, streams)
        if kind == "COMMAND_INT" and m.command == mav.MAV_CMD_DO_REPOSITION and m.frame != mav.MAV_FRAME_GLOBAL_INT:
            # PX4 v1.17 SIH answers DO_REPOSITION in MAV_FRAME_GLOBAL and the relative-altitude frames so
            self.counters.commands_refused += 1
            return [self.telemetry.command_ack(m.command, RESULT_UNSUPPORTED_MAV_FRAME,
                                               m.get_srcSystem(), m.get_srcComponent())]
        if kind in _COMMAND_PARAMS:
            return self._command(m, _COMMAND_PARAMS[kind](m), streams)
        handler = _HANDLERS.get(kind)
        if handler is None:
            self.counters.unknown_messages += 1
            return []
        return handler(self, m)

    # ----- setpoints ------------------------------------------------------------------------
    def _on_global_setpoint(self, m: mav.MAVLink_set_position_target_global_int_message) -> Replies:
        local = global_to_local(m, self.commander.home)
        return self._on_setpoint(local) if not isinstance(local, str) else self._rejected(local)

    def _on_setpoint(self, m: mav.MAVLink_set_position_target_local_ned_message) -> Replies:
        """A bad setpoint is counted and never flown; PX4 sends no reply either way."""
        sp = decode_setpoint(m, self.commander.vehicle.estimate.psi)
        refusal = sp if isinstance(sp, str) else self.commander.accept_setpoint(sp)
        return [] if refusal is None else self._rejected(refusal)

    def _on_manual_control(self, m: mav.MAVLink_manual_control_message) -> Replies:
        if m.target in (0, self.sysid):              # PX4 checks its own `target` field
            self.commander.manual_input(m.x, m.y, m.z, m.r)
        else:
            self.counters.wrong_target += 1
        return []

    def _on_attitude_target(self, m: mav.MAVLink_set_attitude_target_message) -> Replies:
        sp = decode_attitude(m)
        if sp is None:
            return []                                    # PX4 acts on neither: not even a keep-alive
        refusal = sp if isinstance(sp, str) else self.commander.accept_attitude_setpoint(sp)
        return [] if refusal is None else self._rejected(refusal)

    def _rejected(self, reason: str) -> Replies:
        c = self.counters
        c.setpoints_rejected += 1
        c.setpoint_reasons[reason] = c.setpoint_reasons.get(reason, 0) + 1
        return []

    # ----- commands -------------------------------------------------------------------------
    def _command(self, m: mav.MAVLink_message, p: list[float], streams: StreamSchedule) -> Replies:
        handler = _COMMANDS.get(m.command)
        result, extra = handler(self, p, streams) if handler is not None else (mav.MAV_RESULT_UNSUPPORTED, [])
        if result not in (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_IN_PROGRESS):
            self.counters.commands_refused += 1
        ack = self.telemetry.command_ack(m.command, result, m.get_srcSystem(), m.get_srcComponent())
        return [ack, *extra]

    def _arm_disarm(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        if p[0] not in (0.0, 1.0):
            return mav.MAV_RESULT_DENIED, []
        if p[0] == 1.0:
            return self.commander.arm(), []
        return self.commander.disarm(force=p[1] == FORCE_ARM_MAGIC), []

    def _takeoff(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        # param7 is the altitude AMSL and param4 the yaw in degrees NED; NaN means "the default"
        altitude = p[6] - self.commander.home.alt_m if math.isfinite(p[6]) else None
        yaw = yaw_ned_to_enu(math.radians(p[3])) if math.isfinite(p[3]) else None
        return self.commander.takeoff(altitude, yaw), []

    def _set_mode(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        if not all(math.isfinite(x) for x in p[:3]) or not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mav.MAV_RESULT_DENIED, []
        mode = Mode.from_main_sub(int(p[1]), int(p[2]))
        if mode is None:
            return mav.MAV_RESULT_DENIED, []
        return self.commander.request_mode(mode), []

    def _reposition(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        """DO_REPOSITION: param2 must ask for the mode change (bit 0, nothing else), as PX4's
        commander requires; lat/lon/alt AMSL in params 5-7 and the heading (NED rad) in param 4,
        each NaN (or out of range) to keep the current one."""
        if not math.isfinite(p[1]) or int(p[1]) != 1:
            return mav.MAV_RESULT_UNSUPPORTED, []
        home = self.commander.home
        here_lat, here_lon, here_alt = self.commander.geodetic()
        lat = p[4] if math.isfinite(p[4]) and abs(p[4]) <= 90.0 else here_lat
        lon = p[5] if math.isfinite(p[5]) and abs(p[5]) <= 180.0 else here_lon
        alt = p[6] if math.isfinite(p[6]) else here_alt
        x, y, z = ned_to_enu(*geodetic_to_ned(lat, lon, alt, home.lat_deg, home.lon_deg, home.alt_m))
        yaw = yaw_ned_to_enu(p[3]) if math.isfinite(p[3]) else None
        return self.commander.reposition((x, y, z), yaw), []

    def _mission_start(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        first = int(p[0]) if math.isfinite(p[0]) and p[0] >= 0 else None
        return self.commander.start_mission(first), []

    def _change_speed(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        return self.commander.change_speed(p[1] if math.isfinite(p[1]) else 0.0), []

    def _request_message(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        if not math.isfinite(p[0]):
            return mav.MAV_RESULT_DENIED, []
        mid = int(p[0])
        if mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mav.MAV_RESULT_ACCEPTED, [self.telemetry.autopilot_version()]
        if self.telemetry.can_build(mid):
            return mav.MAV_RESULT_ACCEPTED, [self.telemetry.build(mid)]
        return mav.MAV_RESULT_UNSUPPORTED, []

    def _autopilot_capabilities(self, _p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        return mav.MAV_RESULT_ACCEPTED, [self.telemetry.autopilot_version()]

    def _get_home_position(self, _p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        return mav.MAV_RESULT_ACCEPTED, [self.telemetry.home_position()]

    def _set_message_interval(self, p: list[float], streams: StreamSchedule) -> tuple[int, Replies]:
        msg_id, interval_us = p[0], p[1]
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return mav.MAV_RESULT_DENIED, []
        ok = streams.set_interval(int(msg_id), interval_us)
        return (mav.MAV_RESULT_ACCEPTED if ok else mav.MAV_RESULT_DENIED), []

    def _inject_failure(self, p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        """PX4's failure injection, of which the SITL vehicle models GPS off and back on."""
        unit, kind = p[0], p[1]
        if not self.commander.failure_injection_enabled:
            return mav.MAV_RESULT_DENIED, []
        if unit != mav.FAILURE_UNIT_SENSOR_GPS or kind not in (mav.FAILURE_TYPE_OK, mav.FAILURE_TYPE_OFF):
            return mav.MAV_RESULT_UNSUPPORTED, []
        return self.commander.inject_gps_failure(kind == mav.FAILURE_TYPE_OFF), []

    # ----- parameters -----------------------------------------------------------------------
    def _on_param_request_list(self, m: mav.MAVLink_param_request_list_message) -> Replies:
        return [self.telemetry.param_value(n) for n in self.params.names()]

    def _on_param_request_read(self, m: mav.MAVLink_param_request_read_message) -> Replies:
        name = m.param_id if m.param_index < 0 else None
        names = self.params.names()
        if name is None:
            if m.param_index >= len(names):
                return []
            name = names[m.param_index]
        return [self.telemetry.param_value(name)] if name in self.params else []

    def _on_param_set(self, m: mav.MAVLink_param_set_message) -> Replies:
        name = m.param_id
        if name not in self.params:
            return []
        try:
            self.params.set(name, decode_param(param_value_bytes(m), m.param_type))
        except ParamError as e:
            self.commander.announce(mav.MAV_SEVERITY_WARNING, str(e))
        return [self.telemetry.param_value(name)]   # PX4 echoes the value it now holds

    # ----- link housekeeping ----------------------------------------------------------------
    def _on_ping(self, m: mav.MAVLink_ping_message) -> Replies:
        if m.target_system != 0:
            return []   # a reply to somebody's ping, not a request
        return [self.telemetry.ping(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent())]

    def _on_timesync(self, m: mav.MAVLink_timesync_message) -> Replies:
        if m.tc1 != 0:
            return []   # a reply, not a request
        return [self.telemetry.timesync(m.ts1, m.get_srcSystem(), m.get_srcComponent())]

    def _ignore(self, m: mav.MAVLink_message) -> Replies:
        return []


_COMMAND_PARAMS: dict[str, Callable[[mav.MAVLink_message], list[float]]] = {
    "COMMAND_LONG": lambda m: [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7],
    # COMMAND_INT carries latitude and longitude as degE7 integers in x and y
    "COMMAND_INT": lambda m: [m.param1, m.param2, m.param3, m.param4, m.x / 1e7, m.y / 1e7, m.z],
}

CommandHandler = Callable[[MavlinkServer, list[float], StreamSchedule], tuple[int, Replies]]


def _mode_request(mode: Mode) -> CommandHandler:
    """A command whose only effect is asking for a mode (NAV_LAND, NAV_RETURN_TO_LAUNCH, ...)."""
    def handler(server: MavlinkServer, _p: list[float], _streams: StreamSchedule) -> tuple[int, Replies]:
        return server.commander.request_mode(mode), []
    return handler


_COMMANDS: dict[int, CommandHandler] = {
    mav.MAV_CMD_COMPONENT_ARM_DISARM: MavlinkServer._arm_disarm,
    mav.MAV_CMD_NAV_TAKEOFF: MavlinkServer._takeoff,
    mav.MAV_CMD_NAV_LAND: _mode_request(Mode.LAND),
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: _mode_request(Mode.RTL),
    mav.MAV_CMD_NAV_LOITER_UNLIM: _mode_request(Mode.LOITER),
    mav.MAV_CMD_DO_SET_MODE: MavlinkServer._set_mode,
    mav.MAV_CMD_DO_REPOSITION: MavlinkServer._reposition,
    mav.MAV_CMD_MISSION_START: MavlinkServer._mission_start,
    mav.MAV_CMD_DO_CHANGE_SPEED: MavlinkServer._change_speed,
    mav.MAV_CMD_REQUEST_MESSAGE: MavlinkServer._request_message,
    mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: MavlinkServer._autopilot_capabilities,
    mav.MAV_CMD_GET_HOME_POSITION: MavlinkServer._get_home_position,
    mav.MAV_CMD_SET_MESSAGE_INTERVAL: MavlinkServer._set_message_interval,
    mav.MAV_CMD_INJECT_FAILURE: MavlinkServer._inject_failure,
}

_HANDLERS = {
    "SET_POSITION_TARGET_LOCAL_NED": MavlinkServer._on_setpoint,
    "SET_POSITION_TARGET_GLOBAL_INT": MavlinkServer._on_global_setpoint,
    "SET_ATTITUDE_TARGET": MavlinkServer._on_attitude_target,
    "MANUAL_CONTROL": MavlinkServer._on_manual_control,
    "PARAM_REQUEST_LIST": MavlinkServer._on_param_request_list,
    "PARAM_REQUEST_READ": MavlinkServer._on_param_request_read,
    "PARAM_SET": MavlinkServer._on_param_set,
    "PING": MavlinkServer._on_ping,
    "TIMESYNC": MavlinkServer._on_timesync,
    # acknowledged silently: what other vehicles' and GCS traffic commonly carries
    "COMMAND_ACK": MavlinkServer._ignore,
    "SYSTEM_TIME": MavlinkServer._ignore,
    "PARAM_VALUE": MavlinkServer._ignore,
    "ATTITUDE": MavlinkServer._ignore,
}
