"""The bridge: each vehicle's MAVLink telemetry onto the zenoh keys of docs/design.md §8.

`TelemetryBridge` consumes plain pymavlink messages (it knows nothing of the link class): call
`on_message(sysid, msg)` from a MAVLink reader thread for every message of a vehicle, or
`attach(sysid, link.add_listener)`. Per vehicle it

- publishes `State` on mlcs/uav/<id>/state for every LOCAL_POSITION_NED (with the latest
  ATTITUDE), once the vehicle's HOME_POSITION is known, in the fleet ENU frame (`FleetFrame`).
  The fleet origin is `fleet` if given, else the home of vehicle `origin_sysid`, else the first
  home that arrives (which vehicle that is depends on timing: pass one of the two for a
  reproducible frame; `mlcs bridge` uses the vehicle on its first URL). Homes that arrive
  before the origin is known are kept and resolved when it is;
- publishes `Health` on mlcs/uav/<id>/health at ~2 Hz and at once when mode, armed state,
  landed state or pre-arm health change;
- holds the liveliness token mlcs/uav/<id>/alive while the vehicle is alive: declared on the
  first HEARTBEAT, undeclared (subscribers get a DELETE) when nothing at all was heard from it
  for `alive_timeout` (1.0 s; every message of any of its components counts, as in
  QGroundControl, so a lossy radio that eats a few 1 Hz heartbeats in a row cannot drop a
  vehicle whose 50 Hz states still arrive) or no HEARTBEAT came from its autopilot for
  `heartbeat_timeout` (30 s: an autopilot that died while a companion computer still talks),
  re-declared on the next HEARTBEAT. Both are vehicle seconds, as PX4's own link timers are:
  the silence (wall) times the vehicle clock's rate, which the link's TIMESYNC measures
  (`bridge.link.round_trip`), or `speed_factor` until it has. A watchdog thread checks at 10 Hz.
  Loss and return also go out as `Event`s ("link_lost" / "link_restored") on mlcs/events.

HOME_POSITION: PX4 streams it slowly or only on request. Until it is known `needs_home(sysid)`
is True and the `request_home(sysid)` callback (if given) is called about once a second; the
link owner sends MAV_CMD_REQUEST_MESSAGE(242) with it.

Standalone, without a ground station: `mlcs bridge URL [URL...]` (`bridge.bridge_cli`).
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from bridge.link.round_trip import RoundTrip, VehicleClock, arrived_ns  # noqa: E402
from bridge.mavlink.frames import FleetFrame, attitude_ned_to_enu, ned_to_enu  # noqa: E402
from bridge.mavlink.px4 import AUTOPILOT_COMPID, px4_mode_label  # noqa: E402
from bridge.mavlink.sequence_loss import SequenceLoss  # noqa: E402
from bridge.zenoh import keys, publishing, schemas  # noqa: E402
from bridge.zenoh.resolution import METRES, RADIANS, rounded  # noqa: E402

# EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE) as Health.landed_state names it
_LANDED = {0: "UNDEFINED", 1: "ON_GROUND", 2: "IN_AIR", 3: "TAKEOFF", 4: "LANDING"}


# The liveliness rules (vehicle seconds, docs/design.md §8). Any message: a 50 Hz stream through
# 50 % loss goes silent for 1 s with probability 0.5^50 per second. Heartbeat alone: 29 lost in a
# row at 1 Hz through 50 % loss happen in a 300 s flight with probability 2.5e-7.
ALIVE_TIMEOUT_S = 1.0
HEARTBEAT_TIMEOUT_S = 30.0
LATENCY_WINDOW = 50   # states whose age on arrival Health.latency_ms and state_latency_s are taken over


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


@dataclass
class _Vehicle:
    sysid: int
    last_rx: float                       # monotonic, any message
    last_hb: float | None = None         # monotonic, HEARTBEAT from the autopilot
    rx_count: int = 0
    rx_mark: tuple[float, int] = (0.0, 0)
    rx_rate: float = 0.0
    seq: SequenceLoss = field(default_factory=SequenceLoss)   # what the sequence numbers say never arrived
    loss_mark: tuple[int, int] = (0, 0)
    loss: float | None = None
    round_trip: RoundTrip | None = None  # the link's TIMESYNC: round trip and the vehicle's clock
    clock: VehicleClock | None = None    # round_trip.clock(), refreshed with each Health
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCY_WINDOW))   # states' age on arrival, s
    mode: str = "UNKNOWN"
    armed: bool = False
    landed: str = "UNDEFINED"
    battery: float = -1.0
    battery_from_status: bool = False    # BATTERY_STATUS seen: prefer it to SYS_STATUS
    prearm_ok: bool | None = None
    t: float = 0.0                       # newest vehicle time seen, s since boot
    home: tuple[float, float, float, tuple[float, float, float]] | None = None
    offset: tuple[float, float, float] | None = None
    attitude: tuple[float, float, float] | None = None   # ENU, rounded to RADIANS
    token: Any = None
    alive: bool = False
    ever_alive: bool = False
    health_key: tuple | None = None
    next_health: float = 0.0
    next_home_request: float = 0.0
    state: schemas.State | None = None


class TelemetryBridge:
    """MAVLink messages in, zenoh State/Health/liveliness out (see the module docstring).

    session: an open zenoh session (the bridge never closes it).
    fleet: the common ENU frame; None = the first vehicle's home, once it is known.
    request_home: called as request_home(sysid) while a vehicle's home is unknown (~1 Hz).
    origin_sysid: without `fleet`, the vehicle whose home is the fleet origin (None: the first
    home received). defer_origin: take no origin until set_origin_sysid() is called.
    compid: only this component's messages describe the vehicle (None = any component).
    alive_timeout, heartbeat_timeout: the liveliness rules, vehicle seconds; speed_factor: the
    vehicles' clock rate (vehicle s per wall s) assumed until a link's TIMESYNC measures it.
    Thread-safe: on_message may be called from one reader thread per vehicle.
    """

    def __init__(self, session, fleet: FleetFrame | None = None,
                 request_home: Callable[[int], None] | None = None, *,
                 origin_sysid: int | None = None, defer_origin: bool = False,
                 alive_timeout: float = ALIVE_TIMEOUT_S, heartbeat_timeout: float = HEARTBEAT_TIMEOUT_S,
                 speed_factor: float = 1.0, health_period: float = 0.5, home_request_period: float = 1.0,
                 compid: int | None = AUTOPILOT_COMPID, publish_events: bool = True,
                 publishers: publishing.Publishers | None = None) -> None:
        for name, value in (("alive_timeout", alive_timeout), ("heartbeat_timeout", heartbeat_timeout),
                            ("speed_factor", speed_factor)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.session = session
        self.publishers = publishers or publishing.Publishers(session)
        self._own_publishers = publishers is None
        self.fleet = fleet
        self.origin_sysid = origin_sysid
        self._defer_origin = defer_origin and origin_sysid is None
        self.request_home = request_home
        self.alive_timeout = alive_timeout
        self.heartbeat_timeout = heartbeat_timeout
        self.speed_factor = speed_factor
        self.health_period = health_period
        self.home_request_period = home_request_period
        self.compid = compid
        self.publish_events = publish_events
        self.states_published = 0
        self._vehicles: dict[int, _Vehicle] = {}
        self._round_trips: dict[int, RoundTrip] = {}
        self._asking: set[int] = set()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._closed = False
        self._watchdog = threading.Thread(target=self._watch, name="mav2zenoh-watchdog", daemon=True)
        self._watchdog.start()

    # ----- wiring -----
    def attach(self, sysid: int | None, add_listener: Callable[[Callable[[Any], None]], Any],
               round_trip: RoundTrip | None = None) -> None:
        """Register with a link's add_listener(cb); cb(msg) is then fed to on_message(sysid, msg).
        round_trip: the link's TIMESYNC (Health.rtt_ms, the vehicle's clock), if it measures one."""
        if sysid is not None and round_trip is not None:
            with self._lock:
                self._round_trips[sysid] = round_trip
                if sysid in self._vehicles:
                    self._vehicles[sysid].round_trip = round_trip
        add_listener(self.listener(sysid))

    def state_latency_s(self, sysid: int) -> float | None:
        """How old the vehicle's least-delayed recent state was on arrival (wall s, on its TIMESYNC
        clock; None before that clock is known)."""
        with self._lock:
            v = self._vehicles.get(sysid)
            return min(v.latencies) if v is not None and v.latencies else None

    def link_loss(self, sysid: int) -> tuple[int, int]:
        """(received, missed) of the vehicle's messages over the whole link, by sequence number."""
        with self._lock:
            v = self._vehicles.get(sysid)
            return (0, 0) if v is None else (v.seq.received, v.seq.missed)

    def listener(self, sysid: int | None = None) -> Callable[[Any], None]:
        """A callback msg -> on_message(sysid, msg) (sysid None: the message's source system)."""
        return lambda msg: self.on_message(sysid, msg)

    def set_origin_sysid(self, sysid: int) -> None:
        """Make vehicle `sysid`'s home the fleet origin (no effect once the origin is fixed)."""
        out: list = []
        with self._lock:
            if self.fleet is not None or (self.origin_sysid is not None and not self._defer_origin):
                return
            self.origin_sysid, self._defer_origin = sysid, False
            v = self._vehicles.get(sysid)
            if v is not None and v.home is not None:
                self._fix_origin(v.home, time.monotonic(), out)
        for key, obj in out:
            self._put(key, obj)

    def needs_home(self, sysid: int) -> bool:
        """True while a vehicle that was heard from has no HOME_POSITION yet."""
        with self._lock:
            v = self._vehicles.get(sysid)
            return v is not None and v.home is None

    def origin_offset(self, sysid: int) -> tuple[float, float, float] | None:
        """The vehicle's local origin in the fleet ENU frame (for FleetFrame.to_vehicle_ned);
        None before its home (and the fleet origin) is known."""
        with self._lock:
            v = self._vehicles.get(sysid)
            return None if v is None else v.offset


    def is_alive(self, sysid: int) -> bool:
        with self._lock:
            v = self._vehicles.get(sysid)
            return v is not None and v.alive

    def latest_state(self, sysid: int) -> schemas.State | None:
        with self._lock:
            v = self._vehicles.get(sysid)
            return None if v is None else v.state

    @property
    def sysids(self) -> list[int]:
        with self._lock:
            return sorted(self._vehicles)

    # ----- input -----
    def on_message(self, sysid: int | None, msg: Any) -> None:
        """Feed one pymavlink message of vehicle `sysid` (None: msg.get_srcSystem())."""
        kind = msg.get_type()
        if kind == "BAD_DATA" or self._closed:
            return
        src = msg.get_srcSystem()
        if sysid is None:
            sysid = src
        elif src != sysid:
            return
        if sysid <= 0:
            return
        now = time.monotonic()
        wall = getattr(msg, "_timestamp", None) or time.time()
        out: list[tuple[str, schemas.Message]] = []
        with self._lock:
            if self._closed:
                return
            v = self._vehicles.get(sysid)
            if v is None:
                v = self._vehicles[sysid] = _Vehicle(sysid, now, rx_mark=(now, 0),
                                                     round_trip=self._round_trips.get(sysid))
            v.last_rx = now
            v.rx_count += 1
            v.seq.note(msg.get_srcComponent(), msg.get_seq())
            if self.compid is not None and msg.get_srcComponent() != self.compid:
                return
            handler = _HANDLERS.get(kind)
            if handler is not None:
                handler(self, v, msg, now, wall, out)
        for key, obj in out:
            self._put(key, obj)

    # ----- message handlers (called with the lock held; append what to publish) -----
    def _on_heartbeat(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        if m.type == mav.MAV_TYPE_GCS or m.autopilot == mav.MAV_AUTOPILOT_INVALID:
            return
        v.last_hb = now
        v.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        v.mode = px4_mode_label(m.custom_mode, m.base_mode, m.autopilot)
        if not v.alive:
            v.token = self.session.liveliness().declare_token(keys.uav_alive(v.sysid))
            v.alive = True
            if self.publish_events:
                kind, text = ("link_restored", "heartbeat back") if v.ever_alive else ("link_up", "first heartbeat")
                out.append((keys.EVENTS, schemas.Event(t=v.t, wall=time.time(), kind=kind, sysid=v.sysid,
                                                message=f"vehicle {v.sysid}: {text}")))
            v.ever_alive = True
            if v.home is None:
                v.next_home_request = 0.0        # ask at once (from the watchdog thread)
        self._health_if_changed(v, now, out)

    def _on_local_position(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        v.t = max(v.t, m.time_boot_ms / 1000.0)
        if v.offset is None or v.attitude is None or not _finite(m.x, m.y, m.z, m.vx, m.vy, m.vz):
            return
        local = (float(m.x), float(m.y), float(m.z))
        st = schemas.State(sysid=v.sysid, t=m.time_boot_ms / 1000.0,
                      position=rounded(FleetFrame.to_fleet_enu(local, v.offset), METRES),
                      velocity=rounded(ned_to_enu(m.vx, m.vy, m.vz), METRES), attitude=v.attitude,
                      local_ned=local, received=wall)
        v.state = st
        if v.clock is not None and v.clock.steady:      # its age when it arrived, not when it was read
            v.latencies.append(arrived_ns(m) / 1e9 - v.clock.our_time(st.t))
        out.append((keys.uav_state(v.sysid), st))

    def _on_attitude(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        if _finite(m.roll, m.pitch, m.yaw):         # rounded once here, not at each of the states it goes into
            v.attitude = rounded(attitude_ned_to_enu(m.roll, m.pitch, m.yaw), RADIANS)

    def _on_home(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        home = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3, (m.x, m.y, m.z))
        if not _finite(*home[:3], *home[3]):
            return
        v.home = home
        if self.fleet is None:
            if self._defer_origin or (self.origin_sysid is not None and self.origin_sysid != v.sysid):
                return                          # kept in v.home until the origin is known
            self._fix_origin(home, now, out)
            return
        first = v.offset is None
        v.offset = self.fleet.vehicle_origin_offset_enu(*home)
        if first:
            self._health(v, now, out)

    def _fix_origin(self, home, now: float, out: list) -> None:
        self.fleet = FleetFrame(*home[:3])
        for other in self._vehicles.values():
            if other.home is not None:
                other.offset = self.fleet.vehicle_origin_offset_enu(*other.home)
                if other.last_hb is not None:
                    self._health(other, now, out)

    def _on_extended_sys_state(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        v.landed = _LANDED.get(m.landed_state, str(m.landed_state))
        self._health_if_changed(v, now, out)

    def _on_sys_status(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        if not v.battery_from_status:
            v.battery = m.battery_remaining / 100.0 if m.battery_remaining >= 0 else -1.0
        bit = mav.MAV_SYS_STATUS_PREARM_CHECK
        if m.onboard_control_sensors_present & bit:
            v.prearm_ok = bool(m.onboard_control_sensors_health & bit)
        self._health_if_changed(v, now, out)

    def _on_battery_status(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        if m.id == 0:
            v.battery_from_status = True
            v.battery = m.battery_remaining / 100.0 if m.battery_remaining >= 0 else -1.0

    def _on_timed(self, v: _Vehicle, m, now: float, wall: float, out: list) -> None:
        v.t = max(v.t, m.time_boot_ms / 1000.0)

    # ----- health -----
    def _health_if_changed(self, v: _Vehicle, now: float, out: list) -> None:
        if (v.mode, v.armed, v.landed, v.prearm_ok) != v.health_key and v.last_hb is not None:
            self._health(v, now, out)

    def _health(self, v: _Vehicle, now: float, out: list) -> None:
        t0, n0 = v.rx_mark
        if now - t0 >= 0.25:
            v.rx_rate = (v.rx_count - n0) / (now - t0)
            v.rx_mark = (now, v.rx_count)
            r0, m0 = v.loss_mark
            got, missed = v.seq.received - r0, max(0, v.seq.missed - m0)   # < 0: the last window's came late
            if got + missed > 0:
                v.loss = missed / (got + missed)
            v.loss_mark = (v.seq.received, v.seq.missed)
        v.health_key = (v.mode, v.armed, v.landed, v.prearm_ok)
        v.next_health = now + self.health_period
        link_age = now - v.last_hb if v.last_hb is not None else now - v.last_rx
        rtt = v.round_trip.median_s() if v.round_trip is not None else None
        clock = v.clock = v.round_trip.clock() if v.round_trip is not None else None
        if clock is None or not clock.steady:
            v.latencies.clear()          # ages taken on a clock that no longer holds
        out.append((keys.uav_health(v.sysid), schemas.Health(
            sysid=v.sysid, t=v.t, mode=v.mode, armed=v.armed, landed_state=v.landed,
            battery_remaining=v.battery, link_age=link_age, rx_rate_hz=v.rx_rate,
            prearm_ok=v.prearm_ok, origin_enu=v.offset, loss=v.loss,
            rtt_ms=None if rtt is None else 1000.0 * rtt,
            clock_skew=None if clock is None else clock.rate,
            clock_offset_ms=None if clock is None else 1000.0 * (clock.vehicle_time(now) - time.time()),
            latency_ms=1000.0 * statistics.median(v.latencies) if v.latencies else None,
            fleet_origin=None if self.fleet is None else (self.fleet.origin_lat, self.fleet.origin_lon,
                                                          self.fleet.origin_alt))))

    # ----- watchdog: liveliness, periodic health, home requests -----
    def _watch(self) -> None:
        while not self._stop.wait(0.1):
            try:
                self.check()
            except Exception as exc:  # never let the watchdog die
                print(f"mav2zenoh: watchdog error: {exc!r}", file=sys.stderr)

    def check(self, now: float | None = None) -> None:
        """One watchdog pass (the thread calls this at 10 Hz)."""
        now = time.monotonic() if now is None else now
        out: list[tuple[str, schemas.Message]] = []
        ask: list[int] = []
        with self._lock:
            for v in self._vehicles.values():
                if v.alive:
                    rate = self._clock_rate(v)
                    silent = rate * (now - v.last_rx)
                    no_hb = rate * (now - v.last_hb) if v.last_hb is not None else silent
                    if silent > self.alive_timeout or no_hb > self.heartbeat_timeout:
                        self._undeclare(v)
                        if self.publish_events:
                            why = (f"nothing heard for {silent:.1f} s of vehicle time" if silent > self.alive_timeout
                                   else f"no heartbeat from its autopilot for {no_hb:.1f} s of vehicle time "
                                        "(other messages still arrive)")
                            out.append((keys.EVENTS, schemas.Event(t=v.t, wall=time.time(), kind="link_lost",
                                                            sysid=v.sysid, message=f"vehicle {v.sysid}: {why}")))
                        self._health(v, now, out)
                    elif v.home is None and now >= v.next_home_request:
                        v.next_home_request = now + self.home_request_period
                        ask.append(v.sysid)
                if v.last_hb is not None and now >= v.next_health:
                    self._health(v, now, out)
        for key, obj in out:
            self._put(key, obj)
        if self.request_home is not None:
            for sysid in ask:
                self._ask_home(sysid)

    def _clock_rate(self, v: _Vehicle) -> float:
        """Vehicle seconds per wall second on this vehicle's link: its TIMESYNC clock's rate once
        measured (refreshed with each Health), else the speed factor given."""
        return v.clock.rate if v.clock is not None else self.speed_factor

    def _ask_home(self, sysid: int) -> None:
        """request_home(sysid) on a short-lived thread (it may block, e.g. waiting for an ACK:
        the watchdog must keep its 10 Hz), at most one in flight per vehicle."""
        with self._lock:
            if sysid in self._asking:
                return
            self._asking.add(sysid)

        def ask() -> None:
            try:
                self.request_home(sysid)
            except Exception as exc:
                print(f"mav2zenoh: request_home({sysid}) failed: {exc!r}", file=sys.stderr)
            finally:
                with self._lock:
                    self._asking.discard(sysid)
        threading.Thread(target=ask, name=f"mav2zenoh-home {sysid}", daemon=True).start()

    def _undeclare(self, v: _Vehicle) -> None:
        token, v.token, v.alive = v.token, None, False
        if token is not None:
            try:
                token.undeclare()
            except Exception:
                pass

    def _put(self, key: str, obj: schemas.Message) -> None:
        if self._closed:
            return
        try:
            if self.publishers.put(key, obj) and isinstance(obj, schemas.State):
                self.states_published += 1
        except Exception as exc:   # a publishing error must not kill a MAVLink reader thread
            print(f"mav2zenoh: cannot publish {key}: {exc!r}", file=sys.stderr)

    def close(self) -> None:
        """Stop the watchdog, drop every liveliness token and publisher (not the session)."""
        with self._lock:
            self._closed = True
        self._stop.set()
        if self._watchdog.is_alive() and threading.current_thread() is not self._watchdog:
            self._watchdog.join(timeout=2.0)
        with self._lock:
            for v in self._vehicles.values():
                self._undeclare(v)
        if self._own_publishers:
            self.publishers.close()

    def __enter__(self) -> "TelemetryBridge":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


_HANDLERS: dict[str, Callable] = {
    "HEARTBEAT": TelemetryBridge._on_heartbeat,
    "LOCAL_POSITION_NED": TelemetryBridge._on_local_position,
    "ATTITUDE": TelemetryBridge._on_attitude,
    "HOME_POSITION": TelemetryBridge._on_home,
    "EXTENDED_SYS_STATE": TelemetryBridge._on_extended_sys_state,
    "SYS_STATUS": TelemetryBridge._on_sys_status,
    "BATTERY_STATUS": TelemetryBridge._on_battery_status,
    "GLOBAL_POSITION_INT": TelemetryBridge._on_timed,
}
