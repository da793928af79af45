"""Formations of N > 3 robots (docs/design.md §5.8): kinematics, Jacobian, missions, simulated flights."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import simulate
from ground_station.formation import batch
from ground_station.formation import kinematics as kin
from ground_station.formation.controller import Gains, control
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.report import error_metrics
from ground_station.planner.mission import MissionError, load_mission
from ground_station.planner.trajectory import variables

ANGLES = (3, 4, 5)


@st.composite
def formations(draw, robots=st.integers(4, 12)):
    n = draw(robots)
    f = st.floats(-5.0, 5.0)
    pose = [draw(f), draw(f), draw(f), draw(st.floats(-3.0, 3.0)), draw(st.floats(-1.4, 1.4)),
            draw(st.floats(-3.0, 3.0))]
    shape = [draw(st.floats(0.5, 4.0)), draw(st.floats(0.5, 4.0)), draw(st.floats(0.3, math.pi - 0.3))]
    return np.array(pose + shape + [draw(f) for _ in range(3 * (n - 3))])


@settings(max_examples=150, deadline=None)
@given(formations())
def test_forward_inverts_inverse_and_the_further_robots_sit_at_c_plus_r_s(q):
    xi = kin.inverse(q)
    assert xi.shape == q.shape
    back = kin.forward(xi, near=q)
    np.testing.assert_allclose(back, q, atol=1e-9)
    np.testing.assert_allclose(kin.inverse(back), xi, atol=1e-9)
    c, rot = q[0:3], kin.rotation_matrix(q)
    np.testing.assert_allclose(xi[9:].reshape(-1, 3), c + q[9:].reshape(-1, 3) @ rot.T, atol=1e-12)
    np.testing.assert_array_equal(xi[:9], kin.inverse(q[:9]))          # robots 1-3: the paper's, untouched


@settings(max_examples=60, deadline=None)
@given(formations())
def test_jacobian_is_the_derivative_of_ik_and_full_rank(q):
    jac = kin.jacobian_inverse(q)
    h = 1e-6
    fd = np.column_stack([(kin.inverse(q + h * e) - kin.inverse(q - h * e)) / (2 * h) for e in np.eye(len(q))])
    np.testing.assert_allclose(jac, fd, atol=1e-7)
    assert np.linalg.matrix_rank(jac) == len(q)
    np.testing.assert_allclose(kin.jacobian(kin.inverse(q), near=q) @ jac, np.eye(len(q)), atol=1e-8)


@settings(max_examples=40, deadline=None)
@given(st.lists(formations(robots=st.just(6)), min_size=1, max_size=5))
def test_the_batched_kinematics_agree_with_the_scalar_ones(qs):
    q = np.array(qs)
    np.testing.assert_allclose(batch.inverse_many(q), [kin.inverse(r) for r in q], atol=1e-12)
    np.testing.assert_allclose(batch.jacobian_inverse_many(q), [kin.jacobian_inverse(r) for r in q], atol=1e-12)


def test_malformed_formation_vectors_are_refused():
    for bad in (np.zeros(10), np.zeros(6), np.zeros((3, 4))):
        with pytest.raises(ValueError, match="3N"):
            kin.inverse(bad)
    with pytest.raises(ValueError, match="3N"):
        batch.inverse_many(np.zeros((2, 10)))
    q = np.array([0, 0, 2, 0, 0, 0, 2, 2, 1.0, 0, 0, math.nan])
    with pytest.raises(ValueError, match="non-finite"):
        kin.inverse(q)


def test_gains_extend_to_further_robots_with_p_f_gains():
    g = Gains(np.arange(1.0, 10.0), 2.0).for_variables(15)
    np.testing.assert_array_equal(g.k1, np.r_[np.arange(1.0, 10.0), np.full(6, 7.0)])
    np.testing.assert_array_equal(g.k2, np.full(15, 2.0))
    with pytest.raises(ValueError, match="cannot serve"):
        Gains(np.ones(12), 1.0).for_variables(15)


def test_the_control_law_drives_every_variable_to_the_desired_formation():
    """Perfect velocity tracking, ξ̇ = J⁻¹(q)·q̇_r: q̃ of all 3N variables decays (eq. 5's V̇ < 0)."""
    m = load_mission("hexagon")
    q_d, qd1, qd2 = m.desired(30.0)
    xi = kin.inverse(q_d) + np.random.default_rng(1).normal(0.0, 0.2, 18)
    errors = []
    for _ in range(200):                                  # 4 s at 50 Hz, q_d held still
        cmd = control(q_d, np.zeros(18), np.zeros(18), kin.forward(xi, near=q_d), m.gains)
        errors.append(cmd.lyapunov)
        xi = xi + 0.02 * cmd.xi_dot_r
    assert np.all(np.diff(errors) < 0.0)
    assert errors[-1] < 0.01 * errors[0]


@pytest.mark.parametrize("name", ["tetrahedron", "hexagon"])
def test_the_layer_feedforward_is_the_second_derivative_of_the_desired_positions(name):
    layer = FormationLayer(load_mission(name))
    fd = (layer.xi_d[2:] - 2 * layer.xi_d[1:-1] + layer.xi_d[:-2]) / layer.dt ** 2
    np.testing.assert_allclose(layer.xi_ddot_ff[1:-1], fd, atol=1e-6)
    assert np.abs(layer.xi_ddot_ff[:, 9:]).max() > 0.015                  # further robots really accelerate


# ----- missions ------------------------------------------------------------------------------------

HEXAGON = (Path(__file__).resolve().parents[1] / "ground_station" / "missions" / "hexagon.toml").read_text()


def _load(tmp_path: Path, text: str):
    path = tmp_path / "m.toml"
    path.write_text(text)
    return load_mission(path)


def _refused(tmp_path: Path, text: str) -> str:
    with pytest.raises(MissionError) as e:
        _load(tmp_path, text)
    return str(e.value)


def test_vertex_shapes_give_the_written_vertices_scaled_in_time():
    m = load_mission("hexagon")
    assert m.variables == variables(6) and m.variables[-3:] == ("x6_F", "y6_F", "z6_F")
    for t, scale in ((0.0, 1.0), (10.0, 1.25), (30.0, 0.75)):
        q, _, _ = m.desired(t)
        rel = (kin.inverse(q) - np.tile(q[0:3], 6)).reshape(6, 3)
        np.testing.assert_allclose(np.linalg.norm(rel, axis=1), 1.5 * scale, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(rel[[0, 3, 1, 4, 2, 5]] - rel[[3, 1, 4, 2, 5, 0]], axis=1),
                                   1.5 * scale, atol=1e-12)                # neighbours one radius apart


@pytest.mark.parametrize("change, field, reason", [
    ("vehicles = 6", "vehicles = 2", "from 3 to 32"),
    ("vehicles = 6", "vehicles = 6.0", "integer"),
    ("vehicles = 6", "vehicles = 7", "array of 7"),
    ("[-1.5, 0.0, 0.0],", "[-1.5, 0.0],", r"shape.vertices\[4\]"),
    ("[1.5, 0.0, 0.0],", "[1.6, 0.0, 0.0],", "centroid at the origin"),
    ("[-0.75, 1.299038105676658, 0.0],\n    [-0.75, -1.299038105676658, 0.0],",
     "[-0.75, -1.299038105676658, 0.0],\n    [-0.75, 1.299038105676658, 0.0],", "counter-clockwise"),
    ("[formation.psi_F]", "[formation.p_F]\noffset = 1.0\n\n[formation.psi_F]", "formation.p_F"),
    ("[0.75, 1.299038105676658, 0.0],", "[1.3, 0.1, 0.0],", "vehicles 1 and 4"),
    ("amplitude = 0.25", "amplitude = 0.7", "vehicles 1 and 4"),
])
def test_bad_n_vehicle_missions_are_refused_with_the_field_named(tmp_path, change, field, reason):
    assert change in HEXAGON
    msg = _refused(tmp_path, HEXAGON.replace(change, field, 1))
    assert reason.replace("\\", "") in msg or pytest.fail(msg)


def test_further_robot_variables_need_their_vehicles(tmp_path):
    text = (Path(__file__).resolve().parents[1] / "ground_station" / "missions" / "circle-yaw.toml").read_text()
    msg = _refused(tmp_path, text + "\n[formation.x4_F]\noffset = 1.0\n")
    assert "formation.x4_F" in msg and "unknown key" in msg


# ----- flights in the simulator ---------------------------------------------------------------------

GOAL_M = 0.010


@pytest.mark.parametrize("name, duration", [("tetrahedron", None), ("hexagon", 100.0), ("grid-9", 60.0)])
def test_new_missions_fly_in_the_simulator_within_10_mm(name, duration):
    """Ideal conditions, judged on truth after T0: every length variable within 10 mm peak, and
    every angle within 10 mm at the formation's largest lever arm. The whole tetrahedron; half
    of hexagon's lap (2.5 breaths) and one figure eight of grid-9, to save the suite's time
    (`mlcs sim hexagon` and `mlcs sim grid-9` fly them whole: benchmarks.sim_scaling)."""
    m = load_mission(name)
    r = simulate(m, SimConfig(duration_s=duration))
    assert r.ended == "completed" and r.outcome.landed
    errors = error_metrics(r.series, m.transient_s)["errors"]
    q_d = r.series.q_d
    offsets = (r.series.xi_d - np.tile(q_d[:, 0:3], m.vehicles)).reshape(len(q_d), m.vehicles, 3)
    arm = float(np.linalg.norm(offsets, axis=2).max())
    for k, v in enumerate(m.variables):
        bound = GOAL_M / arm if k in ANGLES or v == "beta_F" else GOAL_M
        assert errors[v]["peak"] < bound, (v, errors[v]["peak"], bound)
    assert set(error_metrics(r.series, m.transient_s)["vehicles"]) == {str(i) for i in range(1, m.vehicles + 1)}
