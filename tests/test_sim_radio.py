"""The simulated radio of `mlcs sim` (ground_station.fleets.sim.radio): latency both ways, jitter in
order, and telemetry that predicts only from what has arrived."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import SimFleet
from ground_station.fleets.sim.radio import Telemetry
from ground_station.flight.fleet import Target
from vehicle_sitl.dynamics.model import State

DT = 0.005


def test_telemetry_predicts_from_the_arrived_states_own_age():
    tel = Telemetry(0.05, 0.0, DT, noise_m=0.0, predict=True, seed=0)
    for k in range(1, 101):                                              # moving east at 1 m/s
        tel.push((State(x=k * DT, vx=1.0),), k)
    xi = tel.read([State(x=100 * DT, vx=1.0)], 100)
    assert xi[0] == pytest.approx(100 * DT)                              # 90 * DT + 1 m/s * 50 ms
    raw = Telemetry(0.05, 0.0, DT, noise_m=0.0, predict=False, seed=0)
    for k in range(1, 101):
        raw.push((State(x=k * DT, vx=1.0),), k)
    assert raw.read([State()], 100)[0] == pytest.approx(90 * DT)          # 50 ms old


def test_setpoints_reach_the_vehicles_one_latency_late():
    cfg = SimConfig(latency_s=0.05)
    fleet = SimFleet(np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]]), cfg, 50.0, 0.5)
    fleet.arm()
    fleet.start_offboard([Target((p[0], p[1], 0.0), (0.0, 0.0, 0.0), None, 0.0) for p in fleet.pads])
    assert all(v.setpoint is None for v in fleet.vehicles)               # on its way
    fleet.wait_until(0.04)
    assert all(v.setpoint is None for v in fleet.vehicles)
    fleet.wait_until(0.06)
    assert all(v.setpoint is not None for v in fleet.vehicles)           # arrived at 50 ms
    instant = SimFleet(np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]]), SimConfig(), 50.0, 0.5)
    instant.arm()
    instant.start_offboard([Target((p[0], p[1], 0.0), (0.0, 0.0, 0.0), None, 0.0) for p in instant.pads])
    assert all(v.setpoint is not None for v in instant.vehicles)
