"""The `mlcs` command: one entry point, a subcommand per part of the system."""

from __future__ import annotations

import sys

USAGE = """usage: mlcs COMMAND [options]

commands:
  sitl      start PX4-compatible SITL vehicles (mlcs sitl --count 3)
  sim       fly a mission in the in-process simulator (mlcs sim circle-yaw --out DIR)
  demo      start 3 SITL vehicles and fly them (what `make demo` runs)

'mlcs COMMAND --help' describes each command."""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    cmd, rest = argv[0], argv[1:]
    if cmd == "sitl":
        from vehicle_sitl.cli import main as sitl_main
        return sitl_main(rest)
    if cmd == "demo":
        from ground_station.demo import main as demo_main
        return demo_main(rest)
    if cmd == "sim":
        from ground_station.sim_cli import main as sim_main
        return sim_main(rest)
    print(f"mlcs: unknown command {cmd!r}\n\n{USAGE}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
