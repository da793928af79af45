"""The streams mlcs fly asks each vehicle for (ground_station.fleets.mavlink.fleet.SLOW_STREAMS_HZ),
against a real `mlcs sitl` vehicle: what the formation reads keeps coming at its rate, the
slowed streams come at theirs, and what nothing reads is stopped (each frame read costs the
ground station CPU)."""

from __future__ import annotations

import collections
import threading

import pytest

from ground_station.fleets.mavlink.fleet import SLOW_STREAMS_HZ, MavlinkFleet
from vehicle_sitl.testing.sitl_fleet import mav
from vehicle_sitl.testing.zenoh_helpers import open_router

WINDOW_S = 3.0             # of vehicle time: rates are the vehicle's, however slow the host
SETTLE_S = 0.5             # of vehicle time after connect: a stream stopped in flight, its last frame


@pytest.mark.timeout(60)
def test_the_fleet_stops_what_it_never_reads_and_slows_what_it_reads_rarely(fleet_factory, tmp_path):
    router, _ = open_router()
    sitl = fleet_factory(1)
    fleet = MavlinkFleet(router, [f"udpin://127.0.0.1:{sitl.api_remote_port(0)}"], tmp_path, 50.0, count=1)
    heard: collections.Counter = collections.Counter()
    clock = {"now_ms": None, "from_ms": None}             # vehicle time: the newest LOCAL_POSITION_NED's
    done = threading.Event()

    def count(m) -> None:
        """Each frame counted at the vehicle time of the newest position, within the window."""
        if m.get_msgId() == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            clock["now_ms"] = m.time_boot_ms
            if clock["from_ms"] is None:
                clock["from_ms"] = m.time_boot_ms + 1000 * SETTLE_S
        now, start = clock["now_ms"], clock["from_ms"]
        if now is None or now < start:
            return
        if now < start + 1000 * WINDOW_S:
            heard[m.get_msgId()] += 1
        else:
            done.set()
    try:
        fleet.connect()
        fleet.links[0].add_listener(count)
        assert done.wait(30.0), clock
        fleet.links[0].remove_listener(count)
    finally:
        fleet.close()
        router.close()
    rate = {msg_id: n / WINDOW_S for msg_id, n in heard.items()}
    assert rate.get(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0) > 40       # PX4's onboard 50 Hz, kept
    stopped = [msg_id for msg_id, hz in SLOW_STREAMS_HZ.items() if hz == 0]
    assert len(stopped) >= 6 and not [m for m in stopped if m in heard], heard
    for msg_id, hz in SLOW_STREAMS_HZ.items():
        if hz > 0:
            assert rate.get(msg_id, 0) == pytest.approx(hz, rel=0.35, abs=0.4), (msg_id, rate.get(msg_id))
