"""Flying on after a vehicle is lost: on_loss = "reshape" | "spare" (planner.reshape), in the simulator."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import simulate
from ground_station.flight.observer import FlightObserver
from ground_station.flight.recorder import with_truth
from ground_station.flight.series import FormationSeries
from ground_station.formation.controller import measure
from ground_station.formation.flown import flown_formation
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.report import build_report, error_metrics
from ground_station.outputs.run_folder import write_run
from ground_station.planner.mission import MissionError, load_mission
from ground_station.planner.reshape import keep_out_violation, plan_transfer_of_spare

MISSIONS = Path(__file__).resolve().parents[1] / "ground_station" / "missions"
LOSS_AT_S = 45.0          # flight time: mission time 17.5 s (take-off, 20 s assembly and settling first)
GOAL_M = 0.010


def _flown_after(series, t: float) -> list[int]:
    """Robots (1-based) with a desired position at every tick after mission time t."""
    after = series.t > t
    return [k + 1 for k in range(series.robots) if np.isfinite(series.xi_d[after, 3 * k]).all()]


def _assert_within_goal(mission, series) -> None:
    errors = error_metrics(series, mission.transient_s)["errors"]
    for v in mission.variables:
        limit = GOAL_M if v not in ("phi_F", "theta_F", "psi_F", "beta_F") else GOAL_M / 1.875
        assert errors[v]["peak"] < limit, (v, errors[v])


@pytest.mark.parametrize("lost", [2, 5])
def test_reshape_flies_on_with_five_and_lands_them(lost):
    """A triangle vehicle (2) or a further one (5) lost mid-mission: the other five fly on at once,
    nobody moves out of turn, every vehicle still heard lands and disarms."""
    m = dataclasses.replace(load_mission("hexagon"), on_loss="reshape")
    live = _LiveTicks()
    r = simulate(m, SimConfig(duration_s=50.0, link_losses=((lost, LOSS_AT_S),)), observers=[live])
    out = r.outcome
    assert r.ended == "completed" and out.landed, r.ended
    assert [p["name"] for p in out.phases][-4:] == ["mission", "return", "land", "landed"]
    (reshape,) = out.reshapes
    assert reshape["lost"] == [lost] and reshape["robots_left"] == [lost] and reshape["spares"] == []
    t_loss = reshape["mission_time_s"]
    assert _flown_after(r.series, t_loss) == [k for k in range(1, 7) if k != lost]
    assert any(e["kind"] == "reshape" and "flying on with 5" in e["message"] for e in r.events)
    _assert_within_goal(m, r.series)
    report = build_report(m.name, r.series, m.transient_s)
    assert report["invalid_samples"] == 0 and report["ok"]               # a dropped robot is not a bad sample
    assert [d["sysid"] for d in out.lost] == [lost]
    # live views see the lost vehicle where it was last seen, not on its vertex
    k = lost - 1
    after = [(xi[3 * k:3 * k + 3], xi_d[3 * k:3 * k + 3]) for t, xi, xi_d in live.ticks if t > t_loss + 1.0]
    assert after and np.ptp([p for p, _ in after], axis=0).max() < 0.2             # holding where it was lost
    assert max(float(np.linalg.norm(p - d)) for p, d in after) > 0.5                 # its vertex moved on


class _LiveTicks(FlightObserver):
    """What a live observer (zenoh, Foxglove) is given each mission tick: (t, ξ, ξ_d)."""

    def __init__(self) -> None:
        self.ticks: list[tuple[float, np.ndarray, np.ndarray]] = []

    def on_mission_tick(self, tick) -> None:
        self.ticks.append((tick.t, tick.xi.copy(), tick.command.xi_d.copy()))


def test_after_a_corner_is_lost_the_errors_are_those_of_the_robots_that_fly(tmp_path):
    """Robot 2 (a corner of the triangle) lost: from the loss on, its columns are NaN, the pose
    is fitted to the five robots that fly (moving one moves it), p_F and β_F are undefined, and
    the report keeps the errors before and after the loss apart; `mlcs fly`'s truth path
    (recorder.with_truth) judges the same, whatever the truth says of the lost vehicle."""
    m = dataclasses.replace(load_mission("hexagon"), on_loss="reshape")
    r = simulate(m, SimConfig(duration_s=50.0, link_losses=((2, LOSS_AT_S),)))
    s, layer = r.series, FormationLayer(m, duration_s=50.0)
    t_loss = r.outcome.reshapes[0]["mission_time_s"]
    after = s.t >= t_loss - 1e-9
    for a in (s.xi, s.xi_d, s.xi_meas):
        assert np.isnan(a[after, 3:6]).all() and np.isfinite(a[~after, 3:6]).all()
    for q in (s.q, s.q_meas):
        assert np.isnan(q[after][:, [6, 8]]).all() and np.isfinite(q[after][:, [0, 1, 2, 3, 4, 5, 7, 9]]).all()
    flown = np.array([True, False, True, True, True, True])
    moved_by, old_way = [], []
    for k in np.flatnonzero(after)[::25]:
        j = int(round(s.t[k] / layer.dt))
        np.testing.assert_allclose(s.q[k], flown_formation(s.xi[k], flown, layer.q_d[j], layer.xi_d[j]), atol=1e-12)
        moved = s.xi[k].copy()
        moved[9] += 0.05                                                   # robot 4, no corner
        moved_by.append(flown_formation(moved, flown, layer.q_d[j], layer.xi_d[j])[0] - s.q[k, 0])
        old_way.append(measure(np.where(np.isfinite(s.xi[k]), s.xi[k], layer.xi_d[j]), layer.q_d[j])[0] - s.q[k, 0])
    assert min(moved_by) > 0.005                                           # the pose is the flown robots'
    assert max(np.abs(old_way)) > 1e-5                                     # not the triangle with robot 2 on ξ_d
    files = write_run(tmp_path, m, r.outcome, r.config.conditions())
    rep = json.loads(files["report.json"].read_text())
    assert rep["loss_mission_time_s"] == pytest.approx(t_loss) and rep["ok"] and rep["under_covered"] == []
    assert rep["errors_after_loss"]["p_F"]["peak"] is None and rep["coverage_after_loss"]["errors"]["p_F"] is None
    assert rep["vehicles_after_loss"]["2"]["position"]["peak"] is None
    split = [error_metrics(s, 0.0, (s.t >= m.transient_s) & (s.t < t_loss - 1e-9 if before else after))["errors"]
             for before in (True, False)]
    assert rep["errors_before_loss"]["x_F"]["peak"] == pytest.approx(split[0]["x_F"]["peak"])
    assert rep["errors_after_loss"]["x_F"]["peak"] == pytest.approx(split[1]["x_F"]["peak"])
    assert rep["errors"]["x_F"]["peak"] == pytest.approx(max(split[0]["x_F"]["peak"], split[1]["x_F"]["peak"]))
    assert "## Before and after the first loss (mission time 17.50 s)" in files["report.md"].read_text()
    assert {"position_errors.png", "shape_errors.png"} <= set(files)
    seen = FormationSeries(t=s.t, q_d=s.q_d, q=s.q_meas, xi_d=s.xi_d, xi=s.xi_meas, sp_vel=s.sp_vel, sp_acc=s.sp_acc)
    truth = np.where(np.isfinite(s.xi), s.xi, 1e3).reshape(len(s), 6, 3)   # the lost vehicle's truth: anything
    flown_truth = with_truth(dataclasses.replace(r.outcome, series=seen), truth, {}, layer).series
    np.testing.assert_allclose(flown_truth.q, s.q, atol=1e-12)
    np.testing.assert_array_equal(np.isnan(flown_truth.xi), np.isnan(s.xi))


def test_spare_takes_the_lost_vertex_once_its_way_is_clear():
    m = load_mission("hexagon-spare")
    assert m.vehicles == 7 and m.spares == 1 and m.on_loss == "spare"
    r = simulate(m, SimConfig(duration_s=55.0, link_losses=((2, LOSS_AT_S),)))
    out = r.outcome
    assert r.ended == "completed" and out.landed, r.ended
    (reshape,) = out.reshapes
    (spare,) = reshape["spares"]
    assert spare["robot"] == 2 and spare["vehicle"] == 7
    assert reshape["mission_time_s"] < spare["from_mission_time_s"] < spare["until_mission_time_s"] < 55.0
    assert _flown_after(r.series, spare["until_mission_time_s"]) == [1, 2, 3, 4, 5, 6]   # whole again
    during = (r.series.t > reshape["mission_time_s"]) & (r.series.t < spare["until_mission_time_s"])
    assert not np.isfinite(r.series.xi_d[during, 3:6]).any()                          # robot 2 not judged meanwhile
    assert any(e["kind"] == "spare_in_place" and e["sysid"] == 7 for e in r.events)
    _assert_within_goal(m, r.series)
    # judged on the robots that fly: robot 2's side of the triangle is undefined until the spare is in it
    whole = r.series.t >= spare["until_mission_time_s"] + 0.1
    assert np.isnan(r.series.xi[during, 3:6]).all() and np.isnan(r.series.xi_meas[during, 3:6]).all()
    assert np.isnan(r.series.q[during][:, [6, 8]]).all() and np.isfinite(r.series.q[whole][:, 6:9]).all()
    moving = r.series.t >= spare["from_mission_time_s"]
    assert np.isnan(r.series.xi_d[moving, 18:21]).all()                              # its own place left behind
    rep = build_report(m.name, r.series, m.transient_s)
    assert rep["loss_mission_time_s"] == pytest.approx(reshape["mission_time_s"]) and rep["ok"]
    assert rep["coverage_after_loss"]["errors"]["p_F"] == 1.0 and rep["coverage_after_loss"]["vehicles"]["2"] == 1.0
    assert rep["errors_after_loss"]["p_F"]["peak"] < GOAL_M


def test_a_path_through_the_lost_vehicle_is_refused_and_everyone_lands(tmp_path):
    """A hexagon turning on the spot sweeps its corners through the lost vehicle's last position."""
    text = (MISSIONS / "hexagon.toml").read_text()
    for a, b in (('rate = "0.02*pi"', 'rate = "0.05"'), ('amplitude = 4.0', 'amplitude = 0.0'),
                 ("vehicles = 6\n", 'vehicles = 6\non_loss = "reshape"\n')):
        assert a in text
        text = text.replace(a, b)
    (tmp_path / "turning.toml").write_text(text)
    m = load_mission(tmp_path / "turning.toml")
    r = simulate(m, SimConfig(duration_s=50.0, link_losses=((4, LOSS_AT_S),)))
    assert r.ended.startswith("cannot fly on without the lost vehicle: robot "), r.ended
    assert "where a lost vehicle was last seen" in r.ended and r.outcome.landed


def test_a_transfer_waits_for_the_lost_vertex_to_clear_and_never_starts_on_a_hover():
    m = load_mission("hexagon-spare")
    layer = FormationLayer(m)
    j = 1600                                             # mission time 32 s
    held = layer.xi_d[j, 3:6].copy()                     # robot 2's vehicle lost on its vertex
    flown = set(range(7)) - {1}
    tr = plan_transfer_of_spare(layer.xi_d, layer.dt, j, 6, 1, flown, [held], 1.0)
    assert tr is not None and tr.j0 > j
    assert np.linalg.norm(layer.xi_d[tr.j1, 3:6] - held) >= 1.0    # the vertex has moved off the lost vehicle
    assert np.linalg.norm(layer.xi_d[j + 50, 3:6] - held) < 1.0     # and had not a second after the loss
    hover = np.repeat(layer.xi_d[j:j + 1], 3000, axis=0)   # a formation that never moves on
    assert plan_transfer_of_spare(hover, layer.dt, 0, 6, 1, flown, [held], 1.0) is None
    assert keep_out_violation(hover, layer.ts[:3000], 0, flown, [held], 0.5) is None
    assert "robot 2" in keep_out_violation(hover, layer.ts[:3000], 0, {1}, [held], 0.5)


@pytest.mark.parametrize("edit, field, reason", [
    ("vehicles = 6\n", 'vehicles = 6\non_loss = "spare"\n', "spares >= 1"),
    ("vehicles = 6\n", 'vehicles = 6\nspares = 3\non_loss = "reshape"\n', "at least 4 vehicles"),
    ("vehicles = 6\n", "vehicles = 6\nspares = 4\n", "from 0 to vehicles - 3 = 3"),
    ("vehicles = 6\n", 'vehicles = 6\non_loss = "hover"\n', "land, reshape, spare"),
    ("vehicles = 6\n", 'vehicles = 6\non_loss = "reshape"\non_link_loss = "wait:5"\n', "give one of them"),
])
def test_loss_policies_that_do_not_fit_the_formation_are_refused(tmp_path, edit, field, reason):
    (tmp_path / "m.toml").write_text((MISSIONS / "hexagon.toml").read_text().replace(edit, field, 1))
    with pytest.raises(MissionError) as e:
        load_mission(tmp_path / "m.toml")
    assert reason in str(e.value), str(e.value)


def test_three_vehicles_only_land(tmp_path):
    text = (MISSIONS / "circle-yaw.toml").read_text()
    (tmp_path / "m.toml").write_text(text.replace("[gains]", 'on_loss = "reshape"\n\n[gains]', 1))
    with pytest.raises(MissionError) as e:
        load_mission(tmp_path / "m.toml")
    assert "on_loss" in str(e.value) and 'only "land" applies' in str(e.value), str(e.value)
