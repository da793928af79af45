"""How a flight is aborted: the exceptions that end it early, and the safe state that follows.

Any fault of the flight sequence (a stop request, a lost vehicle the mission cannot ride out, a
vehicle out of offboard, a separation or planning failure, a fleet command refused) raises
`Abort`; `flight.sequence.Flight.run` catches it and brings every vehicle to the safe state:
everyone still heard holds, then lands and disarms, and a lost vehicle whose link comes back
within LINK_RETURN_WAIT_S is landed too (docs/design.md §10). Every wait is in vehicle time.
"""

from __future__ import annotations

from collections.abc import Callable

from ground_station.flight.assignment import AssignedFleet

LAND_TIMEOUT_S = 60.0        # vehicle time to land and disarm
SAFE_HOLD_S = 2.0            # safe state: vehicle time holding before landing
SAFE_POLL_S = 0.1            # safe state: vehicle time between checks that all have landed
LINK_RETURN_WAIT_S = 20.0    # safe state: vehicle time a lost vehicle is waited for, to land it too

EventSink = Callable[..., None]     # (kind, message, sysid=None): the flight's events


class Abort(Exception):
    """Ends the flight early; the message is the reason the run folder and the CLI show."""


class VehicleLost(Abort):
    """An Abort because vehicles stopped being heard; the mission's on_link_loss may ride it out."""

    def __init__(self, message: str, sysids: list[int]) -> None:
        super().__init__(message)
        self.sysids = sysids


def land_everyone(fleet: AssignedFleet, missing: set[int], event: EventSink) -> None:
    """Every vehicle still with us: hold, then land and disarm (bounded in vehicle time). The
    fleet commands every vehicle it can still reach, the lost ones too: a vehicle whose state
    stopped arriving (a zenoh router gone) may still hear its MAVLink link. `missing` (the
    vehicles lost and not heard again) loses each one that comes back and is landed."""
    alive = [s for s in fleet.sysids if s not in missing]
    lost = set(missing)
    for sysid, why in fleet.hold(fleet.sysids):
        event("command_failed", f"hold: {why}", sysid)
    fleet.wait(SAFE_HOLD_S)
    for sysid, why in fleet.land(fleet.sysids):
        event("command_failed", f"land: {why}", sysid)
    _wait_landed(fleet, alive, LAND_TIMEOUT_S)
    _land_returning(fleet, lost, missing, alive, event)


def _wait_landed(fleet: AssignedFleet, sysids: list[int], until_s: float, waited: float = 0.0) -> None:
    """Poll (bounded: until `until_s` of vehicle time counted from `waited`) for them to land."""
    while waited < until_s and not fleet.landed(sysids):
        fleet.wait(SAFE_POLL_S)
        waited += SAFE_POLL_S


def _land_returning(fleet: AssignedFleet, lost: set[int], missing: set[int], alive: list[int],
                    event: EventSink) -> None:
    """A lost vehicle holds on its own failsafe; if its link comes back (bounded wait) it is
    landed too, so an outage never leaves a vehicle hovering with nobody to bring it down."""
    waiting, waited = set(lost), 0.0
    while waiting and waited < LINK_RETURN_WAIT_S + LAND_TIMEOUT_S:
        heard = [s for s in sorted(waiting) if s not in fleet.lost()]
        if heard:
            for s in heard:
                event("link_restored", f"vehicle {s} heard again: landing it", s)
            for sysid, why in fleet.land(heard):
                event("command_failed", f"land: {why}", sysid)
            waiting -= set(heard)
            missing -= set(heard)
            alive.extend(heard)
        elif waited >= LINK_RETURN_WAIT_S:
            break
        fleet.wait(SAFE_POLL_S)
        waited += SAFE_POLL_S
    _wait_landed(fleet, alive, LINK_RETURN_WAIT_S + LAND_TIMEOUT_S, waited)
