"""The sensor presets (vehicle_sitl.control.sensors) produce fixes with their own numbers.

Every source of every preset is checked for what its fixes are: the rate (exact spacing), the
latency (a fix is the truth at the instant it was taken, delivered delay_s later), the white
noise σ, and the bias: its σ and its correlation time τ. Statistics are over many fixes or over
many seeds (independent sensors); each tolerance is about 4 standard errors of its estimate,
given next to it.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vehicle_sitl.control.sensors import (
    PRESETS,
    Accelerometer,
    FixSensor,
    FixSource,
    GaussMarkov,
    Gyroscope,
    Sensors,
    normal_stream,
    sensor_preset,
    specific_force,
)
from vehicle_sitl.dynamics.physics import G

SOURCES = {"mocap": PRESETS["mocap"].horizontal,
           "rtk-horizontal": PRESETS["rtk"].horizontal, "rtk-vertical": PRESETS["rtk"].vertical,
           "gps-horizontal": PRESETS["gps"].horizontal, "gps-barometer": PRESETS["gps"].vertical,
           "compass": PRESETS["gps"].heading}


def _ramp(t: float) -> tuple[float, float, float]:
    """A true position moving at 1, -2 and 0.5 m/s: a fix taken late shows it at once."""
    return 1.0 * t, -2.0 * t, 0.5 * t


def _errors(source: FixSource, seed: int, times: np.ndarray) -> np.ndarray:
    """(fixes, 2) fix − truth of a two-axis sensor stepped at `times` (each taking one fix)."""
    sensor = FixSensor(source, (0, 1), normal_stream(seed, 1), t0=float(times[0]))
    fixes = [f for t in times for f in sensor.step(float(t), _ramp(float(t)))]
    last = float(times[-1]) + source.delay_s
    fixes += sensor.step(last, _ramp(last))
    return np.array([np.subtract(f.position, _ramp(f.taken_at)[:2]) for f in fixes[:len(times)]])


def test_presets_are_within_the_published_ranges():
    assert PRESETS["ideal"].ideal and PRESETS["ideal"].numbers() == {"preset": "ideal"}
    mocap, rtk, gps = (PRESETS[n] for n in ("mocap", "rtk", "gps"))
    assert mocap.horizontal.sigma_m == pytest.approx(0.001, rel=0.05) and 100 <= mocap.horizontal.rate_hz <= 200
    assert 0.01 <= rtk.horizontal.sigma_m <= 0.02 and 0.02 <= rtk.vertical.sigma_m <= 0.03
    assert 5 <= rtk.horizontal.rate_hz <= 10 and rtk.horizontal.delay_s == 0.110   # EKF2_GPS_DELAY
    assert 1.0 <= gps.horizontal.sigma_m <= 2.5 and gps.horizontal.rate_hz == 5.0
    assert gps.horizontal.bias_m > 3 * gps.horizontal.noise_m      # mostly a slow wander
    assert gps.vertical.device.startswith("barometer")
    assert rtk.numbers()["horizontal"]["noise_m"] == 0.010
    assert mocap.heading.rate_hz == mocap.horizontal.rate_hz and mocap.heading.bias_m == 0.0     # the rigid body
    assert rtk.heading is gps.heading and rtk.heading.device.startswith("magnetometer")
    assert rtk.numbers()["heading"]["noise_deg"] == 0.9 and rtk.numbers()["imu"]["accel_bias_mg"] == 3.0
    assert all(PRESETS[n].imu.gyro_noise_density == math.radians(0.005) for n in ("mocap", "rtk", "gps"))
    with pytest.raises(ValueError, match="ideal, mocap, rtk, gps"):
        sensor_preset("lidar")


@pytest.mark.parametrize("name", SOURCES)
def test_fixes_come_at_the_rate_and_are_the_truth_when_taken_delivered_delay_later(name):
    exact = dataclasses.replace(SOURCES[name], noise_m=0.0, bias_m=0.0)
    sensor = FixSensor(exact, (0, 1, 2), normal_stream(1, 1))
    fixes, arrived_at = [], []
    for k in range(2001):                               # 10 s on the 200 Hz physics grid
        t = k * 0.005
        for f in sensor.step(t, _ramp(t)):
            fixes.append(f)
            arrived_at.append(t)
    taken = np.array([f.taken_at for f in fixes])
    assert len(fixes) == pytest.approx(10.0 * exact.rate_hz - exact.delay_s * exact.rate_hz, abs=1.0)
    assert np.allclose(np.diff(taken), 1.0 / exact.rate_hz, atol=1e-9)
    assert np.allclose(np.array(arrived_at) - taken, exact.delay_s, atol=1e-9)
    assert np.allclose([f.position for f in fixes], [_ramp(t) for t in taken], atol=1e-12)


@pytest.mark.parametrize("name", SOURCES)
def test_white_noise_has_the_presets_sigma(name):
    """Consecutive fixes differ by the white noise (and the little the bias moved in between):
    Var(e[k+1] − e[k]) = 2σ_w² + 2σ_b²(1 − exp(−Δ/τ)). 20 000 differences: 1 % standard error."""
    src = SOURCES[name]
    period = 1.0 / src.rate_hz
    e = _errors(src, seed=7, times=np.arange(10_000) * period)
    expected = 2 * src.noise_m ** 2 + 2 * src.bias_m ** 2 * (1 - math.exp(-period / src.bias_tau_s))
    assert np.var(np.diff(e, axis=0)) == pytest.approx(expected, rel=0.04)


@pytest.mark.parametrize("name", SOURCES)
def test_total_error_has_the_presets_sigma_over_sensors(name):
    """Over 4000 sensors (seeds) one fix each: σ² = σ_w² + σ_b² (8000 errors: 1.6 % on σ²)."""
    src = SOURCES[name]
    e = np.concatenate([_errors(src, seed, np.array([0.0])) for seed in range(4000)])
    assert np.mean(e) == pytest.approx(0.0, abs=4 * src.sigma_m / math.sqrt(e.size))
    assert np.var(e) == pytest.approx(src.sigma_m ** 2, rel=0.065)


@pytest.mark.parametrize("name", SOURCES)
def test_bias_wanders_with_the_presets_sigma_and_tau(name):
    """The bias alone (white noise off), over 3000 sensors: σ_b² at a fix, and the correlation
    of two fixes τ apart is exp(−1) (6000 pairs: σ² ± 1.8 %, correlation ± 0.011)."""
    src = dataclasses.replace(SOURCES[name], noise_m=0.0)
    pairs = np.concatenate([_errors(src, seed, np.array([0.0, src.bias_tau_s])).T for seed in range(3000)])
    assert np.var(pairs) == pytest.approx(src.bias_m ** 2, rel=0.078)
    assert np.corrcoef(pairs[:, 0], pairs[:, 1])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.05)


def test_gauss_markov_is_stationary_and_exact_for_any_step():
    """Stepped in 1 s or in one 10 s step, the process has σ and correlation exp(−dt/τ)
    (5000 processes each: σ ± 0.7 %, correlation ± 0.012)."""
    fine, coarse = [], []
    for seed in range(5000):
        fine_p = GaussMarkov(2.0, 10.0, normal_stream(seed, 9))
        coarse_p = GaussMarkov(2.0, 10.0, normal_stream(seed + 100_000, 9))
        start_f, start_c = fine_p.value, coarse_p.value
        for _ in range(10):
            fine_p.advance(1.0)
        fine.append((start_f, fine_p.value))
        coarse.append((start_c, coarse_p.advance(10.0)))
    for pairs in (np.array(fine), np.array(coarse)):
        assert np.std(pairs) == pytest.approx(2.0, rel=0.03)
        assert np.corrcoef(pairs.T)[0, 1] == pytest.approx(math.exp(-1.0), abs=0.045)  # ± 0.012


def test_accelerometer_adds_a_flight_bias_and_white_noise_of_its_density():
    """σ = N·√f per sample for the MPU-6000's 400 µg/√Hz at 200 Hz (0.055 m/s²), uncorrelated,
    around a bias that stays for the flight; the biases of 2000 accelerometers have the preset's
    σ (3 mg ± 3 %)."""
    imu = PRESETS["rtk"].imu
    acc = Accelerometer(imu.accel_noise_density, imu.accel_bias, 200.0, normal_stream(3, 0))
    samples = np.array([acc.measure((1.0, -2.0, 0.5)) for _ in range(20_000)]) - (1.0, -2.0, 0.5) - acc.bias
    assert acc.sigma == pytest.approx(400e-6 * 9.80665 * math.sqrt(200.0))
    assert np.std(samples) == pytest.approx(acc.sigma, rel=0.015)
    assert np.abs(np.mean(samples, axis=0)).max() < 4 * acc.sigma / math.sqrt(20_000)
    assert abs(np.corrcoef(samples[:-1, 0], samples[1:, 0])[0, 1]) < 0.03
    biases = np.array([Accelerometer(0.0, imu.accel_bias, 200.0, normal_stream(s, 0)).bias for s in range(2000)])
    assert np.std(biases) == pytest.approx(3e-3 * 9.80665, rel=0.03)


def test_gyroscope_bias_wanders_and_its_noise_has_the_preset_density():
    """White noise σ = 0.005 °/s/√Hz·√200 per sample; the bias is a Gauss–Markov process of σ
    0.02 °/s and τ 300 s: over 1000 gyroscopes it has that σ (± 7 %: 3 standard errors), and
    after 60 s it has moved by σ·√(2(1 − e^(−60/300))) = 0.6 σ RMS."""
    imu = PRESETS["mocap"].imu
    g = Gyroscope(imu, 200.0, normal_stream(5, 3))
    b0 = g.bias
    samples = np.array([g.measure((0.1, 0.2, -0.3)) for _ in range(20_000)]) - (0.1, 0.2, -0.3)
    assert g.sigma == pytest.approx(math.radians(0.005) * math.sqrt(200.0))
    assert np.std(np.diff(samples, axis=0)) / math.sqrt(2.0) == pytest.approx(g.sigma, rel=0.02)
    assert np.abs(np.mean(samples[:2000], axis=0) - b0).max() < 0.3 * imu.gyro_bias   # in 10 s it barely moved
    starts, moves = [], []
    for seed in range(1000):
        gyro = Gyroscope(dataclasses.replace(imu, gyro_noise_density=0.0), 10.0, normal_stream(seed, 3))
        start = gyro.bias[0]
        for _ in range(600):
            gyro.measure((0.0, 0.0, 0.0))
        starts.append(start)
        moves.append(gyro.bias[0] - start)
    assert imu.gyro_bias == pytest.approx(math.radians(0.02)) and imu.gyro_bias_tau_s == 300.0
    assert np.std(starts) == pytest.approx(imu.gyro_bias, rel=0.07)
    assert np.sqrt(np.mean(np.square(moves))) == pytest.approx(
        imu.gyro_bias * math.sqrt(2.0 * (1.0 - math.exp(-60.0 / 300.0))), rel=0.07)


@pytest.mark.parametrize("angles", [(0.0, 0.0, 0.0), (0.2, -0.1, 1.0), (-0.25, 0.25, -2.5)])
def test_specific_force_is_the_body_frame_thrust_and_drag(angles):
    """At rest the accelerometer reads g upwards in the body; flying, the world acceleration
    a = R f − g ẑ of the force it reads."""
    phi, theta, psi = angles
    rest = specific_force((0.0, 0.0, 0.0), phi, theta, psi)
    assert math.hypot(*rest) == pytest.approx(G)
    assert rest == pytest.approx((-G * math.sin(theta), G * math.cos(theta) * math.sin(phi),
                                  G * math.cos(theta) * math.cos(phi)))
    a = np.array([0.7, -1.2, 0.4])
    f = specific_force(a, phi, theta, psi)
    r = Rotation.from_euler("ZYX", [psi, theta, phi]).as_matrix()
    assert r @ np.array(f) - (0.0, 0.0, G) == pytest.approx(a)


def test_the_same_seed_draws_the_same_errors():
    def first_fixes(seed: int) -> list:
        s, here = Sensors(PRESETS["rtk"], seed, 200.0), (0.0, 0.0, 0.0)
        assert s.horizontal.step(0.0, here) == [] and s.vertical.step(0.0, here) == []  # in flight
        return s.horizontal.step(0.2, here) + s.vertical.step(0.2, here)
    assert len(first_fixes(5)) == 2
    assert first_fixes(5) == first_fixes(5)
    assert first_fixes(5) != first_fixes(6)
    with pytest.raises(ValueError):
        Sensors(PRESETS["ideal"], 0, 200.0)
