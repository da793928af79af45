"""Simulation clock: real time, or K times faster (PX4_SIM_SPEED_FACTOR).

Simulation time advances in fixed physics steps and is the only time the vehicle reports; the
wall clock only paces it. When the machine cannot keep up, simulation time slows down rather
than skipping steps, and the lag is measured so a benchmark can report the factor reached.
"""

from __future__ import annotations

import time


class SimClock:
    """Maps simulation time to the wall-clock instant it should be reached at."""

    def __init__(self, speed_factor: float = 1.0) -> None:
        if not speed_factor > 0:
            raise ValueError(f"speed factor must be > 0, got {speed_factor}")
        self.speed_factor = speed_factor
        self._start = self._wall0 = time.monotonic()
        self._epoch_offset = time.time() - self._start
        self._sim0 = 0.0
        self.resyncs = 0

    def wall_deadline(self, sim_t: float) -> float:
        """Monotonic wall time at which sim_t is due."""
        return self._wall0 + (sim_t - self._sim0) / self.speed_factor

    def epoch_deadline(self, sim_t: float) -> float:
        """wall_deadline on the time.time() scale (what other processes and hosts can compare)."""
        return self.wall_deadline(sim_t) + self._epoch_offset

    def lag(self, sim_t: float) -> float:
        """How far (wall seconds) simulation time sim_t is behind schedule; negative = ahead."""
        return time.monotonic() - self.wall_deadline(sim_t)

    def resync(self, sim_t: float) -> None:
        """Forget accumulated lag: from now on sim_t is on time (the run slowed down)."""
        self._wall0 = time.monotonic()
        self._sim0 = sim_t
        self.resyncs += 1

    def elapsed_wall(self) -> float:
        """Wall seconds since the clock started."""
        return time.monotonic() - self._start
