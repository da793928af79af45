"""What a flight reports as it flies: events, control ticks, setpoints and mission ticks.

The flight sequence calls every `FlightObserver` it was given; the recorder (run folder), the
zenoh publisher (`mlcs monitor` and any subscriber), the status line and the progress bar are
observers, so none of them is written into the sequence itself.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ground_station.flight.fleet import Target
from ground_station.formation.controller import FormationCommand
from ground_station.formation.flown import flown_formation
from ground_station.formation.layer import FormationLayer


@dataclass(frozen=True)
class FlightEvent:
    """Something that happened: a phase change, a lost vehicle, an abort, a refused command.
    t: flight time (s); wall: time.time(); sysid: the vehicle concerned, if one."""

    t: float
    wall: float
    kind: str
    phase: str
    message: str
    sysid: int | None = None

    def as_dict(self) -> dict[str, object]:
        """The run folder's form (events.json)."""
        return {"t": round(self.t, 3), "wall": self.wall, "kind": self.kind, "phase": self.phase,
                "sysid": self.sysid, "message": self.message}


@dataclass(frozen=True, eq=False)
class MissionTick:
    """One formation-layer tick of the mission as it was flown.

    t: mission time (s); j: tick index; xi (9,): the positions the layer used (measured);
    q: the formation measured from them; truth (9,) and q_true: the true positions and their
    formation, where the fleet knows them (simulation), else None."""

    t: float
    j: int
    q_d: np.ndarray
    q: np.ndarray
    xi: np.ndarray
    command: FormationCommand
    truth: np.ndarray | None = None
    q_true: np.ndarray | None = None

    @classmethod
    def judged(cls, layer: FormationLayer, j: int, q: np.ndarray, xi: np.ndarray, command: FormationCommand,
               truth: np.ndarray | None) -> "MissionTick":
        """The tick with its true formation, where the fleet knows the truth (n, 3)."""
        q_true = None
        if truth is not None:
            truth = truth.reshape(-1)
            if np.array_equal(truth, xi):
                q_true = q
            else:
                try:
                    q_true = layer.formation(j, truth)
                except ValueError:
                    q_true = None      # the measured formation drives the flight; truth is only kept
        return cls(t=float(layer.ts[j]), j=j, q_d=layer.q_d[j], q=q, xi=xi, command=command,
                   truth=truth, q_true=q_true)


    def without(self, slots: Sequence[int], layer: FormationLayer) -> "MissionTick":
        """This tick with robots `slots` (0-based) nobody flies marked NaN (their positions,
        setpoints and place in the formation), and q, q_true measured from the robots that fly
        alone (formation.flown): what is judged never holds a robot placed on its desired
        position, as the layer's own q does (docs/design.md §10, on_loss)."""
        flown = np.ones(len(self.xi) // 3, dtype=bool)
        flown[list(slots)] = False
        rows = np.repeat(~flown, 3)
        cols = rows.copy()
        cols[:9] = False                                   # robots 1-3's columns are the pose and shape

        def nan(a: np.ndarray | None, mask: np.ndarray) -> np.ndarray | None:
            return None if a is None else np.where(mask, np.nan, a)

        def judged(xi: np.ndarray | None) -> np.ndarray | None:
            return None if xi is None else flown_formation(xi, flown, layer.q_d[self.j], layer.xi_d[self.j])

        c = self.command
        command = dataclasses.replace(c, xi_d=nan(c.xi_d, rows), xi_dot_r=nan(c.xi_dot_r, rows),
                                      xi_ddot_ff=nan(c.xi_ddot_ff, rows), q_dot_r=nan(c.q_dot_r, cols),
                                      q_tilde=nan(c.q_tilde, cols))
        return dataclasses.replace(self, q_d=nan(self.q_d, cols), q=judged(self.xi), xi=nan(self.xi, rows),
                                   command=command, truth=nan(self.truth, rows), q_true=judged(self.truth))


class FlightObserver:
    """Receives what a flight does, as it does it; override what you need. Called on the
    flight's thread: keep it short, and never raise (a failing observer must not stop a
    landing)."""

    def on_event(self, event: FlightEvent) -> None:
        """A phase change or anything else worth an entry in the event log."""

    def on_tick(self, phase: str, t: float) -> None:
        """Every control tick, any phase (t: flight time)."""

    def on_setpoints(self, t: float, sysids: Sequence[int], targets: Sequence[Target]) -> None:
        """What was just sent to each vehicle (t: flight time)."""

    def on_mission_tick(self, tick: MissionTick) -> None:
        """Every formation-layer tick of the mission."""
