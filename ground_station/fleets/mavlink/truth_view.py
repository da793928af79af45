"""The ground truth of simulated vehicles as the ground station receives it (mlcs/sim/*/truth),
in the fleet frame, at the instants of the flight's ticks (docs/design.md §8, §10).

It only judges a flight — the report's errors — and never feeds the formation layer, which
sees what a real drone's ground station would see (mlcs/uav/*/state). While flying it only keeps
the payloads (the ground station's other threads need the CPU); they are decoded when asked
for. A sample carries its vehicle's local frame and that frame's exact geodetic origin; it is
put into the fleet frame with `FleetFrame.local_enu_to_fleet` once the bridge knows the fleet
frame and the vehicle's home, and refused when its origin is not where that vehicle's home says
its frame is (another fleet's vehicle with the same sysid on the same router).

Truth is looked up after the flight, when the samples on both sides of every tick are there:
at a tick the truth of its own time has rarely arrived yet (it is the present, and a fleet
clock extrapolated from delayed states may run ahead of the vehicles). A tick's instant is
the reference vehicle's clock reading t_ref; every other vehicle is taken at its own time at
that instant, found through the wall-clock stamps of the samples — the vehicles' clocks run
apart (separate processes, each slowing down on its own when the machine is busy), so one
offset fixed at the start would drift. Between two samples the position is the cubic Hermite
curve through both positions and velocities (exact for cubic motion).

The samples wait in zenoh's own ring buffer and a thread of ours takes them 10 times a
second, as often as `mlcs sitl` puts a burst: a Python callback on zenoh's network thread would
take the GIL from the link readers for every sample, which adds up at grid-9's rates (docs/design.md §8).
"""

from __future__ import annotations

import math
import struct
import tempfile
import threading
from collections.abc import Callable, Sequence

import numpy as np
import zenoh

from bridge.mavlink.frames import FleetFrame
from bridge.zenoh import keys, publishing, schemas

MAX_SAMPLES = 200_000         # per vehicle: over an hour of vehicle time at 50 Hz
_HEADER = struct.Struct("<IH")   # a kept payload's length, then its encoding's
RING_PER_VEHICLE = 1000       # samples zenoh holds per vehicle between drains: 20 s at x1
DRAIN_WALL_S = 0.1            # how often a thread empties it (vehicle_sitl.truth's BURST_WALL_S)
MAX_GAP_S = 0.25              # vehicle s: samples further apart do not bracket a time (DROP lost many)
ORIGIN_TOLERANCE_M = 1.0      # HOME_POSITION rounds the origin to ~1 cm; another vehicle is metres away
Vec3 = tuple[float, float, float]


class TruthView:
    """The truth samples of a whole flight, per vehicle and in the fleet frame once asked for.

    frame(): the fleet frame (None until known); origin_offset(sysid): where the ground station
    puts the vehicle's local origin in it, from HOME_POSITION (None until known) — both the
    telemetry bridge's. `session` None: fed only through `add` (no zenoh subscription).
    """

    def __init__(self, session, sysids: Sequence[int], frame: Callable[[], FleetFrame | None],
                 origin_offset: Callable[[int], Vec3 | None], tap: publishing.Tap | None = None) -> None:
        self.sysids = list(sysids)
        self._tap = tap
        self._frame = frame
        self._origin_offset = origin_offset
        self._lock = threading.Lock()
        self._draining = threading.Lock()
        self._rows: dict[int, list[tuple[float, ...]]] = {s: [] for s in self.sysids}   # t, wall, p, v
        # Payloads not decoded yet, length-prefixed in an anonymous temporary file: kept in memory they
        # would grow a long flight's ground station sample by sample (benchmarks/soak.py measures it).
        self._raw = tempfile.TemporaryFile(prefix="mlcs-truth-")
        self._raw_count = 0
        self.refused = 0                                  # samples of a frame or vehicle not ours
        self._conditions: dict[int, dict] = {}            # sysid -> what that SITL vehicle simulates
        self._capacity = RING_PER_VEHICLE * max(1, len(self.sysids))
        self._sub = (session.declare_subscriber(keys.SIM_TRUTH_ALL,
                                                zenoh.handlers.RingChannel(self._capacity))
                     if session is not None else None)
        self._stop = threading.Event()
        self._drainer = None
        if self._sub is not None:
            self._drainer = threading.Thread(target=self._drain_every, name="truth-drain", daemon=True)
            self._drainer.start()
        self._sub_conditions = (session.declare_subscriber(keys.SIM_CONDITIONS_ALL, self._on_conditions)
                                if session is not None else None)

    def _drain_every(self) -> None:
        while not self._stop.wait(DRAIN_WALL_S):
            self._drain()

    def _drain(self) -> None:
        """Take what zenoh's ring holds now (bounded: at most its capacity), payloads only; one
        drain at a time, so the payloads stay in their order of arrival."""
        if self._sub is None:
            return
        with self._draining:
            for _ in range(self._capacity):
                try:
                    sample = self._sub.try_recv()
                except Exception:  # noqa: BLE001 - undeclared at shutdown
                    return
                if sample is None:
                    return
                self._on_sample(sample)

    def _on_sample(self, sample) -> None:
        """One sample from the ring (50 Hz of vehicle time per vehicle): keep the payload, nothing more."""
        payload, text = sample.payload.to_bytes(), str(sample.encoding)
        if self._tap is not None:
            self._tap(str(sample.key_expr), payload, text)
        encoding = text.encode()
        with self._lock:
            if not self._raw.closed and self._raw_count < MAX_SAMPLES * len(self.sysids):
                self._raw.write(_HEADER.pack(len(payload), len(encoding)) + payload + encoding)
                self._raw_count += 1

    def _on_conditions(self, sample) -> None:
        payload, encoding = sample.payload.to_bytes(), str(sample.encoding)
        if self._tap is not None:
            self._tap(str(sample.key_expr), payload, encoding)
        try:
            msg = schemas.decode(payload, encoding)
        except schemas.SchemaError:
            return
        if isinstance(msg, schemas.SimConditions) and msg.sysid in self._rows:
            with self._lock:
                self._conditions[msg.sysid] = schemas.to_builtins(msg)

    def conditions(self) -> dict[int, dict]:
        """The simulated conditions each of our SITL vehicles announced (none for a real drone)."""
        with self._lock:
            return dict(self._conditions)

    def _decode(self) -> None:
        """Decode the payloads kept so far, in their order of arrival (the ring's too)."""
        self._drain()
        with self._lock:
            if self._raw.closed:
                return
            self._raw.seek(0)
            raw = self._raw.read()
            self._raw.seek(0)
            self._raw.truncate()
            self._raw_count = 0
        at = 0
        while at + _HEADER.size <= len(raw):
            n_payload, n_encoding = _HEADER.unpack_from(raw, at)
            at += _HEADER.size
            payload, encoding = raw[at:at + n_payload], raw[at + n_payload:at + n_payload + n_encoding].decode()
            at += n_payload + n_encoding
            try:
                msg = schemas.decode(payload, encoding)
            except schemas.SchemaError:
                continue
            if isinstance(msg, schemas.Truth):
                self.add(msg)

    def add(self, msg: schemas.Truth) -> bool:
        """Keep one sample; False when it cannot be placed in the fleet frame yet or is not our
        vehicle's. A time that goes back (the vehicle restarted) starts afresh."""
        if msg.sysid not in self._rows:
            return False
        frame, expected = self._frame(), self._origin_offset(msg.sysid)
        if frame is None or expected is None:
            return False
        if math.dist(frame.geodetic_to_enu(*msg.origin), expected) > ORIGIN_TOLERANCE_M:
            self.refused += 1
            return False
        row = (msg.t, msg.wall, *frame.local_enu_to_fleet(msg.origin, msg.local_position), *msg.velocity)
        with self._lock:
            rows = self._rows[msg.sysid]
            if rows and msg.t <= rows[-1][0]:
                rows.clear()
            if len(rows) < MAX_SAMPLES:
                rows.append(row)
        return True

    def samples(self, sysid: int) -> int:
        self._decode()
        with self._lock:
            return len(self._rows.get(sysid, ()))

    def _arrays(self, sysid: int) -> np.ndarray:
        with self._lock:
            return np.array(self._rows.get(sysid, ()), dtype=float).reshape(-1, 8)

    def positions(self, t_ref: np.ndarray, ref: int) -> tuple[np.ndarray, np.ndarray]:
        """At the instants the reference vehicle's clock read `t_ref` (N,): every vehicle's true
        fleet-ENU position (N, n, 3), NaN where its samples do not bracket the instant, and the
        time each vehicle was taken at (N, n)."""
        t_ref = np.asarray(t_ref, dtype=float).reshape(-1)
        self._decode()
        a = self._arrays(ref)
        wall = _interp(t_ref, a[:, 0], a[:, 1])               # when the reference read t_ref
        pos = np.full((len(t_ref), len(self.sysids), 3), np.nan)
        times = np.full((len(t_ref), len(self.sysids)), np.nan)
        for k, s in enumerate(self.sysids):
            b = a if s == ref else self._arrays(s)
            times[:, k] = t_ref if s == ref else _interp(wall, b[:, 1], b[:, 0])
            pos[:, k] = _hermite(b, times[:, k])
        return pos, times

    def at_flight_times(self, flight_times: np.ndarray, t0: dict[int, float], ref: int
                        ) -> tuple[np.ndarray, dict[str, object]]:
        """The vehicles' true positions (N, n, 3) at these flight times (NaN where their truth does
        not bracket one): a flight time t is vehicle `ref`'s clock at t + t0[ref], and every other
        vehicle is taken at its own time at that instant (positions); and figures for the report.
        truth_clock_drift_s is how far that is, at most, from t + t0[s] (the offsets at connection)."""
        t = np.asarray(flight_times, dtype=float).reshape(-1)
        pos, times = self.positions(t + t0[ref], ref)
        drift = np.abs(times - (t[:, None] + np.array([t0[s] for s in self.sysids])))
        return pos, {"truth_ticks_missing": int((~np.isfinite(pos).all(axis=(1, 2))).sum()),
                     "truth_clock_drift_s": round(float(np.nanmax(drift)), 4) if np.isfinite(drift).any() else None,
                     "truth_refused": self.refused}

    def close(self) -> None:
        self._stop.set()
        if self._drainer is not None:
            self._drainer.join(1.0)
        for sub in (self._sub, self._sub_conditions):
            if sub is not None:
                try:
                    sub.undeclare()
                except Exception:  # noqa: BLE001 - a closed session at shutdown
                    pass
        with self._lock:
            self._raw.close()


def _interp(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """np.interp, NaN outside the samples (and for NaN x)."""
    if len(xp) < 2:
        return np.full(len(x), np.nan)
    out = np.interp(x, xp, fp)
    out[~((x >= xp[0]) & (x <= xp[-1]))] = np.nan
    return out


def _hermite(rows: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions (len(t), 3) at vehicle times t on the cubic through the bracketing samples'
    positions and velocities (rows: t, wall, p, v); NaN outside them or across a gap."""
    out = np.full((len(t), 3), np.nan)
    ts = rows[:, 0]
    if len(ts) < 2:
        return out
    i = np.searchsorted(ts, t, side="left")
    ok = np.isfinite(t) & (i > 0) & (i < len(ts))
    i = np.where(ok, i, 1)
    h = ts[i] - ts[i - 1]
    ok &= h <= MAX_GAP_S
    if not ok.any():
        return out
    i, h, tt = i[ok], h[ok][:, None], t[ok][:, None]
    p0, v0, p1, v1 = rows[i - 1, 2:5], rows[i - 1, 5:8], rows[i, 2:5], rows[i, 5:8]
    s = (tt - ts[i - 1][:, None]) / h
    s2, s3 = s * s, s * s * s
    out[ok] = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * h * v0
               + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * h * v1)
    return out
