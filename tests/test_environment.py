"""The environment layer: separation of measured positions, the whole-mission check of commanded
positions, and the exact clearance of shared-profile straight moves."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.environment import (
    SeparationError,
    check_mission,
    check_separation,
    min_separation,
    move_clearance,
    move_violation,
)
from ground_station.formation import kinematics as kin
from ground_station.planner.mission import load_mission, shipped_missions

SETTINGS = settings(max_examples=200, deadline=None)


def test_min_separation_example():
    xi = np.array([0, 0, 0, 3, 0, 0, 0, 0.5, 0.0])
    d, pair = min_separation(xi)
    assert d == pytest.approx(0.5) and pair == (1, 3)
    d, pair = min_separation(xi.reshape(3, 3))
    assert pair == (1, 3)
    d, pair = min_separation([0, 0, 0, 5, 0, 0, 5, 0.2, 0, 9, 9, 9])  # n = 4 vehicles
    assert d == pytest.approx(0.2) and pair == (2, 3)


@given(st.lists(st.floats(-10, 10), min_size=9, max_size=9))
@SETTINGS
def test_min_separation_matches_brute_force(points):
    pts = np.array(points).reshape(3, 3)
    d, (i, j) = min_separation(points)
    all_d = {(a + 1, b + 1): np.linalg.norm(pts[a] - pts[b]) for a, b in itertools.combinations(range(3), 2)}
    assert d == pytest.approx(min(all_d.values()), abs=1e-12)
    assert i < j and all_d[(i, j)] == pytest.approx(d, abs=1e-12)


def test_check_separation():
    xi = kin.inverse(np.array([0, 0, 2.0, 0, 0, 0, 1.0, 2.0, math.pi / 4]))
    d, pair = check_separation(xi, 0.5)
    assert pair == (1, 2) and d == pytest.approx(1.0)
    with pytest.raises(SeparationError, match=r"robots 1 and 2 are 1\.000 m apart at t = 12\.500 s") as info:
        check_separation(xi, 1.2, t=12.5)
    assert isinstance(info.value, ValueError)
    assert info.value.pair == (1, 2) and info.value.distance == pytest.approx(1.0) and info.value.t == 12.5
    with pytest.raises(ValueError, match="radius"):
        check_separation(xi, -1.0)
    with pytest.raises(ValueError, match="shape"):
        min_separation([0, 0, 0, 1])
    with pytest.raises(ValueError, match="non-finite"):
        min_separation([0, 0, 0, 1, 1, math.nan])


@pytest.mark.parametrize("name", shipped_missions())
def test_shipped_missions_pass_the_commanded_separation_check(name):
    m = load_mission(name)
    dist, pair, t = check_mission(m, 0.02)
    assert dist >= m.min_separation_m and len(pair) == 2 and 0.0 <= t <= m.duration_s


def test_check_mission_names_time_and_pair():
    m = dataclasses.replace(load_mission("breathing-triangle"), min_separation_m=1.2)
    with pytest.raises(SeparationError) as exc:
        check_mission(m, 0.02)
    # p_F = 1.5 + 0.5 sin(2πt/30) falls below 1.2 m first at t ≈ 19.6 s; q_F (pair 1-3) earlier.
    assert exc.value.pair in ((1, 2), (1, 3), (2, 3))
    assert exc.value.t is not None and exc.value.distance < 1.2
    assert "robots" in str(exc.value) and "t = " in str(exc.value)
    with pytest.raises(ValueError, match="dt"):
        check_mission(load_mission("line-pitch"), 0.0)




def test_move_clearance_is_the_exact_minimum_of_a_straight_move():
    start = np.array([[0.0, 0, 0], [2, 0, 0], [0, 5, 0]])
    end = np.array([[2.0, 0, 0], [0, 0, 0], [0, 5, 1]])           # 1 and 2 swap: they meet
    d, pair, s = move_clearance(start, end)
    assert pair == (1, 2) and d == pytest.approx(0.0) and s == pytest.approx(0.5)
    sigma = np.linspace(0, 1, 2001)[:, None, None]
    path = (1 - sigma) * start + sigma * end                     # brute force on a fine grid
    brute = min(np.linalg.norm(path[:, i] - path[:, j], axis=1).min() for i, j in ((0, 2), (1, 2)))
    d13, _, _ = move_clearance(start[[0, 2]], end[[0, 2]])
    d23, _, _ = move_clearance(start[[1, 2]], end[[1, 2]])
    assert min(d13, d23) == pytest.approx(brute, abs=1e-6)


def test_move_violation_allows_ending_tight_but_not_cutting_corners():
    start = np.array([[0.0, 0, 0], [3, 0, 0], [0, 3, 0]])
    tight = np.array([[0.0, 0, 0], [0.6, 0, 0], [0, 3, 0]])      # ends 0.6 m apart: allowed
    assert move_violation(start, tight, 1.0) is None
    swap = start[[1, 0, 2]]
    pair, dist, need, s = move_violation(start, swap, 1.0)
    assert pair == (1, 2) and dist == pytest.approx(0.0) and need == 1.0 and s == pytest.approx(0.5)
