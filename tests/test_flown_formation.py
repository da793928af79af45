"""The formation as the robots that fly it make it (formation.flown): after a loss no robot is
ever judged on its desired position."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground_station.formation.controller import measure
from ground_station.formation.flown import defined_variables, flown_formation
from ground_station.formation.kinematics import rotation_matrix
from ground_station.formation.layer import FormationLayer
from ground_station.observer import MissionTick
from ground_station.planner.mission import load_mission

SHIFT = np.array([0.01, 0.0, 0.0])           # every flown robot 10 mm east of its place


@pytest.fixture(scope="module")
def hexagon() -> FormationLayer:
    return FormationLayer(load_mission("hexagon"), duration_s=12.0)


def _flown(*lost: int, n: int = 6) -> np.ndarray:
    flown = np.ones(n, dtype=bool)
    flown[[k - 1 for k in lost]] = False
    return flown


def test_with_the_triangle_flown_it_is_the_papers_fk(hexagon):
    j = 300
    xi = hexagon.xi_d[j] + np.random.default_rng(1).normal(0.0, 0.01, 18)
    np.testing.assert_array_equal(flown_formation(xi, _flown(), hexagon.q_d[j], hexagon.xi_d[j]),
                                  measure(xi, hexagon.q_d[j]))
    q = flown_formation(xi, _flown(5), hexagon.q_d[j], hexagon.xi_d[j])
    assert np.isnan(q[12:15]).all()                                           # s_5 not flown
    np.testing.assert_array_equal(np.delete(q, range(12, 15)), np.delete(measure(xi, hexagon.q_d[j]), range(12, 15)))


def test_a_corner_not_flown_the_pose_is_fitted_to_the_robots_that_fly(hexagon):
    j = 400
    q_d, xi_d = hexagon.q_d[j], hexagon.xi_d[j]
    flown = _flown(2)
    on_place = flown_formation(xi_d, flown, q_d, xi_d)
    np.testing.assert_allclose(np.delete(on_place, [6, 8]), np.delete(q_d, [6, 8]), atol=1e-12)
    assert np.isnan(on_place[[6, 8]]).all()                                   # p_F, β_F need robot 2
    shifted = flown_formation(xi_d + np.tile(SHIFT, 6), flown, q_d, xi_d)
    np.testing.assert_allclose(shifted[:3] - q_d[:3], SHIFT, atol=1e-12)     # the whole shift, not 2/3 of it
    np.testing.assert_allclose(shifted[3:6], q_d[3:6], atol=1e-12)
    yaw = 0.01                                                                # turn the flown robots about the centre
    turn = rotation_matrix([0.0, 0.0, yaw])
    turned = (xi_d.reshape(-1, 3) - q_d[:3]) @ turn.T + q_d[:3]
    q = flown_formation(turned.reshape(-1), flown, q_d, xi_d)
    assert math.acos((np.trace(rotation_matrix(q).T @ rotation_matrix(q_d)) - 1.0) / 2.0) == pytest.approx(yaw)
    moved = xi_d.copy()
    moved[9] += 0.05                                                          # robot 4 (no corner) moves the pose
    assert abs(flown_formation(moved, flown, q_d, xi_d)[0] - q_d[0]) > 0.005
    garbage = xi_d.copy()
    garbage[3:6] = [np.nan, 1e6, -1e6]                                        # the unflown slot is never read
    np.testing.assert_array_equal(flown_formation(garbage, flown, q_d, xi_d), on_place)


def test_fewer_than_three_robots_or_a_line_define_no_pose(hexagon):
    j = 100
    q_d, xi_d = hexagon.q_d[j], hexagon.xi_d[j]
    assert np.isnan(flown_formation(xi_d, _flown(2, 3, 4, 5), q_d, xi_d)).all()
    line = xi_d.copy()
    line[9:12] = 0.5 * (line[0:3] + line[6:9])                                # robot 4 between robots 1 and 3
    assert np.isnan(flown_formation(line, _flown(2, 5, 6), q_d, xi_d)[:6]).all()
    assert defined_variables(_flown(2, 5, 6))[:6].all()                       # defined, so the NaN counts as missing
    assert defined_variables(_flown(2))[6:9].tolist() == [False, True, False]
    assert defined_variables(_flown(3))[6:9].tolist() == [True, False, False]
    assert not defined_variables(_flown(1))[6:9].any() and defined_variables(_flown(1))[:6].all()
    assert not defined_variables(_flown(1, 2, 3, 4))[:6].any()               # two left: no pose, no s_k


def test_the_recorded_tick_holds_no_robot_placed_on_its_desired_position(hexagon):
    """The layer gives the lost corner its ξ_d (a control choice); the recorded tick is measured
    on the robots that fly, for what the ground station saw and for the truth."""
    j = 500
    xi_d = hexagon.xi_d[j]
    seen = xi_d + np.tile(SHIFT, 6)
    seen[3:6] = xi_d[3:6]                                                     # the layer's virtual slot
    q, cmd = hexagon.step(j, seen)
    assert hexagon.q_d[j][0] - q[0] == pytest.approx(-SHIFT[0] * 2 / 3)     # the layer's view: diluted
    truth = seen + np.tile([0.0, 0.02, 0.0], 6)
    tick = MissionTick.judged(hexagon, j, q, seen, cmd, truth).without([1], hexagon)
    assert hexagon.q_d[j][0] - tick.q[0] == pytest.approx(-SHIFT[0])         # judged: the whole error
    assert tick.q_true[1] - hexagon.q_d[j][1] == pytest.approx(0.02)
    assert np.isnan(tick.xi[3:6]).all() and np.isnan(tick.truth[3:6]).all() and np.isnan(tick.command.xi_d[3:6]).all()
    assert np.isnan(tick.q[[6, 8]]).all() and np.isfinite(tick.q[7])
