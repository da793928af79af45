"""What `mlcs monitor` shows (ground_station/cli/monitor.py): the live table of every vehicle and
the formation, and the JSON lines for scripts, both fed from zenoh samples only (no MAVLink)."""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import zenoh

from bridge.zenoh import keys, schemas

REFRESH_TTY_S = 0.2
REFRESH_PLAIN_S = 1.0
JSON_BACKLOG = 20000       # lines held for a slow stdout; beyond it the oldest are dropped


class LineWriter:
    """Writes JSON lines to stdout from its own thread, so a slow or blocked reader of stdout
    never blocks zenoh's callback threads: up to `backlog` lines wait, then the oldest drop."""

    def __init__(self, out, backlog: int = JSON_BACKLOG) -> None:
        self.out = out
        self.queue: deque[str] = deque(maxlen=backlog)
        self.cv = threading.Condition()
        self.dropped = 0
        self.broken = False
        self._closing = False
        self._thread = threading.Thread(target=self._run, name="monitor-writer", daemon=True)
        self._thread.start()

    def put(self, line: str) -> None:
        with self.cv:
            if len(self.queue) == self.queue.maxlen:
                self.dropped += 1
            self.queue.append(line)
            self.cv.notify()

    def _run(self) -> None:
        while True:
            with self.cv:
                while not self.queue and not self._closing:
                    self.cv.wait(0.5)
                if not self.queue and self._closing:
                    return
                lines = list(self.queue)
                self.queue.clear()
            try:
                self.out.write("\n".join(lines) + "\n")
                self.out.flush()
            except (BrokenPipeError, ValueError, OSError):
                self.broken = True
                return

    def close(self, timeout: float = 10.0) -> None:
        """Write what is queued (bounded by timeout) and stop."""
        with self.cv:
            self._closing = True
            self.cv.notify()
        self._thread.join(timeout)


@dataclass
class _Row:
    alive: bool | None = None
    state: schemas.State | None = None
    state_wall: float = 0.0
    health: schemas.Health | None = None
    health_wall: float = 0.0
    setpoint: schemas.SetpointMsg | None = None


@dataclass
class MonitorModel:
    """What the table shows, updated from zenoh callback threads."""

    rows: dict[int, _Row] = field(default_factory=dict)
    formation_error: schemas.FormationError | None = None
    formation_state: schemas.FormationState | None = None
    last_event: schemas.Event | None = None
    samples: int = 0
    errors: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def row(self, sysid: int) -> _Row:
        r = self.rows.get(sysid)
        if r is None:
            r = self.rows[sysid] = _Row()
        return r

    def update(self, key: str, obj, alive: bool | None = None) -> None:
        now = time.time()
        sysid = keys.sysid_from_key(key)
        with self.lock:
            self.samples += 1
            if alive is not None and sysid is not None:
                self.row(sysid).alive = alive
            elif isinstance(obj, schemas.State):
                r = self.row(obj.sysid)
                r.state, r.state_wall = obj, now
            elif isinstance(obj, schemas.Health):
                r = self.row(obj.sysid)
                r.health, r.health_wall = obj, now
            elif isinstance(obj, schemas.SetpointMsg):
                self.row(obj.sysid).setpoint = obj
            elif isinstance(obj, schemas.FormationError):
                self.formation_error = obj
            elif isinstance(obj, schemas.FormationState):
                self.formation_state = obj
            elif isinstance(obj, schemas.Event):
                self.last_event = obj

    def vehicle_error(self, sysid: int) -> float | None:
        fe = self.formation_error
        if fe is None:
            return None
        if fe.sysids:
            return fe.per_vehicle[fe.sysids.index(sysid)] if sysid in fe.sysids else None
        order = sorted(self.rows)
        i = order.index(sysid) if sysid in order else -1
        return fe.per_vehicle[i] if 0 <= i < len(fe.per_vehicle) else None

    def render(self) -> str:
        now = time.time()
        head = (f"{'id':>3} {'alive':5} {'mode':13} {'arm':3} {'landed':9} {'batt':>4} "
                f"{'E':>8} {'N':>8} {'U':>7} {'|v|':>5} {'err':>6} {'link':>5} {'rx Hz':>5} {'lat ms':>6} {'loss':>5} {'rtt ms':>6}")
        lines = [head]
        with self.lock:
            for sysid in sorted(self.rows):
                r = self.rows[sysid]
                h, s = r.health, r.state
                alive = "?" if r.alive is None else ("yes" if r.alive else "LOST")
                mode = h.mode if h else "-"
                armed = ("yes" if h.armed else "no") if h else "-"
                landed = h.landed_state if h else "-"
                batt = f"{h.battery_remaining * 100:3.0f}%" if h and h.battery_remaining >= 0 else "-"
                if s:
                    e, n, u = s.position
                    pos = f"{e:8.2f} {n:8.2f} {u:7.2f}"
                    speed = f"{math.sqrt(sum(c * c for c in s.velocity)):5.2f}"
                    lat = f"{(r.state_wall - s.received) * 1000:6.1f}"
                else:
                    pos, speed, lat = f"{'-':>8} {'-':>8} {'-':>7}", f"{'-':>5}", f"{'-':>6}"
                err = self.vehicle_error(sysid)
                err_s = f"{err:6.3f}" if err is not None else f"{'-':>6}"
                link = f"{h.link_age + (now - r.health_wall):5.1f}" if h else f"{'-':>5}"
                rx = f"{h.rx_rate_hz:5.0f}" if h else f"{'-':>5}"
                loss = f"{100 * h.loss:4.0f}%" if h and h.loss is not None else f"{'-':>5}"
                rtt = f"{h.rtt_ms:6.1f}" if h and h.rtt_ms is not None else f"{'-':>6}"
                lines.append(f"{sysid:>3} {alive:5} {mode:13.13} {armed:3} {landed:9.9} {batt:>4} "
                             f"{pos} {speed} {err_s} {link} {rx} {lat} {loss} {rtt}")
            if not self.rows:
                lines.append("  (no vehicles yet)")
            fe, fs, ev = self.formation_error, self.formation_state, self.last_event
            if fe is not None:
                shape = math.sqrt(sum(c * c for c in fe.q_tilde[:3]))
                lines.append(f"formation t={fe.t:7.2f} s  |centroid err|={shape:.3f} m  "
                             f"rot err={math.degrees(fe.rot):.2f} deg"
                             + (f"  V={fs.lyapunov:.4g}" if fs is not None else ""))
            if ev is not None:
                who = f" uav {ev.sysid}" if ev.sysid is not None else ""
                phase = f" [{ev.phase}]" if ev.phase else ""
                lines.append(f"event {ev.kind}{phase}{who}: {ev.message}")
            lines.append(f"{self.samples} samples" + (f", {self.errors} undecodable" if self.errors else ""))
        return "\n".join(lines)


def _json_line(key: str, sample) -> str:
    schema = schemas.schema_of(sample.encoding) or None
    kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
    rec: dict = {"key": key, "schema": schema, "kind": kind, "data": None}
    if kind == "put":
        try:
            rec["data"] = schemas.to_builtins(schemas.decode(sample))
        except schemas.SchemaError as exc:
            rec["error"] = str(exc)
            rec["raw"] = sample.payload.to_bytes().decode("utf-8", "replace")[:500]
    return json.dumps(rec, separators=(",", ":"))


class JsonOutput:
    """--json: one line per sample through a LineWriter, stopping after `count` lines."""

    def __init__(self, count: int | None, stop: threading.Event) -> None:
        self.count = count
        self.stop = stop
        self.writer = LineWriter(sys.stdout)
        self.lock = threading.Lock()
        self.received = 0          # lines printed

    def emit(self, line: str) -> None:
        with self.lock:
            if self.stop.is_set() or self.writer.broken:
                self.stop.set()
                return
            self.writer.put(line)
            self.received += 1
            if self.count is not None and self.received >= self.count:
                self.stop.set()

    def on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            self.emit(_json_line(key, sample))
        except BrokenPipeError:
            self.stop.set()

    def on_alive(self, sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        try:
            self.emit(json.dumps({"key": key, "schema": None, "kind": "alive" if alive else "lost", "data": None},
                                 separators=(",", ":")))
        except BrokenPipeError:
            self.stop.set()

    def close(self) -> None:
        """Write what is queued; say how many lines a slow stdout made us drop."""
        self.writer.close()
        if self.writer.dropped:
            print(f"mlcs monitor: stdout too slow, dropped {self.writer.dropped} samples", file=sys.stderr)

    def report(self) -> None:
        """Nothing more to print: every line went out as its sample came."""


class TableOutput:
    """The table: samples update a MonitorModel, stopping after `count` samples."""

    def __init__(self, count: int | None, stop: threading.Event) -> None:
        self.count = count
        self.stop = stop
        self.model = MonitorModel()

    @property
    def received(self) -> int:
        return self.model.samples

    def on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            if sample.kind == zenoh.SampleKind.PUT:
                try:
                    self.model.update(key, schemas.decode(sample))
                except schemas.SchemaError:
                    with self.model.lock:
                        self.model.errors += 1
            if self.count is not None and self.model.samples >= self.count:
                self.stop.set()
        except BrokenPipeError:
            self.stop.set()

    def on_alive(self, sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        try:
            self.model.update(key, None, alive=alive)
            if self.count is not None and self.model.samples >= self.count:
                self.stop.set()
        except BrokenPipeError:
            self.stop.set()

    def close(self) -> None:
        """Nothing to flush: the table is printed by report()."""

    def report(self) -> None:
        """Print the table a last time, as it stood at the end."""
        try:
            print(self.model.render())
        except BrokenPipeError:
            pass
