"""Planner layer: shipped missions, exact derivatives of q_d(t), and mission-file validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ground_station.planner.mission import LinkLossPolicy, MissionError, load_mission, shipped_missions
from ground_station.planner.trajectory import VARIABLES

SHIPPED = ["breathing-triangle", "circle-yaw", "figure-eight", "grid-9", "hexagon", "hexagon-spare", "line-pitch",
           "positioning", "tetrahedron"]
VEHICLES = {"grid-9": 9, "hexagon": 6, "hexagon-spare": 7, "tetrahedron": 4}
IX = {v: i for i, v in enumerate(VARIABLES)}

# A valid mission that exercises every kind of term; the bad-file tests each break one thing.
BASE = """\
duration_s = 20.0
takeoff_altitude_m = 2.0
assembly_s = 5.0
transient_s = 5.0
min_separation_m = 0.5

[gains]
k1 = 1.0
k2 = 2.0

[landing]
descend_speed_m_s = 0.5

[formation.x_F]
offset = 0.5
rate = 0.2
sin = [{ amplitude = 1.5, omega = 2.0, phase = 0.3 }, { amplitude = -0.4, omega = 5.0 }]

[formation.z_F]
offset = 3.0

[formation.theta_F]
rate = "0.02*pi"
sin = [{ amplitude = 0.7, omega = "pi/2", phase = "-pi/3" }]

[formation.p_F]
offset = 1.5
sin = [{ amplitude = 0.5, omega = 3.0, phase = 1.0 }]

[formation.q_F]
offset = 2.0

[formation.beta_F]
offset = "pi/3"
sin = [{ amplitude = 0.2, omega = 4.0 }]
"""


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "m.toml"
    path.write_text(text)
    return path


def mutate(old: str, new: str) -> str:
    assert old in BASE
    return BASE.replace(old, new, 1)


def load_bad(tmp_path: Path, text: str) -> str:
    with pytest.raises(MissionError) as e:
        load_mission(write(tmp_path, text))
    msg = str(e.value)
    assert msg.startswith(str(tmp_path / "m.toml")), msg
    return msg


def test_shipped_missions_all_load():
    assert shipped_missions() == SHIPPED
    for name in SHIPPED:
        m = load_mission(name)
        assert m.name == name
        assert m.duration_s > m.transient_s >= 0
        assert m.vehicles == VEHICLES.get(name, 3)
        assert m.gains.k1.shape == m.gains.k2.shape == (3 * m.vehicles,)
        assert m.control_rate_hz == m.setpoint_rate_hz == 50.0


def test_base_mission_loads(tmp_path):
    m = load_mission(write(tmp_path, BASE))
    assert m.name == "m" and m.origin is None and m.paper_peak_error_m == {}
    np.testing.assert_array_equal(m.gains.k2, np.full(9, 2.0))


@pytest.mark.parametrize("source", SHIPPED + ["BASE"])
def test_derivatives_match_central_differences(source, tmp_path):
    m = load_mission(write(tmp_path, BASE) if source == "BASE" else source)
    h = 1e-4
    for t in np.linspace(0.5, m.duration_s - 0.5, 37):
        q, dq, ddq = m.desired(t)
        qp, dqp, _ = m.desired(t + h)
        qm, dqm, _ = m.desired(t - h)
        np.testing.assert_allclose(dq, (qp - qm) / (2 * h), atol=1e-6, rtol=0)
        np.testing.assert_allclose(ddq, (dqp - dqm) / (2 * h), atol=1e-6, rtol=0)


def test_line_pitch_matches_paper_formulas():
    m = load_mission("line-pitch")
    for t in (0.0, 7.3, 25.0, 50.0, 99.9):
        q, dq, ddq = m.desired(t)
        expected = np.zeros(9)
        expected[[IX["x_F"], IX["z_F"], IX["theta_F"]]] = (
            0.1 * t, 0.5 * math.sin(0.03 * math.pi * t) + 2, 0.02 * math.pi * t)
        expected[[IX["p_F"], IX["q_F"], IX["beta_F"]]] = (1.0, 2.0, math.pi / 4)
        np.testing.assert_allclose(q, expected, atol=1e-12, rtol=0)
        assert dq[IX["z_F"]] == pytest.approx(0.5 * 0.03 * math.pi * math.cos(0.03 * math.pi * t))
        assert dq[IX["theta_F"]] == pytest.approx(0.02 * math.pi)
    assert m.paper_peak_error_m == {"y_F": 0.05, "z_F": 0.05}


def test_circle_yaw_on_radius_4_circle():
    m = load_mission("circle-yaw")
    ts = np.linspace(0, m.duration_s, 401)
    q, dq, _ = m.desired_many(ts)
    np.testing.assert_allclose(np.hypot(q[:, IX["x_F"]], q[:, IX["y_F"]]), 4.0, atol=1e-12)
    np.testing.assert_allclose(q[:, IX["x_F"]], 4 * np.cos(0.01 * np.pi * ts), atol=1e-12)
    np.testing.assert_allclose(q[:, IX["z_F"]], 2.0)
    np.testing.assert_allclose(q[:, IX["psi_F"]], 0.02 * np.pi * ts, atol=1e-12)
    np.testing.assert_allclose(np.hypot(dq[:, IX["x_F"]], dq[:, IX["y_F"]]), 0.04 * np.pi)


@pytest.mark.parametrize("source", SHIPPED + ["BASE"])
def test_desired_many_matches_desired(source, tmp_path):
    m = load_mission(write(tmp_path, BASE) if source == "BASE" else source)
    ts = np.linspace(-1.0, m.duration_s + 1.0, 53)
    many = m.desired_many(ts)
    for k, t in enumerate(ts):
        for a, b in zip(m.desired(t), many):
            np.testing.assert_array_equal(a, b[k])


def test_outside_the_mission_holds_end_pose_with_zero_rates(tmp_path):
    m = load_mission(write(tmp_path, BASE))
    for t, end in ((-3.0, 0.0), (m.duration_s + 3.0, m.duration_s)):
        q, dq, ddq = m.desired(t)
        np.testing.assert_array_equal(q, m.desired(end)[0])
        assert not dq.any() and not ddq.any()


def test_gains_per_variable_table(tmp_path):
    table = "\n".join(f"{v} = {i + 1}" for i, v in enumerate(VARIABLES))
    m = load_mission(write(tmp_path, mutate("k1 = 1.0\n", "") + f"\n[gains.k1]\n{table}\n"))
    np.testing.assert_array_equal(m.gains.k1, np.arange(1.0, 10.0))


def test_malformed_toml_reports_line_and_column(tmp_path):
    msg = load_bad(tmp_path, mutate("assembly_s = 5.0", "assembly_s = 5.0.0"))
    assert "line 3, column" in msg and "malformed TOML" in msg


@pytest.mark.parametrize("old, new, field", [
    ("duration_s", "durration_s", "durration_s"),
    ("rate = 0.2", "rat = 0.2", "formation.x_F.rat"),
    ("omega = 5.0", "omgea = 5.0", "formation.x_F.sin[1].omgea"),
    ("[formation.q_F]", "[formation.r_F]", "formation.r_F"),
])
def test_unknown_key(tmp_path, old, new, field):
    msg = load_bad(tmp_path, mutate(old, new))
    assert f": {field}: unknown key" in msg


def test_missing_shape(tmp_path):
    msg = load_bad(tmp_path, mutate('[formation.q_F]\noffset = 2.0\n', ""))
    assert "formation.q_F: missing required field" in msg


def test_missing_required_top_level_field(tmp_path):
    msg = load_bad(tmp_path, mutate("min_separation_m = 0.5\n", ""))
    assert "min_separation_m: missing required field" in msg


def test_negative_duration(tmp_path):
    msg = load_bad(tmp_path, mutate("duration_s = 20.0", "duration_s = -20.0"))
    assert "duration_s: must be > 0, got -20.0" in msg


def test_p_F_going_nonpositive_names_the_time(tmp_path):
    # p_F = 1 + 2 sin(t) first reaches 0 at t = 7π/6 ≈ 3.665 s; the 0.01 s check first sees 3.67 s.
    msg = load_bad(tmp_path, mutate("amplitude = 0.5, omega = 3.0, phase = 1.0",
                                    "amplitude = 2.0, omega = 1.0, phase = 0.0").replace(
        "offset = 1.5", "offset = 1.0"))
    assert "formation.p_F: p_F = " in msg and "<= 0 at t = 3.67 s" in msg


def test_beta_outside_zero_pi(tmp_path):
    msg = load_bad(tmp_path, mutate('offset = "pi/3"', 'offset = 3.1'))
    assert "formation.beta_F: beta_F = " in msg and "outside (0, pi) at t = " in msg


def test_vehicles_too_close(tmp_path):
    msg = load_bad(tmp_path, mutate("min_separation_m = 0.5", "min_separation_m = 1.2"))
    assert "formation: vehicles 1 and 2 are" in msg and "closer than min_separation_m = 1.2" in msg


@pytest.mark.parametrize("old, new, field", [
    ("k1 = 1.0", "k1 = 0.0", "gains.k1"),
    ("k2 = 2.0", "k2 = -1.0", "gains.k2"),
])
def test_gains_must_be_positive(tmp_path, old, new, field):
    assert f"{field}: must be > 0" in load_bad(tmp_path, mutate(old, new))


def test_per_variable_gain_must_be_positive(tmp_path):
    table = "\n".join(f"{v} = {-1 if v == 'psi_F' else 1}" for v in VARIABLES)
    msg = load_bad(tmp_path, mutate("k2 = 2.0\n", "") + f"\n[gains.k2]\n{table}\n")
    assert "gains.k2.psi_F: must be > 0, got -1.0" in msg


@pytest.mark.parametrize("old, new, field, reason", [
    ("duration_s = 20.0", 'duration_s = "20"', "duration_s", "expected a number, got string"),
    ("k1 = 1.0", "k1 = true", "gains.k1", "expected a number, got boolean"),
    ("omega = 5.0", 'omega = "sqrt(2)"', "formation.x_F.sin[1].omega", "expected a number or"),
    ("omega = 5.0", "omega = \"__import__('os')\"", "formation.x_F.sin[1].omega",
     "expected a number or"),
])
def test_wrong_type(tmp_path, old, new, field, reason):
    assert f"{field}: {reason}" in load_bad(tmp_path, mutate(old, new))


def test_wrong_type_for_a_table(tmp_path):
    text = "landing = 3\n" + mutate("[landing]\ndescend_speed_m_s = 0.5\n", "")
    assert "landing: expected a table, got integer" in load_bad(tmp_path, text)


def test_unknown_mission_name_lists_shipped():
    with pytest.raises(MissionError) as e:
        load_mission("line-pitchh")
    assert "no shipped mission named 'line-pitchh'" in str(e.value)
    assert ", ".join(SHIPPED) in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(MissionError, match="cannot read file"):
        load_mission(tmp_path / "nope.toml")


# ----- honest judging and a safe volume -------------------------------------------------------
@pytest.mark.parametrize("old, new, reason", [
    ("transient_s = 5.0", "transient_s = 5.5", "must be in [0, 0.25 × duration_s = 5 s], got 5.5"),
    ("transient_s = 5.0", "transient_s = 19.99", "got 19.99"),              # judged from one sample
    ("duration_s = 20.0", "duration_s = 2.0", "leaves 76 formation ticks after T0 = 0.5 s"),
])
def test_transient_is_at_most_a_quarter_and_leaves_enough_samples(tmp_path, old, new, reason):
    text = mutate(old, new)
    if new == "duration_s = 2.0":
        text = text.replace("transient_s = 5.0", "transient_s = 0.5")
    msg = load_bad(tmp_path, text)
    assert "transient_s: " in msg and reason in msg


def test_a_formation_below_the_floor_is_refused(tmp_path):
    # the z = -98 m mission a review found accepted: now refused, naming the vehicle and time
    msg = load_bad(tmp_path, mutate("[formation.z_F]\noffset = 3.0", "[formation.z_F]\noffset = -98.0"))
    assert "min_altitude_m: vehicle" in msg and "below the floor of 0.5 m at t = 0.00 s" in msg
    high_floor = BASE.replace("min_separation_m = 0.5", "min_separation_m = 0.5\nmin_altitude_m = 2.5")
    assert "takeoff_altitude_m: 2 m is below min_altitude_m = 2.5 m" in load_bad(tmp_path, high_floor)


def test_a_formation_outside_the_fence_is_refused(tmp_path):
    far = BASE.replace("rate = 0.2", "rate = 6.0")                              # x_F reaches 120 m at 20 s
    msg = load_bad(tmp_path, far)
    assert "max_distance_m: vehicle" in msg and "outside the fence of 100 m" in msg
    assert load_mission(write(tmp_path, far.replace("min_separation_m = 0.5",
                                                    "min_separation_m = 0.5\nmax_distance_m = 200"))).max_distance_m == 200


def test_shortened_keeps_the_transient_honest():
    m = load_mission("circle-yaw")
    short = m.shortened(20.0)
    assert short.duration_s == 20.0 and short.transient_s == 5.0 and m.transient_s == 10.0
    assert m.shortened(500.0).duration_s == 200.0 and m.shortened(500.0).transient_s == 10.0
    with pytest.raises(ValueError, match="duration must be > 0"):
        m.shortened(0.0)


@pytest.mark.parametrize("text, policy", [('"land"', "land"), ('"wait:10"', "wait:10"), ('"wait:0.5"', "wait:0.5")])
def test_on_link_loss_policy(tmp_path, text, policy):
    m = load_mission(write(tmp_path, mutate("min_separation_m = 0.5\n", f"min_separation_m = 0.5\non_link_loss = {text}\n")))
    assert str(m.on_link_loss) == policy
    assert m.on_link_loss.action == policy.split(":")[0]


def test_on_link_loss_defaults_to_land(tmp_path):
    assert load_mission(write(tmp_path, BASE)).on_link_loss == LinkLossPolicy("land", 0.0)


@pytest.mark.parametrize("text", ['"wait"', '"wait:0"', '"wait:-3"', '"wait:nan"', '"wait:1e9"', '"hover"',
                                  '"wait:10s"', "10"])
def test_bad_on_link_loss_is_refused_naming_the_field(tmp_path, text):
    msg = load_bad(tmp_path, mutate("min_separation_m = 0.5\n", f"min_separation_m = 0.5\non_link_loss = {text}\n"))
    assert ": on_link_loss: " in msg and ("wait:S" in msg or "expected a string" in msg), msg
