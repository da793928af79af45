"""The MAVLink fleet's clock: vehicle time ↔ wall time for every wait, rate and timeout the
ground station keeps, and the speed factor that relates them.

A SITL vehicle may run K times faster than the wall clock (`mlcs sitl --speed-factor K`); a real
drone runs at 1. Every rule of the flight is stated in vehicle seconds (take-off timeout, loss
detection, offboard keep-alive) and every wait the ground station does is on the wall clock, so
each conversion goes through one `FleetClock`. Its factor is what the vehicles announce
(mlcs/sim/<id>/conditions, put by every `mlcs sitl` vehicle with its truth) and 1 when they
announce nothing; `mlcs fly --speed-factor K` is checked against the announcement and refused
before anything arms when they differ: a flight that followed the vehicles' clock with every
wall-time timeout, re-send and loss rule off by that ratio would not notice otherwise.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Mapping, Sequence

from bridge.zenoh import keys, schemas
from ground_station.fleets.mavlink.preflight import PreflightRefusal

ANNOUNCE_WAIT_WALL_S = 3.0   # a SITL vehicle announces on connect and every CONDITIONS_EVERY_WALL_S (vehicle_sitl.truth)
ANNOUNCE_REST_WALL_S = 10.0  # once one vehicle announced, how long the others may take (reconnecting)
RATE_TOLERANCE = 0.25        # a vehicle clock's TIMESYNC rate this far from the factor is refused


class SpeedFactorRefusal(PreflightRefusal):
    """The speed factor given and the one the vehicles announce differ (or theirs disagree)."""


class FleetClock:
    """`given`: the speed factor the operator named (None: auto, 1 until the vehicles are heard)."""

    def __init__(self, given: float | None = None) -> None:
        if given is not None and not (math.isfinite(given) and given > 0):
            raise ValueError(f"the speed factor must be a positive number, got {given!r}")
        self.given = given
        self.factor = 1.0 if given is None else float(given)
        self.source = "given" if given is not None else "auto: none announced yet"
        self.announced = False                  # the factor is one the vehicles announced

    def resolve(self, announced: Mapping[int, float | None]) -> float:
        """Settle the factor from what each vehicle (sysid → its announced factor, None: nothing
        heard) announces; SpeedFactorRefusal naming both values when the given one differs."""
        heard = {s: float(k) for s, k in announced.items() if k is not None}
        values = sorted(set(heard.values()))
        silent = sorted(s for s, k in announced.items() if k is None)
        if len(values) > 1 or (values and silent and values != [1.0]):
            said = ", ".join(f"vehicle {s}: x{k:g}" for s, k in sorted(heard.items()))
            quiet = f"; vehicle {', '.join(map(str, silent))}: none (a real drone flies at x1)" if silent else ""
            raise SpeedFactorRefusal(f"the vehicles run at different speed factors ({said}{quiet}): "
                                     "one flight cannot follow two clocks")
        if not values:
            self.source = "given (no vehicle announces one)" if self.given is not None else \
                "auto: no vehicle announces one (real drones fly at x1)"
            return self.factor
        theirs = values[0]
        if self.given is not None and not math.isclose(self.given, theirs, rel_tol=1e-9):
            raise SpeedFactorRefusal(
                f"--speed-factor {self.given:g} was given but the vehicles announce speed factor {theirs:g} "
                f"(mlcs/sim/<id>/conditions of vehicle {', '.join(map(str, sorted(heard)))}): "
                f"omit --speed-factor (auto) or give {theirs:g}")
        self.factor, self.announced = theirs, True
        self.source = "announced by the vehicles" if self.given is None else "given, as the vehicles announce"
        return self.factor

    def check_rates(self, rates: Mapping[int, float | None]) -> None:
        """When no vehicle announced a factor: each vehicle clock's rate against our wall clock
        (TIMESYNC, bridge.link.round_trip; None: not measured yet) must be the factor, else
        SpeedFactorRefusal (SITL vehicles that announce nothing, flown as real drones at 1). An
        announced factor is the vehicle's own word: a SITL on a loaded machine may fall behind it
        for a while, and that is no reason to refuse the flight."""
        if self.announced:
            return
        off = {s: r for s, r in rates.items() if r is not None and abs(r / self.factor - 1.0) > RATE_TOLERANCE}
        if off:
            said = ", ".join(f"vehicle {s}: x{r:.2f}" for s, r in sorted(off.items()))
            raise SpeedFactorRefusal(f"the vehicles' clocks run at another speed than the fleet's x{self.factor:g} "
                                     f"({self.source}): TIMESYNC measures {said}; give --speed-factor")

    def wall_s(self, vehicle_s: float) -> float:
        """Wall seconds that `vehicle_s` of vehicle time take."""
        return vehicle_s / self.factor

    def vehicle_s(self, wall_s: float) -> float:
        """Vehicle seconds that pass in `wall_s` of wall time."""
        return wall_s * self.factor

    def wall_rate_hz(self, vehicle_hz: float) -> float:
        """A rate in vehicle time (a stream at 50 Hz of vehicle time) as the wall clock counts it."""
        return vehicle_hz * self.factor

    def sleep(self, vehicle_s: float) -> None:
        time.sleep(vehicle_s / self.factor)


class Announcements:
    """The speed factor each vehicle announces on mlcs/sim/<id>/conditions, heard from its
    construction on (a SITL vehicle announces on connect and every CONDITIONS_EVERY_WALL_S; a real drone never)."""

    def __init__(self, session) -> None:
        self._since = time.monotonic()
        self._factors: dict[int, float] = {}
        self._heard = threading.Condition()
        self._sub = (session.declare_subscriber(keys.SIM_CONDITIONS_ALL, self._on_conditions)
                     if session is not None else None)

    def _on_conditions(self, sample) -> None:
        try:
            msg = schemas.decode(sample.payload.to_bytes(), str(sample.encoding))
        except schemas.SchemaError:
            return
        if isinstance(msg, schemas.SimConditions) and math.isfinite(msg.speed_factor) and msg.speed_factor > 0:
            with self._heard:
                self._factors[msg.sysid] = msg.speed_factor
                self._heard.notify_all()

    def wait(self, sysids: Sequence[int]) -> dict[int, float | None]:
        """sysid → its announced factor (None: nothing heard): waits up to ANNOUNCE_WAIT_WALL_S from
        construction for every one, and when some announced, up to ANNOUNCE_REST_WALL_S more for
        the rest (a vehicle reconnecting to a new router takes a while)."""
        def every() -> bool:
            return all(s in self._factors for s in sysids)
        with self._heard:
            self._heard.wait_for(every, timeout=max(0.0, self._since + ANNOUNCE_WAIT_WALL_S - time.monotonic()))
            if self._factors.keys() & set(sysids):
                self._heard.wait_for(every, timeout=ANNOUNCE_REST_WALL_S)
            return {s: self._factors.get(s) for s in sysids}

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed already
                pass
