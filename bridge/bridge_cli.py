"""`mlcs bridge URL [URL...]`: publish MAVLink vehicles' telemetry on zenoh, standalone.

The telemetry bridge (`bridge.mav2zenoh`) without a ground station: one `VehicleLink` per vehicle
(a URL carries every system heard on it, `URL#sysid=N` one of them) feeds one `TelemetryBridge`,
which publishes each vehicle's State, Health and liveliness on
the keys of docs/design.md §8 until Ctrl-C/SIGTERM (or --duration). The fleet frame's origin
is --origin, else the home of --origin-sysid, else the home of the vehicle on the first URL.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from bridge.link.errors import LinkError
from bridge.link.systems_heard import SystemsHeard
from bridge.link.vehicle_link import VehicleLink
from bridge.mav2zenoh import ALIVE_TIMEOUT_S, HEARTBEAT_TIMEOUT_S, TelemetryBridge
from bridge.mavlink.dialect import mavlink
from bridge.mavlink.frames import FleetFrame
from bridge.mavlink.url import parse_url, url_sysid, with_sysid
from bridge.zenoh import sessions

MSG_ID_HOME_POSITION = mavlink.MAVLINK_MSG_ID_HOME_POSITION   # 242


def _origin(text: str) -> FleetFrame:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError("expected LAT,LON,ALT (deg, deg, m AMSL)") from None
    return FleetFrame(lat, lon, alt)


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mlcs bridge", description=(
        "Publish MAVLink vehicles' telemetry on zenoh (mlcs/uav/<id>/state, health, alive). "
        "Connects as a zenoh client to the router (default "
        f"${sessions.ENDPOINT_ENV} or {sessions.DEFAULT_ROUTER_ENDPOINT}); --router runs one instead."))
    p.add_argument("urls", nargs="+", metavar="URL",
                   help="MAVLink URL: udpin://0.0.0.0:14540, udpout://host:port, tcp://host:port, "
                        "serial:///dev/ttyUSB0:57600; every system heard on it is bridged, "
                        "URL#sysid=N only that one")
    p.add_argument("--connect", default=None, metavar="ENDPOINT", help="zenoh router endpoint to connect to")
    p.add_argument("--router", action="store_true",
                   help="run a router-mode session listening on the endpoint instead of connecting")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")
    p.add_argument("--origin", type=_origin, default=None, metavar="LAT,LON,ALT",
                   help="fleet frame origin (default: the home of the vehicle on the first URL)")
    p.add_argument("--origin-sysid", type=int, default=None, metavar="ID",
                   help="fleet frame origin at this vehicle's home")
    p.add_argument("--timeout", type=_positive, default=ALIVE_TIMEOUT_S, metavar="S",
                   help="drop a vehicle's liveliness token after S s of vehicle time in which nothing at all "
                        f"was heard from it (default {ALIVE_TIMEOUT_S:g}; also after "
                        f"{HEARTBEAT_TIMEOUT_S:g} s without its autopilot's heartbeat)")
    p.add_argument("--speed-factor", type=_positive, default=1.0, metavar="K",
                   help="the vehicles' speed factor (a SITL's; 1 for real drones), the vehicle time the "
                        "timeouts are counted in until each link's TIMESYNC measures its vehicle's clock")
    p.add_argument("--wait", type=float, default=15.0, metavar="S",
                   help="give each vehicle S seconds to send its first heartbeat (default 15)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="exit after S seconds")
    return p


class _Links:
    """The vehicles bridged, by sysid: one link per URL that names a vehicle (`URL#sysid=N`, or the
    only one on it) and one per system heard on a URL that names none, whenever it is first heard
    (a drone switched on later joins), all on the URL's one connection."""

    def __init__(self, a: argparse.Namespace, bridge: TelemetryBridge, first_url: bool) -> None:
        self._a = a
        self._bridge = bridge
        self._origin_url = a.urls[0] if first_url else None
        self.by_sysid: dict[int, VehicleLink] = {}
        self._opened: list[VehicleLink] = []
        self._heard = SystemsHeard(a.urls)        # listens on the URLs that name no sysid

    def open(self, stop: threading.Event) -> str | None:
        """Open what is known now (a URL naming none: every system heard within --wait); the error if any."""
        try:
            self._heard.open(self._a.wait)
        except (OSError, LinkError, ValueError) as exc:
            return str(exc)
        named = [u for u in self._a.urls if url_sysid(u) is not None]
        for url in named:
            if (why := self._open(url)) is not None:
                return why
        listened = set(self._heard.heard())
        deadline = time.monotonic() + self._a.wait
        while not stop.is_set() and not all(self._heard.heard()[u] for u in listened):
            if time.monotonic() >= deadline:
                silent = [u for u, s in self._heard.heard().items() if not s]
                return f"{', '.join(silent)}: no heartbeat from any autopilot within {self._a.wait:g}s"
            stop.wait(0.05)
        return self.add_heard()

    def add_heard(self) -> str | None:
        """Open a link for every system heard since the last call; the error if one fails."""
        for url, sysids in self._heard.heard().items():
            for sysid in sysids:
                if sysid not in self.by_sysid and (why := self._open(with_sysid(url, sysid))) is not None:
                    return why
        return None

    def _open(self, url: str) -> str | None:
        link = VehicleLink(url)          # the URL names its sysid: the link passes only that vehicle's messages
        self._bridge.attach(link.sysid, link.add_listener, link.round_trip)   # TIMESYNC: its vehicle's clock
        try:
            link.open(timeout=self._a.wait)
        except (OSError, LinkError, ValueError) as exc:
            link.close()
            return f"{url}: {exc}"
        self._opened.append(link)
        if link.sysid in self.by_sysid:
            return f"{url}: sysid {link.sysid} is already bridged from another URL"
        if self._origin_url is not None and url.split("#")[0] == self._origin_url.split("#")[0]:
            self._bridge.set_origin_sysid(link.sysid)
            self._origin_url = None
        if self.by_sysid:
            print(f"mlcs bridge: vehicle {link.sysid} ({url}) -> zenoh", file=sys.stderr, flush=True)
        self.by_sysid[link.sysid] = link
        return None

    def close(self) -> None:
        for link in self._opened:
            link.close()
        self._heard.close()


def main(argv: list[str] | None = None) -> int:
    """`mlcs bridge URL [URL...]`: publish these vehicles' telemetry on zenoh until Ctrl-C/SIGTERM."""
    p = _parser()
    a = p.parse_args(argv)
    for url in a.urls:
        try:
            parse_url(url)
        except ValueError as exc:
            p.error(str(exc))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = sessions.open_session("router" if a.router else "client", a.zenoh_config, a.connect)
    except sessions.ConfigError as exc:
        print(f"mlcs bridge: {exc}", file=sys.stderr)
        return 1
    links: _Links | None = None

    def request_home(sysid: int) -> None:
        link = None if links is None else links.by_sysid.get(sysid)
        if link is not None:
            link.request_message(MSG_ID_HOME_POSITION)

    first_url = a.origin is None and a.origin_sysid is None
    bridge = TelemetryBridge(session, fleet=a.origin, request_home=request_home, alive_timeout=a.timeout,
                             speed_factor=a.speed_factor,
                             origin_sysid=a.origin_sysid, defer_origin=first_url)
    links = _Links(a, bridge, first_url)
    try:
        if (why := links.open(stop)) is not None:
            print(f"mlcs bridge: {why}", file=sys.stderr)
            return 1
        if stop.is_set():
            return 0
        print(f"mlcs bridge: vehicles {', '.join(map(str, links.by_sysid))} -> zenoh "
              f"({'router' if a.router else 'client'}, {sessions.config_source(a.zenoh_config)}); Ctrl-C to stop",
              file=sys.stderr, flush=True)
        deadline = None if a.duration is None else time.monotonic() + a.duration
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            stop.wait(0.2)
            if (why := links.add_heard()) is not None:
                print(f"mlcs bridge: {why}", file=sys.stderr)
                return 1
    finally:
        links.close()
        bridge.close()
        session.close()
    print(f"mlcs bridge: stopped ({bridge.states_published} states published)", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
