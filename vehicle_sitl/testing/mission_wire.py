"""The mission protocol and AUTO.MISSION as a pymavlink ground station sees them: expectations
shared by `mlcs sitl` (tests/test_sitl_mission.py) and PX4 SIH (tests/test_px4_clients.py).

Each function talks to one vehicle through a StreamingClient and asserts what PX4 v1.17 answers
(mavlink_mission.cpp, navigator): the same assertions hold for both autopilots.
"""

from __future__ import annotations

import asyncio
import math
import time

from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import geodetic_to_ned, ned_to_geodetic
from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import StreamingClient

MISSION, FENCE, RALLY, ALL = (mav.MAV_MISSION_TYPE_MISSION, mav.MAV_MISSION_TYPE_FENCE, mav.MAV_MISSION_TYPE_RALLY,
                              mav.MAV_MISSION_TYPE_ALL)
REL = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
NAN = math.nan
UINT16_NONE = 65535
LEG2_SPEED = 0.6                   # m/s: what DO_CHANGE_SPEED asks for the second leg
MISSION_MODE_SUSPENDED = 2         # MISSION_CURRENT.mission_mode: a mission, and not in AUTO.MISSION
Item = tuple   # (frame, command, p1, p2, p3, p4, lat_deg, lon_deg, z)


def upload(c: StreamingClient, items: list[Item], kind: int = MISSION, timeout: float = 10.0) -> int | None:
    """Upload as QGroundControl does (MISSION_COUNT, each requested MISSION_ITEM_INT); the
    result of the vehicle's final MISSION_ACK, None if none came."""
    c.drain()
    c.mav.mission_count_send(c.sysid, 1, len(items), kind)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = c._pump(0.05)
        if m is None or getattr(m, "mission_type", MISSION) != kind:
            continue
        if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            send_item(c, m.seq, items[m.seq], kind)
        elif m.get_type() == "MISSION_ACK":
            return m.type
    return None


def send_item(c: StreamingClient, seq: int, item: Item, kind: int) -> None:
    frame, command, p1, p2, p3, p4, lat, lon, z = item
    scale = 1e7 if frame != mav.MAV_FRAME_MISSION else 1.0
    c.mav.mission_item_int_send(c.sysid, 1, seq, frame, command, 0, 1, p1, p2, p3, p4, round(lat * scale),
                                round(lon * scale), z, kind)


def download(c: StreamingClient, kind: int = MISSION, timeout: float = 10.0) -> list | None:
    """Download as QGroundControl does; the MISSION_ITEM_INTs, None if the vehicle stopped answering."""
    c.drain()
    c.mav.mission_request_list_send(c.sysid, 1, kind)
    count = c.wait("MISSION_COUNT", lambda m: m.mission_type == kind, timeout)
    if count is None:
        return None
    items = []
    for seq in range(count.count):
        for _attempt in range(3):
            c.mav.mission_request_int_send(c.sysid, 1, seq, kind)
            got = c.wait("MISSION_ITEM_INT", lambda m: m.seq == seq and m.mission_type == kind, 1.0)
            if got is not None:
                items.append(got)
                break
        else:
            return None
    c.mav.mission_ack_send(c.sysid, 1, mav.MAV_MISSION_ACCEPTED, kind)
    return items


def clear(c: StreamingClient, kind: int) -> int | None:
    c.drain()
    c.mav.mission_clear_all_send(c.sysid, 1, kind)
    ack = c.wait("MISSION_ACK", lambda m: m.mission_type == kind, 5.0)
    return None if ack is None else ack.type


def home_of(c: StreamingClient):
    """HOME_POSITION: the reference every item here is placed from."""
    c.drain()
    c.mav.command_long_send(c.sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, mav.MAVLINK_MSG_ID_HOME_POSITION,
                            0, 0, 0, 0, 0, 0)
    home = c.wait("HOME_POSITION", timeout=5.0)
    assert home is not None, "no HOME_POSITION"
    return home


def at(home, north: float, east: float) -> tuple[float, float]:
    """Latitude and longitude north/east metres from home."""
    lat, lon, _ = ned_to_geodetic(north, east, 0.0, home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3)
    return lat, lon


def _same(got, item: Item) -> bool:
    frame, command, p1, p2, _p3, _p4, lat, lon, z = item
    scale = 1e7 if frame != mav.MAV_FRAME_MISSION else 1.0
    return (got.frame == frame and got.command == command and abs(got.x - round(lat * scale)) <= 1
            and abs(got.y - round(lon * scale)) <= 1 and abs(got.z - z) < 1e-3
            and all(math.isclose(g, w, abs_tol=1e-4) or (math.isnan(g) and math.isnan(w))
                    for g, w in ((got.param1, p1), (got.param2, p2))))


def mission_protocol_as_px4(c: StreamingClient) -> None:
    """Upload, download and clear of missions, fences and rally points, and PX4's answers to
    what it refuses: an unsupported frame or command, a fence item in a mission, a polygon of two
    vertices, more items than it stores. A refused upload leaves the stored plan as it was."""
    home = home_of(c)
    assert clear(c, ALL) == mav.MAV_MISSION_ACCEPTED
    assert download(c, MISSION) == [] and download(c, FENCE) == [] and download(c, RALLY) == []
    n1, e1 = at(home, 3.0, 0.0)
    mission = [(REL, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, *at(home, 0.0, 0.0), 2.5),
               (REL, mav.MAV_CMD_NAV_WAYPOINT, 0, 0.3, 0, NAN, n1, e1, 2.5),
               (mav.MAV_FRAME_MISSION, mav.MAV_CMD_DO_CHANGE_SPEED, 1, 1.0, -1, 0, 0, 0, 0),
               (REL, mav.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, n1, e1, 0.0)]
    assert upload(c, mission) == mav.MAV_MISSION_ACCEPTED
    got = download(c, MISSION)
    assert got is not None and len(got) == len(mission) and all(_same(g, w) for g, w in zip(got, mission)), got
    # not started, not in AUTO.MISSION; the current item is the first, or none yet (PX4 says either, by timing)
    current = c.wait("MISSION_CURRENT", lambda m: m.total == len(mission), 5.0)
    assert current is not None and current.seq in (0, UINT16_NONE) and (current.mission_state, current.mission_mode) \
        == (mav.MISSION_STATE_NOT_STARTED, MISSION_MODE_SUSPENDED), current

    refused = {
        mav.MAV_MISSION_UNSUPPORTED_FRAME: [(mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, 0, 0, -2)],
        mav.MAV_MISSION_UNSUPPORTED: [(REL, mav.MAV_CMD_NAV_SPLINE_WAYPOINT, 0, 0, 0, 0, n1, e1, 2.0)],
        mav.MAV_MISSION_ERROR: [mission[0], (REL, mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 50, 0, 0, 0, n1, e1, 0)],
    }
    for result, items in refused.items():
        assert upload(c, items) == result, (result, items)
    got = download(c, MISSION)
    assert got is not None and len(got) == len(mission), "a refused upload replaced the mission"

    square = [at(home, n, e) for n, e in ((-40, -40), (-40, 40), (40, 40), (40, -40))]
    fence = [(REL, mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, 60.0, 0, 0, 0, *at(home, 0, 0), 0.0)] + \
        [(REL, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 4, 0, 0, 0, lat, lon, 0.0) for lat, lon in square]
    two_vertices = [(REL, mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 2, 0, 0, 0, lat, lon, 0.0)
                    for lat, lon in square[:2]]
    assert upload(c, two_vertices, FENCE) == mav.MAV_MISSION_ERROR
    assert upload(c, fence, FENCE) == mav.MAV_MISSION_ACCEPTED
    rally = [(REL, mav.MAV_CMD_NAV_RALLY_POINT, 0, 0, 0, 0, *at(home, n, 5.0), 3.0) for n in (-5.0, 5.0)]
    assert upload(c, rally, RALLY) == mav.MAV_MISSION_ACCEPTED
    # PX4 gives fence vertices back in MAV_FRAME_GLOBAL_INT, their altitude unchanged
    fence_back = [(mav.MAV_FRAME_GLOBAL_INT, *item[1:]) for item in fence]
    for kind, items in ((FENCE, fence_back), (RALLY, rally)):
        got = download(c, kind)
        assert got is not None and len(got) == len(items) and all(_same(g, w) for g, w in zip(got, items)), \
            (kind, [(g.frame, g.command, g.param1, g.param2, g.x, g.y, g.z) for g in got or []], items)
    for kind, capacity in ((FENCE, 64), (RALLY, 32)):
        c.drain()
        c.mav.mission_count_send(c.sysid, 1, capacity + 1, kind)
        ack = c.wait("MISSION_ACK", lambda m: m.mission_type == kind, 5.0)
        assert ack is not None and ack.type == mav.MAV_MISSION_NO_SPACE, (kind, ack)

    assert clear(c, FENCE) == mav.MAV_MISSION_ACCEPTED
    assert download(c, FENCE) == [] and len(download(c, RALLY) or []) == len(rally)
    assert clear(c, ALL) == mav.MAV_MISSION_ACCEPTED
    assert download(c, MISSION) == [] and download(c, RALLY) == []
    # PX4 v1.17 enters AUTO.MISSION with no mission on board (and does nothing there)
    assert c.set_mode(*Mode.MISSION.value) == mav.MAV_RESULT_ACCEPTED
    empty = c.wait("MISSION_CURRENT", lambda m: m.mission_state == mav.MISSION_STATE_NO_MISSION, 5.0)
    assert empty is not None and empty.total == UINT16_NONE, empty
    assert c.set_mode(*Mode.LOITER.value) == mav.MAV_RESULT_ACCEPTED


def mission_flight_as_px4(c: StreamingClient, tol: float, land_tol: float, timeout: float = 120.0) -> dict:
    """AUTO.MISSION from the ground: take-off to 2.5 m, a waypoint 3 m north, DO_CHANGE_SPEED to
    0.6 m/s (neither autopilot's cruise speed), a waypoint 5 m east of it at 3 m, land there. The
    vehicle reports the items reached in order (PX4 reports only the last of a waypoint and the
    action right after it), passes within tol of each waypoint (horizontally: 0.3 m is their
    acceptance radius), flies the second leg at about 0.6 m/s, lands within land_tol of the
    last one and disarms. Returns what it measured (`leg2_speeds`: horizontal speeds, m/s)."""
    home = home_of(c)
    p1, p3 = at(home, 3.0, 0.0), at(home, 3.0, 5.0)
    mission = [(REL, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, *at(home, 0.0, 0.0), 2.5),
               (REL, mav.MAV_CMD_NAV_WAYPOINT, 0, 0.3, 0, NAN, *p1, 2.5),
               (mav.MAV_FRAME_MISSION, mav.MAV_CMD_DO_CHANGE_SPEED, 1, LEG2_SPEED, -1, 0, 0, 0, 0),
               (REL, mav.MAV_CMD_NAV_WAYPOINT, 0, 0.3, 0, NAN, *p3, 3.0),
               (REL, mav.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, *p3, 0.0)]
    assert upload(c, mission) == mav.MAV_MISSION_ACCEPTED
    # DO_CHANGE_SPEED as a command: ACCEPTED, as PX4's navigator answers it (-1: back to the default)
    assert c.command(mav.MAV_CMD_DO_CHANGE_SPEED, 1, -1, -1, 0, 0, 0, 0) == mav.MAV_RESULT_ACCEPTED
    assert c.wait_healthy(60.0)
    assert c.set_mode(*Mode.MISSION.value) == mav.MAV_RESULT_ACCEPTED
    assert c.wait_mode(Mode.MISSION, 5.0) is not None
    assert c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    wp1, wp3 = (3.0 + home.x, home.y, -2.5 + home.z), (3.0 + home.x, 5.0 + home.y, -3.0 + home.z)
    reached: list[int] = []
    currents: list[int] = []
    near = {1: math.inf, 3: math.inf}
    leg2_speeds: list[float] = []
    armed_seen, disarmed, last = False, False, None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not disarmed:
        m = c._pump(0.05)
        if m is None:
            continue
        kind = m.get_type()
        if kind == "MISSION_ITEM_REACHED" and (not reached or reached[-1] != m.seq):
            reached.append(m.seq)
        elif kind == "MISSION_CURRENT" and (not currents or currents[-1] != m.seq):
            currents.append(m.seq)
        elif kind == "LOCAL_POSITION_NED":
            last = m
            near[1] = min(near[1], math.hypot(m.x - wp1[0], m.y - wp1[1]))
            near[3] = min(near[3], math.hypot(m.x - wp3[0], m.y - wp3[1]))
            if reached and reached[-1] in (1, 2) and 1.0 < m.y - home.y < 4.0:
                leg2_speeds.append(math.hypot(m.vx, m.vy))
        elif kind == "HEARTBEAT" and m.autopilot != mav.MAV_AUTOPILOT_INVALID:
            armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            armed_seen |= armed
            disarmed = armed_seen and not armed
    out = dict(reached=reached, currents=currents, near=near, leg2_speeds=leg2_speeds, last=last)
    assert reached == sorted(set(reached)) and reached[:1] == [0] and reached[-2:] == [3, 4] \
        and {1, 2} & set(reached), out
    assert {1, 3, 4} <= set(currents), out
    assert near[1] < tol and near[3] < tol, out
    median = sorted(leg2_speeds)[len(leg2_speeds) // 2] if leg2_speeds else math.nan
    # PX4 SIH flies it somewhat faster (benchmarks/outside_clients.py), where its cruise speed is 5 m/s
    # (mlcs sitl's is 1 m/s)
    assert 0.75 * LEG2_SPEED < median < 1.5 * LEG2_SPEED and max(leg2_speeds) < 2.0 * LEG2_SPEED, out
    assert last is not None and math.hypot(last.x - wp3[0], last.y - wp3[1]) < land_tol, \
        (math.hypot(last.x - wp3[0], last.y - wp3[1]), out)
    assert disarmed, f"not disarmed after landing: {out}"
    return out


async def mavsdk_mission_as_px4(port: int, sysid: int, tol: float, timeout: float = 90.0) -> dict:
    """MAVSDK's MissionRaw plugin, the client QGroundControl-like apps build on: a mission, a
    fence and rally points up and back down unchanged (fence points in GLOBAL_INT, as PX4 gives
    them), then the mission flown from the ground with `start_mission`: take-off to 2 m, a
    waypoint 2 m north, an RTL item: AUTO.MISSION, then AUTO.RTL, landed within tol of home,
    disarmed, and then in HOLD (AUTO.LOITER), as PX4 ends an RTL."""
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.mission_raw import MissionItem
    from mavsdk.plugins.telemetry import FlightMode

    def item(seq, frame, command, p, lat, lon, z, kind):
        scale = 1e7 if frame != mav.MAV_FRAME_MISSION else 1.0
        return MissionItem(seq=seq, frame=frame, command=command, current=int(seq == 0), autocontinue=1,
                           param1=p[0], param2=p[1], param3=p[2], param4=p[3], x=round(lat * scale),
                           y=round(lon * scale), z=z, mission_type=kind)

    def fields(items) -> list[tuple]:
        return [(i.frame, i.command, i.x, i.y, round(i.z, 3), round(i.param1, 3)) for i in items]

    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await _system(mavsdk, sysid)
        deadline = time.monotonic()
        mission, telemetry, action = MissionRawAsync(system), TelemetryAsync(system), ActionAsync(system)
        home = await telemetry.home()
        while not math.isfinite(home.latitude_deg) and time.monotonic() < deadline + 10.0:
            await asyncio.sleep(0.2)                       # HOME_POSITION not heard yet
            home = await telemetry.home()
        origin = (home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)

        def place(n: float, e: float) -> tuple[float, float]:
            lat, lon, _ = ned_to_geodetic(n, e, 0.0, *origin)
            return lat, lon
        plan = [item(0, REL, mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, NAN), *place(0, 0), 2.0, MISSION),
                item(1, REL, mav.MAV_CMD_NAV_WAYPOINT, (0, 0.3, 0, NAN), *place(2, 0), 2.0, MISSION),
                item(2, mav.MAV_FRAME_MISSION, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, (0, 0, 0, 0), 0, 0, 0, MISSION)]
        fence = [item(0, REL, mav.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, (80, 0, 0, 0), *place(0, 0), 0, FENCE)]
        rally = [item(i, REL, mav.MAV_CMD_NAV_RALLY_POINT, (0, 0, 0, 0), *place(-4, 2 * i), 3.0, RALLY)
                 for i in range(2)]
        await mission.upload_mission(plan)
        await mission.upload_geofence(fence)
        await mission.upload_rally_points(rally)
        assert fields(await mission.download_mission()) == fields(plan)
        fence_back = [replace_frame(f, mav.MAV_FRAME_GLOBAL_INT) for f in fields(fence)]
        assert fields(await mission.download_geofence()) == fence_back
        assert fields(await mission.download_rallypoints()) == fields(rally)

        deadline = time.monotonic() + 60.0
        while not await telemetry.health_all_ok() and time.monotonic() < deadline:
            await asyncio.sleep(0.2)
        await action.arm()
        await mission.start_mission()
        modes, disarmed = await _modes_until_disarmed(telemetry, timeout)
        pos = await telemetry.position()
        north, east, _ = geodetic_to_ned(pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m, *origin)
        out = dict(modes=modes, landed_at=(north, east), disarmed=disarmed)
        assert disarmed, out
        assert FlightMode.MISSION in modes and modes.index(FlightMode.MISSION) < modes.index(
            FlightMode.RETURN_TO_LAUNCH), out
        assert math.hypot(north, east) < tol, out                # landed at home
        assert modes[-1] == FlightMode.HOLD, out                 # PX4 leaves AUTO.RTL for HOLD on disarming
        return out


async def _system(mavsdk, sysid: int):
    """The MAVSDK system with this sysid, once discovered (15 s at most)."""
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        for s in await mavsdk.get_systems():
            if await s.get_system_id() == sysid:
                return s
        await asyncio.sleep(0.2)
    raise AssertionError("MAVSDK did not discover the vehicle")


async def _modes_until_disarmed(telemetry, timeout: float) -> tuple[list, bool]:
    """The flight modes MAVSDK reports, in order, until the vehicle disarms (or the timeout)."""
    modes: list = []
    armed_seen, disarmed = False, False
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not disarmed:
        mode = await telemetry.flight_mode()
        if not modes or modes[-1] != mode:
            modes.append(mode)
        armed = await telemetry.armed()
        armed_seen |= armed
        disarmed = armed_seen and not armed
        await asyncio.sleep(0.1)
    return modes, disarmed


def replace_frame(f: tuple, frame: int) -> tuple:
    return (frame, *f[1:])
