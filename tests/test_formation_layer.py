"""The simulator's building blocks: batched kinematics, the tick-grid formation layer, the
whole-mission separation check and the take-off/assembly/landing planner."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.formation import batch
from ground_station.formation.controller import control, measure
from ground_station.formation.kinematics import error, inverse, jacobian_inverse, rotation_error
from ground_station.formation.layer import FormationLayer
from ground_station.formation.safety import SeparationError, check_mission
from ground_station.planner.assembly import (
    Leg,
    leg_clearance,
    plan_landing,
    plan_preflight,
    plan_transfer,
    quintic,
    takeoff_pads,
)
from ground_station.planner.mission import load_mission, shipped_missions


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.column_stack([rng.uniform(-3, 3, (n, 3)), rng.uniform(-4, 4, (n, 3)),
                            rng.uniform(0.5, 3, (n, 2)), rng.uniform(0.2, 2.9, n)])


def test_batch_matches_scalar_kinematics():
    rng = np.random.default_rng(1)
    q = _random_q(rng, 200)
    q[:20, 4] = np.pi / 2 + rng.normal(0, 1e-6, 20)        # near gimbal lock too
    q2 = q + rng.normal(0, 0.1, q.shape)
    xi, jac = batch.inverse_many(q), batch.jacobian_inverse_many(q)
    err, rot = batch.errors_many(q, q2), batch.rotation_errors_many(q, q2)
    for k in range(len(q)):
        np.testing.assert_allclose(xi[k], inverse(q[k]), atol=1e-12)
        np.testing.assert_allclose(jac[k], jacobian_inverse(q[k]), atol=1e-12)
        np.testing.assert_allclose(err[k], error(q[k], q2[k]), atol=1e-12)
        assert rot[k] == pytest.approx(rotation_error(q[k], q2[k]), abs=1e-12)


def test_batch_feedforward_matches_controller():
    rng = np.random.default_rng(2)
    q = _random_q(rng, 100)
    dq, ddq = rng.normal(0, 0.3, q.shape), rng.normal(0, 0.3, q.shape)
    dq[0] = 0.0                                               # at rest: J⁻¹·q̈ only
    ff = batch.feedforward_many(q, dq, ddq)
    for k in range(len(q)):
        ref = control(q[k], dq[k], ddq[k], q[k], load_mission("circle-yaw").gains).xi_ddot_ff
        np.testing.assert_allclose(ff[k], ref, atol=1e-9)


def test_batch_refuses_invalid_shape():
    q = _random_q(np.random.default_rng(3), 3)
    q[1, 6] = -1.0
    with pytest.raises(ValueError, match="row 1"):
        batch.inverse_many(q)


@pytest.mark.parametrize("name", ["line-pitch", "circle-yaw", "breathing-triangle"])
def test_layer_step_equals_controller_control(name):
    """FormationLayer (jacobian="measured") is controller.control on a precomputed grid."""
    m = load_mission(name)
    layer = FormationLayer(m, duration_s=60.0)
    rng = np.random.default_rng(4)
    for j in rng.integers(0, layer.n_ticks, 40):
        j = int(j)
        xi = layer.xi_d[j] + rng.normal(0, 0.02, 9)
        q, cmd = layer.step(j, xi)
        qd, qd1, qd2 = m.desired(layer.ts[j])
        ref = control(qd, qd1, qd2, measure(xi, qd), m.gains)
        np.testing.assert_allclose(q, measure(xi, qd), atol=1e-12)
        for f in ("xi_d", "xi_dot_r", "xi_ddot_ff", "q_dot_r", "q_tilde"):
            np.testing.assert_allclose(getattr(cmd, f), getattr(ref, f), atol=1e-9, err_msg=f)
        assert cmd.lyapunov == pytest.approx(ref.lyapunov, abs=1e-12)
        assert cmd.rot_error == pytest.approx(ref.rot_error, abs=1e-12)


def test_layer_desired_jacobian_agrees_at_small_errors_and_without_feedforward():
    m = load_mission("circle-yaw")
    a = FormationLayer(m, duration_s=20.0)
    b = FormationLayer(m, duration_s=20.0, jacobian="desired", feedforward=False)
    assert np.all(b.xi_ddot_ff == 0.0)
    xi = a.xi_d[300] + 1e-4
    np.testing.assert_allclose(a.step(300, xi)[1].xi_dot_r, b.step(300, xi)[1].xi_dot_r, atol=1e-5)
    with pytest.raises(ValueError, match="jacobian"):
        FormationLayer(m, jacobian="nearest")


def test_layer_grid_covers_the_mission():
    m = load_mission("line-pitch")
    layer = FormationLayer(m)
    assert layer.n_ticks == 5001 and layer.ts[-1] == pytest.approx(100.0)


# --------------------------------------------------------------------------------------------
# environment layer: whole-mission check of commanded positions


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


# --------------------------------------------------------------------------------------------
# take-off, assembly and landing planner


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
    plan = plan_preflight(target, 2.0, 15.0, clearance)
    landing = plan_landing(target, plan.pads, 2.0, 100.0, clearance, 0.5)
    for leg in plan.legs + landing:
        d, _, _ = leg_clearance(leg.start, leg.end)
        assert d >= min(clearance, min_sep) - 1e-9, leg.name
    for a, b in zip(plan.legs, plan.legs[1:]):
        assert a.t1 == pytest.approx(b.t0)
        np.testing.assert_allclose(a.end, b.start)
    np.testing.assert_allclose(plan.legs[-1].end, target)
    np.testing.assert_allclose(landing[0].start, target)
    assert np.all(landing[-1].end[:, 2] < 0.0)                  # ends at touchdown


def test_transfer_falls_back_to_layers_when_the_straight_legs_cross():
    start = np.array([[0.0, 0, 2], [2, 0, 2], [1, 2, 2]])
    end = start[[1, 0, 2]]                                       # robots 1 and 2 swap places
    legs = plan_transfer(start, end, 0.0, 10.0, 1.0)
    assert [lg.name for lg in legs] == ["assemble:layer", "assemble:across", "assemble:settle"]
    for leg in legs:
        assert leg_clearance(leg.start, leg.end)[0] >= 1.0 - 1e-9
