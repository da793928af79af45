"""`mlcs monitor`: watch a flight live from zenoh only (no MAVLink), e.g. one started elsewhere.

    mlcs monitor [KEYEXPR] [--json] [--connect ENDPOINT] [--zenoh-config F] [--count N] [--duration S]

Table mode (default) shows one row per vehicle: alive (liveliness token), mode, armed, landed
state, battery, fleet ENU position and velocity, its formation position error, link age, rx
rate and state latency; plus the formation's error and the last event. It redraws ~5 Hz on a
terminal and prints a plain table once a second otherwise.

`--json` prints one line per sample for scripts:
    {"key": "mlcs/uav/1/state", "schema": "mlcs.State/1", "kind": "put", "data": {...}}
Liveliness changes appear as {"key": "mlcs/uav/1/alive", "schema": null, "kind": "alive"|"lost",
"data": null}; a sample whose schema is unknown has "data": null and "error": "...".

`--count N` stops after N samples (json lines or received samples), `--duration S` after S
seconds; exit status 0, or 1 when --count was given and not reached. It connects as a zenoh
client (endpoint: --connect, else $MLCS_ZENOH_ENDPOINT, else tcp/127.0.0.1:7447; or a JSON5
config from --zenoh-config / $ZENOH_CONFIG).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

import zenoh

from bridge.zenoh import keys, sessions
from ground_station.outputs.monitor import REFRESH_PLAIN_S, REFRESH_TTY_S, JsonOutput, MonitorModel, TableOutput


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="mlcs monitor", description=(
        "Live table (or JSON lines) of every vehicle's state, health and liveliness and the "
        "formation's errors, from zenoh only."))
    p.add_argument("keyexpr", nargs="?", default=keys.ALL, help=f"key expression to watch (default {keys.ALL})")
    p.add_argument("--json", action="store_true", help="one JSON line per sample instead of the table")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help=f"zenoh router endpoint (default ${sessions.ENDPOINT_ENV} or {sessions.DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N samples")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    a = p.parse_args(argv)
    try:
        zenoh.KeyExpr(a.keyexpr)
    except zenoh.ZError as exc:
        p.error(f"bad key expression {a.keyexpr!r}: {exc}")
    return a


def _refresh_until_stopped(stop: threading.Event, deadline: float | None, model: MonitorModel | None,
                           tty: bool) -> None:
    """Wait for the end (stop or deadline), redrawing `model`'s table meanwhile (None: nothing to draw)."""
    period = REFRESH_TTY_S if tty else REFRESH_PLAIN_S
    next_draw = time.monotonic() + (0.0 if tty else period)
    while not stop.is_set():
        now = time.monotonic()
        if deadline is not None and now >= deadline:
            break
        if model is not None and now >= next_draw:
            text = model.render()
            if tty:
                sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
            else:
                sys.stdout.write(text + "\n\n")
            sys.stdout.flush()
            next_draw = now + period
        wait = period if deadline is None else min(period, max(0.0, deadline - now))
        stop.wait(min(wait, max(0.0, next_draw - now)) if model is not None else wait)


def main(argv: list[str] | None = None) -> int:
    a = _parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = sessions.open_session("client", a.zenoh_config, a.connect)
    except sessions.ConfigError as exc:
        print(f"mlcs monitor: {exc}", file=sys.stderr)
        return 1

    out = JsonOutput(a.count, stop) if a.json else TableOutput(a.count, stop)
    subs = [session.declare_subscriber(a.keyexpr, out.on_sample),
            session.liveliness().declare_subscriber(a.keyexpr, out.on_alive, history=True)]
    tty = sys.stdout.isatty() and not a.json
    deadline = None if a.duration is None else time.monotonic() + a.duration
    try:
        _refresh_until_stopped(stop, deadline, out.model if isinstance(out, TableOutput) else None, tty)
    except BrokenPipeError:
        pass
    finally:
        stop.set()
        for s in subs:
            s.undeclare()
        session.close()
        out.close()
    out.report()
    if a.count is not None and out.received < a.count:
        print(f"mlcs monitor: only {out.received} of {a.count} samples before the end", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
