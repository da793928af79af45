"""The mission's on_link_loss policy (issue 9) on the in-process fleet: a vehicle whose link
drops out mid-mission, then "land" or "wait:S" (hold everyone, re-assemble on q_d(now), resume).
No network, seconds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import build_simulation, run_simulation
from ground_station.flight.observer import FlightObserver
from ground_station.planner.mission import LinkLossPolicy, load_mission

LOST_AT = 40.0         # flight time; circle-yaw's mission starts at 22.5 s


class _Setpoints(FlightObserver):
    def __init__(self) -> None:
        self.t: list[float] = []
        self.velocity: list[np.ndarray] = []

    def on_setpoints(self, t, sysids, targets) -> None:
        self.t.append(t)
        self.velocity.append(np.array([tg.velocity for tg in targets]))


def _fly(policy: str, outages, duration_s: float = 60.0, observers=()):
    mission = dataclasses.replace(load_mission("circle-yaw"), on_link_loss=LinkLossPolicy.parse(policy))
    config = SimConfig(duration_s=duration_s, link_outages=tuple(outages))
    flight, fleet = build_simulation(mission, config, observers)
    return flight, fleet, run_simulation(flight, fleet, config).outcome


def _phases(out) -> list[str]:
    return [p["name"] for p in out.phases]


def test_wait_holds_everyone_then_reassembles_on_the_moving_formation_and_completes():
    sp = _Setpoints()
    flight, fleet, out = _fly("wait:10", [(2, LOST_AT, 2.0)], observers=[sp])
    assert out.ended == "completed" and out.landed
    assert _phases(out)[5:] == ["mission", "hold", "reassemble", "mission", "return", "land", "landed"]
    [lost] = out.lost
    assert lost["sysid"] == 2 and lost["t_s"] == LOST_AT
    assert LOST_AT + 2.0 <= lost["restored_t_s"] <= LOST_AT + 2.0 + 0.6          # heard, then 0.5 s confirmed
    t = out.series.t
    gap = np.flatnonzero(np.diff(t) > 1.5 * flight.layer.dt)
    assert len(gap) == 1                                                      # no mission ticks while waiting
    assert t[gap[0]] == pytest.approx(lost["mission_time_s"] - flight.layer.dt)
    assert t[gap[0] + 1] == pytest.approx(lost["resumed_mission_time_s"])     # resumed on the mission's clock
    assert t[-1] == pytest.approx(60.0)
    resumed = lost["resumed_mission_time_s"]
    err = np.abs(out.series.q_tilde[:, :3])
    assert err[t >= resumed].max() < 0.015                                    # joined the moving formation
    assert err[t >= resumed + 1.0].max() < 0.006                              # and tracks it (≈ 4 mm)
    ts, v = np.array(sp.t), np.array(sp.velocity)
    back_at = out.mission_start_s + resumed
    merging = (ts > lost["restored_t_s"]) & (ts <= back_at + 1.0)           # through the merge into the mission
    steps = np.abs(np.diff(v[merging], axis=0)).max()
    assert 0.0 < steps < 0.03, steps     # no velocity step, only the layer's feedback (the mission's start: 0.2 m/s)
    assert all(not fleet.vehicles[i].armed for i in range(3))


def test_wait_gives_up_after_S_seconds_and_lands_everyone_the_lost_one_when_it_is_back():
    _, fleet, out = _fly("wait:3", [(2, LOST_AT, 10.0)])
    assert out.ended == "vehicle 2 not heard again within 3 s (on_link_loss = wait:3)"
    assert _phases(out)[-3:] == ["mission", "hold", "safe-state"]
    kinds = [e["kind"] for e in out.events]
    assert kinds.index("abort") < kinds.index("link_restored")               # landed once heard again
    assert out.landed and all(not v.armed for v in fleet.vehicles)


def test_land_after_a_2s_outage_lands_everyone_and_the_lost_vehicle_once_it_is_back():
    _, fleet, out = _fly("land", [(2, LOST_AT, 2.0)])
    assert out.ended == "vehicle 2 lost during mission"
    assert "hold" not in _phases(out) and out.landed
    assert [e["sysid"] for e in out.events if e["kind"] == "link_restored"] == [2]
    assert all(not v.armed for v in fleet.vehicles)


def test_a_second_vehicle_lost_while_waiting_aborts():
    _, _, out = _fly("wait:10", [(2, LOST_AT, 2.0), (3, LOST_AT + 1.0, 100.0)])
    assert out.ended == "vehicle 3 lost during hold"
    assert [d["sysid"] for d in out.lost] == [2, 3]


def test_when_the_missions_time_runs_out_while_waiting_the_formation_returns_and_lands():
    flight, _, out = _fly("wait:10", [(2, 22.5 + 27.0, 2.0)], duration_s=30.0)
    assert out.ended == "completed" and out.landed
    assert "mission_time_up" in [e["kind"] for e in out.events]
    assert _phases(out)[-5:] == ["hold", "reassemble", "return", "land", "landed"]
    assert out.series.t[-1] < 27.0
