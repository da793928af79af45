"""The formation as Foxglove shows it: one view for flight.mcap, `mlcs fly --foxglove` and `mlcs view`.

Fed with our telemetry messages as they come (`observe`: State, Health, FormationState,
FormationError, Event; `set_positions` where the positions are not on zenoh, as in `mlcs sim`),
it logs on the foxglove Context it was given (an MCAP file, a WebSocket server, or both):
- `/scene` (SceneUpdate, at the owner's `emit`): each vehicle, the desired (blue) and the actual
  (orange) structure as lines while a formation is flown, the centroid's last TRAIL_S s, and the
  mission's whole desired path (again every PATH_REPEAT_S, so a viewer that joins late has it);
- `/tf` (FrameTransforms): world → formation (centroid, R(φ,θ,ψ); before the mission the
  vehicles' centroid, level) → uav<sysid>: one tree for the whole flight;
- `/location/uav<sysid>` (LocationFix): each vehicle on Foxglove's map, from the fleet frame's
  geodetic origin (Health.fleet_origin, else the one given);
- `/errors` (mlcs.FormationErrors/1, JSON): q̃ by name in mm and degrees, for Plot panels;
- `/log` (Log): every event.
"""

from __future__ import annotations

import argparse
import math
import re
import threading
from collections import deque
from collections.abc import Callable
from typing import ClassVar

import foxglove
import msgspec
import numpy as np
from foxglove import channels as fch
from foxglove import messages as fm

from bridge.mavlink.frames import enu_to_ned, ned_to_geodetic
from bridge.zenoh import schemas
from ground_station.formation.kinematics import rotation_matrix
from ground_station.planner.mission import Mission
from ground_station.planner.trajectory import VARIABLES

TRAIL_S = 20.0              # the centroid's path shown behind the formation,
TRAIL_STEP_S = 0.25         # a point every 0.25 s (80 points: what keeps a scene small)
PATH_REPEAT_S = 5.0
FORMATION_FRESH_S = 1.0     # structure lines are drawn while formation states keep coming
VEHICLE_SIZE_M = 0.35
_LEVELS = {"abort": fm.LogLevel.Error, "vehicle_lost": fm.LogLevel.Error, "separation": fm.LogLevel.Error,
           "left_offboard": fm.LogLevel.Error, "command_failed": fm.LogLevel.Warning,
           "holding": fm.LogLevel.Warning}
_DESIRED, _ACTUAL = fm.Color(r=0.2, g=0.6, b=1.0, a=0.9), fm.Color(r=1.0, g=0.45, b=0.1, a=1.0)
_ANGLES = ("phi_F", "theta_F", "psi_F", "beta_F")
_VIEWED = re.compile(r"^mlcs/(?:(?P<newest>uav/\d+/(?:state|health)|formation/state)|formation/error|events)$")
PATH_POINTS = 400           # the mission's desired path, sampled
DEFAULT_ADDRESS = ("127.0.0.1", 8765)        # Foxglove's own default WebSocket port
DEFAULT = f"{DEFAULT_ADDRESS[0]}:{DEFAULT_ADDRESS[1]}"


def desired_path(mission: Mission) -> np.ndarray:
    """(PATH_POINTS, 3) the mission's desired centroid path, for the scene."""
    return mission.desired_many(np.linspace(0.0, mission.duration_s, PATH_POINTS))[0][:, :3]


def add_foxglove_argument(p: argparse.ArgumentParser, help_text: str) -> None:
    """`--foxglove [HOST:]PORT` (alone: DEFAULT), the same in `mlcs fly` and `mlcs view`."""
    p.add_argument("--foxglove", nargs="?", const=DEFAULT, default=None, metavar="[HOST:]PORT", help=help_text)


def parse_address(text: str) -> tuple[str, int]:
    """[HOST:]PORT (host default 127.0.0.1) of a Foxglove WebSocket server; ValueError naming the form."""
    host, _, port = text.rpartition(":")
    try:
        number = int(port)
    except ValueError:
        number = -1
    if not 0 <= number <= 65535 or host.startswith("[") != host.endswith("]"):
        raise ValueError(f"--foxglove: expected [HOST:]PORT with PORT in 0..65535, got {text!r}")
    return (host.strip("[]") or DEFAULT_ADDRESS[0]), number


def serve(context: foxglove.Context, host: str, port: int) -> foxglove.WebSocketServer:
    """Serve `context` over the Foxglove WebSocket protocol (Foxglove: Open connection →
    ws://host:port). RuntimeError naming the address when it cannot listen there."""
    try:
        return foxglove.start_server(name="mlcs", host=host, port=port, context=context)
    except Exception as e:  # noqa: BLE001 - the SDK raises its own error types
        raise RuntimeError(f"cannot serve Foxglove on {host}:{port}: {e}") from None


class FormationErrors(msgspec.Struct, kw_only=True):
    """The formation error q̃ = q_d − q by name (mm, degrees), one per formation tick: what a
    Foxglove Plot panel plots as `/errors.x_F_mm`. t: mission time, s."""

    schema: ClassVar[str] = "mlcs.FormationErrors/1"
    t: float
    x_F_mm: float
    y_F_mm: float
    z_F_mm: float
    phi_F_deg: float
    theta_F_deg: float
    psi_F_deg: float
    p_F_mm: float
    q_F_mm: float
    beta_F_deg: float
    rot_deg: float
    per_vehicle_mm: list[float]


def formation_errors(err: schemas.FormationError) -> FormationErrors:
    named = {(f"{v}_deg" if v in _ANGLES else f"{v}_mm"): (math.degrees(e) if v in _ANGLES else 1000.0 * e)
             for v, e in zip(VARIABLES, err.q_tilde)}
    return FormationErrors(t=err.t, rot_deg=math.degrees(err.rot),
                           per_vehicle_mm=[1000.0 * e for e in err.per_vehicle], **named)


def _vec(p) -> fm.Vector3:
    return fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pt(p) -> fm.Point3:
    return fm.Point3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


Quat = tuple[float, float, float, float]      # (x, y, z, w), Foxglove's order
_IDENTITY = fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)


def _q(x: Quat) -> fm.Quaternion:
    return fm.Quaternion(x=x[0], y=x[1], z=x[2], w=x[3])


def _zyx(phi: float, theta: float, psi: float) -> Quat:
    """The quaternion of R = Rz(ψ)·Ry(θ)·Rx(φ), the kinematics' rotation_matrix (closed form: a
    scipy Rotation per vehicle per scene cost the recording more than all its messages)."""
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def _times(a: Quat, b: Quat) -> Quat:
    """a·b (Hamilton product)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def _stamp(ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class FormationView:
    """The viewing channels of one formation on `context`; thread-safe (zenoh's threads feed it).

    desired_path: (n, 3) the mission's desired centroid path, None when not known (mlcs view
    without --mission); origin: the fleet frame's geodetic origin until a Health names it;
    on_error(what, exception): a sample that cannot be decoded (it is skipped)."""

    def __init__(self, context: foxglove.Context, desired_path: np.ndarray | None = None,
                 origin: tuple[float, float, float] | None = None,
                 on_error: Callable[[str, Exception], None] | None = None) -> None:
        self._ctx = context
        self._on_error = on_error
        self._newest: dict[str, tuple[bytes, str, int]] = {}     # key -> (payload, encoding, ns), not decoded yet
        self._desired_path = desired_path
        self._origin = origin
        self._lock = threading.Lock()
        self._scene = fch.SceneUpdateChannel("/scene", context=context)
        self._tf = fch.FrameTransformsChannel("/tf", context=context)
        self._log = fch.LogChannel("/log", context=context)
        self._errors = foxglove.Channel(
            "/errors", message_encoding="json", context=context,
            schema=foxglove.Schema(name=FormationErrors.schema, encoding="jsonschema",
                                   data=msgspec.json.encode(msgspec.json.schema(FormationErrors))))
        self._locations: dict[int, fch.LocationFixChannel] = {}
        self._vehicles: dict[int, tuple[np.ndarray, float]] = {}    # sysid -> (ENU position, ENU yaw)
        self._formation: schemas.FormationState | None = None
        self._formation_ns = 0
        self._trail: deque[tuple[float, ...]] = deque()
        self._path_ns: int | None = None
        self._sysids: list[int] = []                # formation order, as FormationError names it
        self._kinds: dict[str, str] = {}            # key -> "newest", "each" or "ignored" (_VIEWED's answer)

    # ----- what comes in --------------------------------------------------------------------------
    def offer(self, key: str, payload: bytes, encoding: str, ns: int) -> None:
        """A sample of ours as it came on zenoh. Of states, health and formation states only the
        newest of each key is drawn, so they are decoded when the scene is (at 10 Hz, not at
        every sample); errors and events are decoded now. Keys the view does not read are ignored."""
        kind = self.kind(key)
        if kind == "ignored":
            return
        if kind == "newest":
            with self._lock:
                self._newest[key] = (payload, encoding, ns)
        else:
            self._decode(key, payload, encoding, ns)

    def kind(self, key: str) -> str:
        """How `offer` treats a key's samples: "newest" (only the last is drawn), "each" or "ignored"."""
        kind = self._kinds.get(key)
        if kind is None:
            m = _VIEWED.match(key)
            kind = self._kinds[key] = "ignored" if m is None else "newest" if m.group("newest") else "each"
        return kind

    def offer_newest(self, samples: dict[str, tuple[bytes, str, int]]) -> None:
        """offer() for a batch of "newest" keys' last samples, key -> (payload, encoding, ns): one lock."""
        with self._lock:
            self._newest.update(samples)

    def _decode(self, key: str, payload: bytes, encoding: str, ns: int) -> None:
        try:
            msg = schemas.decode(payload, encoding)
        except schemas.SchemaError as e:
            if self._on_error is not None:
                self._on_error(f"cannot view {key}", e)
            return
        self.observe(msg, ns)

    def observe(self, msg: schemas.Message, ns: int) -> None:
        """One of our telemetry messages, heard (or made) at log time `ns`."""
        with self._lock:
            if isinstance(msg, schemas.State):
                self._vehicles[msg.sysid] = (np.asarray(msg.position, dtype=float), float(msg.attitude[2]))
            elif isinstance(msg, schemas.Health):
                if msg.fleet_origin is not None:
                    self._origin = tuple(msg.fleet_origin)
            elif isinstance(msg, schemas.FormationState):
                self._formation, self._formation_ns = msg, ns
            elif isinstance(msg, schemas.FormationError):
                self._sysids = list(msg.sysids)
                self._errors.log(msgspec.json.encode(formation_errors(msg)), log_time=ns)
            elif isinstance(msg, schemas.Event):
                self._log.log(fm.Log(timestamp=_stamp(ns), level=_LEVELS.get(msg.kind, fm.LogLevel.Info),
                                     message=msg.message, name=f"mlcs.{msg.phase or 'bridge'}", file=msg.kind,
                                     line=msg.sysid or 0), log_time=ns)

    def set_positions(self, sysids: list[int], positions: np.ndarray) -> None:
        """Vehicle positions (fleet ENU) from where they are not on zenoh (the in-process sim)."""
        with self._lock:
            for k, sysid in enumerate(sysids):
                self._vehicles[sysid] = (np.asarray(positions[k], dtype=float), 0.0)

    # ----- what goes out ----------------------------------------------------------------------------
    def emit(self, ns: int) -> None:
        """The scene, the transforms and the map positions as they are now, at log time `ns`."""
        with self._lock:
            newest, self._newest = self._newest, {}
        for key, (payload, encoding, at) in newest.items():
            self._decode(key, payload, encoding, at)
        with self._lock:
            form = self._formation if ns - self._formation_ns <= FORMATION_FRESH_S * 1e9 else None
            if self._vehicles:
                sysids = sorted(self._vehicles)
                positions = np.array([self._vehicles[s][0] for s in sysids])
                yaws = [self._vehicles[s][1] for s in sysids]
            elif form is not None:                         # only the formation is heard (a replayed mlcs sim)
                positions = np.reshape(form.xi, (-1, 3))
                sysids = self._sysids if len(self._sysids) == len(positions) else list(range(1, len(positions) + 1))
                yaws = [0.0] * len(sysids)
            else:
                return
            if form is not None and (not self._trail or ns - self._trail[-1][0] >= TRAIL_STEP_S * 1e9 - 1):
                self._trail.append((ns, *form.q[:3]))
            while self._trail and self._trail[0][0] < ns - TRAIL_S * 1e9:
                self._trail.popleft()
            entities = [self._vehicle_entity(ns, sysids, positions, form)]
            if self._desired_path is not None and (self._path_ns is None or ns - self._path_ns >= PATH_REPEAT_S * 1e9):
                self._path_ns = ns
                entities.append(fm.SceneEntity(
                    timestamp=_stamp(ns), frame_id="world", id="desired_path",
                    lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.02, color=_DESIRED,
                                            points=[_pt(p) for p in self._desired_path])]))
            self._scene.log(fm.SceneUpdate(entities=entities), log_time=ns)
            self._tf.log(fm.FrameTransforms(transforms=self._transforms(ns, sysids, positions, yaws, form)),
                         log_time=ns)
            if self._origin is not None:
                for s, p in zip(sysids, positions):
                    self._location(s).log(self._fix(ns, s, p), log_time=ns)

    def _vehicle_entity(self, ns: int, sysids: list[int], positions: np.ndarray,
                        form: schemas.FormationState | None) -> fm.SceneEntity:
        size = fm.Vector3(x=VEHICLE_SIZE_M, y=VEHICLE_SIZE_M, z=VEHICLE_SIZE_M / 2)
        lines = []
        if form is not None:
            xi_d, xi = np.reshape(form.xi_d, (-1, 3)), np.reshape(form.xi, (-1, 3))
            lines = [fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.03, color=_DESIRED,
                                      points=[_pt(p) for p in xi_d]),
                     fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineLoop, thickness=0.03, color=_ACTUAL,
                                      points=[_pt(p) for p in xi]),
                     fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, thickness=0.015, color=_ACTUAL,
                                      points=[_pt(p[1:]) for p in self._trail])]
        return fm.SceneEntity(
            timestamp=_stamp(ns), frame_id="world", id="formation",
            spheres=[fm.SpherePrimitive(pose=fm.Pose(position=_vec(p), orientation=_IDENTITY),
                                        size=size, color=_ACTUAL) for p in positions],
            texts=[fm.TextPrimitive(pose=fm.Pose(position=_vec(p + (0.0, 0.0, 0.4)),
                                                 orientation=_IDENTITY),
                                    billboard=True, font_size=14.0, scale_invariant=True,
                                    color=_ACTUAL, text=f"uav{s}") for s, p in zip(sysids, positions)],
            lines=lines)

    @staticmethod
    def _transforms(ns: int, sysids: list[int], positions: np.ndarray, yaws: list[float],
                    form: schemas.FormationState | None) -> list[fm.FrameTransform]:
        centre = np.asarray(form.q[:3]) if form is not None else positions.mean(axis=0)
        r_f = _zyx(*form.q[3:6]) if form is not None else (0.0, 0.0, 0.0, 1.0)
        to_formation = rotation_matrix(form.q).T if form is not None else np.eye(3)
        inv = (-r_f[0], -r_f[1], -r_f[2], r_f[3])
        out = [fm.FrameTransform(timestamp=_stamp(ns), parent_frame_id="world", child_frame_id="formation",
                                 translation=_vec(centre), rotation=_q(r_f))]
        for s, p, yaw in zip(sysids, positions, yaws):
            out.append(fm.FrameTransform(
                timestamp=_stamp(ns), parent_frame_id="formation", child_frame_id=f"uav{s}",
                translation=_vec(to_formation @ (p - centre)),
                rotation=_q(_times(inv, (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))))))
        return out

    def _location(self, sysid: int) -> fch.LocationFixChannel:
        ch = self._locations.get(sysid)
        if ch is None:
            ch = self._locations[sysid] = fch.LocationFixChannel(f"/location/uav{sysid}", context=self._ctx)
        return ch

    def _fix(self, ns: int, sysid: int, p: np.ndarray) -> fm.LocationFix:
        lat, lon, alt = ned_to_geodetic(*enu_to_ned(*p), *self._origin)
        return fm.LocationFix(timestamp=_stamp(ns), frame_id=f"uav{sysid}", latitude=lat, longitude=lon, altitude=alt)
