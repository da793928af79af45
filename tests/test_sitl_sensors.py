"""`mlcs sitl --sensors`: the vehicle reports its estimate and EKF2's accuracy on the wire, never
the truth; the same seed draws the same errors as an in-process vehicle (what `mlcs sim` flies).
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest

from bridge.mavlink.frames import enu_to_ned
from vehicle_sitl.autopilot.commander import Home
from vehicle_sitl.cli import _config, add_arguments, main
from vehicle_sitl.control.sensors import PRESETS
from vehicle_sitl.dynamics.model import ModelError, State
from vehicle_sitl.runner import VehicleConfig
from vehicle_sitl.testing.sitl_fleet import mav, streaming_client
from vehicle_sitl.testing.sitl_wire import collect
from vehicle_sitl.vehicle import SimVehicle

pytestmark = pytest.mark.usefixtures("split_fleet_lines")
STEP_MS = 5        # the 200 Hz physics step


def _twin_estimates(seed: int, steps: list[int]) -> dict[int, tuple[tuple[float, float, float], tuple[float, float]]]:
    """(estimate, σ) of an in-process RTK vehicle idle at home, facing north as `mlcs sitl`'s
    instance 0 (the accelerometer's bias turns with the body), after each number of steps."""
    v = SimVehicle(state=State(psi=VehicleConfig(0, Home(0.0, 0.0, 0.0)).yaw_enu), sensors=PRESETS["rtk"],
                   sensor_seed=seed, model_error=ModelError.drawn(5.0, seed))
    out = {}
    for k in range(1, max(steps) + 1):
        v.step()
        if k in steps:
            out[k] = (v.estimate[:3], v.estimate_sigma)
    return out


@pytest.mark.timeout(90)
def test_rtk_vehicle_reports_its_estimate_and_accuracy_never_the_truth(fleet_factory):
    """Idle on its pad the vehicle is at (0, 0, 0): LOCAL_POSITION_NED is its estimation error.
    It is an RTK-sized error, equal to the in-process vehicle's of the same seed (instance 0 of
    --seed 3), and ESTIMATOR_STATUS carries that vehicle's σ."""
    fleet = fleet_factory(1, speed_factor=4, extra=["--sensors", "rtk", "--seed", "3"])
    c = streaming_client(fleet, 0)
    try:
        assert c.wait_healthy(10)
        got = collect(c, {"LOCAL_POSITION_NED", "ESTIMATOR_STATUS", "GPS_RAW_INT"}, sim_s=3.0)
    finally:
        c.close()
    lpos, status, gps = got["LOCAL_POSITION_NED"], got["ESTIMATOR_STATUS"], got["GPS_RAW_INT"]
    assert len(lpos) >= 100 and len(status) >= 2 and gps
    steps = {round(m.time_boot_ms / STEP_MS): m for m in lpos}
    steps_status = {round(m.time_usec / (1000 * STEP_MS)): m for m in status}
    twin = _twin_estimates(3, sorted(set(steps) | set(steps_status)))

    for k, m in steps.items():
        assert (m.x, m.y, m.z) == pytest.approx(enu_to_ned(*twin[k][0]), abs=1e-6)
    rtk = PRESETS["rtk"]
    err = np.array([(m.x, m.y, m.z) for m in lpos])
    sigma = np.array([rtk.horizontal.sigma_m] * 2 + [rtk.vertical.sigma_m])
    assert np.all(np.abs(err).max(axis=0) < 4 * sigma), err.max(axis=0)
    assert 0.2 < np.sqrt(np.mean((err / sigma) ** 2)) < 2.0
    assert np.all(err.std(axis=0) > 0.0)               # a live estimate, not a constant

    for k, m in steps_status.items():
        sx, sz = twin[k][1]
        assert m.pos_horiz_accuracy == pytest.approx(math.sqrt(2) * sx, rel=1e-6)
        assert m.pos_vert_accuracy == pytest.approx(sz, rel=1e-6)
        assert math.sqrt(2) * rtk.horizontal.bias_m < m.pos_horiz_accuracy < math.sqrt(2) * rtk.horizontal.sigma_m
    assert gps[-1].fix_type == mav.GPS_FIX_TYPE_RTK_FIXED and (gps[-1].h_acc, gps[-1].v_acc) == (16, 22)


def test_sensors_flag_and_seed_per_instance():
    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg = _config(p.parse_args(["--sensors", "gps", "--seed", "5"]), 2)
    assert (cfg.sensors, cfg.seed, cfg.sensor_seed) == ("gps", 5, 7)
    assert _config(p.parse_args([]), 0).sensors == "ideal"
    with pytest.raises(SystemExit) as exc:
        main(["--sensors", "lidar"])
    assert exc.value.code == 2
