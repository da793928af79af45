"""The vehicle's disturbance observer (vehicle_sitl.dynamics.disturbance): it measures drag and wind, and
the controller with it holds position where the paper's saturated loops are blown away."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vehicle_sitl.control.controller import DEFAULT_GAINS, Setpoint
from vehicle_sitl.dynamics.model import ArDroneParams, Wind, hover_state, with_drag
from vehicle_sitl.vehicle import SimVehicle

DRAG = 0.17
NO_OBSERVER = dataclasses.replace(DEFAULT_GAINS, disturbance_tau_s=0.0)


def _hover(seconds: float, wind: Wind, gains=DEFAULT_GAINS) -> tuple[SimVehicle, np.ndarray]:
    params = with_drag(ArDroneParams(), DRAG)
    v = SimVehicle(state=hover_state(0.0, 0.0, 2.0, params=params), params=params, wind=wind, gains=gains)
    v.arm(True)
    v.on_ground = False
    v.setpoint = Setpoint(position=(0.0, 0.0, 2.0), yaw=0.0)
    track = []
    for _ in range(int(seconds * 200)):
        v.step()
        track.append((v.state.x, v.state.y, v.state.z))
    return v, np.array(track)


def test_the_observer_measures_the_drag_of_a_steady_wind():
    v, _ = _hover(10.0, Wind(mean=(3.0, -1.0, 0.0)))
    s = v.state
    expected = [DRAG / v.params.m * (w - vel) for w, vel in zip((3.0, -1.0, 0.0), (s.vx, s.vy, s.vz))]
    assert v.observer.value == pytest.approx(expected, abs=0.01)       # 1.19 and -0.40 m/s²
    calm, _ = _hover(3.0, Wind())
    assert np.abs(calm.observer.value).max() < 1e-3


def test_with_it_the_vehicle_holds_in_a_wind_its_loops_alone_cannot_hold():
    _, held = _hover(20.0, Wind(mean=(3.0, 0.0, 0.0)))
    _, blown = _hover(20.0, Wind(mean=(3.0, 0.0, 0.0)), NO_OBSERVER)
    after = slice(10 * 200, None)                                        # after the first 10 s
    assert np.abs(held[after, 0]).max() < 0.01                           # 1.2 m/s² of drag held
    assert blown[after, 0].max() > 0.3                                   # saturated at k1 + integral limit


def test_it_rejects_gusts_better_than_the_loops_alone():
    gust = dict(mean=(1.0, 0.0, 0.0), gust_sigma=0.75, seed=4)
    _, with_it = _hover(60.0, Wind(**gust))
    _, without = _hover(60.0, Wind(**gust), NO_OBSERVER)
    rms = lambda t: float(np.sqrt(np.mean(np.sum(t[2000:, :2] ** 2, axis=1))))  # noqa: E731
    assert rms(with_it) < 0.6 * rms(without), (rms(with_it), rms(without))
