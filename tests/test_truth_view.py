"""The ground station's view of the SITL ground truth (ground_station.fleets.mavlink.truth_view), without
processes: two moving vehicles with different homes and clocks — one booted 7.31 s later,
one running 2 % slow — put into the fleet frame and taken at the same instants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.mavlink.frames import FleetFrame, ned_to_geodetic
from bridge.zenoh import schemas
from ground_station.fleets.mavlink.truth_view import MAX_GAP_S, TruthView

HOME = (47.397742, 8.545594, 488.0)
ORIGINS = {1: HOME, 2: ned_to_geodetic(25.0, 3.0, -0.5, *HOME)}      # vehicle 2: 3 m east, 25 m north
BOOT = {1: 1000.0, 2: 1007.31}    # wall time each vehicle's clock read 0
RATE = {1: 1.0, 2: 0.98}          # vehicle seconds per wall second: vehicle 2 falls behind


def clock(sysid: int, wall: float) -> float:
    return (wall - BOOT[sysid]) * RATE[sysid]


def wall_of(sysid: int, t: float) -> float:
    return BOOT[sysid] + t / RATE[sysid]


def motion(sysid: int, t: float) -> tuple[np.ndarray, np.ndarray]:
    """True local ENU position and velocity at the vehicle's own time t: a climbing circle, fast
    (1 rad/s) so that the interpolation is put to work."""
    r, om, phase = 1.5, 1.0, 0.7 * sysid
    c, s = math.cos(om * t + phase), math.sin(om * t + phase)
    return (np.array([r * c, r * s, 2.0 + 0.1 * t + 0.2 * math.sin(3 * t)]),
            np.array([-r * om * s, r * om * c, 0.1 + 0.6 * math.cos(3 * t)]))


def sample(sysid: int, t: float, **change) -> schemas.Truth:
    p, v = motion(sysid, t)
    fields = dict(sysid=sysid, t=t, wall=wall_of(sysid, t), origin=ORIGINS[sysid], local_position=tuple(p.tolist()),
                  velocity=tuple(v.tolist()), attitude=(0.0, 0.0, 1.0), body_rates=(0.0, 0.0, 0.0),
                  wind=(0.0, 0.0, 0.0), motor_speeds=(361.0,) * 4)
    return schemas.Truth(**{**fields, **change})


def fleet_position(frame: FleetFrame, sysid: int, t: float) -> np.ndarray:
    return np.array(frame.geodetic_to_enu(*ORIGINS[sysid])) + motion(sysid, t)[0]


@pytest.fixture
def frame_and_view():
    frame = FleetFrame(*HOME)
    # what the bridge knows from HOME_POSITION (1e-7 deg, 1 mm): the frames' offsets to ~1 cm
    rounded = {s: (round(o[0] * 1e7) * 1e-7, round(o[1] * 1e7) * 1e-7, round(o[2] * 1e3) * 1e-3)
               for s, o in ORIGINS.items()}
    offsets = {s: frame.vehicle_origin_offset_enu(*o) for s, o in rounded.items()}
    return frame, TruthView(None, [1, 2], lambda: frame, offsets.get)


def test_two_vehicles_at_one_instant_in_the_fleet_frame(frame_and_view):
    frame, view = frame_and_view
    for s in (1, 2):
        for k in range(600):                      # each on its own 50 Hz grid of its own time
            assert view.add(sample(s, k * 0.02))
    t_ref = np.array([8.5, 8.513, 9.5071, 11.98])        # vehicle 1's clock at four instants
    pos, times = view.positions(t_ref, ref=1)
    t2 = [clock(2, wall_of(1, t)) for t in t_ref]         # vehicle 2's clock at the same instants
    np.testing.assert_allclose(times, np.column_stack([t_ref, t2]), atol=1e-9)
    want = np.array([[fleet_position(frame, s, t) for s, t in ((1, a), (2, b))] for a, b in zip(t_ref, t2)])
    np.testing.assert_allclose(pos, want, atol=1e-6)
    # the exact origin, not HOME_POSITION's rounded one: vehicle 2 really is 3 m east, 25 m north
    assert fleet_position(frame, 2, 0.0) - motion(2, 0.0)[0] == pytest.approx((3.0, 25.0, 0.5), abs=1e-6)


def test_no_truth_outside_the_samples_or_across_a_gap(frame_and_view):
    _, view = frame_and_view
    for t in (1.0, 1.02, 1.04, 1.04 + MAX_GAP_S + 0.02, 1.04 + MAX_GAP_S + 0.04):
        view.add(sample(1, t))
        view.add(sample(2, clock(2, wall_of(1, t))))
    pos, _ = view.positions(np.array([1.01, 1.1, 0.9, 2.0]), ref=1)
    assert np.isfinite(pos[0]).all()
    assert np.isnan(pos[1:]).all()                # in the gap, before the first, after the last


def test_restart_foreign_vehicle_and_unknown_frame(frame_and_view):
    _, view = frame_and_view
    for t in (1.0, 1.02, 1.04):
        view.add(sample(1, t))
    view.add(sample(1, 0.5))                      # its time went back: the vehicle restarted
    assert view.samples(1) == 1
    far = sample(2, 1.0, origin=ned_to_geodetic(60.0, 0.0, 0.0, *HOME))
    assert not view.add(far) and view.refused == 1          # a vehicle 2 whose home is not ours
    assert not view.add(schemas.Truth(**{**schemas.to_builtins(sample(2, 1.0)), "sysid": 3}))   # not in the fleet
    blind = TruthView(None, [1], lambda: None, lambda s: None)
    assert not blind.add(sample(1, 1.0)) and blind.samples(1) == 0   # before the fleet frame is known


def test_flight_times_are_the_reference_clock_and_the_drift_of_the_others_is_reported(frame_and_view):
    """A flight time t is vehicle 1's clock at t + t0[1]; vehicle 2 runs 2 % slow, so at that
    instant its own clock is 2 % of t behind t + t0[2] (t0: both clocks at one wall instant)."""
    frame, view = frame_and_view
    for k in range(300):
        t = 10.0 + 0.02 * k
        view.add(sample(1, t))
        view.add(sample(2, clock(2, wall_of(1, t))))
    t0 = {1: 10.0, 2: clock(2, wall_of(1, 10.0))}
    flight = np.array([0.5, 2.0, 5.9, 7.0])            # the last is past vehicle 1's samples
    pos, figures = view.at_flight_times(flight, t0, ref=1)
    want = np.array([[fleet_position(frame, 1, t0[1] + t), fleet_position(frame, 2, clock(2, wall_of(1, t0[1] + t)))]
                     for t in flight[:3]])
    np.testing.assert_allclose(pos[:3], want, atol=1e-6)
    assert np.isnan(pos[3]).all()
    assert figures["truth_ticks_missing"] == 1
    assert figures["truth_clock_drift_s"] == pytest.approx(0.02 * 5.9, abs=1e-4)
    assert figures["truth_refused"] == 0
