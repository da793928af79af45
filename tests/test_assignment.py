"""Vehicles assigned to the formation's robots (ground_station.flight.assignment), and flights through it."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.environment import move_clearance
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import default_pads, simulate
from ground_station.flight.assignment import assign
from ground_station.planner.assembly import default_clearance
from ground_station.planner.mission import load_mission


def test_assign_undoes_a_shuffle_and_minimises_the_squared_travel():
    rng = np.random.default_rng(3)
    robots = rng.uniform(-5, 5, (7, 2))
    perm = rng.permutation(7)
    vehicles = robots[perm] + rng.normal(0, 0.01, (7, 2))
    order = assign(vehicles, robots)
    np.testing.assert_array_equal(vehicles[order], vehicles[np.argsort(perm)])
    best = min(sum(float(np.sum((vehicles[list(p)][k] - robots[k]) ** 2)) for k in range(7))
               for p in itertools.permutations(range(7)))
    assert sum(float(np.sum((vehicles[order][k] - robots[k]) ** 2)) for k in range(7)) == pytest.approx(best)


def test_assign_refuses_mismatched_or_non_finite_positions():
    with pytest.raises(ValueError, match="same shape"):
        assign(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="finite"):
        assign(np.array([[0.0, math.nan], [1, 1], [2, 2]]), np.zeros((3, 2)))


@settings(max_examples=100, deadline=None)
@given(st.integers(3, 9), st.integers(0, 2**31))
def test_straight_moves_to_the_assignment_keep_pairs_a_sqrt2_share_of_the_spacing_apart(n, seed):
    """CAPT (Turpin et al. 2014): starts and goals each at least Δ apart, every vehicle on a
    straight line with one time profile to its assigned goal: no pair ever closer than Δ/√2."""
    rng = np.random.default_rng(seed)
    spacing = 1.0

    def spread(k: int) -> np.ndarray:
        pts: list[np.ndarray] = []
        while len(pts) < k:
            p = rng.uniform(-4, 4, 3)
            if all(np.linalg.norm(p - q) >= spacing for q in pts):
                pts.append(p)
        return np.array(pts)

    start, goal = spread(n), spread(n)
    order = assign(start, goal)
    dist, _, _ = move_clearance(start[order], goal)
    assert dist >= spacing / math.sqrt(2) - 1e-9


def test_a_shuffled_fleet_flies_the_same_formation_robot_for_robot():
    """The pads of a hexagon flight shuffled: the assignment gives each robot the vehicle below
    its vertex, so the flight is the same, to the bit, and report.json says who flew what."""
    m = load_mission("hexagon")
    pads = default_pads(m, default_clearance(m.min_separation_m))
    perm = [3, 0, 5, 1, 4, 2]
    plain = simulate(m, SimConfig(duration_s=20.0))
    shuffled = simulate(m, SimConfig(duration_s=20.0, pads=pads[perm]))
    assert plain.completed and shuffled.completed
    assert plain.outcome.assignment == {str(k): k for k in range(1, 7)}
    assert shuffled.outcome.assignment == {str(k + 1): perm.index(k) + 1 for k in range(6)}
    np.testing.assert_array_equal(shuffled.series.xi, plain.series.xi)
    np.testing.assert_array_equal(shuffled.series.q, plain.series.q)
    assigned = [e for e in shuffled.events if e["kind"] == "assigned"]
    assert len(assigned) == 1 and "1 <- 2" in assigned[0]["message"], assigned
