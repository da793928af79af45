"""The compiled kernels (vehicle_sitl.dynamics.physics, formation.kernels) compute what their Python
source computes when interpreted: the same run with NUMBA_DISABLE_JIT=1 in a child process gives
the same bits. That is what lets `mlcs sim` and the SITL vehicles use them without changing any
result (docs/design.md §6, §5.8)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

# A vehicle flying a setpoint through wind with the disturbance observer on (firmware, RK4,
# ground contact, observer), then fk and J⁻¹ of formations of 3, 4 and 9 robots near and at
# gimbal lock, with and without `near`; everything printed as exact float hex.
PROGRAM = r"""
import json, math
import numpy as np
from vehicle_sitl.control.controller import Setpoint
from vehicle_sitl.dynamics.model import Wind, hover_state
from vehicle_sitl.vehicle import SimVehicle
from ground_station.formation import kinematics

v = SimVehicle(hover_state(z=0.0), wind=Wind(mean=(1.0, -0.5, 0.0), gust_sigma=0.4, seed=3))
v.arm(True)
v.setpoint = Setpoint(position=(1.0, 2.0, 1.5), velocity=(0.0, 0.0, 0.0), acceleration=(0.0, 0.0, 0.0), yaw=0.7)
states = []
for k in range(3000):
    v.step()
    if k % 50 == 0:
        states.append([x.hex() for x in v.state] + [x.hex() for x in v.observer.value])
rng = np.random.default_rng(5)
kin = []
for n in (3, 4, 9):
    for theta in (0.3, math.pi / 2, -math.pi / 2 + 1e-9, 1.2):
        q = np.concatenate((rng.normal(size=3), [0.4, theta, -2.0, 1.2, 0.9, 1.1], rng.normal(size=3 * n - 9)))
        xi = kinematics.inverse(q)
        for near in (None, q + 1e-3):
            kin.append([x.hex() for x in kinematics.forward(xi, near=near)])
        kin.append([x.hex() for x in kinematics.jacobian_inverse(q).ravel()])
print(json.dumps({"vehicle": states, "kinematics": kin}))
"""


def _run(disable_jit: bool) -> dict[str, list[list[str]]]:
    env = dict(os.environ, NUMBA_DISABLE_JIT="1" if disable_jit else "0")
    out = subprocess.run([sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=240,
                         check=True)
    return json.loads(out.stdout)


def test_compiled_kernels_give_the_interpreted_bits():
    compiled, interpreted = _run(False), _run(True)
    assert len(compiled["vehicle"]) == 60 and len(compiled["kinematics"]) == 36
    moved = np.array([[float.fromhex(x) for x in row[:3]] for row in compiled["vehicle"]])
    assert np.linalg.norm(moved[-1] - [1.0, 2.0, 1.5]) < 0.2        # it flew to the setpoint
    assert compiled["vehicle"] == interpreted["vehicle"]
    assert compiled["kinematics"] == interpreted["kinematics"]


# Every compiled kernel's signatures after the warm-ups mlcs sim, mlcs sitl and mlcs fly run
# before their clocks, then after flights that take every path (sensed and ideal, observer on
# and off, wind, the ground station's compensation, jacobian measured and desired, landing, a
# spare taking a lost vehicle's vertex).
WARM_PROGRAM = r"""
import json
import numba
from vehicle_sitl.dynamics import physics
from vehicle_sitl.vehicle import warm_up
from ground_station.formation import kernels
from ground_station.planner.mission import load_mission
from ground_station.fleets.sim.fleet import build_simulation
from ground_station.fleets.sim.config import SimConfig

def signatures():
    return {f"{m.__name__}.{n}": [str(s) for s in f.signatures] for m in (physics, kernels)
            for n, f in vars(m).items() if isinstance(f, numba.core.dispatcher.Dispatcher)}

configs = [SimConfig(duration_s=3.0, land=True, sensors="rtk", wind_mean_m_s=1.0, wind_gust_m_s=0.3,
                     drag_kg_s=0.17, compensation="adaptive", jacobian="desired"),
           SimConfig(duration_s=3.0, vehicle_observer=False, noise_m=0.002, latency_s=0.02),
           SimConfig(duration_s=55.0, link_losses=((2, 45.0),))]
names = ("tetrahedron", "circle-yaw", "hexagon-spare")
flights = [build_simulation(load_mission(name), cfg)[0] for name, cfg in zip(names, configs)]
warm_up()
for flight in flights:
    flight.layer.warm_up()
warm = signatures()
for flight in flights:
    flight.run()
print(json.dumps({"warm": warm, "flown": signatures()}))
"""


def test_warm_up_compiles_everything_a_flight_calls():
    """A kernel first compiled mid-flight holds the GIL for seconds (mlcs fly once lost a vehicle
    to offboard loss that way): after the warm-ups, flying must compile nothing more."""
    out = subprocess.run([sys.executable, "-c", WARM_PROGRAM], capture_output=True, text=True, timeout=240,
                         check=True)
    seen = json.loads(out.stdout)
    assert seen["warm"]["vehicle_sitl.dynamics.physics.run_steps"] and seen["warm"]["ground_station.formation.kernels.layer_tick"]
    assert seen["flown"] == seen["warm"]
