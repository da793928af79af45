"""The `mlcs` command: one entry point, a subcommand per part of the system."""

from __future__ import annotations

import importlib
import sys

USAGE = """usage: mlcs COMMAND [options]

commands:
  sitl      start PX4-compatible SITL vehicles (mlcs sitl --count 3)
  px4-sih   start real PX4 SITL with SIH from a PX4 build (PX4_DIR=… mlcs px4-sih --count 3)
  ardupilot-sitl  start real ArduCopter SITL from an ArduPilot build (AP_DIR=… mlcs ardupilot-sitl --count 3)
  fly       fly a formation mission over MAVLink (mlcs fly circle-yaw --vehicle URL x3)
  check     pre-flight audit: each vehicle's failsafe parameters and state (mlcs check circle-yaw --vehicle URL x3)
  sim       fly a mission in the in-process simulator (mlcs sim circle-yaw --out DIR)
  monitor   live table of every vehicle and the formation, from zenoh (--json for scripts)
  bridge    publish MAVLink vehicles' telemetry on zenoh (mlcs bridge udpin://0.0.0.0:14540)
  router    run the zenoh router the other processes connect to (tcp/127.0.0.1:7447)
  relay     a UDP relay with a bad link between MAVLink peers (mlcs relay LISTEN_URL FORWARD_URL --link-loss 0.2)
  view      serve any flight on zenoh live to Foxglove (ws://127.0.0.1:8765; mlcs view --mission circle-yaw)
  record    record zenoh traffic to an MCAP file (mlcs record --out flight.mcap mlcs/**)
  replay    republish an MCAP recording on zenoh with its timing (mlcs replay runs/latest/flight.mcap)
  plot      redraw a run's figures from its folder or an .mcap (mlcs plot runs/latest)
  demo      3 SITL vehicles + mlcs fly circle-yaw: what `make demo` runs
  land      land every vehicle and wait until each is down and disarmed (no ground station needed)
  hold      put every vehicle in AUTO.LOITER (hold position)
  rtl       send every vehicle home (AUTO.RTL)
  disarm    disarm every vehicle (refused in the air)
  kill      force-disarm every vehicle: motors off, in the air too (needs --yes)

'mlcs COMMAND --help' describes each command."""


COMMANDS = {   # subcommand -> (module, function taking argv); imported only when used
    "sitl": ("vehicle_sitl.cli", "main"),
    "px4-sih": ("vehicle_sitl.px4.sih", "main"),
    "ardupilot-sitl": ("vehicle_sitl.ardupilot.sitl", "main"),
    "fly": ("ground_station.cli.fly", "main"),
    "check": ("ground_station.cli.check", "main"),
    "sim": ("ground_station.cli.sim", "main"),
    "monitor": ("ground_station.cli.monitor", "main"),
    "bridge": ("bridge.bridge_cli", "main"),
    "router": ("bridge.zenoh.router", "router_main"),
    "relay": ("bridge.relay", "main"),
    "view": ("ground_station.cli.view", "main"),
    "record": ("ground_station.cli.record", "record_main"),
    "replay": ("ground_station.cli.record", "replay_main"),
    "plot": ("ground_station.cli.plot", "main"),
    "demo": ("ground_station.cli.demo", "main"),
    "land": ("ground_station.cli.fleet_commands", "land_main"),
    "hold": ("ground_station.cli.fleet_commands", "hold_main"),
    "rtl": ("ground_station.cli.fleet_commands", "rtl_main"),
    "disarm": ("ground_station.cli.fleet_commands", "disarm_main"),
    "kill": ("ground_station.cli.fleet_commands", "kill_main"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0
    cmd, rest = argv[0], argv[1:]
    entry = COMMANDS.get(cmd)
    if entry is not None:
        module, func = entry
        return getattr(importlib.import_module(module), func)(rest)
    print(f"mlcs: unknown command {cmd!r}\n\n{USAGE}", file=sys.stderr)
    return 2

