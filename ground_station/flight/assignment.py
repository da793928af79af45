"""Which vehicle flies which robot of the formation: the assignment, and the fleet seen through it.

Vehicles stand wherever they were put; the formation's robots 1…N are vertices of a shape. Before
anything arms the flight assigns each robot the vehicle that minimises the sum of *squared*
straight-line distances from the vehicles to the robots' first positions
(`scipy.optimize.linear_sum_assignment`). Squared, not plain, distances: for vehicles moving at
once on straight lines with one time profile (our legs) the squared-distance optimum never has
two paths that swap through each other, and keeps every pair at least min(start, goal)
separation / √2 apart (Turpin, Michael and Kumar, "CAPT: Concurrent assignment and planning of
trajectories for multiple robots", IJRR 2014). The legs are then still checked pair by pair
(planner.assembly), so the bound is a reason, not the only guard.

`AssignedFleet` presents a fleet in formation order under an assignment, so the flight sequence
and everything it feeds (the formation layer, the run folder's robot columns, report.json's
`vehicles`) speak of robots while the fleet below keeps speaking of its vehicles.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from ground_station.flight.fleet import Fleet, Target


def assign(vehicles: np.ndarray, robots: np.ndarray) -> list[int]:
    """order[k] = the row of `vehicles` (n, 2 or 3) that flies robot k (row of `robots`, same
    width, n rows), minimising Σ |vehicle − robot|²; ties go to the lower-numbered vehicle."""
    a = np.asarray(vehicles, dtype=float)
    b = np.asarray(robots, dtype=float)
    if a.ndim != 2 or a.shape != b.shape or not np.all(np.isfinite(a)) or not np.all(np.isfinite(b)):
        raise ValueError(f"assign needs two finite (n, d) arrays of the same shape, got {a.shape} and {b.shape}")
    cost = ((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)       # (vehicle, robot)
    rows, cols = linear_sum_assignment(cost)
    order = [0] * len(b)
    for r, c in zip(rows.tolist(), cols.tolist()):
        order[c] = r
    return order


class AssignedFleet:
    """A Fleet in formation order: robot k is vehicle `order[k]` of the fleet below (identity
    until `assign` is called). Per-vehicle arrays and lists are permuted both ways; whatever is
    keyed by sysid passes through unchanged."""

    def __init__(self, fleet: Fleet) -> None:
        self.inner = fleet
        self._order: list[int] | None = None
        self._since: list[tuple[float, list[int]]] = []     # (flight time, order) of each assignment

    def assign(self, order: Sequence[int]) -> None:
        """Fly robot k with the fleet's vehicle order[k] from now on (a permutation); a loss may
        re-assign mid-flight (planner.reshape)."""
        if sorted(order) != list(range(len(self.inner.sysids))):
            raise ValueError(f"an assignment must be a permutation of the {len(self.inner.sysids)} vehicles, "
                             f"got {list(order)}")
        identity = list(order) == list(range(len(self.inner.sysids)))
        self._order = None if identity else list(order)        # None: nothing to permute, every tick
        self._since.append((self.inner.now(), list(order)))

    @property
    def order(self) -> list[int]:
        return list(self._order) if self._order is not None else list(range(len(self.inner.sysids)))

    @property
    def sysids(self) -> list[int]:
        ids = self.inner.sysids
        return ids if self._order is None else [ids[i] for i in self._order]

    def _rows(self, arr: np.ndarray | None) -> np.ndarray | None:
        return arr if arr is None or self._order is None else np.asarray(arr)[self._order]

    def _to_vehicles(self, per_robot: Sequence[Target]) -> list[Target]:
        if self._order is None:
            return list(per_robot)
        out: list[Target | None] = [None] * len(per_robot)
        for k, i in enumerate(self._order):
            out[i] = per_robot[k]
        return out  # type: ignore[return-value]

    def headings(self) -> list[float]:
        h = self.inner.headings()
        return h if self._order is None else [h[i] for i in self._order]

    def hold_positions(self) -> np.ndarray:
        return self._rows(self.inner.hold_positions())

    def observe(self) -> np.ndarray:
        return self._rows(self.inner.observe())

    def velocities(self) -> np.ndarray:
        return self._rows(self.inner.velocities())

    def position_accuracy(self) -> np.ndarray | None:
        return self._rows(self.inner.position_accuracy())

    def truth(self) -> np.ndarray | None:
        return self._rows(self.inner.truth())

    def start_offboard(self, first: Sequence[Target]) -> None:
        self.inner.start_offboard(self._to_vehicles(first))

    def send(self, targets: Sequence[Target]) -> None:
        self.inner.send(self._to_vehicles(targets))

    def truth_at(self, flight_times: np.ndarray) -> tuple[np.ndarray | None, dict[str, object]]:
        """A MAVLink fleet's truth after the flight (MavlinkFleet.truth_at), robots in order."""
        pos, figures = self.inner.truth_at(flight_times)  # type: ignore[attr-defined]
        if pos is None or not self._since:
            return pos, figures
        t = np.asarray(flight_times, dtype=float).reshape(-1)
        out = pos.copy()
        for t_from, order in self._since:            # each assignment from the time it was made
            rows = t >= t_from
            out[rows] = pos[rows][:, order]
        return out, figures

    def __getattr__(self, name: str):
        """Everything else (connect, arm, now, lost, land, …) is the fleet's own: sysid-keyed or
        fleet-wide, so the order does not matter."""
        return getattr(self.inner, name)
