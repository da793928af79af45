"""Identity, telemetry streams and link services of the SITL vehicle on the MAVLink wire, as PX4
SITL behaves (docs/design.md §7): who sends, at which rates, in which frame and time; what it
answers on request (REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, PING, TIMESYNC). Real processes
(see sitl_wire).
"""

from __future__ import annotations

import math
import statistics
import time

import pytest

from bridge.mavlink.frames import geodetic_to_ned
from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import mav, streaming_client
from vehicle_sitl.testing.sitl_wire import (
    ACCEPTED,
    ARM,
    DENIED,
    NAN,
    ON_GROUND,
    TEMP_REJECTED,
    UNSUPPORTED,
    K,
    collect,
    is_armed,
    rate_hz,
)

pytestmark = pytest.mark.usefixtures("split_fleet_lines")


# ----- 1. identity and streams -----------------------------------------------------------------
@pytest.mark.timeout(90)
def test_identity_streams_and_simulation_time(fleet_factory):
    speed = 4
    fleet = fleet_factory(2, speed_factor=speed)
    clients = [streaming_client(fleet, i) for i in range(2)]
    try:
        for i, c in enumerate(clients):
            # everything on vehicle i's own API port comes from (sysid i+1, compid 1)
            sources = set()
            for _ in range(300):
                m = c.conn.recv_match(blocking=True, timeout=3)
                assert m is not None, f"vehicle {i + 1} sends nothing on its API port"
                if m.get_type() != "BAD_DATA":
                    sources.add((m.get_srcSystem(), m.get_srcComponent()))
            assert sources == {(i + 1, 1)}

            hb = c.wait("HEARTBEAT", timeout=5)
            assert hb is not None
            assert hb.type == mav.MAV_TYPE_QUADROTOR
            assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
            assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert not is_armed(hb)
            mode = Mode.from_custom_mode(hb.custom_mode)
            assert mode is not None and mode.custom_mode == hb.custom_mode
            assert hb.custom_mode == (mode.value[0] << 16) | (mode.value[1] << 24)

            # 50 Hz position and attitude on the API link, in simulation time
            got = collect(c, {"LOCAL_POSITION_NED", "ATTITUDE", "GLOBAL_POSITION_INT",
                              "ATTITUDE_QUATERNION"}, sim_s=1.2)
            for kind, msgs in got.items():
                assert len(msgs) >= 40, (kind, len(msgs))
                assert rate_hz(msgs) >= 49.0, (kind, rate_hz(msgs))
                deltas = [b.time_boot_ms - a.time_boot_ms for a, b in zip(msgs, msgs[1:])]
                assert statistics.median(deltas) <= 21, (kind, deltas)

            assert c.wait_healthy(10), "no SYS_STATUS with the PREARM_CHECK health bit"
            ss = c.fresh("SYS_STATUS")
            assert ss.onboard_control_sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK
            assert ss.onboard_control_sensors_health & mav.MAV_SYS_STATUS_SENSOR_GPS
            ess = c.wait("EXTENDED_SYS_STATE", timeout=5)
            assert ess is not None and ess.landed_state == ON_GROUND
            for kind in ("ALTITUDE", "BATTERY_STATUS", "HOME_POSITION"):
                assert c.wait(kind, timeout=5) is not None, kind
            home = c.last["HOME_POSITION"]
            gpi = c.fresh("GLOBAL_POSITION_INT")
            assert abs(home.latitude - gpi.lat) <= 1 and abs(home.longitude - gpi.lon) <= 1  # 1e-7 deg
            assert abs(home.altitude - gpi.alt) <= 10 and abs(gpi.relative_alt) <= 10      # mm

        # time fields are simulation time: they advance speed_factor x faster than the wall
        c = clients[0]
        first = c.fresh("LOCAL_POSITION_NED")
        w0 = time.monotonic()
        c.sleep(2.0)
        last = c.fresh("LOCAL_POSITION_NED")
        w1 = time.monotonic()
        ratio = (last.time_boot_ms - first.time_boot_ms) / 1000.0 / (w1 - w0)
        assert 0.8 * speed <= ratio <= 1.2 * speed, ratio
    finally:
        for c in clients:
            c.close()


def test_an_idle_vehicle_wakes_for_what_it_sends_not_every_physics_step(fleet_factory):
    """Disarmed at x1 its loop sleeps until the next stream message or commander update is due
    (50 a second), not every 5 ms physics step (200): what keeps an idle vehicle under 3 % of a
    core (docs/design.md §6). Its 50 Hz streams still leave at their simulation times (above)."""
    fleet = fleet_factory(1, extra=["--no-truth"])
    c = streaming_client(fleet, 0)
    try:
        got = collect(c, {"LOCAL_POSITION_NED"}, sim_s=1.0)
        assert rate_hz(got["LOCAL_POSITION_NED"]) >= 49.0
        status = f"/proc/{fleet.proc.pid}/task/{fleet.proc.pid}/status"      # the loop's own thread

        def sleeps() -> int:
            with open(status) as f:
                return next(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches"))

        s0, w0 = sleeps(), time.monotonic()
        time.sleep(3.0)
        per_s = (sleeps() - s0) / (time.monotonic() - w0)
        assert 40.0 <= per_s < 120.0, per_s
    finally:
        c.close()


# ----- 2. local frame per vehicle ------------------------------------------------------------
def _frames(fleet) -> tuple[list, list, list]:
    local, glob, home = [], [], []
    for i in range(2):
        c = streaming_client(fleet, i)
        try:
            local.append(c.fresh("LOCAL_POSITION_NED", 5))
            glob.append(c.fresh("GLOBAL_POSITION_INT", 5))
            home.append(c.wait("HOME_POSITION", timeout=10))
        finally:
            c.close()
    return local, glob, home


@pytest.mark.timeout(90)
@pytest.mark.parametrize("extra,east,north", [([], 3.0, 0.0), (["--positions", "0,0;5,-2"], 5.0, -2.0)],
                         ids=["default-spacing", "positions"])
def test_local_position_is_relative_to_each_vehicle(fleet_factory, extra, east, north):
    fleet = fleet_factory(2, speed_factor=K, extra=extra)
    local, glob, home = _frames(fleet)
    for lp in local:
        assert lp is not None
        assert abs(lp.x) < 0.01 and abs(lp.y) < 0.01 and abs(lp.z) < 0.01
    for a, b in (glob, home):
        assert a is not None and b is not None
    g = [(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3) for m in glob]
    h = [(m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3) for m in home]
    for pts in (g, h):
        n, e, d = geodetic_to_ned(*pts[1], *pts[0])
        assert abs(n - north) < 0.05 and abs(e - east) < 0.05 and abs(d) < 0.05, (n, e, d)


@pytest.mark.timeout(90)
def test_info_commands_ping_and_timesync(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    c = streaming_client(fleet)
    gcs = fleet.client(0, gcs=True)
    try:
        assert c.wait("HEARTBEAT", timeout=5) is not None

        # ACKs come from (sysid, 1) addressed to the sender
        c.drain()
        c.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                                mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        ack = c.wait("COMMAND_ACK", lambda a: a.command == mav.MAV_CMD_REQUEST_MESSAGE, 3)
        assert ack is not None and ack.result == ACCEPTED
        assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
        assert (ack.target_system, ack.target_component) == (245, 190)
        av = c.wait("AUTOPILOT_VERSION", timeout=3)
        assert av is not None
        assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE

        # HOME_POSITION on request, also when its stream is off on this link
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HOME_POSITION, -1) == ACCEPTED
        assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == ACCEPTED
        assert c.wait("HOME_POSITION", timeout=2) is not None
        assert c.wait("HOME_POSITION", timeout=1.5) is None          # 7 s sim: the stream is off
        assert c.command(mav.MAV_CMD_GET_HOME_POSITION) == ACCEPTED
        home = c.wait("HOME_POSITION", timeout=2)
        assert home is not None
        assert abs(home.latitude * 1e-7 - 47.397742) < 1e-6 and abs(home.longitude * 1e-7 - 8.545594) < 1e-6

        # SET_MESSAGE_INTERVAL: 5 Hz on this link only, -1 stops, 0 restores the default
        lpn = mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 200000) == ACCEPTED
        msgs = collect(c, {"LOCAL_POSITION_NED"}, sim_s=3.0)["LOCAL_POSITION_NED"]
        assert len(msgs) >= 10
        assert 4.5 <= rate_hz(msgs) <= 5.5, rate_hz(msgs)
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1) == ACCEPTED
        assert c.wait("LOCAL_POSITION_NED", timeout=1.5) is None
        gcs_lpn = [m for m in (gcs.fresh("LOCAL_POSITION_NED", 2), gcs.wait("LOCAL_POSITION_NED", timeout=2))]
        assert all(m is not None for m in gcs_lpn), "GCS link lost its stream: intervals are per link"
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0) == ACCEPTED
        msgs = collect(c, {"ATTITUDE", "LOCAL_POSITION_NED"}, sim_s=1.0)["LOCAL_POSITION_NED"]
        assert len(msgs) >= 40 and rate_hz(msgs) >= 49.0
        assert c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 60000, 1000) == DENIED   # no such message

        # unknown command; a command for another vehicle gets no ACK at all
        assert c.command(31000) == UNSUPPORTED
        assert c.command(mav.MAV_CMD_GET_HOME_POSITION, target=7, timeout=1.5) is None
        assert c.command(mav.MAV_CMD_GET_HOME_POSITION, target=1) == ACCEPTED
        # non-finite parameters are answered, never crash the handler
        assert c.command(ARM, 1, NAN) in (ACCEPTED, TEMP_REJECTED)
        assert c.command(ARM, 0, math.inf) == ACCEPTED
        assert c.command(ARM, NAN) == DENIED
        assert c.command(mav.MAV_CMD_DO_SET_MODE, 1, NAN, 0) == DENIED
        assert c.command(mav.MAV_CMD_REQUEST_MESSAGE, math.inf) == DENIED

        # PING: echoed back to the sender
        c.drain()
        c.mav.ping_send(123456789, 42, 0, 0)
        pong = c.wait("PING", lambda p: p.seq == 42, 3)
        assert pong is not None
        assert pong.time_usec == 123456789 and (pong.target_system, pong.target_component) == (245, 190)

        # TIMESYNC: tc1 is the vehicle's simulation time in ns, ts1 echoed
        c.drain()
        ts1 = 987654321012
        c.mav.timesync_send(0, ts1)
        reply = c.wait("TIMESYNC", lambda t: t.ts1 == ts1 and t.tc1 != 0, 3)
        assert reply is not None, "TIMESYNC not answered"
        now_ms = c.fresh("ATTITUDE").time_boot_ms
        assert 0 <= now_ms - reply.tc1 / 1e6 < 1000, (now_ms, reply.tc1)
    finally:
        c.close()
        gcs.close()
    fleet.stop()
    assert "handler errors 0" in "".join(fleet.lines), "".join(fleet.lines)
