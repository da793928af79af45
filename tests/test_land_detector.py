"""The land detector (vehicle_sitl.control.land_detector): PX4's three stages, then a sensed vehicle's
touchdown as its autopilot decides it (never the physics' contact flag), in the commander and
in the in-process fleet."""

from __future__ import annotations

import math

import pytest

from bridge.mavlink.px4 import Mode
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import SimFleet
from vehicle_sitl.autopilot.commander import Commander, Home
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.controller import Setpoint
from vehicle_sitl.control.land_detector import TRIG_TIME_S, LandDetector, LandInputs
from vehicle_sitl.control.sensors import PRESETS
from vehicle_sitl.vehicle import SimVehicle

ON_GROUND = LandInputs(armed=True, thrust=0.0, velocity=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), descent_asked=True)
FLYING = LandInputs(armed=True, thrust=1.0, velocity=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), descent_asked=False)
STEP = 0.02                           # PX4's land detector runs at 50 Hz


def _run(det: LandDetector, u: LandInputs, t0: float, seconds: float) -> list[tuple[float, bool, bool, bool]]:
    out = []
    for k in range(round(seconds / STEP)):
        t = t0 + k * STEP
        det.update(t, u)
        out.append((t, det.ground_contact, det.maybe_landed, det.landed))
    return out


def _first(rows, stage: int) -> float:
    return next(r[0] for r in rows if r[stage])


def test_each_stage_follows_the_last_after_a_third_of_the_trigger_time():
    det = LandDetector()
    assert det.landed                                               # it boots on its pad
    _run(det, FLYING, 0.0, 1.0)
    assert not (det.ground_contact or det.maybe_landed or det.landed)
    rows = _run(det, ON_GROUND, 10.0, 2.0)
    third = TRIG_TIME_S / 3.0
    assert _first(rows, 1) == pytest.approx(10.0 + third, abs=STEP)
    assert _first(rows, 2) == pytest.approx(10.0 + 2 * third, abs=STEP)
    assert _first(rows, 3) == pytest.approx(10.0 + 3 * third, abs=STEP)


@pytest.mark.parametrize("change", [{"thrust": 0.35}, {"velocity": (0.0, 0.0, -0.3)}, {"velocity": (1.6, 0.0, 0.0)},
                                    {"descent_asked": False}])
def test_without_any_one_condition_there_is_no_ground_contact(change):
    """Thrust above 30 % of its range, moving down faster than LNDMC_Z_VEL_MAX, sideways faster
    than LNDMC_XY_VEL_MAX, or no descent asked for: never contact, however long."""
    det = LandDetector()
    _run(det, FLYING, 0.0, 1.0)
    rows = _run(det, LandInputs(**{**ON_GROUND.__dict__, **change}), 1.0, 5.0)
    assert not any(r[1] or r[3] for r in rows)


def test_maybe_landed_needs_minimal_thrust_no_rotation_no_fall_and_a_failed_condition_leaves_at_once():
    det = LandDetector()
    _run(det, FLYING, 0.0, 1.0)
    rows = _run(det, LandInputs(**{**ON_GROUND.__dict__, "thrust": 0.2}), 1.0, 3.0)      # low, not minimal
    assert rows[-1][1] and not any(r[2] for r in rows)
    rows = _run(det, LandInputs(**{**ON_GROUND.__dict__, "rates": (0.4, 0.0, 0.0)}), 4.0, 3.0)  # 23 °/s
    assert not any(r[2] for r in rows)
    rows = _run(det, LandInputs(**{**ON_GROUND.__dict__, "felt": 1.0}), 4.0, 3.0)                # falling
    assert rows[-1][1] and not any(r[2] for r in rows)
    _run(det, ON_GROUND, 7.0, 2.0)
    assert det.landed
    _run(det, FLYING, 9.0, STEP)                                    # the thrust rises: taking off
    assert not (det.ground_contact or det.maybe_landed or det.landed)


def test_landed_widens_the_movement_thresholds_and_disarmed_is_landed():
    det = LandDetector()
    _run(det, FLYING, 0.0, 1.0)
    _run(det, ON_GROUND, 1.0, 2.0)
    assert det.landed
    _run(det, LandInputs(**{**ON_GROUND.__dict__, "velocity": (0.0, 0.0, 0.5), "rates": (0.6, 0.0, 0.0)}), 3.0, 1.0)
    assert det.landed                                              # 2.5× once maybe landed: 0.62 m/s, 50 °/s
    _run(det, FLYING, 4.0, 1.0)
    _run(det, LandInputs(**{**FLYING.__dict__, "armed": False}), 5.0, STEP)
    assert not det.landed
    _run(det, LandInputs(**{**FLYING.__dict__, "armed": False}), 5.0 + STEP, 2.0)
    assert det.landed


def _landing(preset: str) -> tuple[SimVehicle, list[tuple[float, bool, bool]]]:
    """A sensed vehicle hovering at 1 m told to descend at 0.5 m/s (PX4's AUTO.LAND): rows
    (time, physics contact, what its autopilot believes) every step."""
    v = SimVehicle(sensors=PRESETS[preset], sensor_seed=3)
    while v.time < 2.0:
        v.step()
    v.arm(True)
    v.setpoint = Setpoint(position=(0.0, 0.0, 1.0), yaw=0.0)
    while v.time < 12.0:
        v.step()
        assert not v.touched_down or v.time < 2.2          # off the ground once the thrust rose
    v.setpoint = Setpoint(position=(0.0, 0.0, None), velocity=(0.0, 0.0, -0.5), yaw=0.0)
    rows = []
    while v.time < 20.0:
        v.step()
        rows.append((v.time, v.on_ground, v.touched_down))
    return v, rows


@pytest.mark.parametrize("preset", ["mocap", "rtk"])
def test_a_sensed_vehicle_knows_it_landed_a_second_or_so_after_it_touched_down(preset):
    """Never before the touchdown (+ LNDMC_TRIG_TIME), and within 2 s of it (measured 1.1 s: the
    three stages and the thrust falling to its least)."""
    v, rows = _landing(preset)
    touchdown = next(t for t, contact, _ in rows if contact)
    believed = next(t for t, _, landed in rows if landed)
    assert touchdown + TRIG_TIME_S - 0.05 <= believed < touchdown + 2.0, (touchdown, believed)
    assert v.land_detector.landed and v.on_ground


def test_the_commander_lands_and_disarms_on_the_land_detector():
    """AUTO.LAND with rtk: EXTENDED_SYS_STATE says ON_GROUND only once the detector has it (plus
    the commander's 0.5 s dwell), and COM_DISARM_LAND later it disarms."""
    vehicle = SimVehicle(state=SimVehicle().state._replace(psi=math.pi / 2), sensors=PRESETS["rtk"], sensor_seed=4)
    commander = Commander(vehicle, Params(1), Home(47.397742, 8.545594, 488.0))
    seen: list[tuple[float, bool, bool, bool]] = []

    def run(seconds: float) -> None:
        for k in range(int(seconds * 200)):
            vehicle.step()
            if k % 4 == 0:
                commander.update()
                seen.append((vehicle.time, vehicle.on_ground, commander.landed, vehicle.armed))
    run(1.5)
    assert commander.arm() == 0 and commander.takeoff(1.0) == 0
    run(10.0)
    assert commander.mode.label == "AUTO.LOITER" and not commander.landed
    seen.clear()
    assert commander.request_mode(Mode.LAND) == 0
    run(10.0)
    touchdown = next(t for t, contact, _, _ in seen if contact)
    landed = next(t for t, _, said, _ in seen if said)
    disarmed = next(t for t, _, _, armed in seen if not armed)
    assert touchdown + TRIG_TIME_S + 0.5 - 0.05 <= landed < touchdown + 3.0
    assert disarmed == pytest.approx(landed + Params(1)["COM_DISARM_LAND"] - 0.5, abs=0.05)


def test_the_in_process_fleet_lands_a_sensed_fleet_on_its_land_detectors():
    fleet = SimFleet([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]], SimConfig(sensors="mocap", seed=1), 50.0, 0.5)
    fleet.wait_healthy()
    fleet.arm()
    fleet.take_off(1.0)
    fleet.wait(10.0)
    assert fleet.airborne()
    fleet.land(fleet.sysids)
    for _ in range(20 * 50):
        if fleet.landed(fleet.sysids):
            break
        fleet.wait(0.02)
    assert fleet.landed(fleet.sysids) and not fleet.airborne()
    assert all(v.on_ground and v.land_detector.landed for v in fleet.vehicles)
