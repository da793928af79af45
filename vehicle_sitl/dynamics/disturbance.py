"""A disturbance observer for the vehicle's position controller (docs/design.md §6).

The controller's saturated loops (k1 = 0.5 m/s² on position) cannot hold a steady drag of
0.17 kg/s in 3 m/s of wind (1.2 m/s²), and its integral term is slow and bounded. The observer
measures the disturbance directly: what the measured acceleration has that the thrust along
the body's z axis does not explain,

    d = a − (T/m)·b_z + g·ẑ,      T = Cf·Σ Wi²   (rotor speeds the vehicle knows),

low-pass filtered with time constant τ, and the controller subtracts it from the acceleration
it asks for. Since d does not depend on the command (only on drag, wind and thrust error), this
is a feed-forward: it adds no loop. The attitude loop (≈ 1 s) still limits how fast a gust is
rejected; a shorter τ follows gusts better and passes more accelerometer noise (what the observer
buys in harsh gusts: benchmarks/conditions.py, with and without it).
"""

from __future__ import annotations

from dataclasses import dataclass

from vehicle_sitl.dynamics.model import ArDroneParams, State
from vehicle_sitl.dynamics.physics import observer_update

LIMIT_M_S2 = 3.0       # a quadrotor tilted 15° makes 2.6 m/s²; more than this is a fault, not wind


@dataclass
class DisturbanceObserver:
    """The filtered disturbance acceleration (ENU, m/s²), updated every physics step."""

    params: ArDroneParams
    tau_s: float = 0.2
    value: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        self._cf_m = (self.params.cf, self.params.m)

    def reset(self) -> None:
        self.value = (0.0, 0.0, 0.0)

    def constants(self, dt: float) -> tuple[tuple[float, float], float, float]:
        """(thrust constant and mass, filter gain, bound) the compiled update takes for steps of dt."""
        return self._cf_m, dt / (self.tau_s + dt), LIMIT_M_S2

    def update(self, accel: tuple[float, float, float], s: State, dt: float) -> None:
        """One physics step: `accel` the measured (world, m/s²) acceleration, `s` the state with
        the attitude and rotor speeds behind it."""
        self.value = observer_update(self.value, accel, s, *self.constants(dt))
