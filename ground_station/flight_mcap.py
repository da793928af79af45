"""flight.mcap: every run folder's recording, for Foxglove and any MCAP reader (issue 12).

A flight observer, in `mlcs sim` and `mlcs fly` alike. It writes, on one time line (log time =
the flight's start on the wall clock + flight time, so vehicle time keeps its pace at any speed
factor):
- JSON channels with our schemas, one per zenoh key: in `mlcs sim` the flight's own messages
  (`mlcs/events`, `mlcs/uav/<id>/setpoint`, `mlcs/formation/state`, `mlcs/formation/error`,
  built as `publisher` builds them); in `mlcs fly` everything the process puts on zenoh and the
  truth it hears, through `record_sample` as a `telemetry.Publishers` tap (no subscriber: at
  x5 one cost the ground station 17 % of a core and its setpoint rate);
- Foxglove channels made for viewing: `/scene` (SceneUpdate: each vehicle, the desired and the
  actual structure, the centroid's recent path, the mission's whole desired path), `/tf`
  (FrameTransforms world → formation → each vehicle), `/log` (events as Log).
The scene and transforms go at SCENE_RATE_HZ; everything else at the rate it happens.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path

import foxglove
import msgspec
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm

from bridge import telemetry as tm
from ground_station.fleet import Target
from ground_station.observer import FlightEvent, FlightObserver, MissionTick
from ground_station.planner.mission import Mission
from ground_station.publisher import event_messages, setpoint_messages, tick_messages

SCENE_RATE_HZ = 10.0
TRAIL_S = 20.0              # the centroid's path shown behind the formation
PATH_POINTS = 400           # the mission's desired path, sampled
VEHICLE_SIZE_M = 0.35
_LEVELS = {"abort": fm.LogLevel.Error, "vehicle_lost": fm.LogLevel.Error, "separation": fm.LogLevel.Error,
           "left_offboard": fm.LogLevel.Error, "command_failed": fm.LogLevel.Warning,
           "holding": fm.LogLevel.Warning}
_DESIRED, _ACTUAL = fm.Color(r=0.2, g=0.6, b=1.0, a=0.9), fm.Color(r=1.0, g=0.45, b=0.1, a=1.0)


def _vec(p) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pt(p) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _yaw_quaternion(psi: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(psi / 2.0), w=math.cos(psi / 2.0))


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class JsonChannels:
    """One MCAP JSON channel per zenoh key, its JSON schema made from our msgspec struct (so
    Foxglove and any reader know every field): what flight.mcap and `mlcs record` write."""

    def __init__(self, context: foxglove.Context) -> None:
        self._ctx = context
        self._channels: dict[str, foxglove.Channel] = {}

    def log(self, key: str, cls: type | None, payload: bytes, log_time_ns: int) -> None:
        """A payload on `key`; cls None: a schemaless JSON channel (not one of our schemas)."""
        ch = self._channels.get(key)
        if ch is None:
            schema = None if cls is None else foxglove.Schema(
                name=cls.schema, encoding="jsonschema", data=msgspec.json.encode(msgspec.json.schema(cls)))
            ch = foxglove.Channel(key, schema=schema, message_encoding="json", context=self._ctx)
            self._channels[key] = ch
        ch.log(payload, log_time=log_time_ns)


class FlightMcap(FlightObserver):
    """Writes one flight to `path`; close() finishes the file (also after a failed flight)."""

    def __init__(self, path: str | Path, mission: Mission, start_wall: float | None = None,
                 own_messages: bool = True) -> None:
        self.path = Path(path)
        self._own = own_messages                          # build the flight's messages (False: tapped)
        self._desired_path = mission.desired_many(np.linspace(0.0, mission.duration_s, PATH_POINTS))[0][:, :3]
        self._base_ns = int((time.time() if start_wall is None else start_wall) * 1e9)
        self._ctx = foxglove.Context()
        self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=self._ctx)
        self._lock = threading.Lock()                    # zenoh's threads and the flight's
        self._json = JsonChannels(self._ctx)
        self._scene = fch.SceneUpdateChannel("/scene", context=self._ctx)
        self._tf = fch.FrameTransformsChannel("/tf", context=self._ctx)
        self._log = fch.LogChannel("/log", context=self._ctx)
        self._t = 0.0                                     # flight time of the current tick
        self._next_scene = 0.0
        self._trail: deque[tuple[float, ...]] = deque(maxlen=int(TRAIL_S * SCENE_RATE_HZ))
        self._path_sent = False
        self.errors = 0
        self.closed = False

    def _ns(self, t: float) -> int:
        return self._base_ns + int(round(t * 1e9))

    # ----- our schemas, as JSON ---------------------------------------------------------------------
    def _record(self, key: str, msg: tm._Msg, t: float) -> None:
        self._write(key, type(msg), tm.encode(msg)[0], t)

    def _write(self, key: str, cls: type, payload: bytes, t: float) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                self._json.log(key, cls, payload, self._ns(t))
                if cls is tm.Event:
                    self._log_event(tm.decode(payload, tm.encoding_of(tm.Event)), t)
            except Exception as e:  # noqa: BLE001 - recording must never stop a flight
                self.errors += 1
                if self.errors == 1:
                    print(f"mlcs: flight.mcap: cannot record {key}: {e!r}", file=sys.stderr)

    def record_sample(self, key: str, payload: bytes, encoding: str, t: float) -> None:
        """A zenoh sample the flight did not make itself (`mlcs fly`: the bridge's state and
        health, the vehicles' truth) as it came, at flight time t; unknown schemas are skipped."""
        cls = tm.SCHEMAS.get(tm.schema_of(encoding))
        if cls is not None:
            self._write(key, cls, payload, t)

    # ----- the flight -------------------------------------------------------------------------------
    def on_tick(self, phase: str, t: float) -> None:
        self._t = t

    def on_event(self, event: FlightEvent) -> None:
        for key, msg in event_messages(event) if self._own else ():
            self._record(key, msg, event.t)

    def _log_event(self, ev: tm.Event, t: float) -> None:
        """Every event on mlcs/events (the flight's and the bridge's) as a Foxglove Log too."""
        level = _LEVELS.get(ev.kind, fm.LogLevel.Info)
        self._log.log(fm.Log(timestamp=_stamp(self._ns(t)), level=level, message=ev.message,
                             name=f"mlcs.{ev.phase or 'bridge'}", file=ev.kind, line=ev.sysid or 0),
                      log_time=self._ns(t))

    def on_setpoints(self, t: float, sysids: Sequence[int], targets: Sequence[Target]) -> None:
        for key, msg in setpoint_messages(t, sysids, targets) if self._own else ():
            self._record(key, msg, t)

    def on_mission_tick(self, tick: MissionTick) -> None:
        for key, msg in tick_messages(tick) if self._own else ():
            self._record(key, msg, self._t)
        if self._t + 1e-9 >= self._next_scene:
            self._next_scene = self._t + 1.0 / SCENE_RATE_HZ
            xi = tick.truth if tick.truth is not None else tick.xi
            q = tick.q_true if tick.q_true is not None else tick.q
            self._view(np.asarray(xi, dtype=float).reshape(-1, 3), tick.command.xi_d.reshape(-1, 3), q)

    def _view(self, xi: np.ndarray, xi_d: np.ndarray, q: np.ndarray) -> None:
        ns = self._ns(self._t)
        self._trail.append(tuple(q[:3]))
        entities = [fm.SceneEntity(
            timestamp=_stamp(ns), frame_id="world", id="formation",
            spheres=[fm.SpherePrimitive(pose=fm.Pose(position=_vec(p), orientation=_yaw_quaternion(0.0)),
                                        size=fm.Vector3(x=VEHICLE_SIZE_M, y=VEHICLE_SIZE_M, z=VEHICLE_SIZE_M / 2),
                                        color=_ACTUAL) for p in xi],
            lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.03, color=_DESIRED,
                                    points=[_pt(p) for p in xi_d]),
                   fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.03, color=_ACTUAL,
                                    points=[_pt(p) for p in xi]),
                   fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.015, color=_ACTUAL,
                                    points=[_pt(p) for p in self._trail])])]
        if not self._path_sent:                           # the whole desired path, once
            self._path_sent = True
            path = self._desired_path
            entities.append(fm.SceneEntity(timestamp=_stamp(ns), frame_id="world", id="desired_path",
                                           lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip,
                                                                   thickness=0.02, color=_DESIRED,
                                                                   points=[_pt(p) for p in path])]))
        tfs = [fm.FrameTransform(timestamp=_stamp(ns), parent_frame_id="world", child_frame_id="formation",
                                 translation=_vec(q[:3]), rotation=_yaw_quaternion(float(q[5])))]
        tfs += [fm.FrameTransform(timestamp=_stamp(ns), parent_frame_id="world", child_frame_id=f"uav{i + 1}",
                                  translation=_vec(p), rotation=_yaw_quaternion(0.0)) for i, p in enumerate(xi)]
        with self._lock:
            if not self.closed:
                self._scene.log(fm.SceneUpdate(entities=entities), log_time=ns)
                self._tf.log(fm.FrameTransforms(transforms=tfs), log_time=ns)

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
            self._writer.close()
