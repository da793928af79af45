"""What the mission phase cost and achieved, measured while it flies: setpoint rate per
vehicle, CPU, the vehicle-time-per-wall-second factor, the formation layer's own time and
state→setpoint latency. It becomes report.json's `performance` (docs/design.md §10)."""

from __future__ import annotations

import time

import numpy as np

from ground_station.flight.fleet import Fleet


class MissionMeter:
    """Started when the mission starts; `summary()` when it ends."""

    def __init__(self, fleet: Fleet) -> None:
        self.fleet = fleet
        self._sent0 = fleet.setpoints_sent()
        self._cpu0, self._wall0, self._tv0 = time.process_time(), time.monotonic(), fleet.now()
        self._latencies: list[float] = []
        self.formation_wall_s = 0.0

    def setpoints_sent(self) -> None:
        """After each tick's send: the age of the newest state it was computed from (wall s)."""
        received = self.fleet.state_received_at()
        if received is not None:
            self._latencies.append(time.time() - received)

    def summary(self) -> dict[str, object]:
        wall, tv = time.monotonic() - self._wall0, self.fleet.now() - self._tv0
        sent = self.fleet.setpoints_sent()
        perf: dict[str, object] = {
            "setpoint_rate_hz": {str(s): round((sent[s] - self._sent0.get(s, 0)) / tv, 2) if tv > 0 else None
                                 for s in self.fleet.sysids},
            "cpu_percent_of_one_core": round(100 * (time.process_time() - self._cpu0) / wall, 1) if wall > 0 else None,
            "vehicle_time_per_wall_s": round(tv / wall, 3) if wall > 0 else None,
            "formation_layer_wall_s": round(self.formation_wall_s, 3),
        }
        if self._latencies:
            perf["latency_ms_median"] = round(1000 * float(np.median(self._latencies)), 3)
            perf["latency_ms_p99"] = round(1000 * float(np.percentile(self._latencies, 99)), 3)
        return perf
