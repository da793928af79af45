"""Missions: TOML files giving the desired formation q_d(t) and how to fly it.

A mission is refused at load time, before any vehicle arms, if anything in it is wrong: unknown
keys (typos), wrong types, out-of-range values, or a shape that becomes invalid — or brings two
vehicles closer than `min_separation_m` — at any time of the mission (the environment layer,
docs/design.md §5). Every error is a `MissionError` naming the file, the field and the reason.
"""

from __future__ import annotations

import ast
import dataclasses
import math
import operator
import re
import tomllib
from collections.abc import Collection
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

import numpy as np

from bridge.mavlink.px4 import OFFBOARD_MIN_RATE_HZ
from ground_station.environment import CHECK_STEP_S, AirspaceError, SeparationError, check_commanded
from ground_station.formation.controller import Gains
from ground_station.planner.loss_policy import LOSS_POLICIES, LinkLossPolicy
from ground_station.planner.shape import frame_error, shape_functions
from ground_station.planner.trajectory import (
    MAX_ROBOTS,
    SHAPE_VARIABLES,
    VARIABLES,
    FormationTrajectory,
    Sinusoid,
    TimeFunction,
    variables,
)

MAX_TRANSIENT_FRACTION = 0.25
"""T0 may exclude at most this much of the mission from the metrics."""

MIN_SAMPLES_AFTER_TRANSIENT = 100
"""A mission must leave at least this many formation ticks after T0 to judge it on."""

DEFAULT_MIN_ALTITUDE_M = 0.5
"""The floor no commanded position may go below (m above the origin)."""

DEFAULT_MAX_DISTANCE_M = 100.0
"""The fence: how far horizontally from the origin a commanded position may go (m); PX4 SITL's
GF_MAX_HOR_DIST here."""


class MissionError(ValueError):
    """A mission file is unusable; `str()` is "<file>: <field>: <reason>"."""

    def __init__(self, source: str, field: str, reason: str) -> None:
        self.source, self.field, self.reason = source, field, reason
        super().__init__(f"{source}: {field}: {reason}" if field else f"{source}: {reason}")


@dataclass(frozen=True)
class Landing:
    """How the formation comes down after `duration_s`."""

    descend_speed_m_s: float


@dataclass(frozen=True)
class Origin:
    """Geodetic position of the ENU origin, for real flights (WGS-84, degrees and metres AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, eq=False)
class Mission:
    """A validated mission. q_d is valid on [0, duration_s]; see `desired` for outside it."""

    name: str
    description: str
    source: str
    duration_s: float
    formation: FormationTrajectory
    gains: Gains
    takeoff_altitude_m: float
    assembly_s: float
    landing: Landing
    min_separation_m: float
    transient_s: float
    control_rate_hz: float = 50.0
    setpoint_rate_hz: float = 50.0
    paper_peak_error_m: dict[str, float] = dataclasses.field(default_factory=dict)
    origin: Origin | None = None
    min_altitude_m: float = DEFAULT_MIN_ALTITUDE_M
    max_distance_m: float = DEFAULT_MAX_DISTANCE_M
    on_link_loss: LinkLossPolicy = LinkLossPolicy()
    on_loss: str = "land"
    spares: int = 0

    @property
    def vehicles(self) -> int:
        """How many vehicles fly the formation (the mission file's `vehicles`, default 3)."""
        return self.formation.robots

    @property
    def variables(self) -> tuple[str, ...]:
        """Names of q_d's 3N components (planner.trajectory.variables)."""
        return self.formation.variables

    def shortened(self, duration_s: float) -> "Mission":
        """The first `duration_s` of the mission, with T0 at most MAX_TRANSIENT_FRACTION of it
        (so a short test flight is still judged after its start transient, on enough samples)."""
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"duration must be > 0, got {duration_s}")
        d = min(duration_s, self.duration_s)
        return dataclasses.replace(self, duration_s=d, transient_s=min(self.transient_s, MAX_TRANSIENT_FRACTION * d))

    def desired(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, q̇_d, q̈_d), each (3N,), at mission time t seconds (see `desired_many`)."""
        q, dq, ddq = self.desired_many(np.array([t], dtype=float))
        return q[0], dq[0], ddq[0]

    def desired_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, q̇_d, q̈_d), each (T, 3N), at times ts (T,) seconds.

        Outside [0, duration_s] the pose is held at the nearest end with zero rates, so a late or
        early tick never commands a shape the load-time checks did not see.
        """
        ts = np.asarray(ts, dtype=float).reshape(-1)
        q, dq, ddq = self.formation.evaluate(np.clip(ts, 0.0, self.duration_s))
        inside = ((ts >= 0.0) & (ts <= self.duration_s))[:, None]
        return q, dq * inside, ddq * inside


def _missions_dir() -> Traversable:
    return resources.files("ground_station").joinpath("missions")


def shipped_missions() -> list[str]:
    """Names of the missions shipped in ground_station/missions/, sorted."""
    return sorted(p.name[:-5] for p in _missions_dir().iterdir() if p.name.endswith(".toml"))


def load_mission(name_or_path: str | Path) -> Mission:
    """Load and validate a mission: a shipped name ("line-pitch") or a path.

    A `Path`, or a string ending in ".toml" or containing a path separator, is a path; any other
    string is a shipped mission name.
    """
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or s.endswith(".toml") or "/" in s or "\\" in s:
        path = Path(name_or_path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise MissionError(str(path), "", f"cannot read file: {e.strerror or e}") from None
        return parse_mission(text, source=str(path), default_name=path.stem)
    if s not in shipped_missions():
        raise MissionError(s, "", f"no shipped mission named {s!r}; shipped: "
                           + ", ".join(shipped_missions()))
    res = _missions_dir().joinpath(f"{s}.toml")
    return parse_mission(res.read_text(encoding="utf-8"), source=str(res), default_name=s)


def parse_mission(text: str, source: str, default_name: str) -> Mission:
    """Validate TOML text into a Mission; `source` names the file in errors."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = re.search(r"\s*\(at line (\d+), column (\d+)\)", str(e))
        where = f"line {m[1]}, column {m[2]}" if m else ""
        reason = str(e)[: m.start()] if m else str(e)
        raise MissionError(source, where, f"malformed TOML: {reason}") from None
    return _Parser(source).mission(doc, default_name)


_TOP_KEYS = {
    "name", "description", "duration_s", "takeoff_altitude_m", "assembly_s", "transient_s",
    "min_separation_m", "control_rate_hz", "setpoint_rate_hz", "gains", "landing",
    "paper_peak_error_m", "origin", "formation", "min_altitude_m", "max_distance_m", "on_link_loss",
    "vehicles", "shape", "on_loss", "spares",
}

_BINOPS = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
           ast.Div: operator.truediv}
_UNOPS = {ast.USub: operator.neg, ast.UAdd: operator.pos}


def _safe_expr(text: str) -> float:
    """Value of an arithmetic expression of numbers and `pi` (+ - * / and parentheses).

    Lets mission files say omega = "0.03*pi" like the paper, without eval.
    """
    def walk(node: ast.AST) -> float:
        if isinstance(node, ast.Expression):
            return walk(node.body)
        if isinstance(node, ast.Constant) and type(node.value) in (int, float):
            return float(node.value)
        if isinstance(node, ast.Name) and node.id == "pi":
            return math.pi
        if isinstance(node, ast.BinOp) and type(node.op) in _BINOPS:
            return _BINOPS[type(node.op)](walk(node.left), walk(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNOPS:
            return _UNOPS[type(node.op)](walk(node.operand))
        raise ValueError
    if len(text) > 100:
        raise ValueError
    return walk(ast.parse(text, mode="eval"))


class _Parser:
    """Walks the TOML document; each method checks one part and names its dotted path."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, path: str, reason: str) -> MissionError:
        return MissionError(self.source, path, reason)

    def table(self, value: Any, path: str, allowed: Collection[str],
              required: Collection[str] = ()) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a table, got {_type_name(value)}")
        for key in value:
            if key not in allowed:
                raise self.fail(_join(path, key), "unknown key; allowed: "
                                + ", ".join(sorted(allowed)))
        for key in sorted(required):
            if key not in value:
                raise self.fail(_join(path, key), "missing required field")
        return value

    def number(self, value: Any, path: str, *, expr: bool = False) -> float:
        if isinstance(value, str) and expr:
            try:
                x = _safe_expr(value)
            except (ValueError, SyntaxError, ZeroDivisionError):
                raise self.fail(path, f"expected a number or an expression of numbers and pi "
                                      f"(+ - * /), got {value!r}") from None
        elif type(value) in (int, float):
            x = float(value)
        else:
            raise self.fail(path, f"expected a number, got {_type_name(value)}")
        if not math.isfinite(x):
            raise self.fail(path, f"must be finite, got {x}")
        return x

    def positive(self, value: Any, path: str) -> float:
        x = self.number(value, path)
        if x <= 0:
            raise self.fail(path, f"must be > 0, got {x}")
        return x

    def string(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise self.fail(path, f"expected a string, got {_type_name(value)}")
        return value

    def mission(self, doc: dict[str, Any], default_name: str) -> Mission:
        required = {"duration_s", "takeoff_altitude_m", "assembly_s", "transient_s",
                    "min_separation_m", "gains", "landing", "formation"}
        self.table(doc, "", _TOP_KEYS, required)
        duration = self.positive(doc["duration_s"], "duration_s")
        assembly = self.number(doc["assembly_s"], "assembly_s")
        if assembly < 0:
            raise self.fail("assembly_s", f"must be >= 0 (0: no assembly phase), got {assembly}")
        rates: dict[str, float] = {}
        for key in ("control_rate_hz", "setpoint_rate_hz"):
            rates[key] = self.positive(doc.get(key, 50.0), key)
        transient = self.transient(doc["transient_s"], duration, rates["control_rate_hz"])
        if rates["setpoint_rate_hz"] <= OFFBOARD_MIN_RATE_HZ:
            raise self.fail("setpoint_rate_hz", f"must be > {OFFBOARD_MIN_RATE_HZ} Hz "
                            f"(PX4 leaves offboard below it), got {rates['setpoint_rate_hz']}")
        min_sep = self.positive(doc["min_separation_m"], "min_separation_m")
        formation = self.formation(doc["formation"], self.vehicle_count(doc.get("vehicles", 3)), doc.get("shape"))
        mission = Mission(
            name=self.string(doc.get("name", default_name), "name"),
            description=self.string(doc.get("description", ""), "description"),
            source=self.source,
            duration_s=duration,
            formation=formation,
            gains=self.gains(doc["gains"], formation.variables),
            takeoff_altitude_m=self.positive(doc["takeoff_altitude_m"], "takeoff_altitude_m"),
            assembly_s=assembly,
            landing=self.landing(doc["landing"]),
            min_separation_m=min_sep,
            transient_s=transient,
            paper_peak_error_m=self.bounds(doc.get("paper_peak_error_m", {}), formation.variables),
            origin=self.origin(doc["origin"]) if "origin" in doc else None,
            min_altitude_m=self.positive(doc.get("min_altitude_m", DEFAULT_MIN_ALTITUDE_M), "min_altitude_m"),
            max_distance_m=self.positive(doc.get("max_distance_m", DEFAULT_MAX_DISTANCE_M), "max_distance_m"),
            on_link_loss=self.link_loss_policy(doc.get("on_link_loss", "land")),
            on_loss=self.string(doc.get("on_loss", "land"), "on_loss"),
            spares=doc.get("spares", 0),
            **rates,
        )
        self.check_loss_policy(mission)
        if mission.takeoff_altitude_m < mission.min_altitude_m:
            raise self.fail("takeoff_altitude_m", f"{mission.takeoff_altitude_m:g} m is below "
                            f"min_altitude_m = {mission.min_altitude_m:g} m")
        self.check_shape(mission)
        self.check_commanded(mission)
        return mission

    def transient(self, value: Any, duration: float, rate_hz: float) -> float:
        """T0: at most MAX_TRANSIENT_FRACTION of the mission, and MIN_SAMPLES_AFTER_TRANSIENT
        ticks after it, so a report is never judged on a handful of samples."""
        t0 = self.number(value, "transient_s")
        if not 0 <= t0 <= MAX_TRANSIENT_FRACTION * duration:
            raise self.fail("transient_s", f"must be in [0, {MAX_TRANSIENT_FRACTION:g} × duration_s = "
                            f"{MAX_TRANSIENT_FRACTION * duration:g} s], got {t0:g}")
        samples = math.floor((duration - t0) * rate_hz + 1e-9) + 1
        if samples < MIN_SAMPLES_AFTER_TRANSIENT:
            raise self.fail("transient_s", f"leaves {samples} formation ticks after T0 = {t0:g} s; at least "
                            f"{MIN_SAMPLES_AFTER_TRANSIENT} are needed (lengthen duration_s)")
        return t0

    def gains(self, value: Any, names: tuple[str, ...]) -> Gains:
        g = self.table(value, "gains", {"k1", "k2"}, {"k1", "k2"})
        return Gains(k1=self.gain_vector(g["k1"], "gains.k1", names),
                     k2=self.gain_vector(g["k2"], "gains.k2", names))

    def gain_vector(self, value: Any, path: str, names: tuple[str, ...]) -> np.ndarray:
        """A scalar, or a table naming the paper's nine variables; a further robot's coordinates
        take p_F's gain unless the table names them too."""
        if isinstance(value, dict):
            t = self.table(value, path, set(names), set(VARIABLES))
            k = np.array([self.positive(t.get(v, t["p_F"]), _join(path, v if v in t else "p_F")) for v in names])
        else:
            k = np.full(len(names), self.positive(value, path))
        k.flags.writeable = False
        return k

    def vehicle_count(self, value: Any) -> int:
        if type(value) is not int or not 3 <= value <= MAX_ROBOTS:
            raise self.fail("vehicles", f"expected an integer from 3 to {MAX_ROBOTS} (the formation's "
                                        f"vehicles), got {value!r}")
        return value

    def landing(self, value: Any) -> Landing:
        t = self.table(value, "landing", {"descend_speed_m_s"}, {"descend_speed_m_s"})
        return Landing(self.positive(t["descend_speed_m_s"], "landing.descend_speed_m_s"))

    def link_loss_policy(self, value: Any) -> LinkLossPolicy:
        text = self.string(value, "on_link_loss")
        try:
            return LinkLossPolicy.parse(text)
        except ValueError as e:
            raise self.fail("on_link_loss", str(e)) from None

    def check_loss_policy(self, m: Mission) -> None:
        """on_loss and spares fit the formation: spares are its last vehicles, the paper's
        triangle always flown; a formation of three cannot lose a vertex; one policy per loss."""
        if type(m.spares) is not int or not 0 <= m.spares <= m.vehicles - 3:
            raise self.fail("spares", f"expected an integer from 0 to vehicles - 3 = {m.vehicles - 3} "
                                      f"(the last vehicles fly as spares), got {m.spares!r}")
        if m.on_loss not in LOSS_POLICIES:
            raise self.fail("on_loss", f"expected one of {', '.join(LOSS_POLICIES)}, got {m.on_loss!r}")
        need = {"reshape": (m.vehicles - m.spares >= 4, "a formation of at least 4 vehicles (it flies on "
                            "with one fewer; the paper's triangle cannot lose a vertex)"),
                "spare": (m.spares >= 1, "spares >= 1 (a vehicle flying as a spare)")}
        ok, what = need.get(m.on_loss, (True, ""))
        if not ok:
            raise self.fail("on_loss", f"{m.on_loss!r} needs {what}; with {m.vehicles} vehicles and "
                                       f"{m.spares} spares only \"land\" applies")
        if m.on_loss != "land" and m.on_link_loss.action != "land":
            raise self.fail("on_loss", f"on_loss = {m.on_loss!r} and on_link_loss = \"{m.on_link_loss}\" "
                                       "both say what a lost vehicle means: give one of them")

    def bounds(self, value: Any, names: tuple[str, ...]) -> dict[str, float]:
        t = self.table(value, "paper_peak_error_m", set(names))
        return {v: self.positive(x, _join("paper_peak_error_m", v)) for v, x in t.items()}

    def origin(self, value: Any) -> Origin:
        keys = {"lat_deg", "lon_deg", "alt_m"}
        t = self.table(value, "origin", keys, keys)
        lat = self.number(t["lat_deg"], "origin.lat_deg")
        lon = self.number(t["lon_deg"], "origin.lon_deg")
        if not -90 <= lat <= 90:
            raise self.fail("origin.lat_deg", f"must be in [-90, 90], got {lat}")
        if not -180 <= lon <= 180:
            raise self.fail("origin.lon_deg", f"must be in [-180, 180], got {lon}")
        return Origin(lat, lon, self.number(t["alt_m"], "origin.alt_m"))

    def formation(self, value: Any, robots: int, shape: Any) -> FormationTrajectory:
        """The pose's time functions from [formation]; the shape's from [formation] as well, or
        from [shape] (vertices and a scale, planner.shape), never from both."""
        names = variables(robots)
        if shape is None:
            t = self.table(value, "formation", set(names), set(SHAPE_VARIABLES))
            return FormationTrajectory({v: self.time_function(t[v], f"formation.{v}") for v in t}, robots)
        pose = VARIABLES[:6]
        t = self.table(value, "formation", set(names))
        for v in t:
            if v not in pose:
                raise self.fail(f"formation.{v}", "the shape is given by [shape]; give it in one place only")
        functions = {v: self.time_function(t[v], f"formation.{v}") for v in t}
        functions.update(self.vertex_shape(shape, robots))
        return FormationTrajectory(functions, robots)

    def vertex_shape(self, value: Any, robots: int) -> dict[str, TimeFunction]:
        t = self.table(value, "shape", {"vertices", "scale"}, {"vertices"})
        rows = t["vertices"]
        if not isinstance(rows, list) or len(rows) != robots:
            raise self.fail("shape.vertices", f"expected an array of {robots} [x, y, z] points (one per "
                                              f"vehicle), got {_type_name(rows)}"
                            + (f" of {len(rows)}" if isinstance(rows, list) else ""))
        pts = []
        for i, row in enumerate(rows):
            if not isinstance(row, list) or len(row) != 3:
                raise self.fail(f"shape.vertices[{i}]", f"expected [x, y, z] in metres, got {row!r}")
            pts.append([self.number(x, f"shape.vertices[{i}]", expr=True) for x in row])
        vertices = np.array(pts)
        why = frame_error(vertices)
        if why is not None:
            raise self.fail("shape.vertices", why)
        scale = self.time_function(t.get("scale", {"offset": 1.0}), "shape.scale")
        return shape_functions(vertices, scale)

    def time_function(self, value: Any, path: str) -> TimeFunction:
        t = self.table(value, path, {"offset", "rate", "sin"})
        sins = t.get("sin", [])
        if not isinstance(sins, list):
            raise self.fail(_join(path, "sin"), f"expected an array of tables "
                                                f"{{amplitude, omega, phase}}, got {_type_name(sins)}")
        return TimeFunction(
            offset=self.number(t.get("offset", 0.0), _join(path, "offset"), expr=True),
            rate=self.number(t.get("rate", 0.0), _join(path, "rate"), expr=True),
            sinusoids=tuple(self.sinusoid(s, f"{path}.sin[{i}]") for i, s in enumerate(sins)),
        )

    def sinusoid(self, value: Any, path: str) -> Sinusoid:
        t = self.table(value, path, {"amplitude", "omega", "phase"}, {"amplitude", "omega"})
        return Sinusoid(*(self.number(t.get(k, 0.0), _join(path, k), expr=True)
                          for k in ("amplitude", "omega", "phase")))

    def check_shape(self, m: Mission) -> None:
        """p_F, q_F > 0 and β_F in (0, π), densely sampled."""
        ts = np.append(np.arange(0.0, m.duration_s, CHECK_STEP_S), m.duration_s)
        q, _, _ = m.formation.evaluate(ts)
        p, qq, beta = (q[:, VARIABLES.index(v)] for v in SHAPE_VARIABLES)
        for name, bad, what in (
            ("p_F", p <= 0, lambda i: f"p_F = {p[i]:.4g} m <= 0"),
            ("q_F", qq <= 0, lambda i: f"q_F = {qq[i]:.4g} m <= 0"),
            ("beta_F", (beta <= 0) | (beta >= math.pi),
             lambda i: f"beta_F = {beta[i]:.4g} rad is outside (0, pi)"),
        ):
            if bad.any():
                i = int(np.argmax(bad))
                raise self.fail(f"formation.{name}", f"{what(i)} at t = {ts[i]:.2f} s")

    def check_commanded(self, m: Mission) -> None:
        """The environment layer on the commanded positions: every pair apart, every vehicle
        above the floor and inside the fence, all the time (one sampling for both)."""
        try:
            check_commanded(m, CHECK_STEP_S)
        except SeparationError as e:
            i, j = e.pair
            raise self.fail("formation", f"vehicles {i} and {j} are {e.distance:.3f} m apart at "
                            f"t = {e.t:.2f} s, closer than min_separation_m = "
                            f"{m.min_separation_m} m") from None
        except AirspaceError as e:
            raise self.fail("min_altitude_m" if e.what == "floor" else "max_distance_m", str(e)) from None


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _type_name(value: Any) -> str:
    return {bool: "boolean", str: "string", int: "integer", float: "float", list: "array",
            dict: "table"}.get(type(value), type(value).__name__)
