"""The flight on zenoh: events, setpoints sent and the formation's state and errors, live.

A flight observer, so any zenoh subscriber (`mlcs monitor`, a notebook, another team's tool)
sees what the flight does as it does it (keys and schemas: bridge.zenoh, docs/design.md §8).
Publishing never stops a flight: a closed session or a full queue drops the sample.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np

from bridge.zenoh import keys, publishing, schemas
from bridge.zenoh.resolution import METRES, RADIANS, rounded
from ground_station.flight.fleet import Target
from ground_station.flight.observer import FlightEvent, FlightObserver, MissionTick


class FlightPublisher(FlightObserver):
    """Publishes a flight on a zenoh session (mlcs/events, mlcs/uav/<id>/setpoint,
    mlcs/formation/state, mlcs/formation/error)."""

    def __init__(self, session, tap: publishing.Tap | None = None) -> None:
        self.pubs = publishing.Publishers(session, tap)
        self.errors = 0

    def _put(self, key: str, msg) -> None:
        try:
            self.pubs.put(key, msg)
        except Exception as e:  # noqa: BLE001 - telemetry must never stop a landing
            self.errors += 1
            if self.errors == 1:
                print(f"mlcs: cannot publish {key} on zenoh: {e!r}", file=sys.stderr)

    def on_event(self, event: FlightEvent) -> None:
        for key, msg in event_messages(event):
            self._put(key, msg)

    def on_setpoints(self, t: float, sysids: Sequence[int], targets: Sequence[Target]) -> None:
        for key, msg in setpoint_messages(t, sysids, targets):
            self._put(key, msg)

    def on_mission_tick(self, tick: MissionTick) -> None:
        for key, msg in tick_messages(tick):
            self._put(key, msg)

    def close(self) -> None:
        self.pubs.close()


# ----- what a flight says, as (key, message) pairs: zenoh here, flight.mcap (flight_mcap) too ----------
def event_messages(event: FlightEvent) -> list[tuple[str, schemas.Event]]:
    return [(keys.EVENTS, schemas.Event(t=event.t, wall=event.wall, kind=event.kind, phase=event.phase,
                                               sysid=event.sysid, message=event.message))]


def setpoint_messages(t: float, sysids: Sequence[int], targets: Sequence[Target]
                      ) -> list[tuple[str, schemas.SetpointMsg]]:
    return [(keys.uav_setpoint(sysid), schemas.SetpointMsg(
        sysid=sysid, t=t, position=list(rounded(tg.position, METRES)), velocity=list(rounded(tg.velocity, METRES)),
        acceleration=list(rounded(tg.acceleration, METRES)) if tg.acceleration is not None else None,
        yaw=round(tg.yaw, RADIANS)))
        for sysid, tg in zip(sysids, targets)]


def tick_messages(tick: MissionTick) -> list[tuple[str, schemas.FormationState | schemas.FormationError]]:
    cmd, xi = tick.command, tick.xi
    per = np.sqrt(np.square(cmd.xi_d - xi).reshape(-1, 3).sum(axis=1)).tolist()   # each vehicle's distance
    return [(keys.FORMATION_STATE, schemas.FormationState(
        t=tick.t, q_d=tick.q_d.tolist(), q=tick.q.tolist(), xi_d=cmd.xi_d.tolist(), xi=xi.tolist(),
        lyapunov=float(cmd.lyapunov))),
        (keys.FORMATION_ERROR, schemas.FormationError(
            t=tick.t, q_tilde=cmd.q_tilde.tolist(), rot=float(cmd.rot_error), per_vehicle=per))]
