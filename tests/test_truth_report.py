"""What a run reports when the vehicles' truth is known (docs/design.md §9): errors from truth,
errors_estimated from what the ground station saw, errors_source saying which; truth found after
the flight (`mlcs fly`) joins the series, NaN where it is missing; the figures draw both."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ground_station.flight.observer import MissionTick
from ground_station.flight.recorder import FlightRecorder, with_truth
from ground_station.flight.series import FormationSeries
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.figures import write_figures
from ground_station.outputs.report import build_report, render_markdown
from ground_station.planner.mission import load_mission

BIAS = np.array([0.0, 0.02, 0.0] * 3)       # what the ground station sees: every robot 20 mm north


def _fly(truth_from: float | None, layer: FormationLayer | None = None) -> tuple:
    """A recorder fed by the real formation layer on circle-yaw for 4 s, the vehicles exactly on
    ξ_d; the ground station sees them BIAS off; truth from mission time `truth_from` (None: never)."""
    m = load_mission("circle-yaw")
    layer = layer or FormationLayer(m, rate_hz=50.0, duration_s=4.0)
    rec = FlightRecorder()
    for j in range(layer.n_ticks):
        xi_true = layer.xi_d[j]
        xi_seen = xi_true + BIAS
        q, cmd = layer.step(j, xi_seen)
        has = truth_from is not None and layer.ts[j] >= truth_from
        rec.on_mission_tick(MissionTick(t=float(layer.ts[j]), j=j, q_d=layer.q_d[j], q=q, xi=xi_seen, command=cmd,
                                        truth=xi_true if has else None,
                                        q_true=layer.formation(j, xi_true) if has else None))
    return m, rec.series()


def test_errors_from_truth_and_estimated_from_what_the_ground_station_saw(tmp_path):
    m, series = _fly(truth_from=0.0)
    rep = build_report(m.name, series, 1.0, paper=m.paper_peak_error_m)
    assert rep["errors_source"] == "truth" and rep["truth_samples"] == rep["samples"] == 151
    assert rep["errors"]["y_F"]["peak"] == pytest.approx(0.0, abs=1e-9)              # on ξ_d exactly
    assert rep["errors_estimated"]["y_F"]["peak"] == pytest.approx(0.02, abs=1e-6)   # the bias seen
    assert rep["vehicles"]["2"]["position"]["rms"] == pytest.approx(0.0, abs=1e-9)
    assert rep["vehicles_estimated"]["2"]["position"]["rms"] == pytest.approx(0.02, abs=1e-9)
    assert set(rep["errors_estimated"]) == set(rep["errors"])
    assert rep["coverage"]["truth"] == 1.0 and set(rep["coverage"]["errors"].values()) == {1.0}
    assert rep["errors_truth_partial"] is None and rep["loss_mission_time_s"] is None
    assert rep["errors_after_loss"] is None and rep["under_covered"] == [] and rep["ok"]
    md = render_markdown(rep)
    assert "## Formation errors after T0 (ground truth)" in md and "as the ground station saw them" in md
    assert "20.00 mm" in md and "RMS (estimated)" in md
    assert [p.name for p in write_figures(tmp_path, series, 1.0)] == \
        ["path3d.png", "position_errors.png", "angle_errors.png", "shape_errors.png"]


def test_truth_found_after_the_flight_from_when_it_came_in():
    """`mlcs fly`: the flight recorded what it saw; the SITL truth, from mission time 2 s on
    (its publisher reached the router late), is attached after the flight. Covering 101 of the
    151 ticks after T0 it does not judge the flight: the errors are what the ground station saw,
    the truth's own figures are kept apart, and report.md says why."""
    m = load_mission("circle-yaw")
    layer = FormationLayer(m, rate_hz=50.0, duration_s=4.0)
    _, seen = _fly(truth_from=None, layer=layer)
    outcome = FlightRecorder().outcome("completed", True, 4.0)
    outcome = dataclasses.replace(outcome, series=seen, performance={"cpu": 1.0})
    truth = seen.xi_d.reshape(-1, 3, 3).copy()
    truth[seen.t < 2.0] = np.nan
    judged = with_truth(outcome, truth, {"truth_ticks_missing": 100}, layer)
    series = judged.series
    assert np.isnan(series.xi[:100]).all() and np.isnan(series.q[:100]).all()
    np.testing.assert_allclose(series.xi[100:], series.xi_d[100:])
    np.testing.assert_allclose(series.xi_meas, seen.xi)
    np.testing.assert_allclose(series.q_meas, seen.q)
    assert judged.performance == {"cpu": 1.0, "truth_ticks_missing": 100}
    rep = build_report(m.name, series, 1.0, paper=m.paper_peak_error_m)
    assert rep["truth_samples"] == 101 and rep["samples"] == 151
    assert rep["coverage"]["truth"] == pytest.approx(101 / 151)
    assert rep["errors_source"] == "telemetry" and rep["errors"] == rep["errors_estimated"]
    assert rep["errors"]["y_F"]["peak"] == pytest.approx(0.02, abs=1e-6)                # the bias seen
    assert rep["errors_truth_partial"]["y_F"]["peak"] == pytest.approx(0.0, abs=1e-9)   # truth, on its ticks
    assert rep["vehicles_truth_partial"]["2"]["position"]["peak"] == pytest.approx(0.0, abs=1e-9)
    assert rep["coverage"]["errors"]["y_F"] == 1.0 and rep["ok"]                      # telemetry covers it all
    md = render_markdown(rep)
    assert "the truth covered only 66.9 % of the mission ticks after T0 (101 of 151)" in md
    assert "on the partial truth (101 of 151 ticks after T0" in md and "errors_truth_partial" in md
    assert with_truth(outcome, None, {}, layer).series is seen                   # a real drone: none


@pytest.mark.parametrize("truth_from, source", [(1.14, "truth"), (1.16, "telemetry")])
def test_truth_judges_the_flight_from_95_percent_of_the_ticks_after_t0(truth_from, source):
    """151 ticks after T0 = 1 s: truth from 1.14 s covers 144 of them (95.4 %), from 1.16 s 143 (94.7 %)."""
    m, series = _fly(truth_from=truth_from)
    rep = build_report(m.name, series, 1.0, paper=m.paper_peak_error_m)
    assert rep["truth_samples"] == (144 if source == "truth" else 143)
    assert rep["errors_source"] == source and rep["ok"]
    assert (rep["errors_truth_partial"] is None) == (source == "truth")
    assert rep["errors"]["y_F"]["peak"] == pytest.approx(0.0 if source == "truth" else 0.02, abs=1e-6)


def test_errors_covering_less_than_95_percent_of_their_ticks_pass_nothing():
    """What the ground station saw, with x_F unknown at 10 of the 151 ticks after T0 (a failed
    fk, say): x_F covers 93.4 %, so its bound is not passed and the flight is not OK; y_F covers
    every tick and passes. Each field's coverage is its own."""
    m, series = _fly(truth_from=None)
    q = series.q.copy()
    q[100:110, 0] = np.nan
    gappy = FormationSeries(t=series.t, q_d=series.q_d, q=q, xi_d=series.xi_d, xi=series.xi)
    rep = build_report(m.name, gappy, 1.0, paper=m.paper_peak_error_m)
    cov = rep["coverage"]
    assert cov["ticks"] == 151 and cov["truth"] is None
    assert cov["errors"]["x_F"] == pytest.approx(141 / 151) and cov["errors"]["y_F"] == 1.0
    assert cov["errors"]["rot"] == 1.0 and set(cov["vehicles"].values()) == {1.0}
    assert rep["errors"]["x_F"]["peak"] == pytest.approx(0.0, abs=1e-9)      # the ticks it has are fine...
    assert rep["passed"] == {"x_F.peak": False, "y_F.peak": True}            # ...but too few of them
    assert rep["under_covered"] == ["x_F"] and not rep["ok"] and rep["invalid_samples"] == 10
    assert "below 95%, so not judged OK: x_F" in render_markdown(rep)
    whole = build_report(m.name, series, 1.0, paper=m.paper_peak_error_m)
    assert whole["passed"] == {"x_F.peak": True, "y_F.peak": True} and whole["ok"] and whole["under_covered"] == []


def test_without_truth_the_errors_are_what_the_ground_station_saw():
    m, series = _fly(truth_from=None)
    assert series.q_meas is None and series.xi_meas is None
    rep = build_report(m.name, series, 1.0)
    assert rep["errors_source"] == "telemetry" and rep["truth_samples"] == 0
    assert rep["errors"] == rep["errors_estimated"] and rep["vehicles"] == rep["vehicles_estimated"]
    assert rep["errors"]["y_F"]["peak"] == pytest.approx(0.02, abs=1e-6)
    md = render_markdown(rep)
    assert "no ground truth was available" in md and "as the ground station saw them" not in md
