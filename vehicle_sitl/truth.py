"""Ground truth on zenoh (mlcs/sim/<id>/truth): what the simulated vehicle really does, so a
ground station can judge a flight on it rather than on its own telemetry (docs/design.md §8).

The vehicle loop is single-threaded and must never wait on the network (docs/design.md §7): it
only hands each sample to `TruthPublisher.offer` (a bounded queue, the oldest dropped when
full). A background thread opens a zenoh client session — retrying while no router is
reachable, as `mlcs sitl` is usually started before `mlcs fly` — encodes and publishes with
congestion control DROP; a zenoh client reconnects by itself when its router comes back.
It puts the queue in bursts, every BURST_WALL_S or once BURST samples wait, so that zenoh sends
a burst as one batch: one wake of the ground station's router threads instead of five (truth
is judged after the flight, and flight.mcap logs each sample at the instant it was due).
The same thread puts the vehicle's simulated conditions (mlcs/sim/<id>/conditions) on connect
and every CONDITIONS_EVERY_WALL_S, for the ground station's run folder.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import zenoh

from bridge.zenoh import keys, publishing, schemas, sessions
from bridge.zenoh.resolution import METRES, RAD_PER_S_MOTOR, RADIANS, rounded
from vehicle_sitl.dynamics.model import State

TRUTH_EVERY = 4          # physics steps per sample: 50 Hz of vehicle time at 200 Hz physics
QUEUE_LEN = 64           # samples held while the thread is behind (1.3 s of vehicle time)
CONNECT_TIMEOUT_S = 1.0  # wall time one attempt waits for the router
RETRY_WALL_S = 1.0       # wall time between attempts
BURST_WALL_S = 0.1       # wall time between bursts: five samples at x1
BURST = 16               # samples that start a burst sooner (high speed factors; < QUEUE_LEN)
CONDITIONS_EVERY_WALL_S = 0.5   # a ground station that connects later hears them this soon (mlcs fly waits for them)
Vec3 = tuple[float, float, float]


class TruthPublisher:
    """Publishes one vehicle's truth samples from its own thread; `offer` is all the loop calls.

    origin: the geodetic origin of the vehicle's local frame (its home), carried in every sample.
    endpoint: the router to connect to (None: MLCS_ZENOH_ENDPOINT, else tcp/127.0.0.1:7447); a
    ZENOH_CONFIG file replaces it, as for every mlcs client (docs/design.md §8).
    """

    def __init__(self, sysid: int, origin: Vec3, endpoint: str | None = None,
                 conditions: schemas.SimConditions | None = None) -> None:
        self.sysid = sysid
        self.conditions = conditions
        self.origin = tuple(float(v) for v in origin)
        self.endpoint = endpoint
        self.key = keys.sim_truth(sysid)
        self.dropped = 0          # samples pushed out of the full queue (no router, or a slow thread)
        self.published = 0
        self.connected = False
        self._queue: deque[tuple[float, float, State, Vec3]] = deque(maxlen=QUEUE_LEN)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"truth-{sysid}", daemon=True)
        self._thread.start()

    def offer(self, t: float, wall: float, state: State, wind: Vec3) -> None:
        """Hand over the state reached at vehicle time t, due at `wall` (time.time() scale) by the
        vehicle's clock (never blocks: a State is immutable, so this keeps a reference, and a
        full queue drops its oldest sample)."""
        if len(self._queue) == QUEUE_LEN:
            self.dropped += 1
        self._queue.append((t, wall, state, wind))
        if len(self._queue) >= BURST and not self._wake.is_set():
            self._wake.set()

    def message(self, t: float, wall: float, s: State, wind: Vec3) -> schemas.Truth:
        """The mlcs.Truth payload of one sample (the model's state is already ENU/FLU)."""
        return schemas.Truth(sysid=self.sysid, t=t, wall=wall, origin=self.origin,
                        local_position=rounded((s.x, s.y, s.z), METRES), velocity=rounded((s.vx, s.vy, s.vz), METRES),
                        attitude=rounded((s.phi, s.theta, s.psi), RADIANS), body_rates=rounded((s.p, s.q, s.r), METRES),
                        wind=rounded(wind, METRES), motor_speeds=rounded((s.w1, s.w2, s.w3, s.w4), RAD_PER_S_MOTOR))

    def _open(self) -> zenoh.Session | None:
        """A client session, retried until a router answers or close() is called."""
        while not self._stop.is_set():
            try:
                if sessions.config_source() == "defaults":
                    return zenoh.open(sessions.client_config(self.endpoint, CONNECT_TIMEOUT_S))
                return zenoh.open(sessions.load_config("client"))     # ZENOH_CONFIG, as every mlcs client
            except (zenoh.ZError, sessions.ConfigError):
                self._stop.wait(RETRY_WALL_S)
        return None

    def _run(self) -> None:
        session = self._open()
        if session is None:
            return
        self.connected = True
        pubs = publishing.Publishers(session)
        told = -CONDITIONS_EVERY_WALL_S
        try:
            while not self._stop.is_set():
                if self.conditions is not None and time.monotonic() - told >= CONDITIONS_EVERY_WALL_S:
                    pubs.put(keys.sim_conditions(self.sysid), self.conditions)
                    told = time.monotonic()
                self._wake.wait(BURST_WALL_S)
                self._wake.clear()
                while self._queue and not self._stop.is_set():
                    if pubs.put(self.key, self.message(*self._queue.popleft())):
                        self.published += 1
        finally:
            pubs.close()
            session.close()

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close its session (what is still queued is not sent)."""
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)

    def summary(self) -> str:
        """One line for the vehicle's exit report."""
        where = (self.endpoint or sessions.default_endpoint()) if sessions.config_source() == "defaults" else sessions.config_source()
        state = "connected" if self.connected else "never reached a router"
        return f"truth on {self.key} via {where}: {state}, {self.published} published, {self.dropped} dropped"
