"""The MAVLink->zenoh bridge (bridge.mav2zenoh): synthetic PX4 messages, then real SITL vehicles
and `mlcs bridge` processes publishing to real zenoh routers on free loopback ports."""

from __future__ import annotations

import math
import os
import signal
import time

import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav

from bridge.link.vehicle_link import VehicleLink
from bridge.mav2zenoh import TelemetryBridge
from bridge.mavlink.frames import FleetFrame, ned_to_geodetic
from bridge.zenoh import keys, schemas, sessions
from vehicle_sitl.testing.zenoh_helpers import HOME, POSITIONS, Collector, open_router, py, stop_proc


def fake(msg, sysid: int = 1, compid: int = 1):
    """A pymavlink message as if received from (sysid, compid)."""
    msg._header = mav.MAVLink_header(msg.id, srcSystem=sysid, srcComponent=compid)
    msg._timestamp = time.time()
    return msg


def heartbeat(custom_mode: int = (4 << 16) | (3 << 24), armed: bool = False):
    base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mav.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, custom_mode,
                                         mav.MAV_STATE_STANDBY, 3)


# ----- synthetic messages ---------------------------------------------------------------------
def test_bridge_state_health_and_liveliness(clients):
    """Fed synthetic PX4 messages: no State before home; fleet-frame State; token DELETE after 1 s of
    silence and PUT again when the heartbeat returns."""
    bridge_s, sub_s = clients(), clients()
    alive, data = Collector(), Collector()
    subs = [sub_s.liveliness().declare_subscriber(keys.UAV_ALIVE_ALL, alive, history=True),
            sub_s.declare_subscriber("mlcs/**", data)]
    time.sleep(0.2)
    asked: list[int] = []
    fleet = FleetFrame(*HOME)
    b = TelemetryBridge(bridge_s, fleet=fleet, request_home=asked.append)
    try:
        b.on_message(7, fake(heartbeat(), 7))
        assert alive.wait(lambda it: it[1] == "mlcs/uav/7/alive" and it[2] == zenoh.SampleKind.PUT, 3.0)
        assert b.needs_home(7)
        b.on_message(7, fake(mav.MAVLink_attitude_message(1000, 0.0, 0.1, 0.0, 0, 0, 0), 7))
        b.on_message(7, fake(mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.5, 0, 0), 7))
        assert b.states_published == 0
        deadline = time.monotonic() + 2.0
        while not asked and time.monotonic() < deadline:
            time.sleep(0.02)
        assert asked and asked[0] == 7
        lat, lon, alt = ned_to_geodetic(25.0, 3.0, 0.0, *HOME)
        b.on_message(7, fake(mav.MAVLink_home_position_message(
            int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0), 7))
        assert not b.needs_home(7)
        # another component's heartbeat or a GCS's does not count; messages from another sysid are dropped
        b.on_message(7, fake(mav.MAVLink_local_position_ned_message(1020, 1.0, 2.0, -3.0, 0.5, 0, 0), 7))
        b.on_message(7, fake(mav.MAVLink_local_position_ned_message(1040, 9.0, 9.0, -9.0, 0, 0, 0), 8))
        it = data.wait(lambda it: it[1] == "mlcs/uav/7/state", 3.0)
        assert it is not None
        st = schemas.decode(it[4], it[3])
        assert st.sysid == 7 and st.t == pytest.approx(1.02)
        assert st.position == pytest.approx((3.0 + 2.0, 25.0 + 1.0, 3.0), abs=0.02)
        assert st.velocity == pytest.approx((0.0, 0.5, 0.0))
        assert st.attitude == pytest.approx((0.0, -0.1, math.pi / 2))
        assert st.local_ned == (1.0, 2.0, -3.0)
        assert data.wait(lambda it: it[1] == "mlcs/uav/7/health", 3.0) is not None
        h = data.decoded("health")[-1]
        assert h.mode == "AUTO.LOITER" and not h.armed and h.origin_enu == pytest.approx((3.0, 25.0, 0.0), abs=0.02)
        # mode change -> Health at once
        t_change = time.monotonic()
        b.on_message(7, fake(heartbeat(6 << 16, armed=True), 7))
        it = data.wait(lambda it: it[1] == "mlcs/uav/7/health" and b'"OFFBOARD"' in it[4], 2.0)
        assert it is not None and it[0] - t_change < 0.3
        # silence: DELETE after ~1.0 s
        t_last = time.monotonic()
        gone = alive.wait(lambda it: it[2] == zenoh.SampleKind.DELETE, 3.0)
        assert gone is not None and 0.9 < gone[0] - t_last < 1.5
        assert not b.is_alive(7)
        assert data.wait(lambda it: it[1] == keys.EVENTS and b"link_lost" in it[4], 2.0) is not None
        # heartbeat back: PUT again
        b.on_message(7, fake(heartbeat(), 7))
        assert alive.wait(lambda it: it[0] > gone[0] and it[2] == zenoh.SampleKind.PUT, 3.0) is not None
        assert data.wait(lambda it: it[1] == keys.EVENTS and b"link_restored" in it[4], 2.0) is not None
    finally:
        b.close()
    # closing the bridge drops its tokens: a second DELETE
    deletes = lambda: sum(it[2] == zenoh.SampleKind.DELETE for it in list(alive.items))  # noqa: E731
    deadline = time.monotonic() + 3.0
    while deletes() < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    assert deletes() == 2, [(t - gone[0], k, kind) for t, k, kind, *_ in alive.items]
    for s in subs:
        s.undeclare()


def _home_msg(east: float, north: float):
    lat, lon, alt = ned_to_geodetic(north, east, 0.0, *HOME)
    return mav.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                             0, 0, 0, [1, 0, 0, 0], 0, 0, 0, 0)


@pytest.mark.parametrize("how", ["origin_sysid", "defer"])
def test_bridge_fleet_origin_is_the_named_vehicle(clients, how):
    """Vehicle 2's home arriving first must not become the origin when vehicle 1 is named."""
    kw = {"origin_sysid": 1} if how == "origin_sysid" else {"defer_origin": True}
    b = TelemetryBridge(clients(), **kw)
    try:
        for sysid, (e, n) in ((2, (3.0, 0.0)), (1, (0.0, 0.0))):
            b.on_message(sysid, fake(heartbeat(), sysid))
            b.on_message(sysid, fake(mav.MAVLink_attitude_message(10, 0, 0, 0, 0, 0, 0), sysid))
            b.on_message(sysid, fake(_home_msg(e, n), sysid))
            if sysid == 2:
                assert b.fleet is None and b.origin_offset(2) is None
                b.on_message(2, fake(mav.MAVLink_local_position_ned_message(10, 0, 0, 0, 0, 0, 0), 2))
                assert b.latest_state(2) is None
        if how == "defer":
            assert b.fleet is None
            b.set_origin_sysid(1)
        assert b.origin_offset(1) == pytest.approx((0.0, 0.0, 0.0), abs=0.02)
        assert b.origin_offset(2) == pytest.approx((3.0, 0.0, 0.0), abs=0.02)
        b.on_message(2, fake(mav.MAVLink_local_position_ned_message(20, 1.0, 0, 0, 0, 0, 0), 2))
        assert b.latest_state(2).position == pytest.approx((3.0, 1.0, 0.0), abs=0.02)
    finally:
        b.close()


# ----- real SITL vehicles -----------------------------------------------------------------------
def test_sitl_states_in_one_fleet_frame(flight):
    fleet, ep = flight
    s = zenoh.open(sessions.client_config(ep))
    data, alive = Collector(), Collector()
    subs = [s.declare_subscriber("mlcs/uav/**", data),
            s.liveliness().declare_subscriber(keys.UAV_ALIVE_ALL, alive, history=True)]
    for sysid in (1, 2, 3):
        assert data.wait(lambda it, k=keys.uav_state(sysid): it[1] == k, 15.0) is not None, f"no state from {sysid}"
        assert alive.wait(lambda it, k=keys.uav_alive(sysid): it[1] == k and it[2] == zenoh.SampleKind.PUT, 5.0)
    assert data.wait(lambda it: it[1] == keys.uav_health(3), 5.0) is not None
    states = data.decoded("state")
    for sysid, (e, n) in zip((1, 2, 3), POSITIONS):
        last = [st for st in states if st.sysid == sysid][-1]
        assert last.position == pytest.approx((e, n, 0.0), abs=0.05), (sysid, last)
        assert abs(last.local_ned[0]) < 0.05 and abs(last.local_ned[1]) < 0.05
        assert 0.0 <= time.time() - last.received < 5.0 and last.t > 0
    # the rate needs a 0.25 s window: wait for a Health that has one
    it = data.wait(lambda it: it[1] == keys.uav_health(3) and schemas.decode(it[4], it[3]).rx_rate_hz > 10, 3.0)
    assert it is not None, data.decoded("health")
    health = schemas.decode(it[4], it[3])
    assert health.link_age < 1.5 and health.landed_state == "ON_GROUND" and health.mode == "AUTO.LOITER"
    assert health.origin_enu == pytest.approx((0.0, 25.0, 0.0), abs=0.05) and health.prearm_ok
    for sub in subs:
        sub.undeclare()
    s.close()


def test_liveliness_delete_when_vehicle_killed(fleet_factory):
    fleet = fleet_factory(1)
    router_session, ep = open_router()      # its own router: no other test's uav/1 token
    bridge_s, sub_s = zenoh.open(sessions.client_config(ep)), zenoh.open(sessions.client_config(ep))
    alive = Collector()
    sub = sub_s.liveliness().declare_subscriber(keys.UAV_ALIVE_ALL, alive, history=True)
    link = VehicleLink(f"udpin://127.0.0.1:{fleet.api_remote_port(0)}")
    bridge = TelemetryBridge(bridge_s, request_home=lambda sysid: link.request_message(242, timeout=0.5))
    link.add_listener(bridge.listener(None))
    link.open(timeout=10.0)
    conn = [link]
    try:
        assert alive.wait(lambda it: it[1] == "mlcs/uav/1/alive" and it[2] == zenoh.SampleKind.PUT, 10.0)
        deadline = time.monotonic() + 5.0
        while bridge.latest_state(1) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not bridge.needs_home(1)       # HOME_POSITION came (requested or streamed)
        assert bridge.latest_state(1) is not None
        assert bridge.latest_state(1).position == pytest.approx((0.0, 0.0, 0.0), abs=0.05)
        time.sleep(0.3)
        t_kill = time.monotonic()
        os.killpg(fleet.proc.pid, signal.SIGKILL)
        gone = alive.wait(lambda it: it[2] == zenoh.SampleKind.DELETE, 3.0)
        v = bridge._vehicles[1]
        assert gone is not None, ("no liveliness DELETE", time.monotonic() - v.last_rx, v.alive, v.token,
                                  bridge._watchdog.is_alive(), bridge.sysids, alive.items, fleet.proc.poll())
        assert gone[0] - t_kill < 1.5
        assert gone[1] == "mlcs/uav/1/alive"
    finally:
        conn[0].close()
        bridge.close()
        sub.undeclare()
        for s in (bridge_s, sub_s, router_session):
            s.close()


def test_liveliness_delete_when_bridge_killed(fleet_factory):
    """A bridge crash shows as a liveliness DELETE too (its session's tokens vanish with it)."""
    fleet = fleet_factory(1)
    router_session, ep = open_router()
    sub_s = zenoh.open(sessions.client_config(ep))
    alive = Collector()
    sub = sub_s.liveliness().declare_subscriber(keys.UAV_ALIVE_ALL, alive, history=True)
    url = f"udpin://127.0.0.1:{fleet.api_remote_port(0)}"
    bridge = py(f"import sys; from bridge.bridge_cli import main; sys.exit(main([{url!r}, '--connect', {ep!r}]))")
    try:
        assert alive.wait(lambda it: it[1] == "mlcs/uav/1/alive" and it[2] == zenoh.SampleKind.PUT, 15.0), \
            bridge.stderr.read() if bridge.poll() is not None else "no token"
        t_kill = time.monotonic()
        os.killpg(bridge.pid, signal.SIGKILL)
        gone = alive.wait(lambda it: it[2] == zenoh.SampleKind.DELETE, 3.0)
        assert gone is not None and gone[0] - t_kill < 1.5
    finally:
        stop_proc(bridge)
        sub.undeclare()
        sub_s.close()
        router_session.close()
