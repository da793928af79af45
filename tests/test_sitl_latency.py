"""`mlcs sitl --latency/--jitter`: every MAVLink message is delayed both ways, in vehicle time,
as `mlcs sim --latency` delays its radio; the link's TIMESYNC round trip (bridge.link.round_trip)
measures it."""

from __future__ import annotations

import time

import numpy as np
from pymavlink.dialects.v20 import common as mav

from bridge.link.round_trip import RoundTrip
from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink.dialect import mavlink
from vehicle_sitl.testing.sitl_fleet import MavClient


def _round_trips(client: MavClient, n: int) -> np.ndarray:
    """Wall seconds from COMMAND_LONG to its COMMAND_ACK (REQUEST_MESSAGE of HOME_POSITION)."""
    out = []
    for _ in range(n):
        while client.conn.recv_match(blocking=False) is not None:
            pass                               # a backlog would overflow the socket and drop the ACK
        t0 = time.monotonic()
        assert client.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == 0
        out.append(time.monotonic() - t0)
    return np.array(out)


def test_latency_delays_commands_and_telemetry_both_ways(fleet_factory):
    slow = fleet_factory(1, extra=["--latency", "60", "--jitter", "10"])
    fast = fleet_factory(1)
    cs, cf = MavClient(slow.api_remote_port(0), sysid=1), MavClient(fast.api_remote_port(0), sysid=1)
    try:
        assert cs.wait("HEARTBEAT", timeout=5) and cf.wait("HEARTBEAT", timeout=5)
        slow_rtt, fast_rtt = _round_trips(cs, 12), _round_trips(cf, 12)
        assert 0.11 < np.median(slow_rtt) < 0.16, slow_rtt            # 2 x 60 ms, in and out (+ the loop)
        # The spread is the configured jitter's: each way uniform in 60 ± 10 ms, rounded to the
        # 5 ms physics step, plus up to a step of waiting for it: σ = 8.9 ms for a round trip, and
        # the σ of 12 round trips is within 3.1-14.9 ms but for 1 in 10^4 (that model, sampled).
        # Measured: 7.3-11.4 ms, 8.2-11.4 with a CPU hog; with --jitter 0, 0.4-0.7 ms.
        assert 0.0031 < np.std(slow_rtt, ddof=1) < 0.0149, slow_rtt
        assert np.median(fast_rtt) < 0.03, fast_rtt
        # The link's own TIMESYNC round trip (what mlcs fly predicts and leads by) sees the same.
        links = [VehicleLink(f"udpin://127.0.0.1:{f.gcs_remote_port}") for f in (slow, fast)]
        for link in links:
            link.open(timeout=5.0)
        deadline = time.monotonic() + 20.0                              # TIMESYNC requests go at 4 Hz
        while min(lk.round_trip.answered for lk in links) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        slow_link, fast_link = (lk.round_trip for lk in links)
        for link in links:
            link.close()
        assert slow_link.answered >= 10 and fast_link.answered >= 10
        assert 0.11 < slow_link.median_s() < 0.16, slow_link.median_s()
        assert 0.095 < slow_link.min_s() < slow_link.median_s()        # 2 x (60 - 10) ms at the least
        assert fast_link.median_s() < 0.03, fast_link.median_s()
    finally:
        cs.close()
        cf.close()


def test_round_trip_counts_only_answers_to_its_own_requests():
    """The vehicle's own TIMESYNC requests (tc1 = 0), an echo of a time we never sent and a
    repeated answer are not round trips."""
    rt = RoundTrip()
    req = rt.request(1)
    assert req.tc1 == 0 and rt.samples() == 0
    rt.note(mavlink.MAVLink_timesync_message(0, req.ts1))               # a request, not an answer
    rt.note(mavlink.MAVLink_timesync_message(123, req.ts1 + 1))          # forged: never sent
    assert rt.samples() == 0 and rt.median_s() is None
    rt.note(mavlink.MAVLink_timesync_message(123, req.ts1))
    rt.note(mavlink.MAVLink_timesync_message(123, req.ts1))              # replayed
    assert rt.samples() == 1 and rt.answered == 1 and 0.0 <= rt.min_s() == rt.median_s() < 1.0


def _answer(request, rate: float, start: float, extra_down_s: float = 0.0):
    """A vehicle's TIMESYNC answer: its clock (rate x ours + start) read at the round trip's middle,
    then `extra_down_s` more on the way back."""
    time.sleep(extra_down_s)
    mid = (request.ts1 + time.monotonic_ns()) / 2e9 - extra_down_s / 2.0
    return mavlink.MAVLink_timesync_message(int((rate * mid + start) * 1e9), request.ts1)


def test_the_vehicles_clock_is_fitted_from_its_least_delayed_timesync_answers():
    rt = RoundTrip()
    assert rt.clock() is None
    for i in range(12):
        rt.note(_answer(rt.request(1), 5.0, 100.0, extra_down_s=0.03 if i % 4 == 3 else 0.0))   # some late
        time.sleep(0.06)
    clock = rt.clock()
    assert clock is not None and abs(clock.rate - 5.0) < 1e-3, clock
    now = time.monotonic()
    assert abs(clock.vehicle_time(now) - (5.0 * now + 100.0)) < 5e-3          # the late ones are left out
    assert abs(clock.our_time(clock.vehicle_time(now)) - now) < 1e-9
    rt.note(_answer(rt.request(1), 5.0, -1e4))                                 # a reboot: the fit starts again
    assert rt.clock() is None
