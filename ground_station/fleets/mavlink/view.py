"""What the ground station knows of its vehicles, taken from zenoh only (docs/design.md §2).

The formation layer never reads MAVLink: it reads `mlcs/uav/<id>/state`, as any other zenoh
subscriber would, so a real drone and a SITL vehicle take one code path. This module also keeps
the fleet's clock (the vehicles' reported time, never the wall clock) and notices a vehicle
that went silent or whose liveliness token disappeared.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from bridge.zenoh import keys, publishing, schemas
from ground_station.fleets.mavlink.clock import FleetClock

# Vehicle seconds without state before a vehicle counts as lost: PX4's default COM_OF_LOSS_T,
# when the vehicle itself gives up on our setpoints and fails safe. A shorter gap (a radio's
# burst of losses, a short outage) is ridden through on the predicted state.
LOST_AFTER_S = 1.0
# Vehicle seconds a clock or position may be projected past its last sample: a vehicle that
# stalls then stops the fleet clock instead of letting it run ahead and jump back later.
MAX_EXTRAPOLATION_S = 0.25
CLOCK_LEAK = 0.002   # vehicle s per wall s the least-delay clock offset is allowed to drift
# Apparent lateness (vehicle s) that, held for CLOCK_RESET_N states in a row, re-seeds the offset.
# Small on purpose: after a vehicle's clock fell behind the wall clock (a SITL process that could
# not keep up resumes where it was) its states would otherwise look that much older for a minute
# (CLOCK_LEAK gives the offset back only slowly, and the prediction error grows with the speed
# factor); a re-seed on a backlog instead is undone by the next fresh state, since the offset
# takes any higher one at once.
CLOCK_RESET_S = 0.03
CLOCK_RESET_N = 10
MAX_DELAY_S = 0.5    # vehicle s: a longer measured one-way delay is not predicted across (held at this)
# A state stamped this much before the vehicle's newest is from a new boot (PX4's time_boot_ms
# restarts at 0): jitter reorders states by milliseconds, never by a second.
RESTART_BACKSTEP_S = 1.0


@dataclass
class Sample:
    state: schemas.State
    wall: float          # when the bridge received it (time.time())


class FleetView:
    """Latest state and liveliness per vehicle, plus the fleet clock."""

    def __init__(self, session, sysids: list[int], clock: FleetClock | None = None) -> None:
        """clock: the fleet's (its speed factor settled; default x1)."""
        self.sysids = list(sysids)
        self.clock = clock if clock is not None else FleetClock(1.0)
        self._lock = threading.Condition()
        self._state: dict[int, Sample] = {}
        self._alive: set[int] = set()
        self._ever_alive: set[int] = set()
        self._new = 0
        self._awaited: int | None = None      # the vehicle whose next state wait_update is waiting for
        self._clock: dict[int, list] = {}    # sysid -> [offset, wall of offset, n over]
        self._delay: dict[int, float] = {}    # sysid -> one-way delay of the least-delayed states, vehicle s
        self._restarted: dict[int, str] = {}  # sysid -> what showed it rebooted (never flown again)
        self._subs = [
            session.declare_subscriber("mlcs/uav/*/state", publishing.inline(self._on_state)),
            session.liveliness().declare_subscriber("mlcs/uav/*/alive", self._on_alive, history=True),
        ]

    # ----- zenoh callbacks (zenoh's threads) ----------------------------------------------
    def _on_state(self, sample) -> None:
        """Inline (publishing.inline): on the bridge's reader thread as it puts the state, or on
        zenoh's for another process's; it only decodes and takes the view's lock."""
        try:
            st = schemas.decode(sample)
        except Exception:  # noqa: BLE001 - a foreign publisher must not stop the flight
            return
        if st.sysid not in self.sysids:
            return
        with self._lock:
            if st.sysid in self._restarted:
                return                       # a rebooted vehicle is not the one we were flying
            prev = self._state.get(st.sysid)
            if prev is not None and st.t < prev.state.t - RESTART_BACKSTEP_S:
                self._restarted[st.sysid] = (f"restarted: its clock went back from {prev.state.t:.1f} s "
                                             f"to {st.t:.1f} s")
                self._lock.notify_all()
                return
            self._state[st.sysid] = Sample(st, self._arrival(st))
            self._new += 1
            if self._awaited is None or st.sysid == self._awaited:
                self._lock.notify_all()          # nobody waits for the others' states: not woken for them

    def _arrival(self, st: schemas.State) -> float:
        """When the state would have arrived with the least delay seen (wall, time.time()).

        A MAVLink reader that was held up (GIL, CPU) parses a backlog at once and stamps every
        old message "now": taken at face value that makes old states look fresh and moves the
        fleet clock backwards. The offset vehicle time - K*wall of the least-delayed recent
        samples does not move with a backlog; it is re-seeded when a vehicle's clock really
        jumps (a SITL that fell behind resyncs)."""
        k = self.clock.factor
        off = st.t - k * st.received
        c = self._clock.get(st.sysid)
        if c is None:
            self._clock[st.sysid] = [off, st.received, 0]
            return st.received
        best = c[0] - CLOCK_LEAK * (st.received - c[1])
        if off >= best:
            c[:] = [off, st.received, 0]
            return st.received
        arrival = (st.t - best) / k
        c[2] = c[2] + 1 if k * (st.received - arrival) > CLOCK_RESET_S else 0
        if c[2] >= CLOCK_RESET_N:
            c[:] = [off, st.received, 0]
            return st.received
        return arrival

    def _on_alive(self, sample) -> None:
        sysid = keys.sysid_from_key(str(sample.key_expr))
        if sysid is None:
            return
        import zenoh
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self._alive.discard(sysid)
            else:
                self._alive.add(sysid)
                self._ever_alive.add(sysid)
            self._lock.notify_all()

    # ----- queries -------------------------------------------------------------------------
    def wait_update(self, seen: int, timeout: float, sysid: int | None = None) -> int:
        """Block until a state newer than counter `seen` arrives (or timeout); returns the counter.
        With `sysid`, only that vehicle's next state (or a change of liveliness) wakes the
        caller: with nine vehicles the others' states would, many times a tick, for nothing."""
        with self._lock:
            if self._new == seen:
                self._awaited = sysid
                self._lock.wait(timeout)
                self._awaited = None
            return self._new

    def has_state(self, sysid: int) -> bool:
        with self._lock:
            return sysid in self._state

    def state(self, sysid: int) -> Sample | None:
        with self._lock:
            return self._state.get(sysid)

    def age(self, sysid: int) -> float:
        """Wall seconds since the last state of this vehicle reached the bridge (its true receipt
        time: a late state still proves the vehicle is alive)."""
        s = self.state(sysid)
        return float("inf") if s is None else time.time() - s.state.received

    def set_delay(self, sysid: int, seconds: float) -> None:
        """The one-way delay (vehicle s) of this vehicle's least-delayed states, as measured by the
        link (bridge.link.round_trip): a state arrives that much after its stamp, so the clock and the
        prediction add it (docs/design.md §5.3). 0 until measured; clipped to [0, MAX_DELAY_S]."""
        self._delay[sysid] = min(max(float(seconds), 0.0), MAX_DELAY_S) if seconds == seconds else 0.0

    def delay(self, sysid: int) -> float:
        return self._delay.get(sysid, 0.0)

    def sample_time(self, s: Sample) -> float:
        """The vehicle's clock when this sample arrived: its stamp plus the link's delay."""
        return s.state.t + self._delay.get(s.state.sysid, 0.0)

    def vehicle_time(self, sysid: int) -> float:
        """The vehicle's clock now: its last sample's arrival time advanced by the (scaled) wall
        time since, at most MAX_EXTRAPOLATION_S."""
        s = self.state(sysid)
        if s is None:
            raise KeyError(sysid)
        return self.sample_time(s) + min(self.clock.vehicle_s(time.time() - s.wall), MAX_EXTRAPOLATION_S)

    def predicted_position(self, sysid: int, predict: bool = True) -> np.ndarray:
        """Fleet-ENU position now: the delayed sample pushed forward by its velocity (docs/design.md §5)."""
        s = self.state(sysid)
        if s is None:
            raise KeyError(sysid)
        return self.position_of(s, predict)

    def position_of(self, s: Sample, predict: bool = True) -> np.ndarray:
        """A sample's fleet-ENU position, pushed forward to now by its velocity if `predict`: over
        the link's delay and the (scaled) wall time since it arrived."""
        p = np.asarray(s.state.position, dtype=float)
        if not predict:
            return p
        tau = self._delay.get(s.state.sysid, 0.0) + min(self.clock.vehicle_s(time.time() - s.wall),
                                                        MAX_EXTRAPOLATION_S)
        return p + np.asarray(s.state.velocity, dtype=float) * tau

    def why_lost(self, sysid: int) -> str:
        """Why lost() names this vehicle, in words."""
        with self._lock:
            return self._restarted.get(sysid, "no state / liveliness")

    def lost(self) -> list[int]:
        """Vehicles that went silent, whose liveliness token was deleted, or that rebooted."""
        now, clock = time.time(), self.clock
        with self._lock:           # one look under the lock: the flight asks at every state it waits for
            gone = {i for i in self._ever_alive if i not in self._alive} | set(self._restarted)
            gone.update(i for i, s in self._state.items() if clock.vehicle_s(now - s.state.received) > LOST_AFTER_S)
        return sorted(gone)

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
