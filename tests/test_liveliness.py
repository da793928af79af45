"""The bridge's liveliness rules (bridge.mav2zenoh, docs/design.md §8) on a real zenoh session,
fed a vehicle's messages at their real rates: a vehicle is lost when nothing at all is heard from
it for 1 s of *vehicle* time, or when its autopilot's heartbeat is missing for 30 s of vehicle
time while another of its components still talks. Missing heartbeats alone never drop a vehicle
whose states arrive: a lossy radio at x1 eats three 1 Hz heartbeats in a row 0.8 % of the time."""

from __future__ import annotations

import re
import time
from collections.abc import Callable

import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav
from test_mav2zenoh import fake, heartbeat

from bridge import bridge_cli
from bridge.link.round_trip import RoundTrip
from bridge.mav2zenoh import ALIVE_TIMEOUT_S, HEARTBEAT_TIMEOUT_S, TelemetryBridge
from bridge.zenoh import keys, schemas
from vehicle_sitl.testing.zenoh_helpers import Collector

STATE_HZ = 50.0
WATCHDOG_S = 0.1        # the bridge checks at 10 Hz
SLACK_S = 0.4           # a late watchdog pass on a loaded machine, on top of its period


def _alive_events(clients, sysid: int) -> tuple[Collector, Collector, list]:
    """Collectors of vehicle `sysid`'s liveliness samples and of the bridge's events."""
    s = clients()
    alive, events = Collector(), Collector()
    subs = [s.liveliness().declare_subscriber(keys.uav_alive(sysid), alive, history=True),
            s.declare_subscriber(keys.EVENTS, events)]
    return alive, events, subs


def _put(alive: Collector, timeout: float = 3.0):
    return alive.wait(lambda it: it[2] == zenoh.SampleKind.PUT, timeout)


def _delete(alive: Collector, timeout: float):
    return alive.wait(lambda it: it[2] == zenoh.SampleKind.DELETE, timeout)


def _lost_event(events: Collector, sysid: int) -> schemas.Event:
    it = events.wait(lambda it: b"link_lost" in it[4], 3.0)
    assert it is not None, "no link_lost event"
    ev = schemas.decode(it[4], it[3])
    assert ev.sysid == sysid
    return ev


def _states(b: TelemetryBridge, sysid: int, seconds: float, t0_ms: int = 1000,
            each: Callable[[int], object] | None = None) -> float:
    """LOCAL_POSITION_NED (and ATTITUDE every 5th) at STATE_HZ of wall time for `seconds`, no
    heartbeat; each(k) after every message. Returns when the last was fed (monotonic)."""
    n = round(seconds * STATE_HZ)
    start = time.monotonic()
    for k in range(n):
        ms = t0_ms + round(1000 * k / STATE_HZ)
        b.on_message(sysid, fake(mav.MAVLink_local_position_ned_message(ms, 0, 0, -1.0, 0, 0, 0), sysid))
        if k % 5 == 0:
            b.on_message(sysid, fake(mav.MAVLink_attitude_message(ms, 0, 0, 0, 0, 0, 0), sysid))
        if each is not None:
            each(k)
        time.sleep(max(0.0, start + (k + 1) / STATE_HZ - time.monotonic()))
    return time.monotonic()


def test_states_without_heartbeats_keep_a_vehicle_and_a_second_of_silence_drops_it_at_x1(clients):
    alive, events, subs = _alive_events(clients, 11)
    b = TelemetryBridge(clients())
    try:
        b.on_message(11, fake(heartbeat(), 11))
        assert _put(alive) is not None
        last = _states(b, 11, 4.5)           # every heartbeat lost for 4.5 s: the old 3 s rule dropped it here
        assert _delete(alive, 0.0) is None and b.is_alive(11), alive.items
        gone = _delete(alive, ALIVE_TIMEOUT_S + 3.0)
        assert gone is not None, "no DELETE after the silence"
        assert ALIVE_TIMEOUT_S - 0.05 < gone[0] - last < ALIVE_TIMEOUT_S + WATCHDOG_S + SLACK_S, gone[0] - last
        assert "nothing heard for 1.0 s of vehicle time" in _lost_event(events, 11).message
    finally:
        b.close()
        for s in subs:
            s.undeclare()


def _answer(rt: RoundTrip, vehicle_s: float) -> None:
    """The vehicle's TIMESYNC answer to our next request, at once, its clock reading vehicle_s."""
    answer = rt.request(1)           # the vehicle echoes our ts1 with its own time in tc1
    answer.tc1 = int(vehicle_s * 1e9)
    rt.note(fake(answer, 1))


def test_silence_is_counted_on_the_vehicle_clock_timesync_measured(clients):
    """As `mlcs bridge` without --speed-factor: the link's TIMESYNC says the vehicle's clock runs
    4x faster, so a second of its time is a quarter of a wall second."""
    rate = 4.0
    alive, events, subs = _alive_events(clients, 12)
    health = Collector()
    subs.append(clients().declare_subscriber(keys.uav_health(12), health))
    b = TelemetryBridge(clients())
    rt = RoundTrip()
    b.attach(12, lambda _cb: None, rt)
    start = time.monotonic()
    try:
        b.on_message(12, fake(heartbeat(), 12))
        assert _put(alive) is not None
        last = _states(b, 12, 1.5, each=lambda k: k % 5 == 0 and _answer(rt, 100.0 + rate * (time.monotonic() - start)))
        skew = health.wait(lambda it: it[0] <= last and schemas.decode(it[4], it[3]).clock_skew is not None, 0.0)
        assert skew is not None and schemas.decode(skew[4], skew[3]).clock_skew == pytest.approx(rate, rel=0.02)
        gone = _delete(alive, 3.0)
        assert gone is not None, "no DELETE after the silence"
        assert ALIVE_TIMEOUT_S / rate - 0.05 < gone[0] - last < ALIVE_TIMEOUT_S / rate + WATCHDOG_S + SLACK_S, \
            gone[0] - last
        assert re.search(r"nothing heard for \d\.\d s of vehicle time", _lost_event(events, 12).message)
    finally:
        b.close()
        for s in subs:
            s.undeclare()


def test_an_autopilot_silent_while_its_companion_talks_is_lost_after_the_heartbeat_rule(clients):
    """As `mlcs fly --speed-factor 15` before TIMESYNC: the speed factor given converts. The
    companion computer (compid 191) keeps the link busy, so only the heartbeat rule can fire."""
    k = 15.0
    alive, events, subs = _alive_events(clients, 13)
    b = TelemetryBridge(clients(), speed_factor=k)
    companion = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID,
                                              0, 0, mav.MAV_STATE_ACTIVE, 3)
    try:
        b.on_message(13, fake(heartbeat(), 13))
        t_hb = time.monotonic()
        assert _put(alive) is not None
        period = 0.1 / k                      # the companion's 10 Hz of vehicle time
        wall = HEARTBEAT_TIMEOUT_S / k + 1.0
        for n in range(round(wall / period)):
            b.on_message(13, fake(companion, 13, compid=191))
            b.on_message(13, fake(mav.MAVLink_system_time_message(0, n), 13, compid=191))
            if _delete(alive, 0.0) is not None:
                break
            time.sleep(max(0.0, t_hb + (n + 1) * period - time.monotonic()))
        gone = _delete(alive, 0.0)
        assert gone is not None, "the companion kept a dead autopilot alive"
        assert HEARTBEAT_TIMEOUT_S / k - 0.05 < gone[0] - t_hb < HEARTBEAT_TIMEOUT_S / k + WATCHDOG_S + SLACK_S, \
            gone[0] - t_hb
        assert re.search(r"no heartbeat from its autopilot for 3\d\.\d s of vehicle time", _lost_event(events, 13).message)
    finally:
        b.close()
        for s in subs:
            s.undeclare()


def test_bad_liveliness_settings_are_refused(clients, capsys):
    for kw in ({"alive_timeout": 0.0}, {"heartbeat_timeout": -1.0}, {"speed_factor": 0.0}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            TelemetryBridge(clients(), **kw)
    for flag in ("--speed-factor", "--timeout"):          # mlcs bridge refuses them before connecting
        with pytest.raises(SystemExit) as exit_:
            bridge_cli.main(["udpin://127.0.0.1:1", flag, "0"])
        assert exit_.value.code == 2 and f"argument {flag}: must be > 0, got 0" in capsys.readouterr().err
