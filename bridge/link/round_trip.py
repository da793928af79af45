"""A link's round-trip time and the vehicle's clock, measured with MAVLink TIMESYNC as PX4 and MAVSDK do.

We send TIMESYNC with tc1 = 0 and ts1 = our monotonic clock (ns); the vehicle answers with its
own time in tc1 and our ts1 echoed (PX4's timesync, `mlcs sitl` alike), so the round trip is
our clock now minus ts1 — no clock has to agree with another. The ground station needs it
because telemetry stamped by the vehicle's clock says nothing of how long it took to arrive:
a radio's one-way delay is about half the round trip (docs/design.md §5.3). Only answers to
requests of ours still pending count (the vehicle's own TIMESYNC requests to us, tc1 = 0, and
forged or stale echoes are ignored). Times are wall seconds.

Each answer also reads the vehicle's clock (tc1) at about the middle of its round trip, as
NTP and PX4's own timesync do. `clock()` fits those readings, the least-delayed ones only,
with a line: its slope is the vehicle's rate (the speed factor of a SITL; 1 for a drone, to a
few ppm) and it maps a vehicle stamp onto our clock, so a state's true age on arrival can be
measured instead of assumed to be half a round trip. A vehicle clock that goes back (a reboot)
starts the fit again.
"""

from __future__ import annotations

import statistics
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass

import numpy as np

from bridge.mavlink.dialect import MAVLinkMessage, mavlink

PERIOD_S = 0.25          # wall seconds between requests (PX4 itself sends TIMESYNC at 10 Hz)
WINDOW = 16              # round trips the statistics are taken over (the last 4 s)
PENDING = 32             # requests remembered; an answer to an older one is ignored
MAX_RTT_S = 5.0          # an "answer" later than this is not a round trip of this link
CLOCK_FIT_SLACK_S = 0.002  # readings within this (+ half the shortest round trip) of the least-delayed one are fitted
CLOCK_MIN_SPAN_S = 0.5   # our seconds the fitted readings must span before a rate is trusted
CLOCK_MAX_RESIDUAL_S = 0.005   # a clock whose readings lie further off its line is not used to age states


@dataclass(frozen=True)
class VehicleClock:
    """vehicle seconds = at_vehicle + rate * (our monotonic seconds - at_ours); residual_s: how far
    (RMS, our seconds) the fitted readings lie off that line — a SITL that cannot keep its speed
    factor on a loaded machine has a clock too irregular to map states with (`steady`)."""

    rate: float
    at_ours: float
    at_vehicle: float
    residual_s: float = 0.0

    @property
    def steady(self) -> bool:
        return self.residual_s <= CLOCK_MAX_RESIDUAL_S

    def vehicle_time(self, ours: float) -> float:
        return self.at_vehicle + self.rate * (ours - self.at_ours)

    def our_time(self, vehicle: float) -> float:
        """Our monotonic time when the vehicle's clock read `vehicle`."""
        return self.at_ours + (vehicle - self.at_vehicle) / self.rate


class RoundTrip:
    """TIMESYNC requests out (`request`, on the link's reader thread) and their answers in (`note`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: OrderedDict[int, None] = OrderedDict()
        self._rtts: deque[float] = deque(maxlen=WINDOW)
        self._readings: deque[tuple[float, float, float]] = deque(maxlen=WINDOW)   # (ours mid, vehicle, rtt)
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
            now_ns = arrived_ns(m)
            rtt = (now_ns - m.ts1) / 1e9
            if 0.0 <= rtt <= MAX_RTT_S:
                self._rtts.append(rtt)
                self.answered += 1
                vehicle = m.tc1 / 1e9
                if self._readings and vehicle < self._readings[-1][1]:
                    self._readings.clear()         # the vehicle rebooted: its clock starts again
                self._readings.append(((m.ts1 + now_ns) / 2e9, vehicle, rtt))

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

    def clock(self) -> VehicleClock | None:
        """The vehicle's clock against ours (None until the least-delayed readings span
        CLOCK_MIN_SPAN_S): the slope of a line through them, anchored at the newest of them."""
        with self._lock:
            readings = list(self._readings)
        if len(readings) < 3:
            return None
        best = min(r[2] for r in readings)
        good = np.array([r for r in readings if r[2] <= best + max(CLOCK_FIT_SLACK_S, 0.5 * best)])
        if len(good) < 2 or np.ptp(good[:, 0]) < CLOCK_MIN_SPAN_S:
            return None
        ours, vehicle = good[:, 0] - good[0, 0], good[:, 1] - good[0, 1]
        rate, start = np.polyfit(ours, vehicle, 1)
        if not rate > 0:
            return None
        residual = float(np.sqrt(np.mean((vehicle - (rate * ours + start)) ** 2)) / rate)
        anchor = good[-1]          # the newest: mapping recent stamps extrapolates the least
        return VehicleClock(float(rate), float(anchor[0]), float(anchor[1]), residual)


def arrived_ns(m: MAVLinkMessage) -> int:
    """Our monotonic clock (ns) when `m` arrived: its arrival stamp (`_timestamp`, time.time()
    scale, the kernel's for a UDP datagram) moved onto the monotonic clock, or now if it has none.
    A reader held up for a while must not add that wait to a round trip."""
    now_ns = time.monotonic_ns()
    stamp = getattr(m, "_timestamp", None)
    if stamp is None:
        return now_ns
    return now_ns - max(0, int((time.time() - stamp) * 1e9))
