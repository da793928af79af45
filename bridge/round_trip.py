"""A link's round-trip time, measured with MAVLink TIMESYNC as PX4 and MAVSDK do.

We send TIMESYNC with tc1 = 0 and ts1 = our monotonic clock (ns); the vehicle answers with its
own time in tc1 and our ts1 echoed (PX4's timesync, `mlcs sitl` alike), so the round trip is
our clock now minus ts1 — no clock has to agree with another. The ground station needs it
because telemetry stamped by the vehicle's clock says nothing of how long it took to arrive:
a radio's one-way delay is about half the round trip (docs/design.md §5.3). Only answers to
requests of ours still pending count (the vehicle's own TIMESYNC requests to us, tc1 = 0, and
forged or stale echoes are ignored). Times are wall seconds.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import OrderedDict, deque

from bridge.mavlink2 import MAVLinkMessage, mavlink

PERIOD_S = 0.25          # wall seconds between requests (PX4 itself sends TIMESYNC at 10 Hz)
WINDOW = 16              # round trips the statistics are taken over (the last 4 s)
PENDING = 32             # requests remembered; an answer to an older one is ignored
MAX_RTT_S = 5.0          # an "answer" later than this is not a round trip of this link


class RoundTrip:
    """TIMESYNC requests out (`request`, on the link's reader thread) and their answers in (`note`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: OrderedDict[int, None] = OrderedDict()
        self._rtts: deque[float] = deque(maxlen=WINDOW)
        self.answered = 0

    def request(self, target_system: int | None) -> MAVLinkMessage:
        """The next TIMESYNC request (remembered as pending)."""
        ts1 = time.monotonic_ns()
        with self._lock:
            self._pending[ts1] = None
            while len(self._pending) > PENDING:
                self._pending.popitem(last=False)
        target = ((target_system or 0, 0)
                  if "target_system" in mavlink.MAVLink_timesync_message.fieldnames else ())
        return mavlink.MAVLink_timesync_message(0, ts1, *target)

    def note(self, m: MAVLinkMessage) -> None:
        """A TIMESYNC from the vehicle: an answer to one of our pending requests, or nothing."""
        if m.tc1 == 0:
            return                     # the vehicle's own request
        with self._lock:
            if m.ts1 not in self._pending:
                return
            del self._pending[m.ts1]
            rtt = (time.monotonic_ns() - m.ts1) / 1e9
            if 0.0 <= rtt <= MAX_RTT_S:
                self._rtts.append(rtt)
                self.answered += 1

    def samples(self) -> int:
        with self._lock:
            return len(self._rtts)

    def median_s(self) -> float | None:
        """The median of the recent round trips (None before any answer)."""
        with self._lock:
            return statistics.median(self._rtts) if self._rtts else None

    def min_s(self) -> float | None:
        """The shortest recent round trip: the link's fixed delay without its jitter or queueing."""
        with self._lock:
            return min(self._rtts) if self._rtts else None
