"""Link quality on mlcs/uav/<id>/health (issue 9): loss from the gaps in MAVLink sequence numbers,
round trip from the link's TIMESYNC — synthetic sequences, then real `mlcs sitl --link-*`
vehicles, a real VehicleLink and a real zenoh router."""

from __future__ import annotations

import itertools
import json
import random
import time

import pytest
import zenoh
from pymavlink.dialects.v20 import common as mav

from bridge.link.vehicle_link import VehicleLink
from bridge.mav2zenoh import TelemetryBridge
from bridge.mavlink.sequence_loss import SequenceLoss
from bridge.zenoh import keys, schemas, sessions
from vehicle_sitl.testing.zenoh_helpers import Collector, open_router


def _numbered(seq: int, sysid: int = 1, compid: int = 1):
    m = mav.MAVLink_attitude_message(1000, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    m._header = mav.MAVLink_header(m.id, seq=seq, srcSystem=sysid, srcComponent=compid)
    m._timestamp = time.time()
    return m


def test_sequence_gaps_count_as_losses_across_the_wrap_and_late_ones_do_not(clients):
    b = TelemetryBridge(clients())
    try:
        seqs = [250, 251, 252, 254, 255, 0, 3, 2, 4, 5, 5, 250]   # lost: 253 and 1; 2 came late, 5 twice,
        for s in seqs:                                             # 250 is the old one again
            b.on_message(1, _numbered(s))
        b.on_message(1, _numbered(17, compid=2))                # another component keeps its own count
        b.on_message(1, _numbered(18, compid=2))
        assert b.link_loss(1) == (len(seqs) + 2, 2)
        assert b.link_loss(9) == (0, 0)
    finally:
        b.close()


def test_a_jittered_stream_shows_its_loss_not_its_reordering():
    """20 % lost and each message delayed 100 ± 20 ms, 13.7 ms apart (73 a second, mlcs fly's API
    link): arrival order is not sending order, and the loss counted is the loss."""
    rng = random.Random(4)
    arrived = [k for _, k in sorted((k * 0.0137 + 0.1 + rng.uniform(-0.02, 0.02), k)
                                    for k in range(20000) if rng.random() >= 0.2)]
    counter = SequenceLoss()
    for k in arrived:
        counter.note(1, k & 0xFF)
    newest = itertools.accumulate(arrived, max)
    assert sum(k < top for k, top in zip(arrived[1:], newest)) > 0.1 * len(arrived)   # one in five overtaken...
    assert counter.received == len(arrived)
    assert counter.missed / (counter.received + counter.missed) == pytest.approx(0.2, abs=0.01)   # ...loss exact


def _health_of(fleet, seconds: float) -> tuple[schemas.Health, tuple[int, int]]:
    """The last Health a bridge on a VehicleLink to the fleet's vehicle published after `seconds`."""
    router, ep = open_router()
    session = zenoh.open(sessions.client_config(ep))
    seen = Collector()
    sub = session.declare_subscriber(keys.UAV_HEALTH_ALL, seen)
    link = VehicleLink(f"udpin://127.0.0.1:{fleet.api_remote_port(0)}")
    bridge = TelemetryBridge(session)
    try:
        link.open(timeout=10.0)
        bridge.attach(link.sysid, link.add_listener, link.round_trip)
        time.sleep(seconds)
        deadline = time.monotonic() + 5.0
        # through 30 % loss the bridge may wait for a second heartbeat, and on a loaded machine the
        # clock fit for another second of clean TIMESYNC answers: the newest Health once it has them
        while time.monotonic() < deadline:
            health = [h for h in seen.decoded("health") if isinstance(h, schemas.Health)]
            if health and health[-1].latency_ms is not None:
                break
            time.sleep(0.1)
        assert health, "no Health published"
        return health[-1], bridge.link_loss(1)
    finally:
        link.close()
        bridge.close()
        sub.undeclare()
        session.close()
        router.close()


def test_health_reports_the_loss_and_round_trip_of_a_bad_link(fleet_factory):
    """Loss, round trip, and the vehicle's clock from TIMESYNC: its rate (the speed factor) and
    how old its states are on arrival, on that clock (the vehicle delays each way by 40 ms)."""
    lossy = fleet_factory(1, extra=["--link-loss", "0.3", "--link-delay", "40", "--seed", "2"])
    h, (got, missed) = _health_of(lossy, 3.0)
    assert 0.2 < h.loss < 0.4, h
    assert 0.25 < missed / (got + missed) < 0.35
    assert 70.0 < h.rtt_ms < 130.0, h                          # 2 x 40 ms, each way
    assert abs(h.clock_skew - 1.0) < 0.01 and 35.0 < h.latency_ms < 65.0, h
    clean = fleet_factory(1, speed_factor=5.0)
    h, (got, missed) = _health_of(clean, 2.0)
    assert h.loss == 0.0 and missed == 0 and got > 100
    assert h.rtt_ms < 30.0
    # on loopback a state is a fraction of a ms old; the clock's reading is as good as the two
    # ways are alike (a request waits for the vehicle's next step, its answer does not)
    assert abs(h.clock_skew - 5.0) < 0.05 and -2.0 < h.latency_ms < 5.0, h


def test_health_without_link_quality_still_decodes():
    """A Health from an older publisher has no loss or rtt_ms: it decodes, with them None."""
    h = schemas.Health(sysid=1, t=0.0, mode="AUTO.LOITER", armed=False, landed_state="ON_GROUND",
                  battery_remaining=1.0, link_age=0.1, rx_rate_hz=50.0, loss=0.25, rtt_ms=12.0)
    payload, enc = schemas.encode(h)
    assert (schemas.decode(payload, enc).loss, schemas.decode(payload, enc).rtt_ms) == (0.25, 12.0)
    old = {k: v for k, v in json.loads(payload).items() if k not in ("loss", "rtt_ms")}
    back = schemas.decode(json.dumps(old).encode(), enc)
    assert back.loss is None and back.rtt_ms is None and back.rx_rate_hz == 50.0
