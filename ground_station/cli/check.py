"""`mlcs check [MISSION] [--vehicle URL …] [--force]`: the pre-flight audit from the command line.

Prints one table of every vehicle's safety parameters and state, and refuses (exit 2, the
vehicle and the reason named) what ground_station/fleets/mavlink/preflight.py refuses.
`--force` prints the same and exits 0. Exit 1: a vehicle could not be read.
"""

from __future__ import annotations

import argparse
import math
import sys

from bridge.link.errors import LinkError
from bridge.link.systems_heard import SystemsHeard
from bridge.mavlink import signing_key
from bridge.mavlink.px4 import SITL_API_URLS
from ground_station.fleets.mavlink.preflight import EXIT_REFUSED, EXIT_UNREADABLE, check, report
from ground_station.planner.mission import MissionError, load_mission


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs check", description=__doc__.split("\n\n")[0].replace("`", ""))
    p.add_argument("mission", nargs="?", default=None, help="check against this mission too (name or .toml)")
    p.add_argument("--vehicle", action="append", dest="vehicles", metavar="URL",
                   help="MAVLink URL of a vehicle (repeat); default the PX4-SITL API ports 14540-14542")
    p.add_argument("--force", action="store_true", help="report refusals but exit 0")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S", help="wall seconds per vehicle")
    signing_key.add_arguments(p)
    a = p.parse_args(argv)
    try:
        key = signing_key.from_arguments(a)
        mission = None if a.mission is None else load_mission(a.mission)
        if not (math.isfinite(a.timeout) and a.timeout > 0):
            raise ValueError("--timeout must be > 0")
    except (MissionError, ValueError) as e:
        print(f"mlcs check: {e}", file=sys.stderr)
        return EXIT_REFUSED
    try:     # a URL that names no sysid: every vehicle heard on it within about two heartbeats
        heard = SystemsHeard(a.vehicles or SITL_API_URLS, key).open(a.timeout)
    except (LinkError, OSError) as e:
        print(f"mlcs check: {e}", file=sys.stderr)
        return EXIT_UNREADABLE
    with heard:
        urls = heard.wait_briefly(a.timeout)
        readings, findings = check(urls, mission, key, a.timeout)
    text, refusals = report([r for r in readings if not r.error], [f for r, f in zip(readings, findings) if not r.error])
    print(text)
    for r in readings:
        if r.error:
            print(f"mlcs check: {r.url}: could not be read: {r.error}", file=sys.stderr)
    for line in refusals:
        print(f"mlcs check: REFUSED: {line}", file=sys.stderr)
    if any(r.error for r in readings):
        return EXIT_UNREADABLE
    if refusals and not a.force:
        return EXIT_REFUSED
    print("mlcs check: " + ("--force: refusals reported, not enforced" if refusals else "every vehicle passes"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
