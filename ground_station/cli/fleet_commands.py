"""`mlcs land | hold | rtl | disarm | kill`: the command line of the fleet commands
(ground_station/fleets/mavlink/commands.py sends them and judges what each vehicle reports)."""

from __future__ import annotations

import argparse
import sys

from bridge.link.errors import LinkError
from bridge.link.systems_heard import SystemsHeard
from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink import signing_key
from bridge.mavlink.px4 import SITL_API_URLS
from bridge.mavlink.url import parse_url
from ground_station.cli.fly import EXIT_FAILED, EXIT_USAGE
from ground_station.fleets.mavlink.commands import FLEET_COMMANDS, CommandedVehicle, FleetCommand, run_command


def _parser(cmd: FleetCommand) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"mlcs {cmd.name}",
        description=f"{cmd.summary}, one line per vehicle. For when the ground station is gone: "
                    "needs no zenoh, mission or run folder. Exit status 0 only if every vehicle did, 1 "
                    "otherwise, 2 for bad arguments (then nothing is sent).")
    p.add_argument("--vehicle", action="append", dest="vehicles", metavar="URL",
                   help="MAVLink URL of a vehicle (udpin://, udpout://, tcp://, serial://), as many as "
                        "there are; default the PX4-SITL API ports 14540-14542 (as mlcs fly)")
    p.add_argument("--timeout", type=float, default=cmd.timeout_s, metavar="S",
                   help=f"wall seconds for the whole command (default {cmd.timeout_s:g})")
    signing_key.add_arguments(p)
    if cmd.name == "kill":
        p.add_argument("--yes", action="store_true", help="yes, stop the motors even in the air")
    return p


def main(name: str, argv: list[str] | None = None) -> int:
    """`mlcs NAME [options]`: 0 if every vehicle reached the outcome, 1 if one did not, 2 for bad
    arguments (then nothing is sent)."""
    cmd = FLEET_COMMANDS[name]
    a = _parser(cmd).parse_args(argv)
    prog = f"mlcs {cmd.name}"
    urls = a.vehicles or SITL_API_URLS
    if cmd.name == "kill" and not a.yes:
        print(f"{prog}: refused, nothing sent: a force-disarm stops the motors at once and vehicles in the "
              "air fall; add --yes if that is what you want (mlcs land brings them down)", file=sys.stderr)
        return EXIT_USAGE
    if not a.timeout > 0:
        print(f"{prog}: --timeout must be > 0", file=sys.stderr)
        return EXIT_USAGE
    if len(set(urls)) != len(urls):
        print(f"{prog}: a vehicle URL is given twice: {urls}", file=sys.stderr)
        return EXIT_USAGE
    try:
        key = signing_key.from_arguments(a)
        for url in urls:
            parse_url(url)
    except ValueError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        heard = SystemsHeard(urls, key).open(a.timeout)
    except (LinkError, OSError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return EXIT_FAILED
    # Every vehicle on a URL that names none (heard within about two heartbeats: a silent URL
    # keeps its own line, and its link its own --timeout); the connections stay open for the links.
    try:
        urls = heard.wait_briefly(a.timeout)
        vehicles = [CommandedVehicle(k + 1, url, VehicleLink(url, signing_key=key)) for k, url in enumerate(urls)]
        return 0 if run_command(cmd, vehicles, a.timeout) else EXIT_FAILED
    finally:
        heard.close()


def land_main(argv: list[str] | None = None) -> int:
    return main("land", argv)


def hold_main(argv: list[str] | None = None) -> int:
    return main("hold", argv)


def rtl_main(argv: list[str] | None = None) -> int:
    return main("rtl", argv)


def disarm_main(argv: list[str] | None = None) -> int:
    return main("disarm", argv)


def kill_main(argv: list[str] | None = None) -> int:
    return main("kill", argv)
