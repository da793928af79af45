"""The MAVLink command protocol with one vehicle's autopilot: COMMAND_LONG out, COMMAND_ACK back.

A command is re-sent up to `retries` times, `timeout` wall seconds apart, with the confirmation
field counting the attempts, since a lost COMMAND_LONG or ACK is normal on a radio link.
IN_PROGRESS keeps waiting (at least IN_PROGRESS_WAIT_S after each, at most IN_PROGRESS_MAX_S
in all) without re-sending: a re-send would restart what the vehicle is doing. An ACK names
only the command id, so commands with the same id are serialized and different ids run in
parallel. See docs/design.md §7.
"""

from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

from bridge.link.errors import VehicleAddress, command_name, result_name
from bridge.link.stats import LinkStats
from bridge.mavlink.dialect import MAVLinkMessage, mavlink
from bridge.mavlink.px4 import AUTOPILOT_COMPID

IN_PROGRESS_WAIT_S = 3.0           # after IN_PROGRESS, wait at least this long for the next ACK
IN_PROGRESS_MAX_S = 30.0           # longest a command may stay IN_PROGRESS before we give up


def command_params(params: Sequence[float], timeout: float, retries: int) -> list[float]:
    """COMMAND_LONG's 7 params (the missing ones 0); ValueError for more, or a bad timeout/retries."""
    if len(params) > 7:
        raise ValueError(f"COMMAND_LONG has 7 params, got {len(params)}")
    if retries < 0 or not timeout > 0:
        raise ValueError("retries must be >= 0 and timeout > 0")
    return [float(x) for x in params] + [0.0] * (7 - len(params))


class CommandProtocol:
    """Commands to the autopilot at `address`, and the ACKs that the link's reader delivers.

    `send` puts one message on the wire; `link_closed` makes a waiting command give up.
    source_system/source_component are ours: ACKs addressed to another GCS are not ours.
    """

    def __init__(self, address: VehicleAddress, send: Callable[[MAVLinkMessage], None],
                 link_closed: threading.Event, stats: LinkStats, *, source_system: int,
                 source_component: int) -> None:
        self._address = address
        self._send = send
        self._link_closed = link_closed
        self._stats = stats
        self._source_system = source_system
        self._source_component = source_component
        self._acked = threading.Condition()
        self._acks: dict[int, list[MAVLinkMessage]] = {}     # command id -> ACKs not yet read
        self._locks: dict[int, threading.Lock] = {}          # command id -> one command at a time
        self._locks_lock = threading.Lock()
        self._stats_lock = threading.Lock()

    def deliver(self, ack: MAVLinkMessage) -> None:
        """A COMMAND_ACK from the vehicle; kept if it answers a command waiting for it."""
        if ack.get_srcComponent() != AUTOPILOT_COMPID \
                or ack.target_system not in (0, self._source_system) \
                or ack.target_component not in (0, self._source_component):
            return
        with self._acked:
            if ack.command in self._acks:
                self._acks[ack.command].append(ack)
                self._acked.notify_all()

    def interrupt(self) -> None:
        """Wake every waiting command, to see that the link closed."""
        with self._acked:
            self._acked.notify_all()

    def run(self, cmd: int, params: list[float], timeout: float, retries: int) -> int:
        """Send `cmd` until ACKed; MAV_RESULT_ACCEPTED, or CommandError (result None: no ACK at all)."""
        name = command_name(cmd)
        with self._locks_lock:
            lock = self._locks.setdefault(cmd, threading.Lock())
        with lock:
            with self._acked:
                self._acks[cmd] = []
            try:
                return self._attempts(cmd, name, params, timeout, retries)
            finally:
                with self._acked:
                    self._acks.pop(cmd, None)

    def _attempts(self, cmd: int, name: str, p: list[float], timeout: float, retries: int) -> int:
        start = time.monotonic()
        in_progress = False
        for attempt in range(retries + 1):
            self._send_attempt(cmd, p, attempt)
            deadline = time.monotonic() + timeout
            while True:
                for ack in self._take_acks(cmd, deadline):
                    if ack.result == mavlink.MAV_RESULT_ACCEPTED:
                        return ack.result
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        in_progress = True
                        deadline = min(time.monotonic() + max(timeout, IN_PROGRESS_WAIT_S), start + IN_PROGRESS_MAX_S)
                        continue
                    raise self._address.command_error(f"{name} refused: {result_name(ack.result)}",
                                                      command=cmd, result=ack.result)
                if self._link_closed.is_set():
                    raise self._address.error(f"link closed while waiting for the {name} ACK")
                if time.monotonic() >= deadline:
                    break
            if in_progress:  # the vehicle is working on it: re-sending would restart it
                raise self._address.command_error(f"{name} stayed IN_PROGRESS without a final ACK",
                                                  command=cmd, result=None)
        raise self._address.command_error(f"{name}: no COMMAND_ACK after {retries + 1} attempts "
                                          f"({timeout:g} s each)", command=cmd, result=None)

    def _send_attempt(self, cmd: int, p: list[float], attempt: int) -> None:
        """COMMAND_LONG with confirmation = attempt number (0 first, then each re-send)."""
        if attempt:
            with self._stats_lock:
                self._stats.commands_retried += 1
        self._send(mavlink.MAVLink_command_long_message(self._address.sysid, AUTOPILOT_COMPID, cmd,
                                                        min(attempt, 255), *p))
        with self._stats_lock:
            self._stats.commands_sent += 1

    def _take_acks(self, cmd: int, deadline: float) -> list[MAVLinkMessage]:
        """The ACKs for `cmd` received so far, waiting for one until `deadline` or the link closing."""
        with self._acked:
            while not self._acks[cmd] and not self._link_closed.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._acked.wait(remaining)
            acks, self._acks[cmd] = self._acks[cmd], []
        return acks
