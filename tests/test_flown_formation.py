"""The formation as the robots that fly it make it (formation.flown) and what a report makes of
slots not flown (ground_station.outputs.coverage, report.build_report): after a loss no robot is ever
judged on its desired position, and the errors before and after the loss are kept apart."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest

from ground_station.flight.observer import MissionTick
from ground_station.flight.series import FormationSeries
from ground_station.formation.controller import measure
from ground_station.formation.flown import defined_variables, flown_formation
from ground_station.formation.kinematics import rotation_matrix
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.figures import _mark_loss
from ground_station.outputs.report import build_report, render_markdown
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


def _lost_at(layer: FormationLayer, k_loss: int, slot: int, gap: slice = slice(0, 0)) -> FormationSeries:
    """A series on `layer` with every robot 1 mm off its place before tick k_loss and 3 mm
    after it, where `slot` (0-based) is no longer flown; no formation at the ticks of `gap`."""
    n = layer.n_ticks
    xi_d = layer.xi_d.copy()
    xi = xi_d + np.where(np.arange(n)[:, None] < k_loss, 0.001, 0.003) * np.tile([1.0, 0.0, 0.0], 6)
    xi_d[k_loss:, 3 * slot:3 * slot + 3] = np.nan
    xi[k_loss:, 3 * slot:3 * slot + 3] = np.nan
    flown = np.isfinite(xi_d[:, ::3])
    q = np.array([flown_formation(xi[k], flown[k], layer.q_d[k], layer.xi_d[k]) for k in range(n)])
    q[gap] = np.nan
    return FormationSeries(t=layer.ts, q_d=layer.q_d, q=q, xi_d=xi_d, xi=xi)


def test_errors_before_and_after_the_loss_are_apart_each_with_its_coverage(hexagon):
    """12 s at 50 Hz, T0 = 2 s: 501 ticks after T0, the loss of robot 2 at 8 s (tick 400)."""
    series = _lost_at(hexagon, 400, 1)
    rep = build_report("hexagon", series, 2.0)
    assert rep["loss_mission_time_s"] == pytest.approx(8.0)
    assert rep["coverage_before_loss"]["ticks"] == 300 and rep["coverage_after_loss"]["ticks"] == 201
    assert rep["errors_before_loss"]["x_F"]["peak"] == pytest.approx(0.001)
    assert rep["errors_after_loss"]["x_F"]["peak"] == pytest.approx(0.003)   # not 2 mm: robot 2 is not on its place
    assert rep["errors"]["x_F"]["peak"] == pytest.approx(0.003)              # the whole mission after T0
    after = rep["coverage_after_loss"]
    assert after["errors"]["p_F"] is None and after["errors"]["beta_F"] is None and after["errors"]["q_F"] == 1.0
    assert after["vehicles"]["2"] is None and math.isnan(rep["vehicles_after_loss"]["2"]["position"]["peak"])
    assert rep["coverage"]["errors"]["p_F"] == 1.0                            # over the ticks robot 2 flew
    assert rep["invalid_samples"] == 0 and rep["under_covered"] == [] and rep["ok"]
    md = render_markdown(rep)
    assert "## Before and after the first loss (mission time 8.00 s)" in md
    assert "### Before the loss: 300 ticks after T0" in md and "### After the loss: 201 ticks after T0" in md


def test_errors_after_the_loss_covering_less_than_95_percent_fail_the_report(hexagon):
    """No formation at 12 of the 201 ticks after the loss: 94.0 % there, 97.6 % of the whole."""
    rep = build_report("hexagon", _lost_at(hexagon, 400, 1, gap=slice(500, 512)), 2.0)
    assert rep["coverage"]["errors"]["x_F"] == pytest.approx(489 / 501)
    assert rep["coverage_after_loss"]["errors"]["x_F"] == pytest.approx(189 / 201)
    assert "x_F after loss" in rep["under_covered"] and "x_F" not in rep["under_covered"] and not rep["ok"]


def test_the_error_plots_shade_the_mission_after_the_loss(hexagon):
    series = _lost_at(hexagon, 400, 1)
    fig, ax = plt.subplots()
    _mark_loss(ax, series, label=True)
    (span,) = ax.patches
    assert span.get_x() == pytest.approx(8.0) and span.get_x() + span.get_width() == pytest.approx(12.0)
    assert [line.get_xdata()[0] for line in ax.lines] == [pytest.approx(8.0)]
    plt.close(fig)
    fig, ax = plt.subplots()
    _mark_loss(ax, _lost_at(hexagon, hexagon.n_ticks, 1), label=True)      # never lost: nothing drawn
    assert not ax.patches and not ax.lines
    plt.close(fig)
