"""`mlcs sitl`: start one SITL vehicle (--instance I) or N of them, one process each (--count N)."""

from __future__ import annotations

import argparse
import math
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NoReturn

from bridge import link_impairment
from bridge.mavlink import signing_key
from bridge.mavlink.frames import ned_to_enu, ned_to_geodetic, yaw_ned_to_enu
from bridge.mavlink.px4 import SITL_HOME
from vehicle_sitl.autopilot.commander import Home
from vehicle_sitl.autopilot.params import ParamError
from vehicle_sitl.control.sensors import PRESETS
from vehicle_sitl.dynamics.turbulence import LEVELS
from vehicle_sitl.runner import VehicleConfig, VehicleProcess, log
from vehicle_sitl.vehicle import warm_up

DEFAULT_HOME = SITL_HOME
DEFAULT_SPACING_M = 3.0


def _fail(message: str) -> NoReturn:
    """Usage error: one line on stderr and exit status 2, like argparse."""
    print(message, file=sys.stderr)
    raise SystemExit(2)


def _floats(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected numbers separated by commas, got {text!r}") from None
    if not n_min <= len(vals) <= n_max or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what}: expected {n_min}..{n_max} finite numbers, got {text!r}")
    return vals


def parse_positions(text: str) -> list[tuple[float, float]]:
    """--positions E,N;E,N;...: start positions in metres east and north of --home."""
    out = []
    for item in text.split(";"):
        e, n = _floats(item, 2, 2, "--positions")
        out.append((e, n))
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    who = p.add_mutually_exclusive_group()
    who.add_argument("--count", type=int, default=None, help="start N vehicles, instances 0..N-1 (default 1)")
    who.add_argument("--instance", type=int, default=None, help="run only instance I (sysid I+1) in this process")
    p.add_argument("--home", type=lambda t: _floats(t, 3, 3, "--home"), default=list(DEFAULT_HOME),
                   metavar="LAT,LON,ALT", help="geodetic point the fleet's start positions are measured from")
    p.add_argument("--spacing", type=float, default=DEFAULT_SPACING_M,
                   help="default start positions: instance i at i*SPACING m east of --home")
    p.add_argument("--positions", type=parse_positions, default=None, metavar="E,N;E,N;...",
                   help="start position of each instance (m east, north of --home), overrides --spacing")
    p.add_argument("--yaw", type=float, default=0.0, help="initial heading, degrees clockwise from north")
    p.add_argument("--speed-factor", type=float, default=1.0, help="run simulation time K times faster")
    p.add_argument("--wind", type=lambda t: _floats(t, 1, 2, "--wind"), default=[0.0],
                   metavar="MEAN[,GUST]", help="mean wind toward east and gust sigma, m/s (seeded)")
    p.add_argument("--wind-dir", type=float, default=90.0,
                   help="direction the wind blows toward, degrees clockwise from north")
    p.add_argument("--drag", type=float, default=0.17, help="linear drag, kg/s (ArDrone ~0.17)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of gusts and turbulence: each vehicle draws its own stream, as in mlcs sim")
    p.add_argument("--turbulence", choices=tuple(LEVELS), default="none",
                   help="Dryden turbulence (MIL-F-8785C low altitude), scaled from the mean --wind")
    link_impairment.add_arguments(p, "vehicle time", delay_aliases=("--latency",), jitter_aliases=("--jitter",))
    p.add_argument("--no-observer", action="store_true",
                   help="no disturbance observer in the controller (as the paper's group wrote it)")
    p.add_argument("--shared-gusts", action="store_true",
                   help="every vehicle flies the same gusts and turbulence (default: each its own)")
    p.add_argument("--sensors", choices=list(PRESETS), default="ideal",
                   help="what the vehicle measures its position with; PX4 flies and reports its estimate "
                        "(default ideal: the true state)")
    p.add_argument("--model-error", metavar="PCT", type=float, default=None,
                   help="the vehicle's mass, thrust and drag differ from the model its autopilot knows by up "
                        "to ±PCT %% (seeded per vehicle, as in mlcs sim; default 5 with --sensors other than "
                        "ideal, else 0)")
    p.add_argument("--params", type=Path, default=None, help="parameter file (NAME VALUE or QGC .params)")
    p.add_argument("--host", default="127.0.0.1", help="address the links bind to (and send to, without --partner)")
    p.add_argument("--partner", default=None, metavar="HOST",
                   help="address the links send to: the ground station's host (PX4's `mavlink start -t`; "
                        "default --host)")
    p.add_argument("--api-port", type=int, default=14580, help="API link local port of instance 0")
    p.add_argument("--api-remote-port", type=int, default=14540, help="API link remote port of instance 0")
    p.add_argument("--one-api-remote-port", action="store_true",
                   help="every instance's API link sends to --api-remote-port (one port for the fleet, "
                        "as a radio or a mavlink-router endpoint delivers them)")
    p.add_argument("--gcs-port", type=int, default=18570, help="GCS link local port of instance 0")
    p.add_argument("--gcs-remote-port", type=int, default=14550, help="GCS link remote port (all instances)")
    signing_key.add_arguments(p, "MAVLink 2 signing key: unsigned, wrongly signed and replayed input is dropped")
    p.add_argument("--zenoh", default=None, metavar="ENDPOINT",
                   help="zenoh router to publish the ground truth (mlcs/sim/<id>/truth) to "
                        "(default $MLCS_ZENOH_ENDPOINT or tcp/127.0.0.1:7447; retried until one answers)")
    p.add_argument("--no-truth", action="store_true", help="do not publish the ground truth on zenoh")


def _config(a: argparse.Namespace, instance: int) -> VehicleConfig:
    if a.positions is not None:
        if instance >= len(a.positions):
            _fail(f"mlcs sitl: --positions has {len(a.positions)} entries, instance {instance} has none")
        east, north = a.positions[instance]
    else:
        east, north = instance * a.spacing, 0.0
    lat, lon, alt = ned_to_geodetic(north, east, 0.0, *a.home)
    mean = a.wind[0]
    gust = a.wind[1] if len(a.wind) > 1 else 0.0
    heading = math.radians(a.wind_dir)
    try:
        key = signing_key.from_arguments(a)
    except ValueError as e:
        _fail(f"mlcs sitl: {e}")
    return VehicleConfig(
        instance=instance, home=Home(lat, lon, alt), yaw_enu=yaw_ned_to_enu(math.radians(a.yaw)),
        speed_factor=a.speed_factor, host=a.host, partner=a.partner or a.host, api_port=a.api_port + instance,
        api_remote_port=a.api_remote_port + (0 if a.one_api_remote_port else instance), gcs_port=a.gcs_port + instance,
        gcs_remote_port=a.gcs_remote_port,
        wind_mean=ned_to_enu(mean * math.cos(heading), mean * math.sin(heading), 0.0), gust_sigma=gust,
        seed=a.seed, shared_gusts=a.shared_gusts, turbulence=a.turbulence, drag=a.drag, params_file=a.params,
        signing_key=key, link=_impairment(a), sensors=a.sensors, model_error_pct=a.model_error,
        observer=not a.no_observer, truth=not a.no_truth, zenoh_endpoint=a.zenoh)


def _impairment(a: argparse.Namespace) -> link_impairment.Impairment:
    """The --link-* flags (--latency and --jitter are other names of two of them)."""
    try:
        return link_impairment.from_arguments(a)
    except ValueError as e:
        _fail(f"mlcs sitl: {e}")


def _validate(a: argparse.Namespace) -> None:
    if a.count is not None and not 1 <= a.count <= 250:
        _fail("mlcs sitl: --count must be between 1 and 250")
    if a.instance is not None and not 0 <= a.instance <= 253:
        _fail("mlcs sitl: --instance must be between 0 and 253")
    if not (a.speed_factor > 0 and math.isfinite(a.speed_factor)):
        _fail("mlcs sitl: --speed-factor must be a positive number")
    if not a.drag >= 0:
        _fail("mlcs sitl: --drag must be >= 0")
    _impairment(a)
    if a.turbulence != "none" and not a.wind[0] > 0:
        _fail("mlcs sitl: --turbulence needs --wind MEAN > 0 (Dryden's intensities scale with the mean wind)")


def run_instance(a: argparse.Namespace, instance: int) -> int:
    """Run one vehicle in this process until SIGINT/SIGTERM."""
    stop = {"flag": False}

    def on_signal(signum, frame):  # noqa: ARG001
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        proc = VehicleProcess(_config(a, instance))
    except (ParamError, OSError, ValueError) as e:
        log(f"mlcs sitl: instance {instance}: {e}")
        return 2
    log(proc.banner())
    try:
        proc.run(lambda: stop["flag"])
    finally:
        log(proc.report())
        proc.close()
    return 0


def run_fleet(a: argparse.Namespace, argv: list[str]) -> int:
    """Start --count vehicle processes and stop them all on Ctrl-C / SIGTERM."""
    base = [sys.executable, "-m", "vehicle_sitl"]
    rest = _strip_count(argv)
    warm_up()           # compiled once into numba's cache: the children load it instead of each compiling
    children = [subprocess.Popen(base + rest + ["--instance", str(i)]) for i in range(a.count)]
    stop = {"flag": False}

    def on_signal(signum, frame):  # noqa: ARG001
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    codes: dict[int, int] = {}
    while not stop["flag"] and len(codes) < len(children):
        for i, c in enumerate(children):
            if i not in codes and c.poll() is not None:
                codes[i] = c.returncode
                log(f"mlcs sitl: instance {i} exited with status {c.returncode}")
        time.sleep(0.1)
    for c in children:
        if c.poll() is None:
            c.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 5.0
    for i, c in enumerate(children):
        try:
            codes[i] = c.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.kill()
            codes[i] = c.wait()
    return 0 if stop["flag"] and all(v == 0 for v in codes.values()) else max(1, *codes.values())


def _strip_count(argv: list[str]) -> list[str]:
    out, skip = [], False
    for i, tok in enumerate(argv):
        if skip:
            skip = False
            continue
        if tok == "--count":
            skip = True
            continue
        if tok.startswith("--count="):
            continue
        out.append(tok)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="mlcs sitl", description=__doc__)
    add_arguments(parser)
    a = parser.parse_args(argv)
    _validate(a)
    if a.instance is not None:
        return run_instance(a, a.instance)
    if (a.count or 1) == 1:
        return run_instance(a, 0)
    return run_fleet(a, argv)
