"""The attitude estimator (vehicle_sitl.control.attitude) and the vehicles that fly on it.

First the filter alone, fed exact or seeded sensors: its frames, its levelling and at-rest gyro
calibration, the aided tilt correction (a tilt error is taken out at the rate ATT_W_ACC says,
and the position estimate is told exactly what was taken), the heading correction (never tilts).
Then vehicles with sensors: they fly on the estimated attitude, which is not the truth, by the
amounts the sensors imply.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_estimator import hold

from vehicle_sitl.control.attitude import W_ACC, W_HEADING, AttitudeEstimator, quaternion_from_euler
from vehicle_sitl.control.sensors import PRESETS, specific_force
from vehicle_sitl.dynamics.physics import G

DT = 0.005
LEVEL = specific_force((0.0, 0.0, 0.0), 0.0, 0.0, 0.0)      # at rest or hovering level: g along body z
STILL = (0.0, 0.0, 0.0)


def _estimator(phi: float = 0.0, theta: float = 0.0, psi: float = 0.0) -> AttitudeEstimator:
    att = AttitudeEstimator(DT)
    att.tilt_known = True
    att.heading_fix(psi)
    att.q = quaternion_from_euler(phi, theta, psi)
    return att


@pytest.mark.parametrize("angles", [(0.0, 0.0, 0.0), (0.2, -0.1, 1.0), (-0.3, 0.25, -2.9)])
def test_quaternion_euler_and_rotations_agree_with_scipy(angles):
    att = _estimator(*angles)
    assert att.euler() == pytest.approx(angles, abs=1e-12)
    r = Rotation.from_euler("ZYX", angles[::-1]).as_matrix()
    v = (0.3, -1.2, 2.0)
    assert att.to_world(v) == pytest.approx(r @ v, abs=1e-12)
    assert att._to_body(v) == pytest.approx(r.T @ v, abs=1e-12)


def test_first_accelerometer_sample_levels_it_bias_and_all():
    """On its pad the estimator takes its tilt from the specific force it reads: an accelerometer
    bias b tilts it by b/g, which is the tilt its position estimate will agree with."""
    att = AttitudeEstimator(DT)
    bias = (0.03, -0.02, 0.0)
    att.update(STILL, np.add(LEVEL, bias), STILL, at_rest=True)
    phi, theta, _ = att.euler()
    assert att.tilt_known and not att.heading_known and not att.ready
    assert theta == pytest.approx(-math.atan2(0.03, G), abs=1e-4) and phi == pytest.approx(math.atan2(-0.02, G), abs=1e-4)


def test_at_rest_the_gyro_bias_is_the_mean_rate_and_the_tilt_is_levelled():
    """Disarmed and still, a 2° tilt error is levelled at ATT_W_ACC (e^-2 after 10 s: 0.27°) and
    the bias estimate is the mean of the readings (PX4's gyro_calibration)."""
    att = _estimator(phi=math.radians(2.0))
    bias = (0.004, -0.002, 0.001)
    rng = np.random.default_rng(1)
    readings = bias + 0.01 * rng.standard_normal((2000, 3))
    for w in readings:
        att.update(tuple(w), LEVEL, STILL, at_rest=True)
    assert att.bias == pytest.approx(tuple(readings.mean(axis=0)), abs=1e-12)
    assert math.degrees(att.euler()[0]) == pytest.approx(2.0 * math.exp(-W_ACC * 10.0), abs=0.03)


def test_in_flight_a_tilt_error_is_taken_out_and_the_position_estimate_told_what_was_taken():
    """Hovering level with the estimate 1° off in roll: the acceleration error the position
    estimate sees is δ × F; each step's turn removes W_ACC·dt of it, and the change in the
    measured acceleration is what update says it took out (the position estimate stops counting
    it) plus what the gyro-bias integral, learning from the same correction, turns."""
    att = _estimator(phi=math.radians(1.0))
    errors = []
    for _ in range(int(5.0 / DT)):
        force_world = att.to_world(LEVEL)
        error = (force_world[0], force_world[1], force_world[2] - G)        # R̂f − Rf, the truth level
        taken = att.update(STILL, LEVEL, error, at_rest=False)
        by_bias = np.cross(np.multiply(att.to_world(att.rates), DT), force_world)   # the learnt bias's turn
        change = np.subtract(att.to_world(LEVEL), force_world)
        expected = np.add(taken, by_bias)                                # to first order in the turn
        assert np.abs(change - expected).max() < 1e-4 * np.linalg.norm(expected)
        errors.append(math.degrees(att.euler()[0]))
    assert errors[0] == pytest.approx(1.0 * (1 - W_ACC * DT), rel=1e-3)
    # the gyro-bias integral joins in: 5 s later the error is below the proportional term's e^-1
    assert 0.0 < errors[-1] < 1.0 * math.exp(-W_ACC * 5.0)


def test_the_heading_fix_turns_only_the_yaw():
    """0.2 rad of yaw error decays at ATT_W_EXT_HDG (20 s: e^-2); roll and pitch stay."""
    att = _estimator(phi=0.1, theta=-0.05, psi=0.3)
    for k in range(4000):
        if k % 2 == 0:
            att.heading_fix(0.5)
        att.update(STILL, specific_force((0.0, 0.0, 0.0), 0.1, -0.05, 0.0), STILL, at_rest=True)
    phi, theta, psi = att.euler()
    assert psi == pytest.approx(0.5 - 0.2 * math.exp(-W_HEADING * 20.0), abs=2e-3)
    assert (phi, theta) == pytest.approx((0.1, -0.05), abs=2e-3)


def _fly(preset: str, seed: int) -> np.ndarray:
    """test_estimator.hold at 1 m for 30 s: rows (true φ, θ, ψ, estimated φ, θ, ψ) after 10 s."""
    return hold(PRESETS[preset], seed, 30.0, z=1.0, after_s=10.0,
                row=lambda v: (v.state.phi, v.state.theta, v.state.psi, v.estimate.phi, v.estimate.theta,
                               v.estimate.psi))[1]


def test_vehicles_fly_on_an_estimated_attitude_with_the_sensors_errors():
    """mocap: heading from the rigid body (0.15° noise, no bias), so yaw is held on truth
    (measured within 0.03°); rtk: a compass with a 2° σ bias, so the *estimate* holds yaw 0 and
    the truth is off by the bias (seed 2: 1.2° on average). Tilt: the estimate is never the
    truth, and stays close to it (measured 0.08-0.14° RMS, 0.19° at most)."""
    mocap, rtk = _fly("mocap", 2), _fly("rtk", 2)
    for rows in (mocap, rtk):
        tilt_error = np.degrees(rows[:, 3:5] - rows[:, 0:2])
        assert np.all(np.sqrt(np.mean(tilt_error ** 2, axis=0)) < 0.4)
        assert np.all(np.abs(tilt_error).max(axis=0) > 0.01)                # estimated, not copied
        assert np.abs(np.degrees(rows[:, 5])).max() < 0.2                   # the estimate holds yaw 0
    assert np.abs(np.degrees(mocap[:, 2])).max() < 0.1
    assert np.abs(np.degrees(rtk[:, 2])).mean() > 0.6                        # the compass's bias, flown
