"""The planner's take-off, assembly and landing legs: minimum-jerk profiles, pads, and plans
that never bring two vehicles closer than needed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.environment import SeparationError, move_clearance
from ground_station.formation.kinematics import inverse
from ground_station.planner.assembly import (
    Leg,
    MergeLeg,
    active_leg,
    descent_leg,
    plan_assembly,
    plan_reassembly,
    plan_return,
    plan_transfer,
    quintic,
    takeoff_legs,
    takeoff_pads,
)


def test_quintic_profile():
    assert quintic(0.0) == (0.0, 0.0, 0.0)
    assert quintic(1.0)[0] == pytest.approx(1.0) and quintic(1.0)[1] == pytest.approx(0.0)
    assert quintic(0.5)[1] == pytest.approx(1.875)


def test_leg_setpoints_are_consistent_derivatives():
    leg = Leg("x", 1.0, 5.0, np.zeros((3, 3)), np.array([[1.0, 2, 3], [0, 0, 1], [-1, 0, 0]]))
    h = 1e-5
    for t in (1.5, 2.7, 4.2):
        p0, p1 = leg.setpoints(t - h), leg.setpoints(t + h)
        for i in range(3):
            v_num = (np.array(p1[i][0]) - np.array(p0[i][0])) / (2 * h)
            np.testing.assert_allclose(leg.setpoints(t)[i][1], v_num, atol=1e-6)
    assert leg.setpoints(0.0)[0][0] == (0.0, 0.0, 0.0)
    assert leg.setpoints(9.0)[0] == ((1.0, 2.0, 3.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def test_pads_are_spread_to_the_spacing():
    xi = inverse([0, 0, 2, 0, 0, 0, 0.6, 0.6, math.pi / 3])
    pads = takeoff_pads(xi, 1.0)
    d = [np.linalg.norm(pads[i] - pads[j]) for i, j in ((0, 1), (0, 2), (1, 2))]
    assert min(d) == pytest.approx(1.0)
    vertical = inverse([0, 0, 2, 0, math.pi / 2, 0, 1.0, 1.0, math.pi / 3])   # triangle on edge
    pads = takeoff_pads(vertical, 1.0)
    assert min(np.linalg.norm(pads[i] - pads[j]) for i, j in ((0, 1), (0, 2), (1, 2))) >= 1.0 - 1e-9


angles = st.floats(-math.pi, math.pi)


@settings(max_examples=60, deadline=None)
@given(phi=angles, theta=angles, psi=angles, x=st.floats(-5, 5), z=st.floats(0.8, 4),
       side=st.floats(0.6, 3.0), beta=st.floats(0.6, 2.5))
def test_assembly_and_landing_plans_never_come_closer_than_needed(phi, theta, psi, x, z, side, beta):
    """For any formation (tilted, on edge, upside down), the planned legs keep every pair at least
    min(clearance, its distance at the start and end of each leg) apart — min_separation_m at
    worst (targets are at least that far apart)."""
    target = inverse([x, 0.5, z, phi, theta, psi, side, 0.9 * side, beta]).reshape(3, 3)
    min_sep = min(np.linalg.norm(target[i] - target[j]) for i, j in ((0, 1), (0, 2), (1, 2)))
    clearance = 1.0
    takeoff = takeoff_legs(takeoff_pads(target, clearance), 2.0, 0.0)
    plan = plan_assembly(takeoff[-1].end, target, takeoff[-1].t1, 15.0, clearance)
    back = plan_return(target, plan.pads, 2.0, 100.0, clearance)
    landing = back + [descent_leg(back[-1].end, back[-1].t1, 0.5)]
    for leg in takeoff + plan.legs + landing:
        d, _, _ = move_clearance(leg.start, leg.end)
        assert d >= min(clearance, min_sep) - 1e-9, leg.name
    for legs in (takeoff + plan.legs, landing):
        for a, b in zip(legs, legs[1:]):
            assert a.t1 == pytest.approx(b.t0)
            np.testing.assert_allclose(a.end, b.start)
    np.testing.assert_allclose(plan.legs[-1].end, target)
    assert plan.mission_start == pytest.approx(plan.legs[-1].t1)
    np.testing.assert_allclose(landing[0].start, target)
    assert np.all(landing[-1].end[:, 2] < 0.0)                  # ends at touchdown


def test_transfer_falls_back_to_layers_when_the_straight_legs_cross():
    start = np.array([[0.0, 0, 2], [2, 0, 2], [1, 2, 2]])
    end = start[[1, 0, 2]]                                       # robots 1 and 2 swap places
    legs = plan_transfer(start, end, 0.0, 10.0, 1.0)
    assert [lg.name for lg in legs] == ["assemble:layer", "assemble:across", "assemble:settle"]
    for leg in legs:
        assert move_clearance(leg.start, leg.end)[0] >= 1.0 - 1e-9


def test_flight_plan_holds_then_assembles_then_settles():
    hover = np.array([[0.0, 0, 2], [3, 0, 2], [6, 0, 2]])
    target = np.array([[1.0, 1, 2.5], [3, 2, 2.5], [5, 1, 2.5]])
    plan = plan_assembly(hover, target, 4.0, 10.0, 1.0, settle_s=1.0)
    assert [lg.name for lg in plan.legs] == ["hover", "assemble", "settle"]
    assert plan.mission_start == 16.0 and plan.phase(4.5) == "hover" and plan.phase(99.0) == "settle"
    np.testing.assert_allclose(plan.pads, hover[:, :2])
    assert plan.setpoints(4.2)[1] == ((3.0, 0.0, 2.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert plan.setpoints(20.0)[2][0] == (5.0, 1.0, 2.5)       # after the plan: hold its end
    no_assembly = plan_assembly(hover, target, 4.0, 0.0, 1.0)
    assert [lg.name for lg in no_assembly.legs] == ["hover"] and no_assembly.mission_start == 5.0
    assert active_leg(plan.legs, 5.0).name == "assemble" and active_leg(plan.legs, 4.99).name == "hover"


def test_takeoff_idles_then_climbs_and_descent_touches_down():
    pads = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]])
    idle, climb = takeoff_legs(pads, 2.0, 1.0, idle_s=0.5, climb_speed=0.75)
    assert (idle.t0, idle.t1, climb.t0) == (1.0, 1.5, 1.5)
    assert climb.t1 - climb.t0 == pytest.approx(1.875 * 2.0 / 0.75)   # peak speed 0.75 m/s
    np.testing.assert_allclose(climb.end, [[0, 0, 2], [2, 0, 2], [0, 2, 2]])
    down = descent_leg(climb.end, 10.0, 0.5)
    np.testing.assert_allclose(down.end[:, :2], pads)
    assert np.all(down.end[:, 2] < 0) and down.t1 - down.t0 == pytest.approx(1.875 * 2.2 / 0.5)


def _moving_target(t: float):
    """A triangle moving at 0.4 m/s along x from t = 10 s, accelerating at 0.02 m/s² along y."""
    base, tau = np.array([[0.0, 0.0, 2.0], [2.0, 0.0, 2.0], [1.0, 1.7, 2.0]]), t - 10.0
    p = base + np.array([0.4 * tau, 0.01 * tau * tau, 0.0])
    return p, np.tile([0.4, 0.02 * tau, 0.0], (3, 1)), np.tile([0.0, 0.02, 0.0], (3, 1))


def test_a_merge_leaves_rest_and_arrives_on_the_moving_target_with_its_velocity():
    hover = np.array([[-1.0, -1.0, 2.5], [1.5, -1.0, 2.5], [0.5, 1.0, 2.5]])
    leg = MergeLeg("reassemble", 10.0, 15.0, hover, _moving_target)
    p0, v0, _ = leg.motion(10.0)
    np.testing.assert_allclose(p0, hover) and np.testing.assert_allclose(v0, 0.0, atol=1e-12)
    for a, b in zip(leg.motion(15.0), _moving_target(15.0)):
        np.testing.assert_allclose(a, b, atol=1e-12)
    ts = np.linspace(10.0, 15.0, 2001)
    motion = [leg.motion(t) for t in ts]
    p, v, acc = (np.array([m[i] for m in motion]) for i in range(3))
    h = ts[1] - ts[0]
    np.testing.assert_allclose(np.gradient(p, h, axis=0)[1:-1], v[1:-1], atol=1e-4)   # v is p's derivative
    np.testing.assert_allclose(np.gradient(v, h, axis=0)[1:-1], acc[1:-1], atol=1e-3)  # a is v's


def test_plan_reassembly_ends_on_the_tick_grid_and_refuses_a_crossing():
    dt = 0.02
    hover = np.array([[-1.0, -1.0, 2.5], [1.5, -1.0, 2.5], [0.5, 1.0, 2.5]])
    legs = plan_reassembly(hover, 10.0, _moving_target, 0.5, dt, 1.0, 5.0, 1.0)
    assert [leg.name for leg in legs] == ["hover", "reassemble"]
    assert legs[1].t1 / dt == pytest.approx(round(legs[1].t1 / dt), abs=1e-9) and legs[1].t1 >= 16.0 - 1e-9
    swapped = _moving_target(10.0)[0][[1, 0, 2]]                  # vehicles 1 and 2 must pass through each other
    with pytest.raises(SeparationError, match="robots 1 and 2"):
        plan_reassembly(swapped, 10.0, _moving_target, 0.5, dt, 1.0, 5.0, 1.0)
    far = plan_reassembly(hover + [-2.0, 0.0, 0.0], 10.0, _moving_target, 0.5, dt, 1.0, 5.0, 1.0)
    assert far[1].t1 > legs[1].t1                                  # farther out of formation: a longer merge
