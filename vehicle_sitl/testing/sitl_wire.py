"""Helpers shared by the tests of the SITL vehicle on the MAVLink wire (docs/design.md §7).

Those tests start real `python -m vehicle_sitl` fleets on free loopback ports and talk to them
with pymavlink, like MAVSDK or QGroundControl would. The vehicles run faster than real time (each
test's speed factor), so every duration that matters is measured in simulation time (time_boot_ms).
"""

from __future__ import annotations

import math
import re
import struct
import time

from bridge.mavlink.frames import euler_to_quaternion, ned_to_geodetic
from bridge.mavlink.px4 import RESULT_UNSUPPORTED_MAV_FRAME, Mode
from vehicle_sitl.testing.sitl_fleet import StreamingClient, mav

K = 5                      # speed factor of most tests
NAN = float("nan")
ARM = mav.MAV_CMD_COMPONENT_ARM_DISARM
TAKEOFF = mav.MAV_CMD_NAV_TAKEOFF
ACCEPTED = mav.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mav.MAV_RESULT_DENIED
UNSUPPORTED = mav.MAV_RESULT_UNSUPPORTED
INT32 = mav.MAV_PARAM_TYPE_INT32
REAL32 = mav.MAV_PARAM_TYPE_REAL32

POS_ONLY = 0b110111111000              # position used; velocity, acceleration, yaw, yaw rate ignored
POS_YAW = 0b100111111000               # position and yaw used
VEL_ONLY = 0b110111000111              # velocity used; position, acceleration, yaw, yaw rate ignored
BODY_NED = mav.MAV_FRAME_BODY_NED
# RTL flies a position step to home (no trajectory generator): it overshoots and may drift a
# little on the way down, so "landed at home" gets a looser bound than "passed over home".
HOME_TOL = 0.25
SETTLED = 0.02         # m/s: "reached" means there and stopped, not passing through
SETTLE_WALL_S = 40.0
ON_GROUND, IN_AIR, LANDING = (mav.MAV_LANDED_STATE_ON_GROUND, mav.MAV_LANDED_STATE_IN_AIR,
                              mav.MAV_LANDED_STATE_LANDING)


# ----- small helpers -------------------------------------------------------------------------
def drain_split(self) -> None:
    """Fleet._drain that splits lines two child processes wrote into each other.

    The vehicle's log() is print(..., file=sys.stderr): text and newline are two writes on the
    write-through stderr, so the children of a --count N fleet can interleave as
    "...speed x5vehicle 1: API udp ...", and Fleet.start would miss a banner.
    """
    assert self.proc is not None and self.proc.stderr is not None
    for line in self.proc.stderr:
        self.lines.extend(p for p in re.split(r"(?<=\S)(?=vehicle \d+: )", line) if p)


def is_armed(hb) -> bool:
    return bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def wait_disarmed(c: StreamingClient, timeout: float = 30.0):
    return c.wait("HEARTBEAT", lambda h: not is_armed(h), timeout)


def collect(c: StreamingClient, kinds: set[str], sim_s: float, wall_timeout: float = 20.0) -> dict[str, list]:
    """Every message of these types from our vehicle during the next sim_s of simulation time."""
    c.drain()
    out: dict[str, list] = {k: [] for k in kinds}
    end = c.sim_ms + int(sim_s * 1000)
    deadline = time.monotonic() + wall_timeout
    while c.sim_ms < end and time.monotonic() < deadline:
        m = c._pump(0.05)
        if m is not None and m.get_type() in kinds:
            out[m.get_type()].append(m)
    return out


def rate_hz(msgs: list) -> float:
    """Rate in simulation time from the time_boot_ms of consecutive messages."""
    span = msgs[-1].time_boot_ms - msgs[0].time_boot_ms
    return (len(msgs) - 1) * 1000.0 / span


def horizontal(m) -> float:
    return math.hypot(m.x, m.y)


def track(c: StreamingClient, until, wall_timeout: float = 30.0, on_message=None):
    """Pump messages until until(m) is true for one (returned) or the wall timeout (None)."""
    deadline = time.monotonic() + wall_timeout
    while time.monotonic() < deadline:
        m = c._pump(0.05)
        if m is None:
            continue
        if on_message is not None:
            on_message(m)
        if until(m):
            return m
    return None


def bytewise_int(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", value))[0]


def enter_offboard(c: StreamingClient, n: float, e: float, d: float) -> None:
    """Start a position setpoint stream at (n, e, d) and switch to OFFBOARD."""
    c.stream = dict(n=n, e=e, d=d, mask=POS_ONLY)
    c.sim_sleep(1.0)   # > 2 Hz stream established: 1 s of vehicle time of it, however slow the host
    assert c.set_mode(6) == ACCEPTED
    assert c.wait_mode(Mode.OFFBOARD, 5) is not None


DRONEKIT_POSITION = 0b0000111111111000   # DroneKit's documented position-only mask: bit 9 set, accelerations ignored
FORCE_WITH_ACCELERATION = 0b111000111111  # accelerations used with bit 9 ("force"): PX4 refuses it


def force_bit_as_px4(c: StreamingClient, tol: float, hold_s: float = 1.0) -> None:
    """In OFFBOARD: DroneKit's mask is flown (1 m north of here), as PX4 flies it; bit 9 with
    accelerations used is refused, so the vehicle stays where the last good setpoint put it.
    The same expectations for `mlcs sitl` and PX4 SIH (tol: how well its estimate holds)."""
    here = c.fresh("LOCAL_POSITION_NED")
    n, e, d = here.x + 1.0, here.y, here.z
    c.stream = dict(n=n, e=e, d=d, mask=DRONEKIT_POSITION)
    assert c.wait_position(n, e, d, tol, SETTLE_WALL_S) is not None, "DroneKit's position-only mask not flown"
    c.stream = dict(n=n + 5.0, e=e, d=d, mask=FORCE_WITH_ACCELERATION)
    msgs = collect(c, {"LOCAL_POSITION_NED"}, hold_s)["LOCAL_POSITION_NED"]
    # held where it was (PX4 SIH's GPS estimate wanders by decimetres: judged against the first sample)
    assert msgs and max(math.dist((m.x, m.y, m.z), (msgs[0].x, msgs[0].y, msgs[0].z)) for m in msgs) < tol, \
        "a force setpoint was flown"
    c.stream = dict(n=n, e=e, d=d, mask=DRONEKIT_POSITION)


def _east_of_here(c: StreamingClient, east_m: float):
    """HOME_POSITION, its geodetic point, and the point east_m east of here: north and east of
    home (m) and its latitude and longitude."""
    c.mav.command_long_send(c.sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_HOME_POSITION,
                            0, 0, 0, 0, 0, 0)
    home = c.wait("HOME_POSITION", timeout=5.0)
    assert home is not None
    origin = (home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3)
    here = c.fresh("LOCAL_POSITION_NED")
    n, e = here.x - home.x, here.y - home.y + east_m
    lat, lon, _ = ned_to_geodetic(n, e, 0.0, *origin)
    return home, origin, n, e, lat, lon


def global_setpoints_as_px4(c: StreamingClient, tol: float) -> None:
    """In OFFBOARD: SET_POSITION_TARGET_GLOBAL_INT is flown in MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    (above home) and MAV_FRAME_GLOBAL_INT (AMSL), as PX4 flies it; another frame is refused."""
    home, origin, n, e, lat, lon = _east_of_here(c, 1.0)           # 1 m east, 2.5 m above home
    c.stream = dict(lat=lat, lon=lon, alt=2.5, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
    # PX4 v1.17 sets z = (home alt - 2.5) - origin alt, i.e. -2.5 - home.z (mavlink_receiver.cpp): home's
    # offset from the local origin with its sign reversed (0 for mlcs sitl, whose home is its origin)
    assert c.wait_position(n + home.x, e + home.y, -2.5 - home.z, tol, SETTLE_WALL_S) is not None, "relative-alt"
    lat, lon, _ = ned_to_geodetic(n + 1.0, e, 0.0, *origin)       # 1 m further north, 2.0 m above home (AMSL)
    c.stream = dict(lat=lat, lon=lon, alt=origin[2] + 2.0, frame=mav.MAV_FRAME_GLOBAL_INT)
    assert c.wait_position(n + 1.0 + home.x, e + home.y, home.z - 2.0, tol, SETTLE_WALL_S) is not None, "AMSL"
    c.stream = dict(lat=lat + 1e-4, lon=lon, alt=2.0, frame=mav.MAV_FRAME_LOCAL_NED)   # not a global frame
    msgs = collect(c, {"LOCAL_POSITION_NED"}, 1.0)["LOCAL_POSITION_NED"]
    target = (n + 1.0 + home.x, e + home.y, home.z - 2.0)
    assert msgs and max(math.dist((m.x, m.y, m.z), target) for m in msgs) < tol, "a LOCAL_NED frame was flown"
    c.stream = dict(n=target[0], e=target[1], d=target[2], mask=POS_ONLY)


def reposition_as_px4(c: StreamingClient, tol: float) -> None:
    """Airborne: QGroundControl's "go to location" (DO_REPOSITION as COMMAND_INT) is answered as
    PX4 v1.17 answers it (MAV_FRAME_GLOBAL: unsupported frame; no mode-change flag: unsupported)
    and flown in MAV_FRAME_GLOBAL_INT, in AUTO.LOITER: 1.5 m east of here, 2.5 m above home."""
    c.stream = None
    home, origin, n, e, lat, lon = _east_of_here(c, 1.5)

    def go(frame: int, flags: float) -> int | None:
        c.drain()
        c.mav.command_int_send(c.sysid, 1, frame, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, flags, 0, math.nan,
                               round(lat * 1e7), round(lon * 1e7), origin[2] + 2.5)
        ack = c.wait("COMMAND_ACK", lambda a: a.command == mav.MAV_CMD_DO_REPOSITION, 5.0)
        return None if ack is None else ack.result
    assert go(mav.MAV_FRAME_GLOBAL, 1) == RESULT_UNSUPPORTED_MAV_FRAME
    assert go(mav.MAV_FRAME_GLOBAL_INT, 0) == mav.MAV_RESULT_UNSUPPORTED
    assert go(mav.MAV_FRAME_GLOBAL_INT, 1) == ACCEPTED
    assert c.wait_mode(Mode.LOITER, 5) is not None
    assert c.wait_position(n + home.x, e + home.y, home.z - 2.5, tol, SETTLE_WALL_S) is not None, "not flown there"


ATTITUDE_AND_THRUST = 0b00000111   # SET_ATTITUDE_TARGET: body rates ignored
RATES_AND_THRUST = 0b10000000      # attitude ignored


def attitude_q(roll: float, pitch: float, yaw: float) -> list[float]:
    """NED/FRD Euler angles (rad) as SET_ATTITUDE_TARGET's quaternion w, x, y, z."""
    return list(euler_to_quaternion(roll, pitch, yaw))


def attitude_offboard_as_px4(c: StreamingClient, tol: float, tilt_deg: float = 5.0) -> dict:
    """In OFFBOARD, hovering on a position setpoint: the hover thrust is what ATTITUDE_TARGET
    reports. SET_ATTITUDE_TARGET with the nose tilt_deg down and that thrust (over the tilt's
    cosine) for 1.5 s pitches the vehicle to it (within 2 deg) and speeds it up forward, holding
    altitude to 0.5 m/s; level for 1 s; then body rates (yaw 30 deg/s, roll and pitch 0) for 2 s
    turn it at 30 deg/s (within 8, in the second second: PX4 SIH is still getting there in the
    first) staying within 4 deg of level; a position setpoint then stops
    it within tol of where the attitude flight began. MAVSDK's set_attitude and
    set_attitude_rate send exactly these. Returns what it measured."""
    start = c.fresh("LOCAL_POSITION_NED")
    thrusts = [m.thrust for m in collect(c, {"ATTITUDE_TARGET"}, 1.0)["ATTITUDE_TARGET"]]
    assert thrusts, "no ATTITUDE_TARGET"
    hover = sorted(thrusts)[len(thrusts) // 2]
    yaw = c.fresh("ATTITUDE").yaw
    tilt = math.radians(tilt_deg)
    c.stream = dict(q=attitude_q(0.0, -tilt, yaw), thrust=hover / math.cos(tilt), mask=ATTITUDE_AND_THRUST)
    tilted = collect(c, {"ATTITUDE", "LOCAL_POSITION_NED"}, 1.5)
    c.stream = dict(q=attitude_q(0.0, 0.0, yaw), thrust=hover, mask=ATTITUDE_AND_THRUST)
    collect(c, set(), 1.0)
    c.stream = dict(q=[1.0, 0.0, 0.0, 0.0], thrust=hover, mask=RATES_AND_THRUST, rates=(0.0, 0.0, math.radians(30.0)))
    turning = collect(c, {"ATTITUDE", "LOCAL_POSITION_NED"}, 2.0)
    c.stream = dict(n=start.x, e=start.y, d=start.z, mask=POS_ONLY, yaw=yaw)
    back = c.wait_position(start.x, start.y, start.z, tol, SETTLE_WALL_S)

    def forward(m) -> float:
        return m.vx * math.cos(yaw) + m.vy * math.sin(yaw)
    pos, att = tilted["LOCAL_POSITION_NED"], turning["ATTITUDE"]
    late = sorted(math.degrees(a.yawspeed) for a in att[len(att) // 2:])     # the second second
    out = dict(hover_thrust=hover, pitch_deg=math.degrees(tilted["ATTITUDE"][-1].pitch),
               forward_gain=forward(pos[-1]) - forward(pos[0]), max_vz=max(abs(m.vz) for m in pos + turning["LOCAL_POSITION_NED"]),
               turned_deg=math.degrees((att[-1].yaw - att[0].yaw + math.pi) % (2 * math.pi) - math.pi),
               yaw_rate_deg_s=late[len(late) // 2],
               max_tilt_turning_deg=math.degrees(max(max(abs(a.roll), abs(a.pitch)) for a in att)), back=back is not None)
    assert 0.2 < hover < 0.9, out
    assert abs(out["pitch_deg"] + tilt_deg) < 2.0 and out["forward_gain"] > 0.3, out
    assert out["max_vz"] < 0.5, out
    assert abs(out["yaw_rate_deg_s"] - 30.0) < 8.0 and out["turned_deg"] > 25.0, out
    assert out["max_tilt_turning_deg"] < 4.0, out
    assert out["back"], out
    return out


CENTRED = (0, 0, 500, 0)           # MANUAL_CONTROL x, y, z (throttle 0..1000), r: sticks at rest


def manual_control_as_px4(c: StreamingClient, tol: float) -> dict:
    """Airborne in AUTO.LOITER: POSCTL without manual control input is accepted, but PX4 v1.17
    stays in AUTO.LOITER; with QGroundControl's virtual joystick (MANUAL_CONTROL at 50 Hz) it
    is entered and, sticks at rest, holds within tol (after a second to brake and lock); pitch stick forward flies forward,
    throttle up climbs, yaw stick right turns clockwise, and sticks at rest stop it; when the
    joystick goes silent the vehicle holds in AUTO.LOITER (PX4's manual-control-loss failsafe,
    NAV_RCL_ACT after COM_FAIL_ACT_T). Returns what it measured."""
    c.stream = None
    without = c.set_mode(3)
    modes_without = {h.custom_mode for h in collect(c, {"HEARTBEAT"}, 2.0)["HEARTBEAT"]}
    assert c.set_mode(4, 3) == ACCEPTED            # back to AUTO.LOITER first: a fresh request, not the held one
    c.stream = dict(sticks=CENTRED)
    c.sim_sleep(1.0)                               # the joystick heard for 1 s of vehicle time
    entered = c.set_mode(3)
    assert c.wait_mode(Mode.POSCTL, 5) is not None, (without, modes_without, entered)

    def phase(sticks, sim_s):
        c.stream = dict(sticks=sticks)
        got = collect(c, {"LOCAL_POSITION_NED", "ATTITUDE"}, sim_s)
        return got["LOCAL_POSITION_NED"], got["ATTITUDE"]
    phase(CENTRED, 1.0)                            # entering POSCTL brakes what was moving, then locks
    rest, _ = phase(CENTRED, 2.0)
    yaw = c.fresh("ATTITUDE").yaw
    fwd, _ = phase((600, 0, 500, 0), 3.0)
    stopping, _ = phase(CENTRED, 4.0)
    climb, _ = phase((0, 0, 800, 0), 1.5)
    _, turning = phase((0, 0, 500, 500), 2.0)
    phase(CENTRED, 1.0)
    c.stream = None
    left = c.wait("HEARTBEAT", lambda h: h.custom_mode != Mode.POSCTL.custom_mode, 20.0)
    dn, de = fwd[-1].x - fwd[0].x, fwd[-1].y - fwd[0].y
    speeds = [math.hypot(m.vx, m.vy) for m in stopping[-len(stopping) // 3:]]
    out = dict(without=without, modes_without=modes_without, entered=entered,
               rest_drift=max(math.dist((m.x, m.y, m.z), (rest[0].x, rest[0].y, rest[0].z)) for m in rest),
               forward=dn * math.cos(yaw) + de * math.sin(yaw), sideways=-dn * math.sin(yaw) + de * math.cos(yaw),
               stopped_speed=sorted(speeds)[len(speeds) // 2], climbed=climb[0].z - climb[-1].z,
               turned_deg=math.degrees((turning[-1].yaw - turning[0].yaw + math.pi) % (2 * math.pi) - math.pi),
               after_loss=None if left is None else Mode.from_custom_mode(left.custom_mode))
    assert without == ACCEPTED and modes_without == {Mode.LOITER.custom_mode} and entered == ACCEPTED, out
    assert out["rest_drift"] < tol, out
    assert out["forward"] > 0.5 and abs(out["sideways"]) < 0.5 * out["forward"], out
    assert out["stopped_speed"] < 0.3, out                 # above PX4's estimate noise on GPS
    assert out["climbed"] > 0.3, out
    assert out["turned_deg"] > 20.0, out
    assert out["after_loss"] is Mode.LOITER, out
    return out
