"""`mlcs fly MISSION --vehicle URL ...`: the formation flight over MAVLink and zenoh.

The flight is ground_station.flight.sequence's, on the MAVLink fleet (ground_station.fleets.mavlink.fleet); its
events, setpoints and formation go out on zenoh (ground_station.outputs.publisher).

Exit status 0 only when the mission completed and every vehicle landed and disarmed; otherwise
non-zero with the reason on the last line. The run folder is always complete and says how the
run ended, also after Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import signal
import sys
import time
from pathlib import Path

from bridge.mavlink import signing_key
from bridge.mavlink.px4 import sitl_api_urls
from bridge.mavlink.url import parse_url
from bridge.zenoh import sessions
from ground_station.environment import AirspaceError, SeparationError
from ground_station.fleets.mavlink.fleet import MavlinkFleet
from ground_station.fleets.mavlink.preflight import PreflightRefusal
from ground_station.flight.assignment import AssignedFleet
from ground_station.flight.observer import FlightObserver
from ground_station.flight.recorder import with_truth
from ground_station.flight.sequence import Flight, FlightConfig
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.flight_mcap import FlightMcap
from ground_station.outputs.foxglove_view import add_foxglove_argument, parse_address
from ground_station.outputs.publisher import FlightPublisher
from ground_station.outputs.run_folder import PhaseFile, write_run
from ground_station.outputs.run_log import make_run_dir
from ground_station.planner.mission import LinkLossPolicy, MissionError, load_mission

EXIT_USAGE, EXIT_FAILED = 2, 1


def _speed_factor(text: str) -> float | None:
    """--speed-factor: "auto" (None) or a positive number."""
    if text == "auto":
        return None
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be auto or a positive number, got {text!r}") from None
    if not (math.isfinite(k) and k > 0):
        raise argparse.ArgumentTypeError(f"must be auto or a positive number, got {text!r}")
    return k


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("mission", help="shipped mission name (e.g. circle-yaw) or path to a TOML file")
    p.add_argument("--vehicle", action="append", dest="vehicles", metavar="URL",
                   help="MAVLink URL of a vehicle (udpin://, udpout://, tcp://, serial://); "
                        "give one per vehicle of the mission (3 for the paper's), or fewer that carry "
                        "them all between them (URL#sysid=N picks one of several on a link; a URL without "
                        "it stands for every system heard on it); default the PX4-SITL API ports "
                        "14540, 14541, … (14540-14542 for three)")
    p.add_argument("--speed-factor", type=_speed_factor, default=None, metavar="auto|K",
                   help="the vehicles' simulation speed factor: auto (default) takes what they announce "
                        "(mlcs/sim/<id>/conditions; 1 for real drones); a value that differs from it is "
                        "refused before anything arms (exit 2)")
    p.add_argument("--runs", type=Path, default=Path("runs"), help="where run folders go")
    p.add_argument("--zenoh-config", default=None, help="zenoh JSON5 config file (else ZENOH_CONFIG)")
    p.add_argument("--listen", default=None, help="zenoh router endpoint to listen on "
                   f"(default {sessions.DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--connect", default=None, help="join an existing zenoh router at ENDPOINT instead")
    p.add_argument("--duration", type=float, default=None, help="fly only the first S seconds of the mission")
    p.add_argument("--connect-timeout", type=float, default=10.0, help="seconds to wait for each vehicle")
    signing_key.add_arguments(p)
    p.add_argument("--compensation", choices=("none", "adaptive"), default="none",
                   help="the adaptive dynamic compensation of each vehicle's tracking bias and lag")
    p.add_argument("--on-link-loss", default=None, metavar="POLICY",
                   help='a vehicle lost in the mission: "land" everyone, or "wait:S" (hold everyone up to '
                        "S s, then re-assemble on q_d(now) and resume); default the mission's on_link_loss")
    p.add_argument("--no-mcap", action="store_true",
                   help="do not record the run folder's flight.mcap (zenoh topics and a Foxglove scene)")
    add_foxglove_argument(p, "also serve the flight live over Foxglove's WebSocket protocol at "
                             "[HOST:]PORT (alone: 127.0.0.1:8765): the channels flight.mcap records")
    p.add_argument("--no-predict", action="store_true",
                   help="feed delayed states to the formation layer as they are (no prediction)")
    p.add_argument("--force", action="store_true",
                   help="fly despite the pre-flight audit's refusals (mlcs check's; reported in preflight.txt)")


class _StatusLine(FlightObserver):
    """Events as lines on stderr; the mission's live error line redrawn on a TTY (dropped
    otherwise), at most five times a second."""

    def __init__(self, mission_duration_s: float) -> None:
        self.tty = sys.stderr.isatty()
        self._last = 0.0
        self.duration = mission_duration_s

    def line(self, text: str) -> None:
        print(("\n" if self.tty else "") + text, file=sys.stderr, flush=True)

    def on_event(self, event) -> None:
        self.line(f"[{event.phase}] {event.message}")

    def on_mission_tick(self, tick) -> None:
        if not self.tty or time.monotonic() - self._last < 0.2:
            return
        self._last = time.monotonic()
        e, cmd = tick.command.q_tilde, tick.command
        text = (f"[mission] t = {tick.t:6.1f}/{self.duration:.0f} s  |x,y,z err| = "
                f"{1000 * math.sqrt(e[0] ** 2 + e[1] ** 2 + e[2] ** 2):6.1f} mm  "
                f"shape err = {1000 * max(abs(e[6]), abs(e[7])):5.1f} mm  V = {cmd.lyapunov:.2e}")
        print("\r" + text[:110].ljust(110), end="", file=sys.stderr, flush=True)


def _mission(a: argparse.Namespace):
    """The mission, shortened by --duration (Mission.shortened keeps T0 honest)."""
    mission = load_mission(a.mission)
    if a.on_link_loss is not None:
        try:
            policy = LinkLossPolicy.parse(a.on_link_loss)
        except ValueError as e:
            raise ValueError(f"--on-link-loss: {e}") from None
        mission = dataclasses.replace(mission, on_link_loss=policy)
    return mission if a.duration is None else mission.shortened(a.duration)


def _open_session(a: argparse.Namespace):
    if a.connect:
        return sessions.open_session("client", a.zenoh_config, a.connect)
    return sessions.open_session("router", a.zenoh_config, a.listen)


def _judged_on_truth(outcome, fleet: AssignedFleet, layer: FormationLayer):
    """The outcome with the SITL vehicles' ground truth, now that all of it is in (unchanged
    without). Truth only judges the flight: failing to look it up must not cost the run folder."""
    if outcome.mission_start_s is None:
        return outcome
    try:
        return with_truth(outcome, *fleet.truth_at(outcome.mission_start_s + outcome.series.t), layer)
    except Exception as e:  # noqa: BLE001
        print(f"mlcs fly: the ground truth could not be used, errors are from telemetry: {e!r}", file=sys.stderr)
        return outcome


def _recording(a: argparse.Namespace, run_dir: Path, mission, started: float, live: tuple[str, int] | None,
               status: _StatusLine) -> FlightMcap | None:
    """flight.mcap (unless --no-mcap) and the live Foxglove view (--foxglove), one context for both."""
    if a.no_mcap and live is None:
        return None
    recording = FlightMcap(None if a.no_mcap else run_dir / "flight.mcap", mission, start_wall=started,
                           own_messages=False, live=live)
    if recording.server is not None:
        status.line(f"mlcs fly: live in Foxglove at ws://{live[0]}:{recording.server.port}")
    return recording


def _usage(message: str) -> int:
    print(f"mlcs fly: {message}", file=sys.stderr)
    return EXIT_USAGE


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs fly", description=__doc__)
    add_arguments(p)
    a = p.parse_args(argv)
    try:
        for url in a.vehicles or ():
            parse_url(url)
        key = signing_key.from_arguments(a)
        live = None if a.foxglove is None else parse_address(a.foxglove)
    except ValueError as e:
        return _usage(str(e))
    try:
        mission = _mission(a)
    except (MissionError, ValueError) as e:
        print(f"mlcs fly: mission refused before anything was armed: {e}", file=sys.stderr)
        return EXIT_USAGE
    urls = a.vehicles or sitl_api_urls(mission.vehicles)
    if len(urls) > mission.vehicles:
        return _usage(f"{mission.name} flies {mission.vehicles} vehicles, got {len(urls)} URLs")

    run_dir = make_run_dir(a.runs, mission.name)
    status = _StatusLine(mission.duration_s)
    status.line(f"mlcs fly: {mission.name} ({mission.duration_s:g} s) with {', '.join(urls)}"
                + (f", speed factor x{a.speed_factor:g} (vehicle time runs {a.speed_factor:g}x faster)"
                   if a.speed_factor not in (None, 1) else "") + f"; run folder {run_dir}")
    try:
        session = _open_session(a)
    except Exception as e:  # noqa: BLE001 - zenoh raises its own error types
        print(f"mlcs fly: cannot open the zenoh session: {e}\n"
              f"mlcs fly: (is another router on that endpoint? use --connect ENDPOINT to join it)",
              file=sys.stderr)
        return EXIT_FAILED
    started = time.time()
    # Built before the flight: precomputing every tick (and, on a cold cache, compiling) must not delay it.
    layer = FormationLayer(mission, rate_hz=mission.control_rate_hz, jacobian="desired")
    layer.warm_up()
    # flight.mcap taps what this process puts on zenoh and the truth it hears: no subscriber of its own
    try:
        recording = _recording(a, run_dir, mission, started, live, status)
    except RuntimeError as e:                   # the live view's port is taken
        session.close()
        print(f"mlcs fly: {e}; nothing was armed", file=sys.stderr)
        return EXIT_FAILED
    tap = None if recording is None else recording.tap(lambda: fleet.now(), lambda: fleet.clock.factor)
    fleet = MavlinkFleet(session, urls, run_dir, mission.control_rate_hz, a.speed_factor,
                         connect_timeout_s=a.connect_timeout, signing_key=key, predict=not a.no_predict,
                         origin=mission.origin, tap=tap, audit=mission, force=a.force, count=mission.vehicles)
    publisher = FlightPublisher(session, tap)
    observers = [publisher, status, PhaseFile(run_dir)] + ([recording] if recording is not None else [])
    flight = Flight(fleet, mission, layer, FlightConfig(compensation=a.compensation), observers=observers)

    def on_signal(signum, frame):  # noqa: ARG001
        flight.request_stop(f"interrupted by {signal.Signals(signum).name}")
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        outcome = _judged_on_truth(flight.run(), flight.fleet, layer)
        write_run(run_dir, mission, outcome,
                  {"source": "mlcs fly", "speed_factor": fleet.clock.factor,
                   "speed_factor_source": fleet.clock.source, "predict": not a.no_predict,
                   "compensation": a.compensation, "on_link_loss": str(mission.on_link_loss),
                   "vehicles": {str(k): v for k, v in sorted(fleet.sim_conditions().items())}},
                  {"urls": urls, "wall_time_s": round(time.time() - started, 2)})
    except (SeparationError, AirspaceError, PreflightRefusal) as e:
        print(f"mlcs fly: mission refused before anything was armed: {e}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        fleet.close()
        if recording is not None:
            recording.close()
        publisher.close()
        session.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(("\n" if sys.stderr.isatty() else ""), end="", file=sys.stderr)
    print(f"run folder: {run_dir}")
    ok = outcome.completed and outcome.landed
    print(f"mlcs fly: {'completed: mission flown, every vehicle landed and disarmed' if ok else 'FAILED: ' + outcome.ended}")
    return 0 if ok else EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
