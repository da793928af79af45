"""The vehicle's land detector: what the autopilot believes about touching the ground, as PX4's
multicopter land detector decides it (docs/design.md §6).

Three stages, each entered once its conditions held for LNDMC_TRIG_TIME / 3 and left at once
when one fails (PX4's hysteresis):
- ground contact: low thrust (below 30 % of the range from minimum to hover thrust), a descent
  asked for (until landed), no vertical movement (|v_z| ≤ LNDMC_Z_VEL_MAX, 2.5× that once maybe
  landed) and no horizontal movement (|v_xy| ≤ LNDMC_XY_VEL_MAX);
- maybe landed: ground contact, minimal thrust (below 10 % of that range), no rotation
  (|ω_xy| ≤ LNDMC_ROT_MAX, 2.5× once maybe landed) and not falling (the accelerometer feels
  more than 2 m/s² of specific force: PX4's free-fall check);
- landed: maybe landed.
Disarmed, every stage holds. Everything here is the autopilot's knowledge — the estimated
velocity, the gyroscope's rates, the thrust it commands — never the physics' contact flag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

TRIG_TIME_S = 1.0            # LNDMC_TRIG_TIME
Z_VEL_MAX_M_S = 0.25         # LNDMC_Z_VEL_MAX
XY_VEL_MAX_M_S = 1.5         # LNDMC_XY_VEL_MAX
ROT_MAX_RAD_S = math.radians(20.0)   # LNDMC_ROT_MAX
LOW_THRUST = 0.3             # of the minimum-to-hover thrust range: ground contact
MINIMAL_THRUST = 0.1         # ... maybe landed
WIDEN = 2.5                  # thresholds once maybe landed (propellers throttling up and down)
FREEFALL_M_S2 = 2.0          # a specific force below this is falling, not resting


@dataclass(frozen=True)
class LandInputs:
    """What the detector looks at, at one update."""

    armed: bool
    thrust: float                          # commanded, as a fraction of the minimum-to-hover range
    velocity: tuple[float, float, float]   # estimated, ENU, m/s
    rates: tuple[float, float, float]      # the gyroscope's body rates, bias removed, rad/s
    descent_asked: bool                    # the setpoint asks to go down faster than Z_VEL_MAX
    felt: float = 9.8                      # |specific force| the accelerometer measures, m/s²


class _Stage:
    """True once its condition held for `delay_s`, false at once when it fails."""

    def __init__(self, delay_s: float, state: bool) -> None:
        self.delay_s = delay_s
        self.state = state
        self._since: float | None = None

    def update(self, now: float, condition: bool) -> None:
        if not condition:
            self.state, self._since = False, None
        elif not self.state:
            if self._since is None:
                self._since = now
            if now - self._since >= self.delay_s - 1e-9:
                self.state = True


class LandDetector:
    """PX4's three-stage multicopter land detector; starts landed (a vehicle boots on its pad)."""

    def __init__(self, trig_time_s: float = TRIG_TIME_S) -> None:
        stage = trig_time_s / 3.0
        self._contact = _Stage(stage, True)
        self._maybe = _Stage(stage, True)
        self._landed = _Stage(stage, True)

    @property
    def ground_contact(self) -> bool:
        return self._contact.state

    @property
    def maybe_landed(self) -> bool:
        return self._maybe.state

    @property
    def landed(self) -> bool:
        return self._landed.state

    def update(self, now: float, u: LandInputs) -> None:
        vx, vy, vz = u.velocity
        widen = WIDEN if self.maybe_landed else 1.0
        still = abs(vz) <= Z_VEL_MAX_M_S * widen and math.hypot(vx, vy) <= XY_VEL_MAX_M_S
        descending = u.descent_asked or self.maybe_landed or self.landed
        self._contact.update(now, not u.armed or (u.thrust <= LOW_THRUST and descending and still))
        not_rotating = math.hypot(u.rates[0], u.rates[1]) <= ROT_MAX_RAD_S * widen
        self._maybe.update(now, not u.armed or (self.ground_contact and u.thrust <= MINIMAL_THRUST
                                                and not_rotating and u.felt >= FREEFALL_M_S2))
        self._landed.update(now, not u.armed or self.maybe_landed)
