"""What an in-process simulation simulates: `SimConfig`, the conditions `mlcs sim` flies in and
report.json's `conditions` block (docs/design.md §9). The fleet that flies them is
ground_station.fleets.sim.fleet's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ground_station.formation.controller import Gains
from vehicle_sitl.control.sensors import PRESETS, sensor_preset
from vehicle_sitl.dynamics.model import ModelError, model_error_percent
from vehicle_sitl.dynamics.turbulence import LEVELS, DrydenParameters
from vehicle_sitl.vehicle import Rates

SENSOR_PRESETS = tuple(PRESETS)   # what SimConfig.sensors takes


@dataclass(frozen=True)
class SimConfig:
    """Simulator conditions; the defaults are the paper's ideal ones (no drag, wind, delay, noise).

    latency_s        one-way radio latency, s (≥ 0): telemetry to the ground station and setpoints
                     to the vehicles are both delayed by it (ground_station.fleets.sim.radio)
    jitter_s         each message's delay varies uniformly within ±jitter_s (order is kept)
    prediction       predict delayed positions to the present, ξ + v·τ, and lead setpoints by the
                     delay they will take to arrive (docs/design.md §5)
    noise_m          white position noise on telemetry, σ in m
    wind_mean_m_s    mean wind speed, blowing toward `wind_direction_deg` (ENU, from +x, CCW)
    wind_gust_m_s    σ of the seeded Gauss–Markov gusts (time constant wind_tau_s)
    turbulence       Dryden turbulence level (none, light, moderate, severe; vehicle_sitl.dynamics.turbulence),
                     scaled from the mean wind
    shared_gusts     one gust and turbulence history for all vehicles, or (default) each its own,
                     as `mlcs sitl` seeds them: the same seed gives the same wind in both
                     Wind acts through drag only: with drag_kg_s = 0 it has no effect.
    drag_kg_s        linear drag of each vehicle (≈ 0.17 for the ArDrone)
    seed             seeds telemetry noise and gusts (reproducible runs)
    feedforward      send ξ̈_ff (acceleration feed-forward); False: the paper's plain law
    jacobian         "measured": ξ̇_r = J⁻¹(q)·q̇_r (eq. 5, controller.control); "desired": the
                     feed-forward part mapped at q_d, smooth through θ_F = ±90° with noise
                     (FormationLayer)
    vehicle_control_hz, physics_hz   the vehicles' position-controller and physics rates
    control_rate_hz  formation-layer rate (default: the mission's, 50 Hz); physics_hz must be a
                     multiple of it
    duration_s       fly only the first duration_s of the mission (default: all of it)
    gains            override the mission's formation gains
    land             fly the return and landing phases after the mission
    pads             (3, 2) ground positions; default below ξ_d(0) (or, for a mission without
                     assembly, below a home formation at the origin, so the layer has work to do)
    clearance_m      spacing of pads and corner-cutting limit of the legs (default max(1, 2·min_sep))
    compensation     "none" or "adaptive": the ground station's adaptive dynamic compensation
                     (ground_station.flight.compensation) on the mission's setpoints
    vehicle_observer the vehicles' disturbance observer (vehicle_sitl.dynamics.disturbance); False flies
                     the controller as the paper's group wrote it
    link_losses      ((sysid, t_s), ...): from flight time t_s on, the ground station hears nothing
                     from that vehicle, which holds where it is (PX4's offboard-loss failsafe)
    link_outages     ((sysid, t_s, duration_s), ...): as link_losses, but heard again (holding)
                     after duration_s
    sensors          sensor preset of every vehicle (vehicle_sitl.control.sensors: ideal, mocap, rtk, gps):
                     each flies on its estimate and telemetry is that estimate; vehicle i is seeded
                     with seed + i, as `mlcs sitl --seed` seeds instance i
    model_error_pct  each vehicle's mass, thrust and drag errors are drawn uniform in ±this
                     (vehicle_sitl.dynamics.model.ModelError, seeded as its sensors); None: 5 with a
                     sensor preset other than ideal, 0 with ideal
    """

    latency_s: float = 0.0
    jitter_s: float = 0.0
    prediction: bool = True
    noise_m: float = 0.0
    wind_mean_m_s: float = 0.0
    wind_gust_m_s: float = 0.0
    wind_direction_deg: float = 0.0
    wind_tau_s: float = 2.0
    turbulence: str = "none"
    shared_gusts: bool = False
    drag_kg_s: float = 0.0
    seed: int = 0
    feedforward: bool = True
    jacobian: str = "measured"
    vehicle_control_hz: float = 30.0
    physics_hz: float = 200.0
    control_rate_hz: float | None = None
    duration_s: float | None = None
    gains: Gains | None = None
    land: bool = True
    pads: tuple[tuple[float, float], ...] | None = None
    clearance_m: float | None = None
    link_losses: tuple[tuple[int, float], ...] = ()
    link_outages: tuple[tuple[int, float, float], ...] = ()
    compensation: str = "none"
    vehicle_observer: bool = True
    sensors: str = "ideal"
    model_error_pct: float | None = None

    def __post_init__(self) -> None:
        sensor_preset(self.sensors)
        ModelError.drawn(self.model_error_pct or 0.0, 0)          # refuses a bad percentage
        for name in ("latency_s", "jitter_s", "noise_m", "wind_mean_m_s", "wind_gust_m_s", "drag_kg_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        for name in ("vehicle_control_hz", "physics_hz", "wind_tau_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if self.turbulence not in LEVELS:
            raise ValueError(f"turbulence must be one of {', '.join(LEVELS)}, got {self.turbulence!r}")

    def conditions(self, vehicles: int = 3) -> dict[str, object]:
        """The `conditions` block of report.json (for a fleet of `vehicles`)."""
        return {
            "latency_ms": 1000.0 * self.latency_s,
            "jitter_ms": 1000.0 * self.jitter_s,
            "latency_both_ways": True,
            "prediction": self.prediction,
            "noise_mm": 1000.0 * self.noise_m,
            "wind": {"mean_m_s": self.wind_mean_m_s, "gust_m_s": self.wind_gust_m_s,
                     "direction_deg": self.wind_direction_deg, "tau_s": self.wind_tau_s,
                     "shared_gusts": self.shared_gusts, "turbulence": self.turbulence,
                     **({"dryden": DrydenParameters.low_altitude(LEVELS[self.turbulence] * self.wind_mean_m_s,
                                                                 2.0).as_dict()}
                        if self.turbulence != "none" else {})},
            "drag_kg_s": self.drag_kg_s, "seed": self.seed,
            "feedforward": self.feedforward, "jacobian": self.jacobian,
            "vehicle_control_hz": self.vehicle_control_hz, "physics_hz": self.physics_hz,
            # what it really runs at: every round(physics/control)-th physics step
            "vehicle_control_hz_actual": round(Rates(self.physics_hz, self.vehicle_control_hz).control_hz_actual, 3),
            "gains_override": self.gains is not None, "compensation": self.compensation,
            "vehicle_observer": self.vehicle_observer,
            "sensors": sensor_preset(self.sensors).numbers(),
            "model_error": {"pct": self.model_error_percent,
                            "vehicles": {str(i + 1): self.model_error(i).as_dict() for i in range(vehicles)}},
        }

    @property
    def model_error_percent(self) -> float:
        """±% of each vehicle's model errors (model_error_pct, or its default for the preset)."""
        return model_error_percent(self.model_error_pct, sensor_preset(self.sensors).ideal)

    def model_error(self, i: int) -> ModelError:
        """Vehicle i's (0-based) plant errors, seeded as its sensors (seed + i)."""
        return ModelError.drawn(self.model_error_percent, self.seed + i)
