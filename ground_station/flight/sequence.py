"""The flight sequence: one formation flight from connecting to landed, for either fleet.

Phases (each one an event, which observers turn into zenoh messages, the run folder's `phase`
file and the status line):

    connect → health → arm → takeoff → assemble → mission → return → land → landed

and, on any failure or a stop request, `safe-state`: every vehicle still heard holds, then
lands; under `on_link_loss = "wait:S"` a vehicle lost in the mission makes everyone `hold` (≤ S s
for its link), then `reassemble` on q_d(now) and go on with the `mission`. Control ticks run on
one grid of flight time, t_k = k·dt (dt = 1 / the layer's rate); at every airborne tick:

    wait for the fleet clock → faults (stop request, lost vehicle, out of offboard)
    → observe positions → separation (the environment layer) → the phase's setpoints:
        assemble   FlightPlan legs from the hover points to ξ_d(0) (planner.assembly)
        mission    FormationLayer.step (eq. 5) → one Target per vehicle
        return     the assembly plan reversed, back above the pads
A late tick flies the tick of "now" and drops the missed ones: replaying them would send stale
setpoints and then sweep through them faster than real time. What take-off and landing are is
the fleet's business (PX4's AUTO modes, or the simulator's legs). docs/design.md §10.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ground_station.environment import (
    SEPARATION_CONFIDENCE,
    SeparationError,
    check_commanded,
    closest_pair,
    uncertainty_refusal,
)
from ground_station.flight.assignment import AssignedFleet, assign
from ground_station.flight.compensation import AdaptiveCompensation, lead
from ground_station.flight.fleet import Fleet, FleetError, Target
from ground_station.flight.loss_recovery import SETTLE_S, Abort, LossRecovery, VehicleLost
from ground_station.flight.mission_meter import MissionMeter
from ground_station.flight.observer import FlightEvent, FlightObserver, MissionTick
from ground_station.flight.recorder import FlightOutcome, FlightRecorder
from ground_station.formation.controller import FormationCommand
from ground_station.formation.layer import FormationLayer
from ground_station.planner.assembly import Leg, MergeLeg, active_leg, default_clearance, plan_assembly, plan_return
from ground_station.planner.mission import Mission
from ground_station.planner.reshape import Transfer

TAKEOFF_TIMEOUT_S = 40.0     # vehicle time to reach the take-off altitude
LAND_TIMEOUT_S = 60.0        # vehicle time to land and disarm
SAFE_HOLD_S = 2.0            # safe state: vehicle time holding before landing
SAFE_POLL_S = 0.1            # safe state: vehicle time between checks that all have landed
LINK_RETURN_WAIT_S = 20.0    # safe state: vehicle time a lost vehicle is waited for, to land it too
COMPENSATIONS = ("none", "adaptive")


@dataclass(frozen=True)
class FlightConfig:
    """land: fly the return and landing phases (False: stop after the mission, vehicles in the
    air — for simulations only). clearance_m: the legs' corner-cutting limit (default
    planner.assembly.default_clearance). lead: send setpoints for when they will arrive
    (compensation.lead by the fleet's uplink delay). compensation: "none" or "adaptive"
    (compensation.AdaptiveCompensation on the mission's setpoints)."""

    land: bool = True
    clearance_m: float | None = None
    lead: bool = True
    compensation: str = "none"

    def __post_init__(self) -> None:
        if self.compensation not in COMPENSATIONS:
            raise ValueError(f"compensation must be one of {', '.join(COMPENSATIONS)}, got {self.compensation!r}")


class Flight(LossRecovery):
    """Runs one formation flight on a fleet; `request_stop()` (e.g. from a signal handler)
    aborts it safely at the next tick."""

    def __init__(self, fleet: Fleet, mission: Mission, layer: FormationLayer,
                 config: FlightConfig = FlightConfig(), observers: Sequence[FlightObserver] = ()) -> None:
        self.fleet = AssignedFleet(fleet)          # in formation order once assigned (_assign)
        self.mission = mission
        self.layer = layer
        self.config = config
        self.recorder = FlightRecorder(width=len(mission.variables))
        self._observers: list[FlightObserver] = [self.recorder, *observers]
        self.phase = "connect"
        self._dt = layer.dt
        self._clearance = config.clearance_m if config.clearance_m is not None else \
            default_clearance(mission.min_separation_m)
        self._stop_reason: str | None = None
        self._connected = False                 # every vehicle answered: from here on we may have armed some
        self._offboard = False                  # every vehicle must fly our setpoints while True
        self._headings: list[float] = []
        self._k_takeoff = 0                     # the tick the take-off ended at
        self._pads = np.zeros((0, 2))
        self._lost: list[dict] = []             # every loss, in order (report.json's vehicles_lost)
        self._missing: set[int] = set()         # vehicles lost and not heard again since
        self._obs_tick: int | None = None       # the tick of the last observation (one per tick)
        self._xi = np.zeros((0, 3))
        self._dropped: dict[int, np.ndarray] = {}   # slot nobody flies -> where its lost vehicle was seen
        self._reshapes: list[dict] = []              # report.json's reshapes
        self._transfers: list[Transfer] = []         # spares on their way into a lost vehicle's slot
        self._pending: list[Transfer] = []           # ... and those yet to begin
        self._j = 0                                  # the mission tick being flown
        self._mission_start: float | None = None
        self._first_assignment: dict[str, int] = {}
        self._closest_commanded = math.inf          # the mission's closest commanded approach (m)
        self._performance: dict[str, object] = {}

    def add_observer(self, observer: FlightObserver) -> None:
        self._observers.append(observer)                 # before run(): e.g. a recording in the run folder

    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason

    # ----- the whole flight -------------------------------------------------------------------------
    def run(self) -> FlightOutcome:
        """Fly; SeparationError or AirspaceError (before anything arms) if the mission's commanded
        positions ever bring two vehicles closer than its min_separation_m, or leave its floor
        and fence."""
        self._closest_commanded = check_commanded(self.mission)[0]
        ended = "completed"
        try:
            self._preflight()
            k = self._assemble()
            k = self._fly_mission(k)
            if self.config.land:
                self._return_and_land(k)
        except Abort as e:
            ended = str(e)
            self._event("abort", f"aborting: {ended}; bringing every vehicle to a safe state")
            self._safe_state()
        landed = (not self._missing and self.fleet.landed(self.fleet.sysids)) or self._landed_without_the_dropped()
        if ended == "completed" and self.config.land and not landed:
            ended = "mission flown but not every vehicle landed and disarmed"
        self._performance.update(self.fleet.performance())
        return self.recorder.outcome(
            ended, landed, self.fleet.now(), lost=self._lost, pads=self._pads.tolist(),
            mission_start_s=self._mission_start, requested_duration_s=self.layer.duration_s,
            performance=self._performance, assignment=self._first_assignment, reshapes=self._reshapes)

    def _preflight(self) -> None:
        self._enter("connect")
        reached: list[tuple[int, str]] = []
        self._fleet(lambda: reached.extend(self.fleet.connect()))
        self._connected = True
        for sysid, what in reached:
            self._event("connected", what, sysid)
        self._enter("health")
        self._fleet(self.fleet.wait_healthy)
        self._check_uncertainty_margin()
        self._assign()
        self._enter("arm")
        self._headings = self.fleet.headings()
        self._fleet(self.fleet.arm)
        self._enter("takeoff")
        self._fleet(lambda: self.fleet.take_off(self.mission.takeoff_altitude_m))
        self._k_takeoff = self._wait_ticks(self.fleet.taken_off, TAKEOFF_TIMEOUT_S,
                                           "every vehicle at the take-off altitude")

    def _assign(self) -> None:
        """Before arming: robot k gets the vehicle that makes the least squared horizontal travel
        from where the vehicles stand to ξ_d(0) (assignment.assign); from here on the fleet is in
        formation order."""
        order = assign(self.fleet.observe()[:, :2], self.layer.xi_d[0].reshape(-1, 3)[:, :2])
        ids = self.fleet.sysids
        self.fleet.assign(order)
        self._first_assignment = {str(k + 1): s for k, s in enumerate(self.fleet.sysids)}
        self._event("assigned", "robots flown by vehicles: "
                    + ", ".join(f"{k + 1} <- {ids[i]}" for k, i in enumerate(order)))

    def _check_uncertainty_margin(self) -> None:
        """Refuse to take off when the vehicles do not know where they are well enough for this
        formation (environment.uncertainty_refusal)."""
        acc = self.fleet.position_accuracy()
        refusal = None if acc is None else uncertainty_refusal(self._closest_commanded, acc, self.mission.min_separation_m)
        if refusal:
            raise Abort(refusal)

    def _assemble(self) -> int:
        """Offboard from the hover points: hold, assemble ξ_d(0), settle; the mission's first tick."""
        hover = self.fleet.hold_positions()
        self._enter("assemble")
        self._fleet(lambda: self.fleet.start_offboard(self._targets_of(
            [(tuple(p), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for p in hover.tolist()])))
        self._offboard = True
        k = max(self._k_takeoff, self._tick_of(self.fleet.now()))
        try:
            plan = plan_assembly(hover, self.layer.xi_d[0], k * self._dt, self.mission.assembly_s,
                                 self._clearance, SETTLE_S)
        except SeparationError as e:
            raise Abort(f"no collision-free assembly from the take-off points: {e}") from None
        self._pads = plan.pads
        k_mission = math.ceil(plan.mission_start / self._dt - 1e-9)
        self._follow(plan.legs, k, k_mission)
        return k_mission

    def _fly_mission(self, k0: int) -> int:
        """The formation layer at every tick from tick k0; returns the first tick after it."""
        self._reach(k0)
        self._enter("mission")
        layer = self.layer
        self._mission_start = k0 * self._dt
        n = layer.n_ticks
        meter = MissionMeter(self.fleet)
        adaptive = (AdaptiveCompensation(len(self.fleet.sysids), self._dt)
                    if self.config.compensation == "adaptive" else None)
        j = 0
        while j < n:
            try:
                j = self._tick(k0 + j, last=k0 + n - 1) - k0
            except VehicleLost as e:
                if self.mission.on_link_loss.action == "wait":
                    j = self._ride_out(e.sysids, k0) - k0
                elif self.mission.on_loss != "land":
                    self._fly_on_without(e.sysids, j)
                    adaptive = None        # what it learned per vehicle belongs to the old assignment
                else:
                    raise
                continue
            w0 = time.perf_counter()
            xi = self._layer_positions(j)
            try:
                q, cmd = layer.step(j, xi)
            except ValueError as e:
                raise Abort(f"measured formation unusable at t = {layer.ts[j]:.2f} s: {e}") from None
            targets = self._hold_dropped(self._mission_targets(cmd))
            if adaptive is not None:
                adaptive.update(cmd.xi_d.reshape(-1, 3), cmd.xi_dot_r.reshape(-1, 3), cmd.xi_ddot_ff.reshape(-1, 3),
                                self._xi, self.fleet.velocities())
                targets = adaptive.correct(targets)
            meter.formation_wall_s += time.perf_counter() - w0
            self._send(targets)
            meter.setpoints_sent()
            self._notify_mission_tick(j, q, xi, cmd)
            j += 1
        self._performance = meter.summary()
        if adaptive is not None:
            self._performance["compensation"] = adaptive.state()
        return k0 + n

    def _return_and_land(self, k: int) -> None:
        self._reach(k)
        self._enter("return")
        k = self._tick(k)
        try:
            legs = plan_return(self._xi, self._pads, self.mission.takeoff_altitude_m, k * self._dt,
                               self._clearance, fixed=self._dropped)
        except SeparationError as e:
            raise Abort(f"no safe way back above the take-off points: {e}") from None
        self._follow(legs, k, math.ceil((legs[-1].t1 + SETTLE_S) / self._dt - 1e-9))
        self._offboard = False
        self._enter("land")
        refused = self.fleet.land(self.fleet.sysids)
        if refused:
            raise Abort(f"landing: {refused[0][1]}")
        self._wait_ticks(lambda: self.fleet.landed(self.fleet.sysids), LAND_TIMEOUT_S,
                         "every vehicle to land and disarm")
        self._enter("landed")

    # ----- control ticks --------------------------------------------------------------------------
    def _tick_of(self, t: float) -> int:
        """The tick at or just after flight time t."""
        return math.ceil(t / self._dt - 1e-9)

    def _reach(self, k: int) -> None:
        """Wait until tick k's time, checking for faults while waiting."""
        while not self.fleet.wait_until(k * self._dt):
            self._check()
        self._check()

    def _tick(self, k: int, last: int | None = None) -> int:
        """Wait for tick k and return the tick to fly: k, or when late the tick of now (at most
        `last`). Faults are checked while waiting; positions are observed once per tick."""
        self._reach(k)
        now = math.floor(self.fleet.now() / self._dt + 1e-9)
        k = max(k, now if last is None else min(last, now))
        if self._obs_tick != k:
            self._observe(k)
        return k

    def _observe(self, k: int) -> None:
        """Positions at tick k, and the environment layer's separation check while airborne."""
        t = k * self._dt
        self._obs_tick = k
        self._xi = self.fleet.observe()
        if self.fleet.airborne():
            try:
                d, pair, margin = closest_pair(self._xi, self.fleet.position_accuracy())
            except ValueError as e:
                raise Abort(f"unusable vehicle positions at t = {t:.2f} s: {e}") from None
            self.recorder.separation(t, self.phase, d, pair)
            if d - margin < self.mission.min_separation_m:
                mission = self.phase == "mission" and self._mission_start is not None
                err = SeparationError(pair, d, self.mission.min_separation_m,
                                      t - self._mission_start if mission else t)
                within = f" with a {SEPARATION_CONFIDENCE:g}σ margin of {margin:.3f} m" if margin else ""
                ids = self.fleet.sysids
                message = (f"separation: {err}{within} (vehicles {ids[pair[0] - 1]} and {ids[pair[1] - 1]}) "
                           f"[{'mission time' if mission else f'flight time ({self.phase})'}]")
                self._event("separation", message)
                raise Abort(message)
        for o in self._observers:
            o.on_tick(self.phase, t)

    def _wait_ticks(self, done: Callable[[], bool], timeout_s: float, what: str) -> int:
        """Tick until done(), at most timeout_s of vehicle time; returns the tick it held at."""
        k = self._tick_of(self.fleet.now())
        deadline = k * self._dt + timeout_s
        while True:
            k = self._tick(k)
            if done():
                return k
            if k * self._dt > deadline:
                raise Abort(f"timed out waiting for {what}")
            k += 1

    def _follow(self, legs: list[Leg] | list[Leg | MergeLeg], k_from: int, k_to: int) -> None:
        """Fly planned legs at ticks k_from … k_to − 1 (past the last leg: hold its end)."""
        k = k_from
        while k < k_to:
            k = self._tick(k, last=k_to - 1)
            t = k * self._dt
            self._send(self._targets_of(active_leg(legs, t).setpoints(t)))
            k += 1

    # ----- setpoints ------------------------------------------------------------------------------
    def _targets_of(self, per_vehicle: list[tuple]) -> list[Target]:
        return [Target(position=p, velocity=v, acceleration=a, yaw=y)
                for (p, v, a), y in zip(per_vehicle, self._headings)]

    def _mission_targets(self, cmd: FormationCommand) -> list[Target]:
        xd, vr = cmd.xi_d.tolist(), cmd.xi_dot_r.tolist()
        ff = cmd.xi_ddot_ff.tolist() if self.layer.feedforward else None
        out = []
        for i, yaw in enumerate(self._headings):
            s = slice(3 * i, 3 * i + 3)
            out.append(Target(position=tuple(xd[s]), velocity=tuple(vr[s]),
                              acceleration=tuple(ff[s]) if ff else None, yaw=yaw))
        return out

    def _send(self, targets: list[Target]) -> None:
        if self.config.lead:
            targets = lead(targets, self.fleet.uplink_delay_s())
        self._fleet(lambda: self.fleet.send(targets))
        t = self.fleet.now()
        for o in self._observers:
            o.on_setpoints(t, self.fleet.sysids, targets)

    def _notify_mission_tick(self, j: int, q: np.ndarray, xi: np.ndarray, cmd: FormationCommand) -> None:
        truth, virtual = self.fleet.truth(), self._virtual()
        if truth is not None and virtual:                  # live views: the truth as the layer measured it
            truth = truth.copy()
            truth[virtual] = self.layer.xi_d[j].reshape(-1, 3)[virtual]
        tick = MissionTick.judged(self.layer, j, q, xi, cmd, truth)
        # The run folder judges the robots that fly alone; live views show where the vehicles are seen.
        recorded, live = (tick, tick) if not virtual else \
            (tick.without(virtual, self.layer), dataclasses.replace(tick, xi=self._xi.reshape(-1).copy()))
        for o in self._observers:
            o.on_mission_tick(recorded if o is self.recorder else live)

    # ----- faults ---------------------------------------------------------------------------------
    def _check(self) -> None:
        """Abort on a stop request, a lost vehicle or one that left offboard."""
        if self._stop_reason is not None:
            raise Abort(self._stop_reason)
        gone = [s for s in self.fleet.lost() if s not in self._missing]
        if gone:
            self._missing.update(gone)
            t = self.fleet.now()
            for s in gone:
                self._lost.append({"sysid": s, "phase": self.phase, "t_s": round(t, 3),
                                   "mission_time_s": None if self._mission_start is None or self.phase != "mission"
                                   else round(t - self._mission_start, 3), "wall": time.time()})
                self._event("vehicle_lost", f"vehicle {s} lost ({self.fleet.why_lost(s)})", s)
            why = self.fleet.why_lost(gone[0])
            raise VehicleLost(f"vehicle {', '.join(map(str, gone))} lost during {self.phase}"
                              + (f" ({why})" if why.startswith("restarted") else ""), gone)
        if self._offboard:
            left = self.fleet.out_of_offboard()
            if left:
                sysid, label = left[0]
                self._event("left_offboard", f"vehicle {sysid} left offboard ({label})", sysid)
                raise Abort(f"vehicle {sysid} left offboard during {self.phase} (now {label}): "
                            "its setpoints stopped or were refused")

    def _fleet(self, call: Callable[[], object]) -> None:
        """A fleet operation; its failure aborts (naming a lost vehicle where that is the cause)."""
        try:
            call()
        except FleetError as e:
            self._check()
            raise Abort(str(e)) from None

    def _safe_state(self) -> None:
        """Every vehicle still with us: hold, then land and disarm (bounded in vehicle time).
        The fleet commands every vehicle it can still reach, the lost ones too: a vehicle whose
        state stopped arriving (a zenoh router gone) may still hear its MAVLink link."""
        self._offboard = False
        self._enter("safe-state")
        if not self._connected:
            return                              # never connected: nothing was armed, nothing to wait for
        lost = set(self._missing)
        alive = [s for s in self.fleet.sysids if s not in lost]
        for sysid, why in self.fleet.hold(self.fleet.sysids):
            self._event("command_failed", f"hold: {why}", sysid)
        self.fleet.wait(SAFE_HOLD_S)
        for sysid, why in self.fleet.land(self.fleet.sysids):
            self._event("command_failed", f"land: {why}", sysid)
        self._wait_landed(alive, LAND_TIMEOUT_S)
        self._land_returning(lost, alive)

    def _wait_landed(self, sysids: list[int], until_s: float, waited: float = 0.0) -> None:
        """Poll (bounded: until `until_s` of vehicle time counted from `waited`) for them to land."""
        while waited < until_s and not self.fleet.landed(sysids):
            self.fleet.wait(SAFE_POLL_S)
            waited += SAFE_POLL_S

    def _land_returning(self, lost: set[int], alive: list[int]) -> None:
        """A lost vehicle holds on its own failsafe; if its link comes back (bounded wait) it is
        landed too, so an outage never leaves a vehicle hovering with nobody to bring it down."""
        waiting, waited = set(lost), 0.0
        while waiting and waited < LINK_RETURN_WAIT_S + LAND_TIMEOUT_S:
            heard = [s for s in sorted(waiting) if s not in self.fleet.lost()]
            if heard:
                for s in heard:
                    self._event("link_restored", f"vehicle {s} heard again: landing it", s)
                for sysid, why in self.fleet.land(heard):
                    self._event("command_failed", f"land: {why}", sysid)
                waiting -= set(heard)
                self._missing -= set(heard)
                alive.extend(heard)
            elif waited >= LINK_RETURN_WAIT_S:
                break
            self.fleet.wait(SAFE_POLL_S)
            waited += SAFE_POLL_S
        self._wait_landed(alive, LINK_RETURN_WAIT_S + LAND_TIMEOUT_S, waited)

    # ----- events ---------------------------------------------------------------------------------
    def _enter(self, phase: str) -> None:
        self.phase = phase
        self._event("phase", f"phase {phase}")

    def _event(self, kind: str, message: str, sysid: int | None = None) -> None:
        ev = FlightEvent(t=self.fleet.now(), wall=time.time(), kind=kind, phase=self.phase,
                         message=message, sysid=sysid)
        for o in self._observers:
            o.on_event(ev)
