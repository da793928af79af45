"""The in-process simulator flies every shipped mission within its bounds; the run folder and
report.json have the agreed shape; `mlcs sim` refuses bad and unsafe missions.

Bounds (peak after the mission's transient T0, true positions, ideal conditions):
- line-pitch and circle-yaw: the paper's (|ỹ_F|, |z̃_F| < 50 mm; |x̃_F|, |ỹ_F| < 250 mm) and our
  goal of 5× better than the paper's tightest figure, 10 mm, on every position and shape length
  (reached: < 1 mm on both, see benchmarks/sim_speed.py).
- positioning, figure-eight, breathing-triangle: the paper gives no number; we hold them to the same
  10 mm / 0.5° goal. Measured: positioning 5.7 mm at T0 = 15 s (still converging from 1.4 m
  away, the tail is the vehicles' integral terms), figure-eight 3.2 mm (fastest mission,
  0.5 m/s), breathing-triangle 1.3 mm on p_F, q_F.
- drag 0.17 + 50 ms latency (predicted) + 1 mm noise: 25 mm (measured ≈ 8 mm; drag dominates).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground_station.environment import SeparationError
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import simulate
from ground_station.flight.series import FormationSeries
from ground_station.outputs.report import build_report, error_metrics
from ground_station.outputs.run_log import read_timeseries
from ground_station.planner.mission import load_mission
from ground_station.planner.trajectory import VARIABLES

ROOT = Path(__file__).resolve().parents[1]
GOAL_M = 0.010          # 5× better than the paper's 50 mm
GOAL_ROT = np.radians(0.5)


def _fly(name: str, quick: bool = False, **cfg):
    """Fly a shipped mission in the simulator; `quick` assembles in 5 s instead of the mission's
    15 (for tests of conditions, not of the assembly: the mission itself is unchanged)."""
    m = load_mission(name)
    if quick:
        m = dataclasses.replace(m, assembly_s=5.0)
    cfg.setdefault("land", False)
    r = simulate(m, SimConfig(**cfg))
    assert r.ended == "completed", r.ended
    return m, r, error_metrics(r.series, m.transient_s)["errors"]


def _peak(errors, key):
    return errors[key]["peak"]


def _assert_goal(errors, keys=("x_F", "y_F", "z_F", "p_F", "q_F")):
    for k in keys:
        assert _peak(errors, k) < GOAL_M, (k, _peak(errors, k))
    assert _peak(errors, "rot") < GOAL_ROT
    assert _peak(errors, "beta_F") < GOAL_ROT


def _jumps(arr: np.ndarray) -> np.ndarray:
    """Largest per-tick change of any component."""
    return np.abs(np.diff(arr, axis=0)).max(axis=1)


def _no_spike_at_lock(series: FormationSeries, t_lock: float = 25.0, factor: float = 3.0) -> None:
    t = series.t[1:]
    near = (t > t_lock - 2) & (t < t_lock + 2)
    ref = (t > 12) & (t <= series.t[-1])
    for name in ("sp_vel", "sp_acc", "xi_d"):
        d = _jumps(getattr(series, name))
        assert d[near].max() <= factor * np.median(d[ref]) + 1e-12, (name, d[near].max(), np.median(d[ref]))
    # errors: no local spike (the Euler split φ/ψ is excluded: unobservable at lock, docs/design.md §5)
    keep = [VARIABLES.index(v) for v in ("x_F", "y_F", "z_F", "theta_F", "p_F", "q_F", "beta_F")]
    e = np.abs(series.q_tilde[:, keep])
    m_near = (series.t > t_lock - 2) & (series.t < t_lock + 2)
    m_ref = series.t > 12
    assert np.all(e[m_near].max(axis=0) <= 1.5 * e[m_ref].max(axis=0) + 1e-6)
    assert series.rot[m_near].max() <= 1.5 * series.rot[m_ref].max()


# --------------------------------------------------------------------------------------------
# missions


def test_line_pitch_meets_the_paper_and_flies_through_gimbal_lock():
    m, r, e = _fly("line-pitch", duration_s=35.0)
    assert _peak(e, "y_F") < 0.05 and _peak(e, "z_F") < 0.05          # the paper's figure
    _assert_goal(e)
    s = r.series
    lock = np.argmin(np.abs(s.t - 25.0))
    assert s.q_d[lock, 4] == pytest.approx(np.pi / 2)                  # really crosses θ = 90°
    assert abs(s.q[lock, 4] - np.pi / 2) < 1e-3
    _no_spike_at_lock(s)
    rep = build_report(m.name, s, m.transient_s, paper=m.paper_peak_error_m)
    assert rep["passed"] == {"y_F.peak": True, "z_F.peak": True} and rep["ok"]


def test_gimbal_lock_with_noise_is_smooth_with_the_desired_jacobian():
    """With 1 mm noise the measured φ_F/ψ_F split jumps ~1 rad near θ_F = 90°; mapping q̇_d with
    J⁻¹(q_d) keeps the velocity setpoints free of spikes (J⁻¹(q), eq. 5 as written, gives a
    one-tick jump of ~35× the noise floor there: see FormationLayer)."""
    _, r, e = _fly("line-pitch", duration_s=30.0, noise_m=0.001, jacobian="desired")
    d = _jumps(r.series.sp_vel)
    t = r.series.t[1:]
    near, ref = (t > 23) & (t < 27), t > 12
    assert d[near].max() <= 3.0 * np.median(d[ref])
    assert _peak(e, "y_F") < GOAL_M and _peak(e, "z_F") < GOAL_M and _peak(e, "rot") < GOAL_ROT


@pytest.mark.parametrize("feedforward", [True, False])
def test_circle_yaw_meets_the_paper_with_and_without_feedforward(feedforward):
    m, r, e = _fly("circle-yaw", quick=True, duration_s=40.0, feedforward=feedforward)
    assert _peak(e, "x_F") < 0.25 and _peak(e, "y_F") < 0.25            # the paper's figure
    _assert_goal(e)
    assert np.all(r.series.sp_acc == 0.0) != feedforward


def test_positioning_converges_from_the_takeoff_positions():
    m, r, e = _fly("positioning")
    s = r.series
    assert np.linalg.norm(s.q_tilde[0, :3]) > 1.0                        # starts far away
    _assert_goal(e)
    assert np.abs(s.q_tilde[-1, [0, 1, 2, 6, 7]]).max() < 0.001          # converged by the end (60 s)


def test_figure_eight():
    _, _, e = _fly("figure-eight", duration_s=50.0)
    _assert_goal(e)


def test_breathing_triangle_tracks_a_time_varying_shape():
    _, r, e = _fly("breathing-triangle", duration_s=45.0)
    _assert_goal(e)
    assert np.ptp(r.series.q[:, 6]) > 0.9                                # p_F really swings 1–2 m


def test_latency_noise_and_drag_stay_bounded_and_prediction_helps():
    _, _, e = _fly("circle-yaw", quick=True, duration_s=20.0, drag_kg_s=0.17, latency_s=0.05, noise_m=0.001)
    for k in ("x_F", "y_F", "z_F", "p_F", "q_F"):
        assert _peak(e, k) < 0.025, (k, _peak(e, k))
    assert _peak(e, "rot") < np.radians(1.0)
    # 50 ms of delay both ways alone: predicting ξ + v·τ and leading the setpoints by the way back
    # remove most of its effect.
    _, _, with_p = _fly("circle-yaw", quick=True, duration_s=20.0, latency_s=0.05)
    _, _, without = _fly("circle-yaw", quick=True, duration_s=20.0, latency_s=0.05, prediction=False)
    worst = lambda err: max(_peak(err, k) for k in ("x_F", "y_F", "p_F", "q_F"))  # noqa: E731
    assert worst(with_p) < 0.6 * worst(without)


def test_a_measured_separation_violation_ends_the_run():
    """Pads 0.3 m apart: the first airborne tick aborts, and the safe state lands everyone."""
    m = load_mission("positioning")
    r = simulate(m, SimConfig(pads=((0.0, 0.0), (0.3, 0.0), (0.0, 2.0)), land=False))
    assert r.outcome.assignment == {"1": 2, "2": 3, "3": 1}                # vehicle 1 is nearest robot 3's vertex
    assert r.ended.startswith("separation: robots 1 and 3 are 0.300 m apart"), r.ended
    assert "(vehicles 2 and 1)" in r.ended
    assert r.ended.endswith("[flight time (takeoff)]")
    assert [e["kind"] for e in r.events if e["kind"] == "separation"] == ["separation"]
    assert [p["name"] for p in r.outcome.phases][-2:] == ["takeoff", "safe-state"]
    assert r.outcome.landed                                             # held, then landed
    assert len(r.series) == 0                                           # never reached the mission
    rep = build_report(m.name, r.series, m.transient_s, ended=r.ended)
    assert rep["ok"] is False and np.isnan(rep["errors"]["x_F"]["peak"])


def test_unsafe_mission_is_refused_before_flight():
    m = dataclasses.replace(load_mission("line-pitch"), min_separation_m=1.2)
    with pytest.raises(SeparationError, match=r"robots 1 and 2 .* at t = 0\.000 s"):
        simulate(m)


# --------------------------------------------------------------------------------------------
# report.json shape


def test_report_json_shape(tmp_path):
    from ground_station.outputs.run_folder import write_run

    m = load_mission("line-pitch")
    r = simulate(m, SimConfig(duration_s=12.0, land=False))
    files = write_run(tmp_path, m, r.outcome, r.config.conditions())
    rep = json.loads(files["report.json"].read_text())
    for key in ("mission", "duration_s", "transient_s", "errors", "vehicles", "paper"):
        assert key in rep
    assert rep["mission"] == "line-pitch"
    assert rep["duration_s"] == pytest.approx(12.0) and rep["transient_s"] == 10.0
    assert set(rep["errors"]) == set(VARIABLES) | {"rot"}
    for v in rep["errors"].values():
        assert set(v) == {"rms", "peak"} and all(isinstance(x, float) for x in v.values())
    assert set(rep["vehicles"]) == {"1", "2", "3"}
    for v in rep["vehicles"].values():
        assert set(v) == {"position"} and set(v["position"]) == {"rms", "peak"}
    assert rep["paper"] == {"y_F": {"peak": 0.05}, "z_F": {"peak": 0.05}}
    assert rep["passed"] == {"y_F.peak": True, "z_F.peak": True}
    # the in-process fleet knows its truth: the errors are measured on it
    assert rep["errors_source"] == "truth" and rep["truth_samples"] == rep["samples"] > 0
    assert set(rep["errors_estimated"]) == set(rep["errors"]) and set(rep["vehicles_estimated"]) == {"1", "2", "3"}
    assert rep["ended"] == "completed"
    c = rep["conditions"]
    assert {"latency_ms", "noise_mm", "wind", "drag_kg_s", "seed", "feedforward"} <= set(c)
    # the time series round-trips
    s = read_timeseries(tmp_path)
    np.testing.assert_allclose(s.q_tilde, r.series.q_tilde)
    np.testing.assert_allclose(read_timeseries(tmp_path / "timeseries.csv").xi, r.series.xi, atol=1e-8)


def test_report_without_paper_bounds_has_empty_paper():
    m = load_mission("figure-eight")
    series = FormationSeries(t=np.arange(3.0), q_d=np.tile(m.desired(0.0)[0], (3, 1)),
                             q=np.tile(m.desired(0.0)[0], (3, 1)),
                             xi_d=np.zeros((3, 9)), xi=np.zeros((3, 9)))
    rep = build_report(m.name, series, 0.0, paper=m.paper_peak_error_m)
    assert rep["paper"] == {} and rep["passed"] == {} and rep["errors"]["x_F"] == {"rms": 0.0, "peak": 0.0}


# --------------------------------------------------------------------------------------------
# mlcs sim


def _mlcs(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ground_station.cli", "sim", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.sitl
def test_cli_end_to_end_writes_the_run_folder(tmp_path):
    out = tmp_path / "run"
    p = _mlcs("line-pitch", "--out", str(out), "--duration", "12", "--latency", "20", "--noise", "0.5",
              "--wind", "0.5,0.2", "--seed", "3")
    assert p.returncode == 0, p.stderr
    assert str(out) in p.stdout and "completed" in p.stdout
    assert "\r" not in p.stderr                                         # no progress bar off a TTY
    for name in ("timeseries.csv", "timeseries.npz", "report.json", "report.md", "path3d.png",
                 "position_errors.png", "angle_errors.png", "shape_errors.png", "events.json", "ended.txt"):
        f = out / name
        assert f.is_file() and f.stat().st_size > 0, name
    assert (out / "path3d.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads((out / "report.json").read_text())
    assert rep["conditions"]["latency_ms"] == pytest.approx(20.0)
    assert rep["conditions"]["noise_mm"] == pytest.approx(0.5)
    assert rep["conditions"]["wind"]["mean_m_s"] == 0.5 and rep["conditions"]["wind"]["gust_m_s"] == 0.2
    assert rep["conditions"]["drag_kg_s"] == 0.17 and rep["conditions"]["seed"] == 3
    header = (out / "timeseries.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "t" and "err_y_F" in header and "xi3_z" in header and "rot" in header
    md = (out / "report.md").read_text()
    assert "T0" in md and "50.00 mm" in md and "![path3d.png](path3d.png)" in md
    # judged on the truth; with latency and noise, what the formation layer saw differs from it
    assert rep["errors_source"] == "truth" and "as the ground station saw them" in md
    assert rep["errors_estimated"]["y_F"]["rms"] != rep["errors"]["y_F"]["rms"]


@pytest.mark.sitl
def test_cli_sigterm_lands_the_fleet_and_writes_the_run_folder(tmp_path):
    """Like `mlcs fly`: SIGTERM mid-flight brings every vehicle down, the run folder says why."""
    import signal
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "ground_station.cli", "sim", "circle-yaw", "--out", str(out)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the event, not a wall-clock moment: the run folder's `phase` file says the mission began (a
    # fixed delay after flight.mcap appeared came before it on a loaded machine; the whole 200 s
    # mission takes ~2 s of wall time at x100, far longer than this poll)
    phase = out / "phase"
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline and proc.poll() is None and \
            not (phase.exists() and phase.read_text().strip() == "mission"):
        time.sleep(0.005)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 1, stderr
    assert "interrupted by SIGTERM" in stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["ended"] == "interrupted by SIGTERM" and rep["ok"] is False
    assert [p["name"] for p in rep["phases"]][-2:] == ["mission", "safe-state"]   # stopped in the mission
    assert (out / "ended.txt").read_text().strip() == "interrupted by SIGTERM"
    assert phase.read_text().strip() == "safe-state"
    assert 0 <= rep["duration_s"] < 200.0                          # of the mission's 200 s


def _write_mission(path: Path, **changes: str) -> Path:
    text = (ROOT / "ground_station/missions/line-pitch.toml").read_text()
    for old, new in changes.items():
        assert old in text
        text = text.replace(old, new)
    path.write_text(text)
    return path


@pytest.mark.sitl
def test_cli_refuses_an_unsafe_mission(tmp_path):
    bad = _write_mission(tmp_path / "tight.toml", **{"[formation.p_F]\noffset = 1.0": "[formation.p_F]\noffset = 0.3"})
    p = _mlcs(str(bad), "--out", str(tmp_path / "run"), "--quiet")
    assert p.returncode == 2
    msg = p.stderr.strip()
    assert len(msg.splitlines()) == 1
    assert "vehicles 1 and 2" in msg and "t = 0.00 s" in msg and "min_separation_m" in msg
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("change, field", [
    ({"duration_s = 100.0": 'duration_s = "long"'}, "duration_s"),
    ({"[gains]\nk1 = 1.0": "[gains]\nk1 = 1.0\nk3 = 2.0"}, "gains.k3"),
    ({"min_separation_m = 0.5": "min_separation_m = [0.5"}, "line"),
])
@pytest.mark.sitl
def test_cli_refuses_a_malformed_mission(tmp_path, change, field):
    bad = _write_mission(tmp_path / "bad.toml", **change)
    p = _mlcs(str(bad), "--out", str(tmp_path / "run"))
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and field in p.stderr and "bad.toml" in p.stderr


@pytest.mark.sitl
def test_cli_refuses_bad_options(tmp_path):
    p = _mlcs("line-pitch", "--wind", "fast", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "--wind" in p.stderr
    p = _mlcs("no-such-mission", "--out", str(tmp_path / "x"))
    assert p.returncode == 2 and "no shipped mission" in p.stderr


def test_make_run_dir_points_latest_at_the_newest(tmp_path):
    import datetime as dt

    from ground_station.outputs.run_log import make_run_dir

    when = dt.datetime(2025, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    a = make_run_dir(tmp_path, "circle-yaw", when)
    b = make_run_dir(tmp_path, "circle-yaw", when)
    assert a.name == "20250102T030405Z-circle-yaw" and b.name == "20250102T030405Z-circle-yaw-2"
    assert (tmp_path / "latest").resolve() == b.resolve()


@pytest.mark.sitl
def test_mlcs_plot_redraws_a_run_folder(tmp_path):
    """`mlcs sim --no-plots` writes no figures and `mlcs plot` draws them from the time series;
    a non-run folder is refused."""
    import subprocess
    import sys
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "ground_station.cli.sim", "positioning", "--out", str(out),
                        "--duration", "3", "--quiet", "--no-plots"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert list(out.glob("*.png")) == [] and "![" not in (out / "report.md").read_text()
    assert json.loads((out / "report.json").read_text())["performance"]["sim_s_per_wall_s"] > 1.0
    r = subprocess.run([sys.executable, "-m", "ground_station.cli.plot", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.glob("*.png")) == ["angle_errors.png", "path3d.png",
                                                         "position_errors.png", "shape_errors.png"]
    assert all(p.stat().st_size > 10_000 for p in out.glob("*.png"))
    r = subprocess.run([sys.executable, "-m", "ground_station.cli.plot", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not a readable run folder" in r.stderr


def test_each_condition_moves_the_truth_error_the_way_it_should():
    """Sensors, latency and wind raise the error measured on truth; the adaptive compensation
    lowers it for vehicles without their own observer (full numbers: benchmarks/conditions.py)."""
    worst = lambda e: max(_peak(e, k) for k in ("x_F", "y_F", "z_F"))  # noqa: E731
    _, _, ideal = _fly("circle-yaw", quick=True, duration_s=16.0)
    _, _, lab = _fly("circle-yaw", quick=True, duration_s=16.0, sensors="mocap", drag_kg_s=0.17, latency_s=0.05, jitter_s=0.01)
    _, _, windy = _fly("circle-yaw", quick=True, duration_s=16.0, drag_kg_s=0.17, wind_mean_m_s=1.0, wind_gust_m_s=0.75, seed=3)
    assert worst(ideal) < worst(lab) < worst(windy)
    assert worst(lab) < 0.010 and worst(windy) < 0.150                      # issue 8's targets
    field = dict(sensors="rtk", drag_kg_s=0.17, wind_mean_m_s=3.0, turbulence="light", latency_s=0.05)
    _, _, bare = _fly("circle-yaw", quick=True, duration_s=16.0, vehicle_observer=False, **field)
    _, _, adapted = _fly("circle-yaw", quick=True, duration_s=16.0, vehicle_observer=False, compensation="adaptive", **field)
    assert worst(adapted) < 0.5 * worst(bare)      # (the observer's own gain: tests/test_disturbance.py)


def test_invalid_samples_are_counted_and_too_few_or_too_sparse_valid_ones_fail_the_report():
    """T0 = 1 s at 50 Hz: k ticks leave k − 50 after T0. An OK report needs 100 valid ones and
    every error covering 95 % of its ticks (ground_station.outputs.coverage)."""
    m = load_mission("circle-yaw")
    n = 300
    q_d = np.tile(m.desired(0.0)[0], (n, 1))

    def report(k: int, gap: int) -> dict:
        q = q_d[:k].copy()
        q[250:, 0] += 0.01
        q[100:100 + gap] = np.nan                                       # e.g. ticks without a usable fk
        series = FormationSeries(t=np.arange(k) * 0.02, q_d=q_d[:k], q=q, xi_d=np.zeros((k, 9)), xi=np.zeros((k, 9)))
        return build_report(m.name, series, 1.0, paper=m.paper_peak_error_m)
    rep = report(n, 40)
    assert rep["samples"] == 250 and rep["invalid_samples"] == 40
    assert rep["errors"]["x_F"]["peak"] == pytest.approx(0.01)
    assert rep["coverage"]["errors"]["x_F"] == pytest.approx(210 / 250) and not rep["ok"]   # 84 % < 95 %
    assert report(n, 12)["ok"] and not report(n, 13)["ok"]              # 238 / 250 = 95.2 %, 237 / 250 = 94.8 %
    assert report(150, 0)["samples"] == 100 and report(150, 0)["ok"]
    assert report(149, 0)["samples"] == 99 and not report(149, 0)["ok"]  # < 100 valid
