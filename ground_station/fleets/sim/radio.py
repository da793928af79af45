"""The simulated radio of `mlcs sim`: what the ground station and the vehicles hear of each other.

Both directions have the same one-way latency plus jitter (each message's delay uniform in
latency ± jitter, at least zero), at physics-step resolution (5 ms). With jitter a message may
overtake an older one; receivers keep the newest by its send time (the ground station by the
state's time stamp, a vehicle by the setpoint's), so a late old message is ignored. Telemetry
is what the ground station sees: the newest state that has arrived, plus white position noise,
predicted to the present from its own time stamp and velocity (ξ + v·τ, docs/design.md §5) —
so prediction uses only what the ground station has received.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from bridge.link_impairment import ImpairedLine, Impairment

AGE_WINDOW = 50          # states (a quarter second at 200 Hz) in the delay estimate


class Telemetry:
    """What the ground station sees of the vehicles' states, as positions ξ (9,)."""

    def __init__(self, latency_s: float, jitter_s: float, dt: float, noise_m: float, predict: bool,
                 seed: int) -> None:
        self.line: ImpairedLine[tuple] = ImpairedLine(Impairment(delay_s=latency_s, jitter_s=jitter_s), dt,
                                                      seed=f"downlink/{seed}")
        self.dt, self.noise, self.predict = dt, noise_m, predict
        self.rng = np.random.default_rng(seed)
        self._latest: tuple[int, tuple] | None = None
        self._ages: deque[int] = deque(maxlen=AGE_WINDOW)     # steps each state took to arrive
        self.velocities: list[float] = []                      # of the states behind the last read

    def delay_s(self) -> float:
        """The one-way delay the ground station sees (median arrival age of recent states, s)."""
        return float(np.median(self._ages)) * self.dt if self._ages else 0.0

    def push(self, states: tuple, step: int) -> None:
        """Every physics step (when the line is not immediate): the states just reached."""
        self.line.send(states, step)

    def read(self, states_now: Sequence, step: int) -> list[float]:
        """Measured ξ at physics step `step`. Until the first state has arrived the oldest one
        on its way stands in (the first few ms of a run, on the ground)."""
        if self.line.immediate:
            states, tau = states_now, 0.0
        else:
            for arrival, sent, states_sent in self.line.arrived(step):
                self._ages.append(arrival - sent)
                if self._latest is None or sent > self._latest[0]:
                    self._latest = (sent, states_sent)          # newest by its time stamp
            sample = self._latest or self.line.oldest()
            if sample is None:
                states, tau = states_now, 0.0
            else:
                states, tau = sample[1], (step - sample[0]) * self.dt
        self.velocities = [c for st in states for c in (st.vx, st.vy, st.vz)]
        xi: list[float] = []
        if self.predict and tau > 0.0:
            for s in states:
                xi += (s.x + s.vx * tau, s.y + s.vy * tau, s.z + s.vz * tau)
        else:
            for s in states:
                xi += (s.x, s.y, s.z)
        if self.noise > 0.0:
            xi = (np.asarray(xi) + self.rng.normal(0.0, self.noise, len(xi))).tolist()
        return xi
