"""Where a link's reader hands every message from the vehicle: listeners and one-shot waiters.

Listeners see every message (the telemetry bridge is one); a waiter is one caller blocked until
the first message matching its predicate, e.g. a PARAM_VALUE or a heartbeat in a new mode.
Both run on the reader thread, so a bad one is counted in stats.listener_errors and never stops
it, and a wait from there is refused (`may_block`): the reader would be waiting for itself.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable

from bridge.link.stats import LinkStats
from bridge.mavlink.dialect import MAVLinkMessage

Listener = Callable[[MAVLinkMessage], None]
Predicate = Callable[[MAVLinkMessage], bool]


@dataclass
class Waiter:
    """One wait: set with the first matching message that arrives after it was registered."""

    predicate: Predicate
    event: threading.Event = field(default_factory=threading.Event)
    result: MAVLinkMessage | None = None


class Inbox:
    """Listeners and waiters of one link. may_block(what) raises where blocking would deadlock."""

    def __init__(self, stats: LinkStats, may_block: Callable[[str], None]) -> None:
        self._stats = stats
        self._may_block = may_block
        self._lock = threading.Lock()
        self._listeners: list[Listener] = []
        self._waiters: list[Waiter] = []

    def add_listener(self, cb: Listener) -> None:
        with self._lock:
            self._listeners = [*self._listeners, cb]

    def remove_listener(self, cb: Listener) -> None:
        with self._lock:
            self._listeners = [c for c in self._listeners if c is not cb]

    def register(self, predicate: Predicate) -> Waiter:
        """Start waiting now (before sending the request the answer is for), block later in wait()."""
        w = Waiter(predicate)
        with self._lock:
            self._waiters.append(w)
        return w

    def wait(self, w: Waiter, timeout: float) -> MAVLinkMessage | None:
        """The message `w` matched, waiting up to `timeout` s (None if none came); ends the wait."""
        try:
            if timeout > 0:
                self._may_block("waiting")
            w.event.wait(max(0.0, timeout))
            return w.result
        finally:
            with self._lock:
                if w in self._waiters:
                    self._waiters.remove(w)

    def deliver(self, m: MAVLinkMessage) -> None:
        """Hand `m` to every waiter it satisfies, then to every listener (on the reader thread)."""
        with self._lock:
            waiters = list(self._waiters) if self._waiters else ()
            listeners = self._listeners
        for w in waiters:
            if w.event.is_set():
                continue
            try:
                ok = w.predicate(m)
            except Exception:  # noqa: BLE001 - a bad predicate must not stop the reader
                self._stats.listener_errors += 1
                ok = False
            if ok:
                w.result = m
                w.event.set()
        for cb in listeners:
            try:
                cb(m)
            except Exception:  # noqa: BLE001
                self._stats.listener_errors += 1
