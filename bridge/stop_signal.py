"""Stop a long-running command cleanly on Ctrl-C or SIGTERM, within an optional time limit:
what `mlcs router`, `mlcs relay` and `mlcs record` wait with."""

from __future__ import annotations

import signal
import threading
import time

POLL_S = 0.2     # how often a wait looks at the time limit


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set (instead of killing the process mid-write)."""
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    return stop


def wait_until_stopped(stop: threading.Event, duration_s: float | None) -> None:
    """Until `stop` is set or `duration_s` (None: no limit) has passed."""
    deadline = None if duration_s is None else time.monotonic() + duration_s
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        stop.wait(POLL_S if deadline is None else max(0.0, min(POLL_S, deadline - time.monotonic())))
