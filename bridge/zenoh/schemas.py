"""The payloads of the zenoh contract (docs/design.md §8): one msgspec Struct per schema.

Payloads are JSON objects. The schema name and version live in the encoding
(``application/json;mlcs.State/1``), never in the key; `decode` picks the struct from it and
refuses unknown schemas. Units are SI, angles radians; positions, velocities and attitudes are in
the fleet ENU frame (x east, y north, z up; body FLU) unless a field says otherwise. Floats must be
finite: JSON has no NaN (msgspec writes null, which fails validation).
"""


from __future__ import annotations

from typing import Annotated, Any, ClassVar

import msgspec

Vec3 = tuple[float, float, float]
MAX_FORMATION_ROBOTS = 32     # the planner's MAX_ROBOTS (a test checks they agree)
FormationVector = Annotated[list[float], msgspec.Meta(min_length=9, max_length=3 * MAX_FORMATION_ROBOTS)]
"""A formation's q or ξ: 3N values for N robots (N = 3: the paper's nine)."""
MIME = "application/json"


class Message(msgspec.Struct, kw_only=True):
    """Base of every payload; `schema` is the name/version carried in the encoding."""
    schema: ClassVar[str] = ""


class State(Message):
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


class Health(Message):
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


class SetpointMsg(Message):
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


class FormationState(Message):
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


class FormationError(Message):
    """Formation errors (mlcs/formation/error): q_tilde = q_d - q (3N values, angles wrapped), rot: the
    rotation error angle of R_d^T R, rad; per_vehicle: position error norm of each vehicle, m,
    in the order of `sysids` (when given) or the formation's robot order."""

    schema: ClassVar[str] = "mlcs.FormationError/1"
    t: float
    q_tilde: FormationVector
    rot: float
    per_vehicle: list[float]
    sysids: list[int] = []


class Event(Message):
    """Something that happened (mlcs/events): kind e.g. "phase", "vehicle_lost", "link_lost",
    "link_restored", "abort", "end". t: vehicle/mission time, s; wall: time.time()."""

    schema: ClassVar[str] = "mlcs.Event/1"
    t: float
    wall: float
    kind: str
    phase: str | None = None
    sysid: int | None = None
    message: str = ""


class Truth(Message):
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


class SimConditions(Message):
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


SCHEMAS: dict[str, type[Message]] = {cls.schema: cls for cls in (State, Health, SetpointMsg, FormationState,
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


def encoding_of(cls_or_obj: type[Message] | Message) -> str:
    """The zenoh encoding string of a schema: "application/json;mlcs.State/1"."""
    return f"{MIME};{cls_or_obj.schema}"


def encode(obj: Message) -> tuple[bytes, str]:
    """(JSON bytes, encoding string) of a payload struct."""
    if type(obj).schema not in SCHEMAS:
        raise SchemaError(f"{type(obj).__name__} is not an mlcs telemetry schema")
    return _ENCODER.encode(obj), encoding_of(obj)


def schema_of(encoding: Any) -> str:
    """The schema part of an encoding ("mlcs.State/1"), "" if it has none."""
    text = str(encoding)
    return text.split(";", 1)[1] if ";" in text else ""


def decode(sample: Any, encoding: Any = None) -> Message:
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


def to_builtins(obj: Message) -> dict:
    """The struct as plain JSON-able data (what its JSON payload holds)."""
    return msgspec.to_builtins(obj)
