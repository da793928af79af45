"""`mlcs sim MISSION --out DIR …`: fly a mission in the in-process simulator, write the run folder.

The flight is ground_station.flight.sequence's, on the in-process fleet (ground_station.fleets.sim.fleet). Exit
status: 0 the run completed (the report says whether the accuracy bounds were met); 1 the run
was stopped (separation, unusable formation, Ctrl-C / SIGTERM: the vehicles are landed first);
2 refused before flight (bad mission file, unsafe mission, bad option) with a one-line message
on stderr.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from ground_station.environment import AirspaceError, SeparationError
from ground_station.fleets.sim.config import SENSOR_PRESETS, SimConfig
from ground_station.fleets.sim.fleet import SimResult, build_simulation, run_simulation
from ground_station.flight.observer import FlightObserver
from ground_station.outputs.flight_mcap import FlightMcap
from ground_station.outputs.report import format_error
from ground_station.outputs.run_folder import PhaseFile, write_run
from ground_station.outputs.run_log import make_run_dir
from ground_station.planner.mission import Mission, MissionError, load_mission, shipped_missions

DEFAULT_DRAG_WITH_WIND = 0.17
"""Wind acts through linear drag only; --wind without --drag uses the ArDrone's ≈ 0.17 kg/s."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2
        self.exit(2, f"mlcs sim: error: {message}\n")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mlcs sim", description="Fly a formation mission in the in-process simulator "
                "(three ArDrone models + the formation layer, no network, faster than real time) "
                "and write a run folder: timeseries.csv/.npz, report.json, report.md, PNG figures.")
    p.add_argument("mission", metavar="MISSION",
                   help="shipped mission name (" + ", ".join(shipped_missions()) + ") or a .toml path")
    p.add_argument("--out", metavar="DIR", help="run folder to write (default: runs/<UTC time>-<mission>/)")
    p.add_argument("--latency", metavar="MS", type=float, default=0.0,
                   help="one-way radio latency, ms: telemetry to the ground station and setpoints to the "
                        "vehicles are both delayed (default 0)")
    p.add_argument("--jitter", metavar="MS", type=float, default=0.0,
                   help="each message's delay varies uniformly within ±MS, order kept (default 0)")
    p.add_argument("--no-prediction", action="store_true",
                   help="do not predict delayed positions to the present (ξ + v·τ)")
    p.add_argument("--noise", metavar="MM", type=float, default=0.0,
                   help="white position noise on telemetry, σ in mm (default 0)")
    p.add_argument("--wind", metavar="MEAN[,GUST]",
                   help="wind toward +x, m/s, with seeded gusts of σ GUST m/s (e.g. 1,0.75); implies "
                        f"--drag {DEFAULT_DRAG_WITH_WIND} unless --drag is given (wind acts through drag)")
    p.add_argument("--turbulence", choices=("none", "light", "moderate", "severe"), default="none",
                   help="Dryden turbulence (MIL-F-8785C low altitude), scaled from the mean --wind")
    p.add_argument("--shared-gusts", action="store_true",
                   help="all vehicles fly the same gusts and turbulence (default: each its own, as mlcs sitl)")
    p.add_argument("--drag", metavar="KG_PER_S", type=float, default=None,
                   help="linear drag per vehicle, kg/s (ArDrone ≈ 0.17; default 0)")
    p.add_argument("--seed", metavar="N", type=int, default=0, help="seed of noise and gusts (default 0)")
    p.add_argument("--sensors", choices=SENSOR_PRESETS, default="ideal",
                   help="what each vehicle measures its position with; it flies on its estimate and "
                        "telemetry is that estimate (default ideal: the true state); seeded with --seed + vehicle")
    p.add_argument("--model-error", metavar="PCT", type=float, default=None,
                   help="each vehicle's mass, thrust and drag differ from the model its autopilot knows by "
                        "up to ±PCT %% (seeded per vehicle; default 5 with --sensors other than ideal, else 0)")
    p.add_argument("--no-feedforward", action="store_true",
                   help="no acceleration feed-forward (the paper's plain law: ξ_d and ξ̇_r only)")
    p.add_argument("--jacobian", choices=("measured", "desired"), default="measured",
                   help="map q̇_d to robot velocities with J⁻¹ at the measured (eq. 5, default) or "
                        "the desired formation (smooth through θ_F = ±90° with noise)")
    p.add_argument("--compensation", choices=("none", "adaptive"), default="none",
                   help="the ground station's adaptive dynamic compensation of each vehicle's tracking "
                        "bias and lag (default none)")
    p.add_argument("--no-observer", action="store_true",
                   help="vehicles without their disturbance observer (the controller as the paper's group wrote it)")
    p.add_argument("--vehicle-rate", metavar="HZ", type=float, default=30.0,
                   help="vehicles' position-controller rate (default 30, the ArDrone's)")
    p.add_argument("--duration", metavar="S", type=float, default=None,
                   help="fly only the first S seconds of the mission")
    p.add_argument("--no-land", action="store_true", help="stop after the mission (no return/landing)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no summary")
    p.add_argument("--no-plots", action="store_true",
                   help="write no figures (they cost seconds; `mlcs plot RUN` draws them later)")
    p.add_argument("--no-mcap", action="store_true",
                   help="do not record flight.mcap (it costs about a sixth of the simulation's speed)")
    return p


def _parse_wind(text: str | None) -> tuple[float, float]:
    if text is None:
        return 0.0, 0.0
    parts = text.split(",")
    try:
        if len(parts) > 2:
            raise ValueError
        mean = float(parts[0])
        gust = float(parts[1]) if len(parts) == 2 else 0.0
    except ValueError:
        raise ValueError(f"--wind: expected MEAN or MEAN,GUST in m/s, got {text!r}") from None
    return mean, gust


class _Progress(FlightObserver):
    """A one-line \\r progress bar on stderr when it is a terminal (nothing otherwise): phase,
    flight and mission time, the peak formation position error after T0 so far (on the truth
    where the simulation knows it), the speed against the wall clock."""

    def __init__(self, mission: Mission, enabled: bool) -> None:
        self.enabled = enabled
        self.duration = mission.duration_s
        self.transient = mission.transient_s
        self.wall0 = self._last = time.perf_counter()
        self.mission_start: float | None = None
        self.peak_m: float | None = None
        self.phase, self.t = "start", 0.0

    def on_event(self, event) -> None:
        if event.kind == "phase" and event.phase == "mission":
            self.mission_start = event.t

    def on_mission_tick(self, tick) -> None:
        if not self.enabled or tick.t < self.transient:
            return
        q = tick.q_true if tick.q_true is not None else tick.q
        err = float(np.max(np.abs(tick.q_d[:3] - q[:3])))
        self.peak_m = err if self.peak_m is None else max(self.peak_m, err)

    def on_tick(self, phase: str, t: float) -> None:
        self.phase, self.t = phase, t
        now = time.perf_counter()
        if not self.enabled or now - self._last < 0.1:
            return
        self._last = now
        self._draw(now)

    def _draw(self, now: float) -> None:
        phase, t = self.phase, self.t
        mt = 0.0 if self.mission_start is None else min(self.duration, t - self.mission_start)
        width = 30
        done = int(width * mt / self.duration) if self.duration > 0 else width
        wall = now - self.wall0
        peak = "   —   " if self.peak_m is None else f"{1000 * self.peak_m:7.2f}"
        sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] {phase:<10} flight {t:7.1f} s  "
                         f"mission {mt:6.1f} / {self.duration:g} s  peak x/y/z error {peak} mm  "
                         f"{t / wall:5.1f}× real time")
        sys.stderr.flush()

    def done(self) -> None:
        """The bar as the run ended (its last redraw may be up to 0.1 s of wall time old)."""
        if self.enabled:
            self._draw(time.perf_counter())
            sys.stderr.write("\n")
            sys.stderr.flush()


def _summary(folder: Path, result: SimResult, report: dict) -> None:
    m, e = result.mission, report["errors"]
    print(f"run folder: {folder}")
    print(f"{m.name}: {result.ended}; {result.sim_time_s:.1f} s simulated in "
          f"{result.wall_time_s:.2f} s ({result.speed:.0f}× real time)")
    mm = lambda k: f"{1000 * e[k]['peak']:.2f}" if e[k]["peak"] is not None else "—"  # noqa: E731
    rot = e["rot"]["peak"]
    print(f"peak errors after T0 = {m.transient_s:g} s: x {mm('x_F')} mm, y {mm('y_F')} mm, "
          f"z {mm('z_F')} mm, p {mm('p_F')} mm, q {mm('q_F')} mm, rot "
          f"{math.degrees(rot) if rot is not None else math.nan:.3f}°")
    for key, ok in report["passed"].items():
        var, kind = key.split(".")
        print(f"  paper bound {key} < {format_error(var, report['paper'][var][kind])}: "
              f"{format_error(var, e[var][kind])} {'ok' if ok else 'NOT MET'}")


def _config(args: argparse.Namespace) -> SimConfig:
    mean, gust = _parse_wind(args.wind)
    drag = args.drag if args.drag is not None else (DEFAULT_DRAG_WITH_WIND if args.wind else 0.0)
    return SimConfig(
        latency_s=args.latency / 1000.0, jitter_s=args.jitter / 1000.0, prediction=not args.no_prediction,
        noise_m=args.noise / 1000.0, wind_mean_m_s=mean, wind_gust_m_s=gust, drag_kg_s=drag,
        turbulence=args.turbulence, shared_gusts=args.shared_gusts, compensation=args.compensation,
        vehicle_observer=not args.no_observer,
        seed=args.seed, feedforward=not args.no_feedforward, jacobian=args.jacobian,
        vehicle_control_hz=args.vehicle_rate, land=not args.no_land, sensors=args.sensors,
        model_error_pct=args.model_error,
    )


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        mission = load_mission(args.mission)
        if args.duration is not None:
            mission = mission.shortened(args.duration)
        config = _config(args)
        progress = _Progress(mission, enabled=not args.quiet and sys.stderr.isatty())
        flight, fleet = build_simulation(mission, config, [progress])
    except MissionError as exc:
        print(f"mlcs sim: refused: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"mlcs sim: error: {exc}", file=sys.stderr)
        return 2
    folder = Path(args.out) if args.out else make_run_dir("runs", mission.name)
    folder.mkdir(parents=True, exist_ok=True)
    flight.add_observer(PhaseFile(folder))
    recording = None if args.no_mcap else FlightMcap(folder / "flight.mcap", mission,
                                                      positions=(fleet.sysids, fleet.truth))
    if recording is not None:
        flight.add_observer(recording)

    def on_signal(signum, frame):  # noqa: ARG001
        flight.request_stop(f"interrupted by {signal.Signals(signum).name}")
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        result = run_simulation(flight, fleet, config)
    except (SeparationError, AirspaceError) as exc:
        print(f"mlcs sim: refused: {exc}", file=sys.stderr)
        return 2
    finally:
        if recording is not None:
            recording.close()
        for s, h in old.items():
            signal.signal(s, h)
    progress.done()
    write_run(folder, mission, result.outcome, config.conditions(mission.vehicles), plots=not args.no_plots)
    if not args.quiet:
        _summary(folder, result, json.loads((folder / "report.json").read_text(encoding="utf-8")))
    return 0 if result.completed else 1


if __name__ == "__main__":
    sys.exit(main())
