"""The zenoh contract: payload schemas, key expressions, session config and publishing QoS.

Every subscriber (the formation layer, `mlcs monitor`, a notebook, another team's tool)
relies on this module (docs/design.md §8):

Keys (vehicle id = MAVLink sysid)          payload schema (encoding)
  mlcs/uav/<id>/state                        application/json;mlcs.State/1
  mlcs/uav/<id>/health                       application/json;mlcs.Health/1
  mlcs/uav/<id>/setpoint                     application/json;mlcs.Setpoint/1
  mlcs/uav/<id>/alive                        liveliness token (no payload; PUT/DELETE)
  mlcs/formation/state                       application/json;mlcs.FormationState/1
  mlcs/formation/error                       application/json;mlcs.FormationError/1
  mlcs/events                                application/json;mlcs.Event/1
  mlcs/sim/<id>/truth                        application/json;mlcs.Truth/1 (SITL only)

Payloads are msgspec Structs encoded as JSON objects. The schema name and version live in the
encoding (``application/json;mlcs.State/1``), never in the key; `decode` picks the struct from
it and refuses unknown schemas. Units are SI, angles radians; positions, velocities and
attitudes are in the fleet ENU frame (x east, y north, z up; body FLU) unless a field says
otherwise. Floats must be finite: JSON has no NaN (msgspec writes null, which fails validation).

Sessions: one process runs a router-mode session listening on ``tcp/127.0.0.1:7447`` (the
ground station or `mlcs router`); every other process connects there as a client. Multicast
scouting and gossip are off, so nothing leaves loopback. Config precedence: `load_config`.
QoS (`qos_for`): telemetry DROP (a stale sample is worth less than the next one), events BLOCK.
"""

from __future__ import annotations

import json
import os
import re
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import msgspec
import zenoh

# ----- schemas ----------------------------------------------------------------------------------
Vec3 = tuple[float, float, float]
MAX_FORMATION_ROBOTS = 32     # the planner's MAX_ROBOTS (a test checks they agree)
FormationVector = Annotated[list[float], msgspec.Meta(min_length=9, max_length=3 * MAX_FORMATION_ROBOTS)]
"""A formation's q or ξ: 3N values for N robots (N = 3: the paper's nine)."""
MIME = "application/json"


class _Msg(msgspec.Struct, kw_only=True):
    """Base of every payload; `schema` is the name/version carried in the encoding."""
    schema: ClassVar[str] = ""


class State(_Msg):
    """A vehicle's kinematic state (mlcs/uav/<id>/state), one per LOCAL_POSITION_NED.

    t: vehicle time, s since boot (simulation time for SITL); never wall time.
    position: fleet ENU, m. velocity: fleet ENU, m/s. attitude: roll, pitch, yaw of the body
    (FLU) in ENU, rad (ZYX). local_ned: the position in the vehicle's own local NED frame, m.
    received: wall clock time.time() when the bridge received the MAVLink message (latency).
    """

    schema: ClassVar[str] = "mlcs.State/1"
    sysid: int
    t: float
    position: Vec3
    velocity: Vec3
    attitude: Vec3
    local_ned: Vec3
    received: float


class Health(_Msg):
    """A vehicle's status (mlcs/uav/<id>/health), ~2 Hz and on every change.

    mode: PX4 mode label ("OFFBOARD", "AUTO.LOITER", ...). landed_state: MAV_LANDED_STATE name
    without prefix ("ON_GROUND", "IN_AIR", "TAKEOFF", "LANDING", "UNDEFINED").
    battery_remaining: 0..1, or -1 if unknown. link_age: s since the last HEARTBEAT (wall).
    rx_rate_hz: MAVLink messages per second received from this vehicle.
    prearm_ok: SYS_STATUS PREARM_CHECK health bit (None before a SYS_STATUS arrived).
    origin_enu: the vehicle's local-frame origin in the fleet ENU frame, m (None before home).
    loss: fraction of its messages lost since the last Health, by MAVLink sequence numbers.
    rtt_ms: the link's TIMESYNC round trip, median of the last 16, wall ms (None: not measured).
    clock_skew, clock_offset_ms: the vehicle's clock from TIMESYNC (bridge.link.round_trip): vehicle
    seconds per ground-station second (≈ the speed factor), and vehicle minus wall clock now.
    latency_ms: how old its states are on arrival, wall ms, median of the last 50 (on that clock,
    when steady: None for a SITL that cannot hold its speed factor).
    fleet_origin: the fleet ENU frame's geodetic origin (lat, lon deg, alt m AMSL) for maps.
    """

    schema: ClassVar[str] = "mlcs.Health/1"
    sysid: int
    t: float
    mode: str
    armed: bool
    landed_state: str
    battery_remaining: float
    link_age: float
    rx_rate_hz: float
    prearm_ok: bool | None = None
    origin_enu: Vec3 | None = None
    loss: float | None = None
    rtt_ms: float | None = None
    fleet_origin: Vec3 | None = None
    clock_skew: float | None = None
    clock_offset_ms: float | None = None
    latency_ms: float | None = None


class SetpointMsg(_Msg):
    """What the ground station sent a vehicle (mlcs/uav/<id>/setpoint), fleet ENU, SI units.

    Fields left None were not commanded (ignored in the MAVLink type_mask).
    """

    schema: ClassVar[str] = "mlcs.Setpoint/1"
    sysid: int
    t: float
    position: Vec3 | None = None
    velocity: Vec3 | None = None
    acceleration: Vec3 | None = None
    yaw: float | None = None
    yaw_rate: float | None = None


class FormationState(_Msg):
    """Formation variables (mlcs/formation/state): q = [x y z phi theta psi p q beta] (paper
    eqs. 2-4) and, with N > 3 robots, each further robot's place in the formation frame
    [xk yk zk] (3N values, docs/design.md §5.8), desired q_d; robot positions xi = [xi1 ... xiN]
    (3N values), desired xi_d; lyapunov: the control law's Lyapunov function value. t: mission
    time, s."""

    schema: ClassVar[str] = "mlcs.FormationState/1"
    t: float
    q_d: FormationVector
    q: FormationVector
    xi_d: FormationVector
    xi: FormationVector
    lyapunov: float


class FormationError(_Msg):
    """Formation errors (mlcs/formation/error): q_tilde = q_d - q (3N values, angles wrapped), rot: the
    rotation error angle of R_d^T R, rad; per_vehicle: position error norm of each vehicle, m,
    in the order of `sysids` (when given) or the formation's robot order."""

    schema: ClassVar[str] = "mlcs.FormationError/1"
    t: float
    q_tilde: FormationVector
    rot: float
    per_vehicle: list[float]
    sysids: list[int] = []


class Event(_Msg):
    """Something that happened (mlcs/events): kind e.g. "phase", "vehicle_lost", "link_lost",
    "link_restored", "abort", "end". t: vehicle/mission time, s; wall: time.time()."""

    schema: ClassVar[str] = "mlcs.Event/1"
    t: float
    wall: float
    kind: str
    phase: str | None = None
    sysid: int | None = None
    message: str = ""


class Truth(_Msg):
    """What a simulated vehicle really does (mlcs/sim/<id>/truth), from the SITL process itself
    at >= 50 Hz of vehicle time; a real drone has no such key.

    A vehicle does not know the ground station's fleet frame, so positions are in its own local
    frame with that frame's origin beside them (fleet ENU: FleetFrame.local_enu_to_fleet).
    t: vehicle time, s (simulation time, the clock of its MAVLink time fields).
    wall: the time.time() instant t was due at by the vehicle's clock: lines up vehicles that
    run in separate processes (each with its own clock) on one machine, or on NTP-synchronised
    ones. It is the schedule, not when the step ran: a SITL catching up runs several steps at
    once, and their states' arrival is judged by the same schedule (ground_station.fleets.mavlink.view).
    origin: geodetic origin of the local frame (lat deg, lon deg, alt m AMSL), exactly as
    simulated (HOME_POSITION rounds it to 1e-7 deg and 1 mm).
    local_position: true position in the local ENU frame, m. velocity: ENU, m/s.
    attitude: roll, pitch, yaw of the body (FLU) in ENU, rad (ZYX). body_rates: FLU, rad/s.
    wind: the air's velocity at the vehicle, ENU, m/s. motor_speeds: rotors 1-4, rad/s (None: PX4 SIH).
    """

    schema: ClassVar[str] = "mlcs.Truth/1"
    sysid: int
    t: float
    wall: float
    origin: Vec3
    local_position: Vec3
    velocity: Vec3
    attitude: Vec3
    body_rates: Vec3
    wind: Vec3 | None = None
    motor_speeds: tuple[float, float, float, float] | None = None


class SimConditions(_Msg):
    """What a simulated vehicle simulates (mlcs/sim/<id>/conditions, every few seconds from the
    SITL process), so a ground station's run folder can record the conditions it flew in.
    wind_mean: ENU, m/s; link: the `--link-*` impairment of each of its MAVLink links (both
    ways, vehicle time: loss, burst, delay_ms, jitter_ms, duplicate, outages_s)."""

    schema: ClassVar[str] = "mlcs.SimConditions/1"
    sysid: int
    speed_factor: float
    sensors: str
    wind_mean: Vec3
    gust_sigma: float
    turbulence: str
    shared_gusts: bool
    drag_kg_s: float
    observer: bool
    seed: int
    link: dict[str, Any]
    model_error: dict[str, float] = {}     # its plant against the model it knows: mass_pct, thrust_pct, drag_pct


SCHEMAS: dict[str, type[_Msg]] = {cls.schema: cls for cls in (State, Health, SetpointMsg, FormationState,
                                                               FormationError, Event, Truth, SimConditions)}
def _enc_hook(obj: Any) -> Any:
    """numpy scalars and arrays (what the formation code computes with) as plain numbers/lists."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, (int, float)):
        return float(obj) if isinstance(obj, float) else int(obj)
    raise NotImplementedError(f"cannot encode {type(obj).__name__} in an mlcs payload")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)
_DECODERS = {name: msgspec.json.Decoder(cls) for name, cls in SCHEMAS.items()}


class SchemaError(ValueError):
    """A sample whose encoding names no known schema, or whose payload does not fit it."""


def encoding_of(cls_or_obj: type[_Msg] | _Msg) -> str:
    """The zenoh encoding string of a schema: "application/json;mlcs.State/1"."""
    return f"{MIME};{cls_or_obj.schema}"


def encode(obj: _Msg) -> tuple[bytes, str]:
    """(JSON bytes, encoding string) of a payload struct."""
    if type(obj).schema not in SCHEMAS:
        raise SchemaError(f"{type(obj).__name__} is not an mlcs telemetry schema")
    return _ENCODER.encode(obj), encoding_of(obj)


def schema_of(encoding: Any) -> str:
    """The schema part of an encoding ("mlcs.State/1"), "" if it has none."""
    text = str(encoding)
    return text.split(";", 1)[1] if ";" in text else ""


def decode(sample: Any, encoding: Any = None) -> _Msg:
    """The struct in a zenoh Sample (or in raw payload bytes with an encoding string).

    Raises SchemaError for a non-JSON or unknown schema, or a payload that fails validation.
    """
    if encoding is None:
        payload, encoding = sample.payload, sample.encoding
    else:
        payload = sample
    text = str(encoding)
    mime, _, schema = text.partition(";")
    cls = SCHEMAS.get(schema)
    if mime != MIME or cls is None:
        raise SchemaError(f"unknown telemetry schema in encoding {text!r} "
                          f"(known: {', '.join(encoding_of(c) for c in SCHEMAS.values())})")
    data = payload.to_bytes() if hasattr(payload, "to_bytes") else bytes(payload)
    try:
        return _DECODERS[schema].decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise SchemaError(f"payload does not fit {schema}: {exc}") from None


def to_builtins(obj: _Msg) -> dict:
    """The struct as plain JSON-able data (what its JSON payload holds)."""
    return msgspec.to_builtins(obj)


# ----- key expressions --------------------------------------------------------------------------
PREFIX = "mlcs"
ALL = "mlcs/**"
UAV_STATE_ALL = "mlcs/uav/*/state"
UAV_HEALTH_ALL = "mlcs/uav/*/health"
UAV_SETPOINT_ALL = "mlcs/uav/*/setpoint"
UAV_ALIVE_ALL = "mlcs/uav/*/alive"
FORMATION_STATE = "mlcs/formation/state"
FORMATION_ERROR = "mlcs/formation/error"
EVENTS = "mlcs/events"
SIM_ALL = "mlcs/sim/**"
SIM_TRUTH_ALL = "mlcs/sim/*/truth"
SIM_CONDITIONS_ALL = "mlcs/sim/*/conditions"


def _vehicle_key(kind: str, leaf: str) -> Callable[[int], str]:
    """The key function of one per-vehicle topic: sysid -> "mlcs/<kind>/<sysid>/<leaf>"."""
    return lambda sysid: f"{PREFIX}/{kind}/{int(sysid)}/{leaf}"


uav_state, uav_health, uav_setpoint, uav_alive = (_vehicle_key("uav", leaf)
                                                  for leaf in ("state", "health", "setpoint", "alive"))
sim_truth, sim_conditions = _vehicle_key("sim", "truth"), _vehicle_key("sim", "conditions")


_VEHICLE_KEY = re.compile(r"^mlcs/(uav|sim)/(\d+)/([^/]+)$")


def parse_vehicle_key(key: Any) -> tuple[int, str] | None:
    """(sysid, leaf) of a per-vehicle key ("mlcs/uav/3/state" -> (3, "state")), else None."""
    m = _VEHICLE_KEY.match(str(key))
    return (int(m.group(2)), m.group(3)) if m else None


def sysid_from_key(key: Any) -> int | None:
    """The vehicle id in a per-vehicle key ("mlcs/uav/3/alive" -> 3), None for other keys."""
    parsed = parse_vehicle_key(key)
    return parsed[0] if parsed else None


# ----- session config ---------------------------------------------------------------------------
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
ENDPOINT_ENV = "MLCS_ZENOH_ENDPOINT"      # overrides DEFAULT_ROUTER_ENDPOINT (tests, parallel runs)
CONFIG_ENV = "ZENOH_CONFIG"               # path to a JSON5 file, as zenoh's tools use
CLIENT_CONNECT_TIMEOUT_S = 5.0            # a client waits this long for the router at open
Role = Literal["router", "client"]


class ConfigError(RuntimeError):
    """A zenoh config that cannot be read, or a session that cannot be opened."""


def default_endpoint() -> str:
    """MLCS_ZENOH_ENDPOINT if set, else tcp/127.0.0.1:7447."""
    return os.environ.get(ENDPOINT_ENV, "").strip() or DEFAULT_ROUTER_ENDPOINT


def _quiet(cfg: zenoh.Config) -> zenoh.Config:
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg


def router_config(listen: str | Sequence[str] | None = None, connect: Sequence[str] = ()) -> zenoh.Config:
    """Router mode listening on `listen` only (one endpoint or several; default:
    default_endpoint(), loopback), joined to the routers at `connect` (router to router: a
    router retries them until they answer and again after they restart), no scouting."""
    endpoints = [listen] if isinstance(listen, str) else list(listen or [default_endpoint()])
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    cfg.insert_json5("listen/endpoints", json.dumps(endpoints))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return _quiet(cfg)


def client_config(connect: str | None = None, timeout_s: float | None = None) -> zenoh.Config:
    """Client mode connecting to the router at `connect` (default: default_endpoint()), no
    scouting; opening waits up to timeout_s (default CLIENT_CONNECT_TIMEOUT_S) for the router,
    then fails."""
    if timeout_s is None:
        timeout_s = CLIENT_CONNECT_TIMEOUT_S
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("client"))
    cfg.insert_json5("connect/endpoints", json.dumps([connect or default_endpoint()]))
    cfg.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    return _quiet(cfg)


def _config_file(path: str | os.PathLike, source: str) -> zenoh.Config:
    p = Path(path).expanduser()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            return zenoh.Config.from_file(str(p))
        return zenoh.Config.from_json5(p.read_text())
    except OSError as exc:
        raise ConfigError(f"zenoh config {p} ({source}): cannot read it: {exc.strerror or exc}") from None
    except zenoh.ZError as exc:
        detail = " ".join(str(exc).split())
        raise ConfigError(f"zenoh config {p} ({source}) is not a valid zenoh JSON5 config: {detail}") from None


def config_source(path: str | None = None) -> str:
    """Where load_config would take the config from: "file <p>", "ZENOH_CONFIG <p>" or "defaults"."""
    if path:
        return f"file {path}"
    env = os.environ.get(CONFIG_ENV, "").strip()
    return f"{CONFIG_ENV} {env}" if env else "defaults"


def load_config(role: Role, path: str | None = None, endpoint: str | None = None) -> zenoh.Config:
    """The zenoh config for a router or client session.

    Precedence: `path` (a JSON5 file) > the ZENOH_CONFIG environment variable (a JSON5 file
    path) > our defaults (`router_config` / `client_config`) with `endpoint` (else
    MLCS_ZENOH_ENDPOINT, else tcp/127.0.0.1:7447). Files are used as written; a file that
    cannot be read or parsed raises ConfigError naming it.
    """
    if role not in ("router", "client"):
        raise ValueError(f"zenoh role must be 'router' or 'client', not {role!r}")
    if path:
        return _config_file(path, "--zenoh-config")
    env = os.environ.get(CONFIG_ENV, "").strip()
    if env:
        return _config_file(env, f"from ${CONFIG_ENV}")
    return router_config(endpoint) if role == "router" else client_config(endpoint)


def open_session(role: Role, path: str | None = None, endpoint: str | None = None) -> zenoh.Session:
    """A zenoh session from load_config(role, path, endpoint); ConfigError if it cannot open."""
    return open_session_with(load_config(role, path, endpoint), role, path, endpoint)


def open_session_with(cfg: zenoh.Config, role: Role, path: str | None = None,
                      endpoint: str | None = None) -> zenoh.Session:
    """A zenoh session from a config built by hand (router_config with peers); ConfigError if it
    cannot open."""
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        where = config_source(path)
        if where == "defaults":
            where = f"defaults, endpoint {endpoint or default_endpoint()}"
        hint = ("is the port already in use?" if role == "router" else
                "is a router running there? (`mlcs fly` or `mlcs router` start one; "
                f"set --connect, ${ENDPOINT_ENV} or ${CONFIG_ENV} to point elsewhere)")
        detail = " ".join(str(exc).split())
        raise ConfigError(f"cannot open zenoh {role} session ({where}): {detail} -- {hint}") from None


# ----- subscribing and publishing ---------------------------------------------------------------
def inline(callback: Callable[[Any], Any]) -> zenoh.handlers.Callback:
    """A subscriber callback run on the thread delivering the sample (zenoh's, or the putter's),
    not on a Python thread of its own: that hop costs a wake and a GIL hand-over per sample, 900
    a second at grid-9. Never for a callback that blocks. (zenoh-python's unstable `indirect`.)"""
    return zenoh.handlers.Callback(callback, indirect=False)


def qos_for(cls: type[_Msg]) -> dict:
    """declare_publisher keyword arguments: events BLOCK (none may be lost); truth DROP, batched (put
    in bursts, judged after the flight: a burst is one network message, one wake of the router's)."""
    if cls is Event:
        return {"congestion_control": zenoh.CongestionControl.BLOCK}
    if cls is Truth:
        return {"congestion_control": zenoh.CongestionControl.DROP}
    return {"congestion_control": zenoh.CongestionControl.DROP, "express": True}   # the rest of telemetry


Tap = Callable[[str, bytes, str], None]
"""(key, payload, encoding) of a sample as it is put or heard."""


class Publishers:
    """Declares one zenoh publisher per key (on first use) and puts encoded structs on it.

    Thread-safe. `put(key, obj)` never raises for a closed session (returns False instead), so a
    telemetry path cannot crash its MAVLink reader thread at shutdown. `tap(key, payload, encoding)`
    also gets every payload put (what this process says, no subscriber: ground_station.outputs.flight_mcap).
    """

    def __init__(self, session: zenoh.Session, tap: Tap | None = None) -> None:
        self.session = session
        self.tap = tap
        self._pubs: dict[tuple[str, str], zenoh.Publisher] = {}
        self._lock = threading.Lock()

    def publisher(self, key: str, cls: type[_Msg]) -> zenoh.Publisher:
        with self._lock:
            pub = self._pubs.get((key, cls.schema))
            if pub is None:
                pub = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding_of(cls)),
                                                     **qos_for(cls))
                self._pubs[(key, cls.schema)] = pub
            return pub

    def put(self, key: str, obj: _Msg) -> bool:
        payload, encoding = encode(obj)
        try:
            self.publisher(key, type(obj)).put(payload)
        except zenoh.ZError:
            if self.session.is_closed():
                return False
            raise
        if self.tap is not None:
            self.tap(key, payload, encoding)
        return True

    def close(self) -> None:
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        for pub in pubs:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass


# ----- `mlcs router` ----------------------------------------------------------------------------
