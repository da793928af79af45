"""`mlcs router`: the zenoh router every mlcs process connects to, alone or joined to the
routers of other hosts (router to router: vehicles and their router on one host, the ground
station and monitoring on another; docs/guide/telemetry.md "Two hosts", docs/design.md §8)."""

from __future__ import annotations

import argparse
import os
import sys

from bridge.stop_signal import stop_on_signals, wait_until_stopped
from bridge.zenoh import sessions


def router_main(argv: list[str] | None = None) -> int:
    """`mlcs router [--listen ENDPOINT…] [--connect ENDPOINT…] [--zenoh-config F]`: a zenoh
    router until Ctrl-C/SIGTERM; --connect joins it to other routers (one per host)."""
    p = argparse.ArgumentParser(prog="mlcs router", description=(
        "Run the zenoh router every mlcs process connects to (loopback only, no scouting). "
        f"Default endpoint: ${sessions.ENDPOINT_ENV} or {sessions.DEFAULT_ROUTER_ENDPOINT}; a JSON5 config from "
        f"--zenoh-config or ${sessions.CONFIG_ENV} replaces the defaults. With --connect, the router joins "
        "the routers of other hosts (router to router), retrying until they answer."))
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to listen on, repeatable (default {sessions.default_endpoint()})")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another host's router to join, repeatable (e.g. tcp/192.168.1.10:7447)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="exit after S seconds")
    a = p.parse_args(argv)
    stop = stop_on_signals()
    if (a.zenoh_config or os.environ.get(sessions.CONFIG_ENV, "").strip()) and (a.listen or a.connect):
        print("mlcs router: --listen/--connect and a zenoh config file exclude each other "
              "(put the endpoints in the file)", file=sys.stderr)
        return 2
    try:
        if a.zenoh_config or os.environ.get(sessions.CONFIG_ENV, "").strip():
            session = sessions.open_session("router", a.zenoh_config)
        else:
            session = sessions.open_session_with(sessions.router_config(a.listen, a.connect), "router",
                                           endpoint=", ".join(a.listen or []))
    except sessions.ConfigError as exc:
        print(f"mlcs router: {exc}", file=sys.stderr)
        return 1
    where = sessions.config_source(a.zenoh_config)
    if where == "defaults":
        where = ", ".join(a.listen or [sessions.default_endpoint()]) + \
            (f"; joined to {', '.join(a.connect)}" if a.connect else "")
    print(f"mlcs router: zenoh router {session.zid()} listening ({where}); Ctrl-C to stop",
          file=sys.stderr, flush=True)
    try:
        wait_until_stopped(stop, a.duration)
    finally:
        session.close()
    print("mlcs router: stopped", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(router_main())
