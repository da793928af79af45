"""In-process simulation: the vehicles' physics stepped in this process, behind the fleet interface.

`SimFleet` is the fleet the flight sequence (ground_station.flight.sequence) flies when no network is
wanted: n SimVehicles (model + firmware + their own ~30 Hz controller, vehicle_sitl.vehicle)
stepped at 200 Hz whenever the sequence waits for a time, so simulation time runs as fast as
the machine allows. Where PX4 would run AUTO.TAKEOFF, AUTO.LOITER and AUTO.LAND the fleet flies
minimum-jerk legs itself (planner.assembly), at the same control ticks.

Between the ground station and the vehicles sits a simulated radio (ground_station.fleets.sim.radio):
telemetry and setpoints are both delayed by `latency_s` ± `jitter_s`; what the ground station
sees (`observe`) is the newest state that has arrived, plus white position noise σ =
`noise_m`, with `prediction` (default) pushed forward to the present, ξ + v·τ (docs/design.md
§5). The truth is kept apart (`truth`), and the run's accuracy is judged on it. Each vehicle keeps its initial
heading: orientation is not part of the formation. `simulate` flies one mission end to end.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from bridge.link_impairment import ImpairedLine, Impairment
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.radio import Telemetry
from ground_station.flight.fleet import FleetError, Target
from ground_station.flight.observer import FlightObserver
from ground_station.flight.recorder import FlightOutcome
from ground_station.flight.sequence import Flight, FlightConfig
from ground_station.flight.series import FormationSeries
from ground_station.formation.kinematics import inverse
from ground_station.formation.layer import FormationLayer
from ground_station.planner.assembly import Leg, active_leg, default_clearance, descent_leg, takeoff_legs, takeoff_pads
from ground_station.planner.mission import Mission
from vehicle_sitl.control.controller import DEFAULT_GAINS, Setpoint
from vehicle_sitl.control.sensors import sensor_preset
from vehicle_sitl.dynamics.model import ArDroneParams, State, vehicle_wind, with_drag
from vehicle_sitl.vehicle import Rates, SimVehicle, warm_up

_NO_ACC = (None, None, None)
ESTIMATE_CONVERGED_M = 10.0    # σ below it: the estimator has its first fixes (it starts knowing nothing)
ESTIMATE_WAIT_S = 5.0


def default_pads(mission: Mission, clearance: float) -> np.ndarray:
    """Take-off pads (3, 2): below ξ_d(0), spread to `clearance`; for a mission without assembly
    (the formation layer converges from the hover positions, e.g. `positioning`), below a home
    formation of the same shape at the origin with zero angles."""
    q0, _, _ = mission.desired(0.0)
    if mission.assembly_s > 0.0:
        return takeoff_pads(inverse(q0), clearance)
    home = np.concatenate(([0.0, 0.0, mission.takeoff_altitude_m, 0.0, 0.0, 0.0], q0[6:9]))
    return takeoff_pads(inverse(home), clearance)


class SimFleet:
    """SimVehicles on take-off pads, stepped on the control-tick grid (the Fleet interface).

    Per vehicle a mode stands in for PX4's: "standby" (on its pad), "takeoff" (the fleet's climb
    legs), "offboard" (the flight's setpoints), "hold" (where it was), "land" (a descent leg,
    motors off on touchdown). Flight time advances in whole ticks: at each tick the auto modes
    set their setpoints, then the physics steps `physics_hz / tick_hz` times."""

    def __init__(self, pads: np.ndarray, config: SimConfig, tick_hz: float, land_speed_m_s: float) -> None:
        every = config.physics_hz / tick_hz
        if abs(every - round(every)) > 1e-9:
            raise ValueError(f"physics_hz ({config.physics_hz}) must be a multiple of the formation rate ({tick_hz})")
        self._every = int(round(every))
        self._tick_dt = self._every * (1.0 / config.physics_hz)
        self._land_speed = land_speed_m_s
        params = with_drag(ArDroneParams(), config.drag_kg_s)
        rates = Rates(physics_hz=config.physics_hz, control_hz=config.vehicle_control_hz)
        wdir = math.radians(config.wind_direction_deg)
        mean = (config.wind_mean_m_s * math.cos(wdir), config.wind_mean_m_s * math.sin(wdir), 0.0)
        self._pads = np.asarray(pads, dtype=float).reshape(-1, 2)
        sensors = sensor_preset(config.sensors)
        gains = DEFAULT_GAINS if config.vehicle_observer else replace(DEFAULT_GAINS, disturbance_tau_s=0.0)
        self.vehicles = [
            SimVehicle(state=State(x=float(p[0]), y=float(p[1])), params=params, rates=rates, gains=gains,
                       wind=vehicle_wind(config.seed, i + 1, config.shared_gusts, mean, config.wind_gust_m_s,
                                         config.wind_tau_s, config.turbulence, rates.physics_dt),
                       sensors=sensors, sensor_seed=config.seed + i, model_error=config.model_error(i))
            for i, p in enumerate(self._pads)]
        n = len(self.vehicles)
        self.sysids = list(range(1, n + 1))
        self._yaw = [v.state.psi for v in self.vehicles]          # headings are held
        pdt = 1.0 / config.physics_hz
        self._telemetry = Telemetry(config.latency_s, config.jitter_s, pdt, config.noise_m, config.prediction,
                                    config.seed)
        self._uplink: ImpairedLine[tuple[int, Setpoint]] = ImpairedLine(
            Impairment(delay_s=config.latency_s, jitter_s=config.jitter_s), pdt, seed=f"uplink/{config.seed}")
        self._tick = 0
        self._step = 0                       # physics steps done
        self._applied = [-1] * len(self.vehicles)   # send step of the setpoint each vehicle flies
        self._mode = ["standby"] * n
        self._commanded: list[tuple[float, float, float] | None] = [None] * n
        self._takeoff: list[Leg] = []
        self._descents: list[tuple[list[int], Leg]] = []
        self._losses = {int(s): (float(t), math.inf) for s, t in config.link_losses}
        self._losses.update({int(s): (float(t), float(t) + float(d)) for s, t, d in config.link_outages})
        self._lost: set[int] = set()         # not heard now
        self._sent = {s: 0 for s in self.sysids}
        self._retired: set[int] = set()      # out of the flight (on_loss): never in offboard again

    @property
    def pads(self) -> np.ndarray:
        """(n, 2) where each vehicle started, fleet ENU."""
        return self._pads.copy()

    # ----- clock ----------------------------------------------------------------------------------
    def now(self) -> float:
        return self._tick * self._tick_dt

    def wait_until(self, t: float) -> bool:
        target = round(t / self._tick_dt)
        while self._tick < target:
            self._advance()
        return True

    def wait(self, seconds: float) -> None:
        for _ in range(round(seconds / self._tick_dt)):
            self._advance()

    def _advance(self) -> None:
        """One control tick: the auto modes' setpoints at its time, then the physics steps."""
        self._auto(self.now())
        if self._uplink.immediate and self._telemetry.line.immediate:
            for v in self.vehicles:             # nothing passes between them inside a tick
                v.advance(self._every)
            self._step += self._every
        else:
            self._steps_through_radio()
        self._tick += 1

    def _steps_through_radio(self) -> None:
        """A tick's physics steps one at a time, delivering what the delayed links hold."""
        for _ in range(self._every):
            if not self._uplink.immediate:
                for _, sent, (i, sp) in self._uplink.arrived(self._step):
                    if self._mode[i] == "offboard" and sent >= self._applied[i]:
                        self.vehicles[i].setpoint = sp          # newest by send time
                        self._applied[i] = sent
            for v in self.vehicles:
                v.step()
            self._step += 1
            if not self._telemetry.line.immediate:
                self._telemetry.push(tuple(v.estimate for v in self.vehicles), self._step)

    def _auto(self, t: float) -> None:
        for s, (t_loss, t_back) in self._losses.items():
            if t_loss <= t < t_back and s not in self._lost:
                self.hold([s])                  # its failsafe, before it stops hearing us
                self._lost.add(s)
            elif t >= t_back:
                self._lost.discard(s)
        if any(m == "takeoff" for m in self._mode):
            idle = t < self._takeoff[0].t1
            sps = active_leg(self._takeoff, t).setpoints(t)
            for i, v in enumerate(self.vehicles):
                if self._mode[i] == "takeoff":
                    p, vel, acc = sps[i]
                    v.setpoint = None if idle else Setpoint(position=p, velocity=vel, acceleration=acc, yaw=self._yaw[i])
        for idx, leg in self._descents:
            sps = leg.setpoints(t)
            for local, i in enumerate(idx):
                v = self.vehicles[i]
                if self._mode[i] != "land" or not v.armed:
                    continue
                if v.touched_down and t >= leg.t0:
                    v.arm(False)                                    # touched down: motors off
                elif t < leg.t1:
                    p, vel, acc = sps[local]
                    v.setpoint = Setpoint(position=p, velocity=vel, acceleration=acc, yaw=self._yaw[i])
                else:                   # past the leg and not yet landed: descend as PX4's AUTO.LAND
                    x, y, _ = sps[local][0]
                    v.setpoint = Setpoint(position=(x, y, None), velocity=(0.0, 0.0, -self._land_speed),
                                          yaw=self._yaw[i])

    # ----- before take-off --------------------------------------------------------------------------
    def connect(self) -> list[tuple[int, str]]:
        """Nothing to reach: the vehicles are in this process."""
        return []

    def wait_healthy(self) -> None:
        """The pre-arm checks of a simulated vehicle: its position estimate has converged (its
        first fixes arrived) and its attitude estimate is levelled and headed; ideal sensors pass
        at once."""
        for _ in range(round(ESTIMATE_WAIT_S / self._tick_dt)):
            acc = self.position_accuracy()
            if (acc is None or acc.max() < ESTIMATE_CONVERGED_M) and all(v.attitude_ready for v in self.vehicles):
                return
            self._advance()
        raise FleetError(f"position estimates never converged within {ESTIMATE_WAIT_S:g} s "
                         f"(σ = {', '.join(f'{a:.3g}' for a in self.position_accuracy())} m)")

    def arm(self) -> None:
        for v in self.vehicles:
            v.arm(True)

    def headings(self) -> list[float]:
        return [v.state.psi for v in self.vehicles]

    def take_off(self, altitude_m: float) -> None:
        self._takeoff = takeoff_legs(self._pads, altitude_m, self.now())
        self._mode = ["takeoff" if m == "standby" else m for m in self._mode]

    def taken_off(self) -> bool:
        return bool(self._takeoff) and self.now() >= self._takeoff[-1].t1

    def hold_positions(self) -> np.ndarray:
        out = []
        for i, v in enumerate(self.vehicles):
            if self._mode[i] == "takeoff" and self._takeoff:
                out.append(self._takeoff[-1].end[i])
            elif self._commanded[i] is not None:
                out.append(self._commanded[i])
            else:
                out.append((v.estimate.x, v.estimate.y, v.estimate.z))
        return np.array(out, dtype=float)

    def start_offboard(self, first: Sequence[Target]) -> None:
        for i in range(len(self.vehicles)):
            if self.sysids[i] not in self._lost and self.sysids[i] not in self._retired:
                self._mode[i] = "offboard"
        self.send(first)

    def retire(self, sysids: Sequence[int]) -> None:
        self._retired.update(sysids)

    # ----- control ---------------------------------------------------------------------------------
    def observe(self) -> np.ndarray:
        return np.asarray(self._telemetry.read([v.estimate for v in self.vehicles], self._step)).reshape(-1, 3)

    def velocities(self) -> np.ndarray:
        return np.asarray(self._telemetry.velocities).reshape(-1, 3)

    def truth(self) -> np.ndarray:
        return np.array([[v.state.x, v.state.y, v.state.z] for v in self.vehicles])

    def position_accuracy(self) -> np.ndarray | None:
        """(n,) σ of each vehicle's position estimate, m: the RMS length of its 3-D error,
        √(σx² + σy² + σz²) (from ESTIMATOR_STATUS: hypot(pos_horiz_accuracy, pos_vert_accuracy));
        None with ideal sensors."""
        sigmas = [v.estimate_sigma for v in self.vehicles]
        if any(s is None for s in sigmas):
            return None
        return np.array([math.sqrt(2.0 * h * h + z * z) for h, z in sigmas])

    def state_received_at(self) -> None:
        return None

    def uplink_delay_s(self) -> float:
        """What telemetry's own delay says of the way back (the radio is symmetric)."""
        return self._telemetry.delay_s()

    def send(self, targets: Sequence[Target]) -> None:
        for i, (v, tg) in enumerate(zip(self.vehicles, targets)):
            if self._mode[i] != "offboard":
                continue
            sp = Setpoint(position=tg.position, velocity=tg.velocity,
                          acceleration=tg.acceleration or _NO_ACC, yaw=tg.yaw)
            if self._uplink.immediate:
                v.setpoint = sp
            else:
                self._uplink.send((i, sp), self._step)
            self._commanded[i] = tg.position
            self._sent[self.sysids[i]] += 1

    def setpoints_sent(self) -> dict[int, int]:
        return dict(self._sent)

    # ----- faults ----------------------------------------------------------------------------------
    def airborne(self) -> bool:
        return not all(v.touched_down for v in self.vehicles)

    def lost(self) -> list[int]:
        now = self.now()
        return sorted(s for s, (t_loss, t_back) in self._losses.items() if t_loss <= now < t_back)

    def why_lost(self, sysid: int) -> str:
        return f"not heard since t = {self._losses[sysid][0]:g} s" if sysid in self._losses else "not lost"

    def out_of_offboard(self) -> list[tuple[int, str]]:
        return []                       # nothing takes a simulated vehicle out of offboard

    # ----- ending -----------------------------------------------------------------------------------
    def hold(self, sysids: Sequence[int]) -> list[tuple[int, str]]:
        for s in sysids:
            i = self.sysids.index(s)
            v = self.vehicles[i]
            if not v.armed or s in self._lost:          # a vehicle not heard hears nothing either
                continue
            here = (v.estimate.x, v.estimate.y, v.estimate.z)   # where it believes it is, as PX4's hold
            self._mode[i] = "hold"
            self._commanded[i] = here
            v.setpoint = None if v.touched_down else Setpoint(position=here, yaw=self._yaw[i])
        return []

    def land(self, sysids: Sequence[int]) -> list[tuple[int, str]]:
        idx = [self.sysids.index(s) for s in sysids
               if s not in self._lost and self.vehicles[self.sysids.index(s)].armed]
        if idx:
            start = self.hold_positions()[idx]
            self._descents.append((idx, descent_leg(start, self.now(), self._land_speed)))
            for i in idx:
                self._mode[i] = "land"
        return []

    def landed(self, sysids: Sequence[int]) -> bool:
        return all(not self.vehicles[self.sysids.index(s)].armed for s in sysids if s not in self._lost)

    def performance(self) -> dict[str, object]:
        return {}

    def close(self) -> None:
        """Nothing to release."""


@dataclass
class SimResult:
    """What a simulation produced: the flight's outcome, and how long it took."""

    mission: Mission
    config: SimConfig
    outcome: FlightOutcome
    sim_time_s: float
    wall_time_s: float

    @property
    def ended(self) -> str:
        return self.outcome.ended

    @property
    def completed(self) -> bool:
        return self.outcome.completed

    @property
    def series(self) -> FormationSeries:
        return self.outcome.series

    @property
    def events(self) -> list[dict]:
        return self.outcome.events

    @property
    def speed(self) -> float:
        """Simulated seconds per wall-clock second."""
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0 else math.inf


def build_simulation(mission: Mission, config: SimConfig | None = None,
                     observers: Sequence[FlightObserver] = ()) -> tuple[Flight, SimFleet]:
    """The flight of `mission` on a SimFleet, ready to run (`request_stop` it from a signal)."""
    cfg = config or SimConfig()
    rate = float(cfg.control_rate_hz or mission.control_rate_hz)
    duration = min(mission.duration_s, cfg.duration_s or mission.duration_s)
    clearance = cfg.clearance_m or default_clearance(mission.min_separation_m)
    pads = default_pads(mission, clearance) if cfg.pads is None else np.asarray(cfg.pads, dtype=float)
    fleet = SimFleet(pads, cfg, rate, mission.landing.descend_speed_m_s)
    layer = FormationLayer(mission, rate_hz=rate, duration_s=duration, feedforward=cfg.feedforward,
                           gains=cfg.gains, jacobian=cfg.jacobian)
    flight_cfg = FlightConfig(land=cfg.land, clearance_m=clearance, lead=cfg.prediction, compensation=cfg.compensation)
    return Flight(fleet, mission, layer, flight_cfg, observers), fleet


def run_simulation(flight: Flight, fleet: SimFleet, config: SimConfig) -> SimResult:
    """Fly a built simulation; its performance gets the simulated and wall time it took."""
    warm_up()                       # the compiled physics and tick load before the wall clock starts
    flight.layer.warm_up()
    wall0 = time.perf_counter()
    outcome = flight.run()
    wall = time.perf_counter() - wall0
    sim_s = fleet.now()
    outcome.performance.update({"sim_time_s": round(sim_s, 3), "wall_time_s": round(wall, 3),
                                "sim_s_per_wall_s": round(sim_s / wall, 2) if wall > 0 else None})
    return SimResult(mission=flight.mission, config=config, outcome=outcome, sim_time_s=sim_s, wall_time_s=wall)


def simulate(mission: Mission, config: SimConfig | None = None,
             observers: Sequence[FlightObserver] = ()) -> SimResult:
    """Fly `mission` on a SimFleet; raises SeparationError before flight if the commanded
    positions of the mission ever bring two vehicles closer than min_separation_m."""
    cfg = config or SimConfig()
    flight, fleet = build_simulation(mission, cfg, observers)
    return run_simulation(flight, fleet, cfg)
