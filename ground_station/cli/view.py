"""`mlcs view`: any flight on the zenoh network, live in Foxglove (issue 12).

    mlcs view [--foxglove [HOST:]PORT] [--connect ENDPOINT] [--mission NAME|FILE] [--duration S]

Subscribes to `mlcs/**` and serves over the Foxglove WebSocket protocol (default
ws://127.0.0.1:8765) the channels a run folder's flight.mcap has: every zenoh key as a JSON
channel with our schema, and foxglove_view's scene, transforms, map positions, named errors and
log, built from the states and formation it hears. Log times are when each sample arrived.
`--mission` adds the mission's whole desired path to the scene. Works for `mlcs fly`, `mlcs
replay` and any other publisher, from any host on the zenoh network.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import foxglove

from bridge.stop_signal import stop_on_signals
from bridge.zenoh import keys, schemas, sessions
from ground_station.outputs.flight_mcap import SCENE_RATE_HZ, JsonChannels
from ground_station.outputs.foxglove_view import (
    DEFAULT,
    FormationView,
    add_foxglove_argument,
    desired_path,
    parse_address,
    serve,
)
from ground_station.planner.mission import MissionError, load_mission


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs view", description=__doc__.split("\n\n")[0])
    add_foxglove_argument(p, f"where to serve Foxglove's WebSocket protocol (default {DEFAULT})")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help=f"zenoh router (default ${sessions.ENDPOINT_ENV} or {sessions.DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--mission", default=None, help="draw this mission's desired path (name or .toml)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    a = p.parse_args(argv)
    try:
        host, port = parse_address(a.foxglove or DEFAULT)
        path = None if a.mission is None else desired_path(load_mission(a.mission))
    except (ValueError, MissionError) as e:
        print(f"mlcs view: {e}", file=sys.stderr)
        return 2
    try:
        session = sessions.open_session("client", a.zenoh_config, a.connect)
    except sessions.ConfigError as e:
        print(f"mlcs view: {e}", file=sys.stderr)
        return 1
    ctx = foxglove.Context()
    try:
        server = serve(ctx, host, port)
    except RuntimeError as e:
        session.close()
        print(f"mlcs view: {e}", file=sys.stderr)
        return 1
    stop = stop_on_signals()
    def skipped(what: str, e: Exception) -> None:
        print(f"mlcs view: skipped a sample ({what}): {e}", file=sys.stderr)
    view, channels, lock = FormationView(ctx, path, on_error=skipped), JsonChannels(ctx), threading.Lock()

    def on_sample(sample) -> None:
        key, encoding, ns = str(sample.key_expr), str(sample.encoding), time.time_ns()
        if not encoding.startswith(schemas.MIME):
            return                                          # not JSON: nothing Foxglove could read
        cls, payload = schemas.SCHEMAS.get(schemas.schema_of(encoding)), sample.payload.to_bytes()
        try:
            with lock:
                channels.log(key, cls, payload, ns)
            if cls is not None:
                view.offer(key, payload, encoding, ns)
        except Exception as e:  # noqa: BLE001 - one bad sample must not stop the view
            skipped(key, e)

    sub = session.declare_subscriber(keys.ALL, on_sample)
    print(f"mlcs view: serving ws://{host}:{server.port} (Foxglove: Open connection → Foxglove WebSocket; "
          f"layout docs/foxglove-layout.json); Ctrl-C to stop", file=sys.stderr, flush=True)
    deadline = None if a.duration is None else time.monotonic() + a.duration
    try:
        while not stop.wait(1.0 / SCENE_RATE_HZ) and (deadline is None or time.monotonic() < deadline):
            view.emit(time.time_ns())
    finally:
        sub.undeclare()
        server.stop()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
