"""The flight sequence's logic (ground_station.flight.sequence) flown on the in-process fleet: phases,
the tick grid, a lost vehicle, a stop request, a stalled ground station. No network, seconds."""

from __future__ import annotations

import numpy as np
import pytest

from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import SimFleet, build_simulation, run_simulation
from ground_station.flight.assignment import AssignedFleet
from ground_station.flight.observer import FlightObserver
from ground_station.planner.mission import load_mission

PHASES = ["connect", "health", "arm", "takeoff", "assemble", "mission", "return", "land", "landed"]


def _fly(mission: str = "circle-yaw", observers=(), **cfg):
    config = SimConfig(**cfg)
    flight, fleet = build_simulation(load_mission(mission), config, observers)
    return flight, fleet, run_simulation(flight, fleet, config).outcome


def _on_ground_disarmed(fleet: SimFleet, sysid: int) -> bool:
    v = fleet.vehicles[sysid - 1]
    return not v.armed and v.state.z < 0.05


def test_a_completed_flight_goes_through_every_phase_on_the_tick_grid():
    flight, fleet, out = _fly("positioning", duration_s=5.0)
    assert out.ended == "completed" and out.landed
    assert [p["name"] for p in out.phases] == PHASES
    starts = [p["start_s"] for p in out.phases]
    assert starts == sorted(starts) and all(p["end_s"] >= p["start_s"] for p in out.phases)
    dt = flight.layer.dt
    assert out.mission_start_s == pytest.approx(round(out.mission_start_s / dt) * dt, abs=1e-12)
    assert out.series.t[0] == 0.0 and out.series.t[-1] == pytest.approx(5.0)
    assert np.allclose(np.diff(out.series.t), dt)                      # no tick skipped or repeated
    assert all(_on_ground_disarmed(fleet, s) for s in fleet.sysids)
    np.testing.assert_allclose(np.array(out.pads), fleet.pads)         # landed where it took off
    for s in fleet.sysids:
        v = fleet.vehicles[s - 1].state
        assert np.hypot(v.x - out.pads[s - 1][0], v.y - out.pads[s - 1][1]) < 0.05


def test_a_lost_vehicle_aborts_the_mission_and_the_others_land():
    flight, fleet, out = _fly("circle-yaw", duration_s=30.0, link_losses=((2, 30.0),))
    assert out.ended == "vehicle 2 lost during mission"
    assert [(d["sysid"], d["phase"], d["t_s"]) for d in out.lost] == [(2, "mission", 30.0)]
    assert out.lost[0]["mission_time_s"] == pytest.approx(30.0 - out.mission_start_s)
    assert [p["name"] for p in out.phases][-1] == "safe-state"
    assert any(e["kind"] == "vehicle_lost" and e["sysid"] == 2 for e in out.events)
    assert _on_ground_disarmed(fleet, 1) and _on_ground_disarmed(fleet, 3)
    lost = fleet.vehicles[1]
    assert lost.armed and lost.state.z > 1.5                            # its own failsafe holds it
    assert not out.landed
    assert out.series.t[-1] == pytest.approx(30.0 - out.mission_start_s - flight.layer.dt)


class _StopAt(FlightObserver):
    """Requests a stop (as the CLIs' signal handlers do) once the mission has flown `t` s."""

    def __init__(self, t: float) -> None:
        self.t, self.flight = t, None

    def on_mission_tick(self, tick) -> None:
        if tick.t >= self.t:
            self.flight.request_stop("interrupted by SIGTERM")


def test_a_stop_request_ends_the_mission_and_lands_everyone():
    stop = _StopAt(5.0)
    config = SimConfig(duration_s=60.0)
    flight, fleet = build_simulation(load_mission("circle-yaw"), config, [stop])
    stop.flight = flight
    out = run_simulation(flight, fleet, config).outcome
    assert out.ended == "interrupted by SIGTERM" and out.landed
    assert out.series.t[-1] == pytest.approx(5.0)                        # stopped at the next tick
    assert [p["name"] for p in out.phases][-2:] == ["mission", "safe-state"]
    assert all(_on_ground_disarmed(fleet, s) for s in fleet.sysids)


class _StallingFleet(SimFleet):
    """A ground station that stalls once: at flight time `at`, the vehicles fly on for `ticks`
    control ticks before the sequence gets to run again."""

    stall_at, stall_ticks = 37.5, 10                     # mission time 15 s

    def wait_until(self, t: float) -> bool:
        super().wait_until(t)
        if self.stall_at is not None and t >= self.stall_at:
            self.stall_at = None
            for _ in range(self.stall_ticks):
                self._advance()
        return True


def test_a_late_tick_flies_the_tick_of_now_without_replaying_the_missed_ones():
    config = SimConfig(duration_s=30.0)
    flight, fleet = build_simulation(load_mission("circle-yaw"), config)
    stalling = _StallingFleet(fleet.pads, config, 1.0 / flight.layer.dt, 0.5)
    flight.fleet = AssignedFleet(stalling)
    out = run_simulation(flight, stalling, config).outcome
    assert out.ended == "completed"
    gaps = np.diff(out.series.t) / flight.layer.dt
    assert np.count_nonzero(np.abs(gaps - 1.0) > 1e-6) == 1              # exactly one jump ...
    assert gaps.max() == pytest.approx(_StallingFleet.stall_ticks + 1)   # ... over the stalled ticks
    assert out.series.t[-1] == pytest.approx(30.0)                       # and the mission still ends on time
    after_t0 = out.series.t >= 10.0
    assert np.abs(out.series.q_tilde[after_t0, :3]).max() < 0.003       # flown on without a kick (0.9 mm unstalled)


def test_estimates_too_uncertain_for_the_formation_are_refused_before_arming():
    """Standalone GPS (σ ≈ 3 m) cannot keep a 2 m triangle 0.5 m apart: refused on the ground;
    RTK (σ ≈ 2.5 cm) flies the same mission."""
    _, gps_fleet, gps = _fly("circle-yaw", duration_s=12.0, sensors="gps")
    assert gps.ended.startswith("position estimates too uncertain for this formation")
    assert not any(v.armed for v in gps_fleet.vehicles) and len(gps.series) == 0
    _, _, rtk = _fly("circle-yaw", duration_s=12.0, sensors="rtk")
    assert rtk.ended == "completed"
