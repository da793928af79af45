"""The position estimator (vehicle_sitl.control.estimator) and the vehicles that fly on it.

The filter is first run on a known motion (a 1 m/s circle climbing and sinking), its
accelerometer and fixes drawn by the presets' sensors, with no vehicle in the loop: how much of
the fixes' noise it removes, whether the σ it reports is its real error, and what fusing each
fix at the time it was taken buys over fusing it as if it were current. Then the vehicles:
`ideal` flies the truth exactly; with sensors the controller, the commander and the in-process
fleet's telemetry all work on the estimate while the truth stays apart.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ground_station.cli import sim as sim_cli
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import SimFleet
from vehicle_sitl.autopilot.commander import Commander, Home
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.controller import Setpoint
from vehicle_sitl.control.estimator import PositionEstimator
from vehicle_sitl.control.sensors import PRESETS, SensorPreset, Sensors, specific_force
from vehicle_sitl.dynamics.model import ModelError, State
from vehicle_sitl.dynamics.physics import G
from vehicle_sitl.runner import VehicleConfig
from vehicle_sitl.vehicle import SimVehicle

HZ = 200.0
DT = 1.0 / HZ


def _circle(t: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Position and velocity of the test motion: 1 m/s around a 1 m circle, z 2 ± 0.5 m."""
    return ((math.cos(t), math.sin(t), 2.0 + 0.5 * math.sin(0.5 * t)),
            (-math.sin(t), math.cos(t), 0.25 * math.cos(0.5 * t)))


def _track(preset: SensorPreset, seed: int, seconds: float, as_current: bool = False) -> np.ndarray:
    """Rows (t, estimate − truth (3), σ_xy, σ_z) at every physics step of the test motion, the
    accelerometer (with its bias) level and the attitude known. `as_current`: every fix is fused
    as if it had been taken when it arrived."""
    sensors = Sensors(preset, seed, HZ)
    p, v = _circle(0.0)
    est = PositionEstimator(preset, HZ, p, v)
    rows = []
    for k in range(1, int(round(seconds * HZ)) + 1):
        t = k * DT
        p, v1 = _circle(t)
        fx, fy, fz = sensors.accelerometer.measure(specific_force([(b - a) / DT for a, b in zip(v, v1)], 0.0, 0.0, 0.0))
        est.predict((fx, fy, fz - G))                       # level, the attitude known: the world frame
        v = v1
        for f in sensors.horizontal.step(t, p, v):
            est.fuse_horizontal(f._replace(taken_at=f.arrives_at) if as_current else f)
        for f in sensors.vertical.step(t, p, v):
            est.fuse_vertical(f._replace(taken_at=f.arrives_at) if as_current else f)
        rows.append((t, *np.subtract(est.position, p), *est.sigma))
    return np.array(rows)


def _white_only(preset: SensorPreset) -> SensorPreset:
    """The preset without its fixes' bias: what a filter can remove is the white noise."""
    return dataclasses.replace(preset, horizontal=dataclasses.replace(preset.horizontal, bias_m=0.0),
                               vertical=dataclasses.replace(preset.vertical, bias_m=0.0))


def _rms(rows: np.ndarray, after_s: float) -> np.ndarray:
    """RMS of estimate − truth per axis after a time."""
    return np.sqrt(np.mean(rows[rows[:, 0] >= after_s, 1:4] ** 2, axis=0))


@pytest.mark.parametrize("name, ratio", [("mocap", 0.35), ("rtk", 0.6)])
def test_filter_error_is_well_below_the_fix_noise(name, ratio):
    """Measured over 30 s: mocap 0.27-0.31 of the fixes' 1 mm, rtk 0.42-0.51 (the filter also
    learns the accelerometer's bias, which the test's accelerometer has)."""
    preset = _white_only(PRESETS[name])
    rows = _track(preset, seed=1, seconds=30.0)
    noise = np.array([preset.horizontal.noise_m] * 2 + [preset.vertical.noise_m])
    assert np.all(_rms(rows, 5.0) < ratio * noise), _rms(rows, 5.0) / noise


@pytest.mark.parametrize("name", ["mocap", "rtk", "gps"])
def test_reported_sigma_is_the_actual_error(name):
    """Over 150 sensors (seeds), at 2 s and 3 s, the error normalised by the reported σ has mean
    square 1 (0.91-0.98 measured; ± 0.07 standard error, the bias being one draw per seed)."""
    z2 = []
    for seed in range(150):
        rows = _track(PRESETS[name], seed, 3.0)
        for k in (399, 599):
            z2.append((rows[k, 1:4] / rows[k, [4, 4, 5]]) ** 2)
    nees = np.mean(z2, axis=0)
    assert np.all((0.7 < nees) & (nees < 1.3)), nees


def test_delayed_fusion_beats_fusing_the_fix_as_if_it_were_current():
    """RTK's fixes are 110 ms old when they arrive; at 1 m/s that is 11 cm. Fused when taken the
    error is ≈ 4 mm (x, y); fused as if current the estimate lags ≈ 10 cm behind (z: 6 against
    25 mm)."""
    preset = _white_only(PRESETS["rtk"])
    delayed = _rms(_track(preset, 2, 20.0), 5.0)
    as_current = _rms(_track(preset, 2, 20.0, as_current=True), 5.0)
    assert np.all(delayed[:2] < 0.006) and np.all(as_current[:2] > 0.08)
    assert np.all(delayed[:2] < 0.1 * as_current[:2]), (delayed, as_current)
    assert delayed[2] < 0.4 * as_current[2], (delayed, as_current)      # z moves at 0.25 m/s only


def test_before_its_first_fix_the_estimator_says_it_knows_nothing():
    est = PositionEstimator(PRESETS["rtk"], HZ, (1.0, 2.0, 0.0))
    assert est.position == (1.0, 2.0, 0.0) and est.sigma[0] > 100.0
    assert est.axes[0].fuse(1.0, 0.0) is False and est.axes[0].dropped == 1   # a fix from the future


def hold(preset: SensorPreset, seed: int, seconds: float = 40.0, z: float = 2.0, after_s: float = 15.0,
         row=lambda v: (*v.state[:3], *v.estimate[:3])) -> tuple[SimVehicle, np.ndarray]:
    """A vehicle 2 s on its pad (its gyroscope calibrates at rest), then asked to hold (0, 0, z)
    at yaw 0: `row(vehicle)` at every step after `after_s` (default: truth x, y, z, estimate
    x, y, z)."""
    v = SimVehicle(sensors=preset, sensor_seed=seed)
    while v.time < 2.0:
        v.step()
    v.arm(True)
    v.setpoint = Setpoint(position=(0.0, 0.0, z), yaw=0.0)
    rows = []
    while v.time < seconds:
        v.step()
        if v.time > after_s:
            rows.append(row(v))
    return v, np.array(rows)


def test_ideal_sensors_fly_the_truth_exactly():
    v, rows = hold(PRESETS["ideal"], 0, 20.0)
    assert v.estimate is v.state and v.estimate_sigma is None
    assert np.array_equal(rows[:, :3], rows[:, 3:])


def test_rtk_hover_stays_within_a_few_cm_on_truth():
    """Measured: within 3.2 cm horizontally and 4.1 cm vertically of the setpoint over 25 s, 2.5
    cm RMS (RTK's fixes: 1.1 cm and 2.2 cm per axis; attitude estimated from an MPU-6000 class
    IMU and a compass; 2.3, 2.6 and 2.0 cm with the attitude known); the truth is not the
    estimate."""
    v, rows = hold(PRESETS["rtk"], 0)
    off = rows[:, :3] - (0.0, 0.0, 2.0)
    assert np.hypot(off[:, 0], off[:, 1]).max() < 0.04 and np.abs(off[:, 2]).max() < 0.05
    assert np.sqrt(np.mean(np.sum(off ** 2, axis=1))) < 0.03
    gap = np.sqrt(np.mean((rows[:, 3:] - rows[:, :3]) ** 2, axis=0))
    sx, sz = v.estimate_sigma
    assert np.all(gap > 0.3 * np.array([sx, sx, sz])) and np.all(gap < 2.0 * np.array([sx, sx, sz]))


def test_the_controller_holds_its_estimate_not_the_truth():
    """With standalone GPS (seed 4: its error is 3 m) the estimate stays within 0.3 m of the
    setpoint horizontally and 5 cm vertically (measured 0.26 m, 5.1 cm) and the truth is off by
    the estimate's error."""
    _, rows = hold(PRESETS["gps"], 4, 30.0)
    truth, est = rows[:, :3], rows[:, 3:]
    assert np.hypot(est[:, 0], est[:, 1]).max() < 0.4 and np.abs(est[:, 2] - 2.0).max() < 0.07
    assert np.hypot(*(est - truth)[:, :2].T).mean() > 1.0
    assert np.allclose(truth.mean(axis=0) - (0.0, 0.0, 2.0), -(est - truth).mean(axis=0), atol=0.3)


def test_take_off_and_hold_decide_on_the_estimate():
    """The commander's take-off ends when the *estimate* reaches its altitude; the truth is then
    off by the barometer's error (seed 1: 0.6 m; PX4 likewise knows only its EKF)."""
    vehicle = SimVehicle(state=State(psi=math.pi / 2), sensors=PRESETS["gps"], sensor_seed=1)
    commander = Commander(vehicle, Params(1), Home(47.397742, 8.545594, 488.0))
    steps = 0

    def run(seconds: float) -> None:
        nonlocal steps
        for _ in range(int(seconds * HZ)):
            vehicle.step()
            steps += 1
            if steps % 4 == 0:
                commander.update()
    run(1.5)
    assert commander.arm() == 0 and commander.takeoff(2.0) == 0
    run(15.0)
    assert commander.mode.label == "AUTO.LOITER"
    assert abs(vehicle.estimate.z - 2.0) < 0.05
    assert abs(vehicle.state.z - vehicle.estimate.z) > 0.1
    assert commander.geodetic()[2] == pytest.approx(488.0 + vehicle.estimate.z)


# ----- in `mlcs sim` ------------------------------------------------------------------------------
PADS = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])


def _estimates(fleet: SimFleet) -> np.ndarray:
    return np.array([v.estimate[:3] for v in fleet.vehicles])


def test_sim_fleet_observes_the_estimates_and_knows_their_accuracy():
    fleet = SimFleet(PADS, SimConfig(sensors="rtk", seed=3), tick_hz=50.0, land_speed_m_s=0.5)
    fleet.arm()
    fleet.take_off(1.0)
    fleet.wait(8.0)
    observed, truth = fleet.observe(), fleet.truth()
    assert np.array_equal(observed, _estimates(fleet))
    assert np.array_equal(truth, [v.state[:3] for v in fleet.vehicles])
    rtk = PRESETS["rtk"]
    sigma = np.array([rtk.horizontal.sigma_m] * 2 + [rtk.vertical.sigma_m])
    assert np.all(np.abs(observed - truth) < 4 * sigma) and np.all(observed != truth)
    sx, sz = np.array([v.estimate_sigma for v in fleet.vehicles]).T
    assert np.allclose(fleet.position_accuracy(), np.sqrt(2 * sx ** 2 + sz ** 2))
    assert fleet.position_accuracy().shape == (3,)
    assert np.all(fleet.position_accuracy() < np.linalg.norm(sigma))


def test_sim_fleet_delays_the_estimates_it_observes():
    """With 40 ms latency (two 50 Hz ticks) and no prediction the fleet sees the estimates of
    two ticks ago."""
    fleet = SimFleet(PADS, SimConfig(sensors="rtk", latency_s=0.04, prediction=False), 50.0, 0.5)
    fleet.arm()
    fleet.take_off(1.0)
    seen = []
    for _ in range(200):
        fleet.wait(0.02)
        seen.append(_estimates(fleet))
    assert np.array_equal(fleet.observe(), seen[-3])


def test_sim_vehicles_are_seeded_like_mlcs_sitl_instances():
    """Vehicle i of a simulation with seed S draws the sensor errors of `mlcs sitl --seed S`
    instance i: an in-process vehicle with sensor seed S + i."""
    fleet = SimFleet(PADS, SimConfig(sensors="gps", seed=5), 50.0, 0.5)
    fleet.wait(0.5)
    for i, p in enumerate(PADS):
        twin = SimVehicle(state=State(x=float(p[0]), y=float(p[1])), sensors=PRESETS["gps"], sensor_seed=5 + i)
        for _ in range(100):
            twin.step()
        assert twin.estimate[:3] == fleet.vehicles[i].estimate[:3]


def test_ideal_sim_fleet_observes_the_truth_and_has_no_accuracy():
    fleet = SimFleet(PADS, SimConfig(), 50.0, 0.5)
    fleet.arm()
    fleet.take_off(1.0)
    fleet.wait(3.0)
    assert np.array_equal(fleet.observe(), fleet.truth()) and fleet.position_accuracy() is None


def test_sensors_are_a_condition_of_the_run():
    rtk = SimConfig(sensors="rtk").conditions()["sensors"]
    assert rtk["preset"] == "rtk" and rtk["horizontal"]["noise_m"] == 0.010
    assert rtk["vertical"]["delay_s"] == 0.110 and rtk["accel_noise_ug_per_rt_hz"] == 400.0
    assert SimConfig().conditions()["sensors"] == {"preset": "ideal"}
    with pytest.raises(ValueError, match="unknown sensor preset"):
        SimConfig(sensors="lidar")
    assert sim_cli._config(sim_cli._parser().parse_args(["circle-yaw", "--sensors", "mocap"])).sensors == "mocap"
    with pytest.raises(SystemExit):
        sim_cli._parser().parse_args(["circle-yaw", "--sensors", "lidar"])


def test_model_errors_are_a_condition_and_the_same_in_mlcs_sim_and_mlcs_sitl():
    """With sensors every vehicle flies a plant ±5 % off its nominal model unless --model-error
    says otherwise; vehicle i of `mlcs sim --seed S` flies the plant of `mlcs sitl --seed S`
    instance i; with ideal sensing the plant is the model."""
    rtk = SimConfig(sensors="rtk", seed=3).conditions(4)["model_error"]
    assert rtk["pct"] == 5.0 and sorted(rtk["vehicles"]) == ["1", "2", "3", "4"]
    assert len({tuple(v.values()) for v in rtk["vehicles"].values()}) == 4
    assert all(abs(x) <= 5.0 for v in rtk["vehicles"].values() for x in v.values())
    assert SimConfig().conditions()["model_error"]["vehicles"]["1"] == ModelError().as_dict()
    assert SimConfig(sensors="mocap", model_error_pct=0.0).model_error(0) == ModelError()
    with pytest.raises(ValueError, match="model error"):
        SimConfig(model_error_pct=-1.0)
    parsed = sim_cli._config(sim_cli._parser().parse_args(["circle-yaw", "--sensors", "rtk", "--model-error", "2"]))
    assert parsed.model_error_percent == 2.0
    fleet = SimFleet(PADS, SimConfig(sensors="rtk", seed=3), 50.0, 0.5)
    for i, v in enumerate(fleet.vehicles):
        sitl = VehicleConfig(instance=i, home=Home(47.397742, 8.545594, 488.0), seed=3, sensors="rtk")
        assert v.model_error == sitl.model_error == SimConfig(sensors="rtk", seed=3).model_error(i)
        assert v.plant == sitl.model_error.plant(v.params) and v.plant != v.params
