"""What the flight sequence flies: a fleet of vehicles behind one small interface.

Two implementations: `ground_station.fleets.sim.fleet.SimFleet` (in-process physics, stepped to the time the
sequence asks for) and `ground_station.fleets.mavlink.fleet.MavlinkFleet` (MAVLink links, state from
zenoh, the vehicles' own clocks). The sequence (`ground_station.flight.sequence`) never knows which one
it flies, the way crazyswarm2's TimeHelper hides simulated from real time (docs/design.md §10).

Conventions: positions are fleet ENU (m), headings ENU yaw (rad, counter-clockwise from east),
vehicles are listed in formation order (robot 1 first), and every time is **flight time**:
seconds of vehicle time since the fleet's clock origin (in-process: the start of the
simulation; MAVLink: the reference vehicle's first state after connecting).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class Target:
    """One vehicle's setpoint: position (m), velocity (m/s), acceleration feed-forward (m/s²,
    None: not commanded) and the heading to hold (rad), all fleet ENU."""

    position: Vec3
    velocity: Vec3
    acceleration: Vec3 | None
    yaw: float


class FleetError(RuntimeError):
    """A fleet operation failed (a vehicle never connected, refused a command, ...); the message
    names the vehicle. The flight aborts with it and brings the others to a safe state."""


class Fleet(Protocol):
    """The vehicles of one flight. Blocking calls are bounded in time."""

    sysids: list[int]
    """MAVLink system ids, in formation order."""

    # ----- before take-off -------------------------------------------------------------------------
    def connect(self) -> list[tuple[int, str]]:
        """Reach every vehicle and its state; FleetError naming the one that cannot be reached.
        Returns (sysid, what was reached) per vehicle, for the event log."""

    def wait_healthy(self) -> None:
        """Until every vehicle passes its pre-arm checks; FleetError naming one that does not."""

    def arm(self) -> None: ...

    def headings(self) -> list[float]:
        """Each vehicle's heading now (the flight holds the headings it had when armed)."""

    def take_off(self, altitude_m: float) -> None:
        """Start climbing to `altitude_m` above each vehicle's ground (PX4: AUTO.TAKEOFF)."""

    def taken_off(self) -> bool:
        """Every vehicle holds at the take-off altitude."""

    def hold_positions(self) -> np.ndarray:
        """(n, 3) where each vehicle holds now (its hold setpoint, else its measured position)."""

    def start_offboard(self, first: Sequence[Target]) -> None:
        """Stream `first` and hand every vehicle to the flight's setpoints (PX4: OFFBOARD)."""

    # ----- the control loop -------------------------------------------------------------------------
    def now(self) -> float:
        """Flight time (vehicle seconds)."""

    def wait_until(self, t: float) -> bool:
        """Let flight time reach t (in-process: step the physics); False when it returned early
        (after a short wall-clock wait, or a vehicle went silent) and the caller should check
        for faults before waiting again."""

    def wait(self, seconds: float) -> None:
        """Let `seconds` of vehicle time pass without control ticks (the safe state)."""

    def observe(self) -> np.ndarray:
        """(n, 3) positions as the ground station sees them now (delayed, noisy, predicted)."""

    def velocities(self) -> np.ndarray:
        """(n, 3) velocities (m/s) of the states behind the last observe()."""

    def position_accuracy(self) -> np.ndarray | None:
        """(n,) σ (m, 3-D RMS) of each vehicle's own position estimate, None where not reported."""

    def truth(self) -> np.ndarray | None:
        """(n, 3) true positions where the fleet knows them (simulation), else None."""

    def state_received_at(self) -> float | None:
        """Wall time (time.time()) the newest state behind the last observe() was received,
        None where states are not received over a link (in-process)."""

    def uplink_delay_s(self) -> float:
        """The one-way delay the fleet estimates setpoints take to reach the vehicles (s)."""

    def send(self, targets: Sequence[Target]) -> None:
        """One setpoint per vehicle, now; FleetError if one cannot be sent (never a NaN)."""

    def setpoints_sent(self) -> dict[int, int]:
        """Setpoints put on the wire so far per vehicle (keep-alive re-sends included)."""

    # ----- faults -------------------------------------------------------------------------------------
    def airborne(self) -> bool:
        """True once any vehicle may be off the ground (then separation is checked)."""

    def lost(self) -> list[int]:
        """Vehicles the ground station no longer hears (no state, or their liveliness is gone)."""

    def why_lost(self, sysid: int) -> str:
        """Why lost() names this vehicle, for the operator (e.g. it went silent, it rebooted)."""

    def out_of_offboard(self) -> list[tuple[int, str]]:
        """(sysid, mode label) of vehicles not flying the flight's setpoints."""

    def retire(self, sysids: Sequence[int]) -> None:
        """These (lost) vehicles are out of the flight: never sent setpoints or put in offboard
        again, so the others fly on without them (mission on_loss); landing still tries them."""

    # ----- ending --------------------------------------------------------------------------------------
    def hold(self, sysids: Sequence[int]) -> list[tuple[int, str]]:
        """Hold position where they are (PX4: AUTO.LOITER), those of them the fleet can still
        reach (others are skipped); the refusals, as (sysid, reason)."""

    def land(self, sysids: Sequence[int]) -> list[tuple[int, str]]:
        """Land where they are and disarm (PX4: AUTO.LAND), those of them the fleet can still
        reach (others are skipped); the refusals, as (sysid, reason)."""

    def landed(self, sysids: Sequence[int]) -> bool:
        """Every one of these vehicles that can still be heard is disarmed."""

    def performance(self) -> dict[str, object]:
        """Fleet-specific performance figures for the report."""

    def close(self) -> None: ...
