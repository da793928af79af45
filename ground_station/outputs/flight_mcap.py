"""flight.mcap: every run folder's recording, for Foxglove and any MCAP reader (issue 12).

A flight observer, in `mlcs sim` and `mlcs fly` alike. It writes, on one time line (log time =
the flight's start on the wall clock + flight time, so vehicle time keeps its pace at any speed
factor):
- JSON channels with our schemas, one per zenoh key: in `mlcs sim` the flight's own messages
  (`mlcs/events`, `mlcs/uav/<id>/setpoint`, `mlcs/formation/state`, `mlcs/formation/error`,
  built as `publisher` builds them); in `mlcs fly` everything the process puts on zenoh and the
  truth it hears, through `record_sample` as a `publishing.Publishers` tap (no subscriber: one
  cost the ground station CPU and, at high speed factors, its setpoint rate; what recording costs
  is benchmarks/recording_cost.py's), queued and written in
  batches at the scene's rate;
- the Foxglove viewing channels of `foxglove_view.FormationView` (scene, transforms, map
  positions, named errors, log), fed with the same messages; the scene at SCENE_RATE_HZ.
`live=(host, port)` also serves all of it over the Foxglove WebSocket protocol while it flies
(`mlcs fly --foxglove`); path None: live only, no file.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path

import foxglove
import msgspec
import numpy as np
from foxglove.mcap import MCAPWriteOptions

from bridge.mavlink.px4 import SITL_HOME
from bridge.zenoh import publishing, schemas
from ground_station.flight.fleet import Target
from ground_station.flight.observer import FlightEvent, FlightObserver, MissionTick
from ground_station.outputs.foxglove_view import FormationView, desired_path, serve
from ground_station.outputs.publisher import event_messages, setpoint_messages, tick_messages
from ground_station.planner.mission import Mission

SCENE_RATE_HZ = 10.0
_WRITE_OPTIONS = MCAPWriteOptions(compression_threads=0)   # zstd's worker threads cost more than they save here
MAX_PENDING = 2000
_UNKNOWN = object()       # a tapped sample's route when its encoding is not one of our schemas


class _Due(msgspec.Struct):
    """Of a truth sample only `wall`: the instant it was due by its vehicle's clock (time.time())."""
    wall: float


_DUE = msgspec.json.Decoder(_Due)


class JsonChannels:
    """One MCAP JSON channel per zenoh key, its JSON schema made from our msgspec struct (so
    Foxglove and any reader know every field): what flight.mcap and `mlcs record` write."""

    def __init__(self, context: foxglove.Context) -> None:
        self._ctx = context
        self._channels: dict[str, foxglove.Channel] = {}

    def log(self, key: str, cls: type | None, payload: bytes, log_time_ns: int) -> None:
        """A payload on `key`; cls None: a schemaless JSON channel (not one of our schemas)."""
        self.channel_log(key, cls)(payload, log_time_ns)

    def channel_log(self, key: str, cls: type | None) -> Callable[[bytes, int], None]:
        """log(payload, log_time_ns) of `key`'s channel, made on first use.

        The payload is JSON bytes already: the channel's own log() would check its encoding and
        type at every sample, which adds up at grid-9's rates."""
        ch = self._channels.get(key)
        if ch is None:
            schema = None if cls is None else foxglove.Schema(
                name=cls.schema, encoding="jsonschema", data=msgspec.json.encode(msgspec.json.schema(cls)))
            ch = foxglove.Channel(key, schema=schema, message_encoding="json", context=self._ctx)
            self._channels[key] = ch
        return ch.base.log


class FlightMcap(FlightObserver):
    """Writes one flight to `path`; close() finishes the file (also after a failed flight).

    positions: where the vehicles are, (n, 3) in formation order, for the scene before the
    mission where no state is on zenoh (`mlcs sim`: its fleet's truth)."""

    def __init__(self, path: str | Path | None, mission: Mission, start_wall: float | None = None,
                 own_messages: bool = True, live: tuple[str, int] | None = None,
                 positions: tuple[list[int], Callable[[], np.ndarray | None]] | None = None) -> None:
        self.path = None if path is None else Path(path)
        self._own = own_messages                          # build the flight's messages (False: tapped)
        self._base_ns = int((time.time() if start_wall is None else start_wall) * 1e9)
        self._ctx = foxglove.Context()
        self._writer = None if self.path is None else foxglove.open_mcap(
            self.path, allow_overwrite=True, writer_options=_WRITE_OPTIONS, context=self._ctx)
        self.server = None if live is None else serve(self._ctx, *live)
        self._lock = threading.Lock()                    # zenoh's threads and the flight's
        self._json = JsonChannels(self._ctx)
        origin = (mission.origin.lat_deg, mission.origin.lon_deg, mission.origin.alt_m) if mission.origin else SITL_HOME
        self.view = FormationView(self._ctx, desired_path(mission), origin, on_error=self._failed)
        self._positions = positions
        self._pending: deque[tuple[str, bytes, str, float]] = deque()   # tapped (monotonic), not yet written
        self._routes: dict[tuple[str, str], object] = {}  # (key, encoding) -> _route's answer
        self._clock: tuple[Callable[[], float], Callable[[], float]] = (lambda: 0.0, lambda: 1.0)   # tap()
        self._heard_t = 0.0                               # flight time of the last tapped sample written
        self._due_t: dict[str, float] = {}                # truth key -> flight time of its last sample
        self._t = 0.0                                     # flight time of the current tick
        self._next_scene = 0.0
        self.errors = 0
        self.closed = False

    def _ns(self, t: float) -> int:
        return self._base_ns + int(round(t * 1e9))

    # ----- our schemas, as JSON ---------------------------------------------------------------------
    def _record(self, key: str, msg: schemas.Message, t: float) -> None:
        """One of the flight's own messages (`mlcs sim`), written and viewed at once."""
        with self._lock:
            if self.closed:
                return
            try:
                ns = self._ns(t)
                self._json.log(key, type(msg), schemas.encode(msg)[0], ns)
                self.view.observe(msg, ns)
            except Exception as e:  # noqa: BLE001 - recording must never stop a flight
                self._failed(f"cannot record {key}", e)

    def tap(self, now: Callable[[], float], speed_factor: Callable[[], float]) -> publishing.Tap:
        """`record_sample`, as the publishing.Publishers tap of `mlcs fly`, putting what it hears
        on the flight's time line: `now()` is the flight time (vehicle s), which runs
        `speed_factor()` times the wall clock (read at each batch: the fleet settles it on connect)."""
        self._clock = (now, speed_factor)
        return self.record_sample

    def record_sample(self, key: str, payload: bytes, encoding: str) -> None:
        """A zenoh sample the flight did not make itself (`mlcs fly`: the bridge's state and
        health, the vehicles' truth) as it came; unknown schemas are skipped. Any thread:
        stamped with the wall clock, queued, and written in a batch on the flight's next tick at
        the flight time it was heard at (`tap`), a truth sample at the time it was due (a vehicle
        puts its truth in bursts, vehicle_sitl.truth). No lock, no decoding and no look at the
        fleet's clock (its view's lock) per sample: the fleet's clock is read once a batch."""
        self._pending.append((key, payload, encoding, time.monotonic()))
        if len(self._pending) >= MAX_PENDING:            # no ticks for a while (the safe state)
            self._drain()

    def _drain(self) -> None:
        """Write the tapped samples: many a drain at grid-9, so each takes its key's route (its
        channel, how the view takes it) from a cache, and the newest of the drawn keys go to the
        view under one lock."""
        with self._lock:
            if self.closed:
                return
            pending, routes = self._pending, self._routes
            newest: dict[str, tuple[bytes, str, int]] = {}
            now, factor = self._clock
            speed_factor = factor()
            wall_now, t = time.monotonic(), self._heard_t
            try:
                t_now = now()
            except Exception:  # noqa: BLE001 - a fleet without a clock (yet, or any more): the last time
                t_now = t
            epoch = t_now - speed_factor * time.time()         # the flight time of time.time() = 0
            while pending:
                key, payload, encoding, heard = pending.popleft()
                # the flight time it was heard at, never before the last one written: the fleet's
                # clock moves by a state's jitter between drains, and log times must not go back
                t = max(t, t_now - speed_factor * (wall_now - heard))
                route = routes.get((key, encoding))
                try:
                    if route is None:
                        route = routes[(key, encoding)] = self._route(key, encoding)
                    if route is _UNKNOWN:
                        continue
                    log, kind, due = route
                    ns = self._ns(self._due_at(key, payload, epoch, speed_factor, t_now, t) if due else t)
                    log(payload, ns)
                    if kind == "newest":
                        newest[key] = (payload, encoding, ns)
                    elif kind == "each":
                        self.view.offer(key, payload, encoding, ns)
                except Exception as e:  # noqa: BLE001 - recording must never stop a flight
                    self._failed(f"cannot record {key}", e)
            self._heard_t = t
            if newest:
                self.view.offer_newest(newest)

    def _due_at(self, key: str, payload: bytes, epoch: float, speed_factor: float, t_now: float,
                heard_t: float) -> float:
        """The flight time a truth sample was due at (its `wall` on the flight's time line, `epoch`
        being time.time() = 0's), never after the drain (another machine's clock) nor before its
        key's last sample; heard_t when its payload has no `wall`."""
        try:
            t = min(t_now, epoch + speed_factor * _DUE.decode(payload).wall)
        except msgspec.DecodeError:
            t = heard_t
        t = self._due_t[key] = max(t, self._due_t.get(key, t))
        return t

    def _route(self, key: str, encoding: str) -> tuple[Callable[[bytes, int], None], str, bool] | object:
        """Where a key's samples go: its channel's log, the view's kind and whether it is stamped
        with the time it was due (truth), or _UNKNOWN (not our schema)."""
        cls = schemas.SCHEMAS.get(schemas.schema_of(encoding))
        if cls is None:
            return _UNKNOWN
        return self._json.channel_log(key, cls), self.view.kind(key), cls is schemas.Truth

    def _failed(self, what: str, e: Exception) -> None:
        self.errors += 1
        if self.errors == 1:
            print(f"mlcs: flight.mcap: {what}: {e!r}", file=sys.stderr)

    # ----- the flight -------------------------------------------------------------------------------
    def on_tick(self, phase: str, t: float) -> None:
        self._t = t
        if t + 1e-9 < self._next_scene:
            return
        self._next_scene = t + 1.0 / SCENE_RATE_HZ
        self._drain()                                    # the tapped samples, a batch at the scene's rate
        with self._lock:
            if self.closed:
                return
            try:
                if self._positions is not None:
                    sysids, where = self._positions
                    p = where()
                    if p is not None:
                        self.view.set_positions(sysids, p)
                self.view.emit(self._ns(t))
            except Exception as e:  # noqa: BLE001
                self._failed("cannot draw the scene", e)

    def on_event(self, event: FlightEvent) -> None:
        for key, msg in event_messages(event) if self._own else ():
            self._record(key, msg, event.t)

    def on_setpoints(self, t: float, sysids: Sequence[int], targets: Sequence[Target]) -> None:
        for key, msg in setpoint_messages(t, sysids, targets) if self._own else ():
            self._record(key, msg, t)

    def on_mission_tick(self, tick: MissionTick) -> None:
        for key, msg in tick_messages(tick) if self._own else ():
            self._record(key, msg, self._t)

    def close(self) -> None:
        self._drain()
        with self._lock:
            if self.closed:
                return
            self.closed = True
            if self._writer is not None:
                self._writer.close()
            if self.server is not None:
                self.server.stop()
