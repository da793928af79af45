"""What each vehicle's link did during a flight, for report.json's `performance`: round trips,
delays, the vehicle clock's rate, command re-sends and messages lost."""

from __future__ import annotations

from collections.abc import Sequence

from bridge.link.vehicle_link import VehicleLink
from bridge.mav2zenoh import TelemetryBridge
from ground_station.fleets.mavlink.view import FleetView


def link_performance(links: Sequence[VehicleLink], sysids: Sequence[int], view: FleetView | None,
                     bridge: TelemetryBridge | None) -> dict[str, object]:
    """Each link's TIMESYNC round trip (wall ms, over its last WINDOW answers), the one-way
    delay the clock and the prediction used (ms of vehicle time), the least-delayed state's
    age on arrival (wall ms) and the vehicle clock's rate, both from TIMESYNC, the command
    re-sends and the fraction of the vehicle's messages lost on the way."""
    def ms(x: float | None) -> float | None:
        return None if x is None else round(1000.0 * x, 3)

    def loss(sysid: int) -> float | None:
        got, missed = bridge.link_loss(sysid)
        return round(missed / (got + missed), 4) if got + missed else None
    return {"round_trip_ms": {str(lk.sysid): {"median": ms(lk.round_trip.median_s()), "min": ms(lk.round_trip.min_s()),
                                              "answers": lk.round_trip.answered} for lk in links},
            "one_way_delay_ms": {str(s): ms(view.delay(s)) for s in sysids} if view else {},
            "state_latency_ms": {str(s): ms(bridge.state_latency_s(s)) for s in sysids} if bridge else {},
            "clock_rate": {str(lk.sysid): None if (c := lk.round_trip.clock()) is None else round(c.rate, 6)
                           for lk in links},
            "commands_retried": {str(lk.sysid): lk.stats.commands_retried for lk in links},
            "link_loss": {str(s): loss(s) for s in sysids} if bridge else {}}
