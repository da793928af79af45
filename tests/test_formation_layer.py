"""The formation layer's building blocks: batched kinematics and the tick-grid formation layer."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.formation import batch
from ground_station.formation.controller import control, measure
from ground_station.formation.kinematics import error, inverse, jacobian_inverse, rotation_error
from ground_station.formation.layer import FormationLayer
from ground_station.planner.mission import load_mission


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
    gains = load_mission("circle-yaw").gains
    for k in range(len(q)):
        ref = control(q[k], dq[k], ddq[k], q[k], gains).xi_ddot_ff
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
