"""The ground station's view of its vehicles (ground_station.fleets.mavlink.view), fed over a real zenoh
session: the clock of a vehicle that fell behind is re-seeded, the link's delay is added to the
clock and to the prediction."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from bridge.zenoh import keys, publishing, schemas
from ground_station.fleets.mavlink.clock import FleetClock
from ground_station.fleets.mavlink.view import MAX_DELAY_S, MAX_EXTRAPOLATION_S, FleetView
from vehicle_sitl.testing.zenoh_helpers import open_router

K = 5.0                  # speed factor
PERIOD = 0.02            # vehicle s between states (50 Hz)
LATENCY_WALL = 0.002     # what loopback takes
W0 = 1.7e9


@pytest.fixture
def view():
    session, _ = open_router()
    fv = FleetView(session, [1], FleetClock(K))
    yield fv, publishing.Publishers(session)
    fv.close()
    session.close()


def _feed(fv: FleetView, pubs, n0: int, n: int, behind_s: float = 0.0) -> None:
    """States n0..n0+n-1 (vehicle time n·PERIOD, 1 m/s east), received LATENCY_WALL after they
    were due, plus behind_s of vehicle time the vehicle has fallen behind the wall clock."""
    for i in range(n0, n0 + n):
        t = i * PERIOD
        st = schemas.State(sysid=1, t=t, position=(t, 0.0, 1.0), velocity=(1.0, 0.0, 0.0), attitude=(0.0, 0.0, 0.0),
                      local_ned=(0.0, t, -1.0), received=W0 + (t + behind_s) / K + LATENCY_WALL)
        seen = fv.wait_update(-1, 0.0)
        pubs.put(keys.uav_state(1), st)
        fv.wait_update(seen, 2.0)
        assert fv.state(1).state.t == pytest.approx(t)


def test_a_vehicle_that_fell_behind_is_reseeded_within_ten_states(view):
    """A SITL vehicle 0.13 s behind at x5 (26 wall ms): its states are taken as arriving when they
    did after ten of them, not as 0.13 s older than they are (the 0.1 wall-s threshold never did)."""
    fv, pubs = view
    _feed(fv, pubs, 0, 50)
    assert fv.state(1).wall == pytest.approx(fv.state(1).state.received, abs=1e-4)
    _feed(fv, pubs, 50, 5, behind_s=0.13)
    late = fv.state(1)
    assert late.state.received - late.wall == pytest.approx(0.13 / K, abs=1e-3)   # looks old: not yet
    _feed(fv, pubs, 55, 10, behind_s=0.13)
    assert fv.state(1).wall == pytest.approx(fv.state(1).state.received, abs=1e-4)


def test_a_backlog_does_not_move_the_clock(view):
    """States parsed late all at once (a reader held up 40 wall ms) keep the arrival times they
    would have had: the offset only takes the least-delayed states."""
    fv, pubs = view
    _feed(fv, pubs, 0, 50)
    for i in range(50, 55):                                     # one backlog, received together
        t = i * PERIOD
        st = schemas.State(sysid=1, t=t, position=(t, 0.0, 1.0), velocity=(1.0, 0.0, 0.0), attitude=(0.0, 0.0, 0.0),
                      local_ned=(0.0, t, -1.0), received=W0 + 54 * PERIOD / K + 0.04)
        seen = fv.wait_update(-1, 0.0)
        pubs.put(keys.uav_state(1), st)
        fv.wait_update(seen, 2.0)
        assert fv.state(1).wall == pytest.approx(W0 + t / K + LATENCY_WALL, abs=1e-4)


def test_the_link_delay_is_added_to_the_clock_and_the_prediction(view):
    fv, pubs = view
    _feed(fv, pubs, 0, 20)
    s = fv.state(1)
    stale = fv.position_of(s)                                   # received long ago: extrapolation capped
    assert stale[0] == pytest.approx(s.state.position[0] + MAX_EXTRAPOLATION_S)
    fv.set_delay(1, 0.04)
    assert fv.sample_time(s) == pytest.approx(s.state.t + 0.04)
    assert fv.vehicle_time(1) == pytest.approx(s.state.t + 0.04 + MAX_EXTRAPOLATION_S)
    assert fv.position_of(s)[0] == pytest.approx(s.state.position[0] + 0.04 + MAX_EXTRAPOLATION_S)
    assert np.array_equal(fv.position_of(s, predict=False), np.array(s.state.position))
    fv.set_delay(1, 3.0)
    assert fv.delay(1) == MAX_DELAY_S                           # an absurd round trip is not flown on
    fv.set_delay(1, math.nan)
    assert fv.delay(1) == 0.0
    fv.set_delay(1, -1.0)
    assert fv.delay(1) == 0.0


def test_a_vehicle_whose_clock_goes_back_rebooted_and_is_never_flown_again(view):
    """PX4's time_boot_ms restarts at 0 with a reboot: a state a second or more older than the
    newest is a new boot, not the vehicle we were flying, even if it keeps talking."""
    fv, pubs = view
    _feed(fv, pubs, 500, 20)                                    # t = 10.0 .. 10.38 s
    assert "restarted" not in fv.why_lost(1)
    newest = fv.state(1).state.t
    for i in (10, 11, 12):                                      # the new boot: t = 0.2 .. 0.24 s
        st = schemas.State(sysid=1, t=i * PERIOD, position=(9.0, 9.0, 0.0), velocity=(0.0, 0.0, 0.0),
                      attitude=(0.0, 0.0, 0.0), local_ned=(0.0, 0.0, 0.0), received=W0 + 30.0)
        pubs.put(keys.uav_state(1), st)
    deadline = time.monotonic() + 2.0
    while "restarted" not in fv.why_lost(1) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert fv.lost() == [1] and "restarted" in fv.why_lost(1)
    assert fv.state(1).state.t == newest                        # its new states are never used


def test_waiting_for_the_reference_vehicle_is_not_woken_by_the_others():
    """The flight waits for the reference vehicle's next state: another vehicle's state is
    counted but does not wake it (nine vehicles' 450 states a second would, for nothing); the
    reference's own state does, at once."""
    session, _ = open_router()
    fv, pubs = FleetView(session, [1, 2]), publishing.Publishers(session)

    def publish(sysid: int) -> None:
        pubs.put(keys.uav_state(sysid), schemas.State(sysid=sysid, t=1.0, position=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0),
                                               attitude=(0.0, 0.0, 0.0), local_ned=(0.0, 0.0, -1.0),
                                               received=time.time()))

    def wait_while(publish_sysid: int, seen: int) -> tuple[int, float]:
        out: list[float] = []
        waiter = threading.Thread(target=lambda: out.extend((fv.wait_update(seen, 1.0, 1), time.monotonic())))
        waiter.start()
        time.sleep(0.1)
        t0 = time.monotonic()
        publish(publish_sysid)
        waiter.join(3.0)
        return int(out[0]), out[1] - t0

    try:
        seen = fv.wait_update(-1, 0.0)
        counter, woke_after = wait_while(2, seen)
        assert counter == seen + 1 and woke_after > 0.8           # counted, slept on to the timeout
        counter, woke_after = wait_while(1, counter)
        assert counter == seen + 2 and woke_after < 0.3
    finally:
        fv.close()
        session.close()
