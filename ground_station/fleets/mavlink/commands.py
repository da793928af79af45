"""The fleet commands (`mlcs land | hold | rtl | disarm | kill`): one PX4 command to every vehicle, for when the ground
station is gone (killed, crashed, its machine lost) and the vehicles are left to their failsafes.

They need nothing of the flight: no zenoh, no run folder, no mission. Each vehicle gets its own
`VehicleLink` and thread, so a vehicle that never answers costs only its own line and the others
are still commanded; a URL that names no sysid stands for every vehicle heard on it (a radio or
a mavlink-router endpoint carrying several), `URL#sysid=N` for one. A command is judged on what the vehicle then reports (its HEARTBEAT and
EXTENDED_SYS_STATE), not on its COMMAND_ACK: PX4 accepts NAV_LAND long before it is down.
Every wait is bounded by `--timeout` in wall seconds, and at that deadline the links still
waiting are closed, which ends their commands too. See docs/design.md §10.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from bridge.link.errors import LinkError, VehicleAddress
from bridge.link.vehicle_link import JOIN_TIMEOUT_S, VehicleLink
from bridge.mavlink.dialect import MAVLinkMessage, mavlink
from bridge.mavlink.px4 import Mode

OPEN_TIMEOUT_S = 5.0    # wall s for a vehicle's first heartbeat (PX4 sends one a second)


@dataclass(frozen=True)
class FleetCommand:
    """What one command sends to a vehicle, and the reported state that means it worked."""

    name: str
    summary: str
    send: Callable[[VehicleLink], object]     # raises CommandError when refused or never ACKed
    reached: Callable[[VehicleLink], bool]    # on the link's newest HEARTBEAT / EXTENDED_SYS_STATE
    outcome: str                              # what a vehicle's line says once reached
    timeout_s: float                          # default --timeout


def _landed_state(link: VehicleLink) -> int | None:
    ext = link.latest("EXTENDED_SYS_STATE")
    return None if ext is None else ext.landed_state


def _landed_and_disarmed(link: VehicleLink) -> bool:
    return not link.armed and _landed_state(link) == mavlink.MAV_LANDED_STATE_ON_GROUND


FLEET_COMMANDS = {c.name: c for c in (
    FleetCommand("land", "NAV_LAND where each vehicle is; waits until it is on the ground and disarmed",
                 VehicleLink.land, _landed_and_disarmed, "landed and disarmed", 60.0),
    FleetCommand("hold", f"hold position ({Mode.LOITER.label}); waits until each vehicle reports it",
                 VehicleLink.hold, lambda lk: lk.mode is Mode.LOITER, f"holding ({Mode.LOITER.label})", 10.0),
    FleetCommand("rtl", f"return to launch ({Mode.RTL.label}); waits until each vehicle reports it",
                 VehicleLink.return_to_launch, lambda lk: lk.mode is Mode.RTL,
                 f"returning to launch ({Mode.RTL.label})", 10.0),
    FleetCommand("disarm", "disarm (PX4 refuses this in the air: land first); waits until disarmed",
                 lambda lk: lk.disarm(), lambda lk: not lk.armed, "disarmed", 10.0),
    FleetCommand("kill", "FORCE-disarm: the motors stop at once, in the air too, and the vehicles fall "
                 "(needs --yes); waits until disarmed",
                 lambda lk: lk.disarm(force=True), lambda lk: not lk.armed, "killed (force-disarmed)", 10.0),
)}


@dataclass
class CommandedVehicle:
    """One vehicle of the command line: its position N, URL and link."""

    number: int
    url: str
    link: VehicleLink

    def line(self, text: str) -> str:
        return f"vehicle {self.number} ({self.url}): {text}"


def _state(link: VehicleLink) -> str:
    """What the vehicle last reported, for a FAILED line: where it is instead."""
    hb = link.heartbeat
    if hb is None:
        return "nothing heard"
    landed = _landed_state(link)
    entry = None if landed is None else mavlink.enums["MAV_LANDED_STATE"].get(landed)
    landed_name = "landed state unknown" if entry is None else entry.name.removeprefix("MAV_LANDED_STATE_")
    mode = link.mode.label if link.mode is not None else f"custom mode {hb.custom_mode}"
    return f"{mode}, {'armed' if link.armed else 'disarmed'}, {landed_name}"


def _reason(e: LinkError) -> str:
    """The error without the 'vehicle N (URL): ' the link puts first (the line says it already)."""
    return str(e).removeprefix(VehicleAddress(e.url, e.sysid).name + ": ")


def _reached(link: VehicleLink, since: MAVLinkMessage | None, reached: Callable[[VehicleLink], bool],
             deadline: float) -> bool:
    """True once a heartbeat newer than `since` is in and `reached(link)` holds, by the deadline.

    Checked at every message from the vehicle (50 Hz), not only at heartbeats: a landing is
    reported by EXTENDED_SYS_STATE, a disarm by a heartbeat, in either order.
    """
    def done(_msg: MAVLinkMessage | None = None) -> bool:
        return link.heartbeat is not since and reached(link)
    return done() or link.wait_for(done, max(0.0, deadline - time.monotonic())) is not None


def _command_one(v: CommandedVehicle, cmd: FleetCommand, deadline: float, timeout_s: float,
                 results: queue.Queue[tuple[CommandedVehicle, bool, str]]) -> None:
    """Open, send, wait for the outcome (one vehicle's thread); put (vehicle, ok, line) in results."""
    link = v.link
    ok, text = False, ""
    try:
        link.open(timeout=max(0.0, min(OPEN_TIMEOUT_S, deadline - time.monotonic())))
        since = link.heartbeat
        cmd.send(link)
        ok = _reached(link, since, cmd.reached, deadline)
        text = cmd.outcome if ok else f"FAILED: not {cmd.outcome} within {timeout_s:g} s (now {_state(link)})"
    except LinkError as e:
        text = f"FAILED: {_reason(e)}"
        if link.heartbeat is not None:
            text += f" (now {_state(link)})"
        if time.monotonic() >= deadline:
            text += f"; --timeout {timeout_s:g} s reached"
    except OSError as e:
        text = f"FAILED: {type(e).__name__}: {e}"
    finally:
        link.close()
        results.put((v, ok, v.line(text)))


def run_command(cmd: FleetCommand, vehicles: list[CommandedVehicle], timeout_s: float) -> bool:
    """Command every vehicle in parallel and print each one's line as it ends; True if all worked.

    At the deadline every link still busy is closed (that ends its command or wait); a vehicle
    whose thread has not ended even then gets its FAILED line here.
    """
    deadline = time.monotonic() + timeout_s
    results: queue.Queue[tuple[CommandedVehicle, bool, str]] = queue.Queue()
    for v in vehicles:
        threading.Thread(target=_command_one, args=(v, cmd, deadline, timeout_s, results),
                         name=f"mlcs {cmd.name} {v.url}", daemon=True).start()
    pending = {v.number: v for v in vehicles}
    failed = False

    def take(until: float) -> None:
        nonlocal failed
        while pending:
            try:
                v, ok, line = results.get(timeout=max(0.0, until - time.monotonic()))
            except queue.Empty:
                return
            del pending[v.number]
            failed |= not ok
            print(line, flush=True)

    take(deadline)
    if pending:
        for v in list(pending.values()):
            v.link.close()
        take(time.monotonic() + 2 * JOIN_TIMEOUT_S)
    for v in pending.values():
        print(v.line(f"FAILED: no outcome within {timeout_s:g} s"), flush=True)
    return not failed and not pending
