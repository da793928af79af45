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
from ground_station.flight.abort import LAND_TIMEOUT_S, Abort, VehicleLost, land_everyone
from ground_station.flight.assignment import AssignedFleet, assign
from ground_station.flight.compensation import AdaptiveCompensation, lead
from ground_station.flight.fleet import Fleet, FleetError, Target
from ground_station.flight.loss_recovery import (
    REASSEMBLY_MIN_S,
    REASSEMBLY_SPEED_M_S,
    RETURN_CONFIRM_S,
    SETTLE_S,
    LossRecovery,
)
from ground_station.flight.mission_meter import MissionMeter
from ground_station.flight.observer import FlightEvent, FlightObserver, MissionTick
from ground_station.flight.recorder import FlightOutcome, FlightRecorder
from ground_station.formation.controller import FormationCommand
from ground_station.formation.layer import FormationLayer
from ground_station.planner.assembly import (
    Leg,
    MergeLeg,
    active_leg,
    default_clearance,
    plan_assembly,
    plan_reassembly,
    plan_return,
)
from ground_station.planner.mission import Mission

TAKEOFF_TIMEOUT_S = 40.0     # vehicle time to reach the take-off altitude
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


class Flight:
    """Runs one formation flight on a fleet; `request_stop()` (e.g. from a signal handler)
    aborts it safely at the next tick (flight.abort). What it does about lost vehicles in the
    mission, and the slots they leave, is its `recovery`'s (flight.loss_recovery)."""

    def __init__(self, fleet: Fleet, mission: Mission, layer: FormationLayer,
                 config: FlightConfig = FlightConfig(), observers: Sequence[FlightObserver] = ()) -> None:
        self.fleet = AssignedFleet(fleet)          # in formation order once assigned (_assign)
        self.mission = mission
        self.layer = layer
        self.config = config if config.clearance_m is not None else \
            dataclasses.replace(config, clearance_m=default_clearance(mission.min_separation_m))
        self.recorder = FlightRecorder(width=len(mission.variables))
        self._observers: list[FlightObserver] = [self.recorder, *observers]
        self.phase = "connect"
        self.recovery = LossRecovery(self.fleet, mission, layer, self.config.clearance_m, self._event, self._swap_pads)
        self._stop_reason: str | None = None
        self._offboard = False                  # every vehicle must fly our setpoints while True
        self._headings: list[float] = []
        self._pads = np.zeros((0, 2))
        self._obs_tick: int | None = None       # the tick of the last observation (one per tick)
        self._xi = np.zeros((0, 3))
        self._mission_start: float | None = None
        self._outcome: dict[str, object] = {"assignment": {}, "performance": {}}   # report.json's, as they come

    def add_observer(self, observer: FlightObserver) -> None:
        self._observers.append(observer)                 # before run(): e.g. a recording in the run folder

    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason

    # ----- the whole flight -------------------------------------------------------------------------
    def run(self) -> FlightOutcome:
        """Fly; SeparationError or AirspaceError (before anything arms) if the mission's commanded
        positions ever bring two vehicles closer than its min_separation_m, or leave its floor
        and fence."""
        closest = check_commanded(self.mission)[0]
        ended = "completed"
        try:
            k = self._assemble(self._preflight(closest))
            k = self._fly_mission(k)
            if self.config.land:
                self._return_and_land(k)
        except Abort as e:
            ended = str(e)
            self._event("abort", f"aborting: {ended}; bringing every vehicle to a safe state")
            self._safe_state()
        rec = self.recovery
        landed = (not rec.missing and self.fleet.landed(self.fleet.sysids)) or rec.landed_without_the_dropped()
        if ended == "completed" and self.config.land and not landed:
            ended = "mission flown but not every vehicle landed and disarmed"
        self._outcome["performance"].update(self.fleet.performance())
        return self.recorder.outcome(
            ended, landed, self.fleet.now(), lost=rec.lost, pads=self._pads.tolist(),
            mission_start_s=self._mission_start, requested_duration_s=self.layer.duration_s,
            reshapes=rec.reshapes, **self._outcome)

    def _preflight(self, closest_commanded_m: float) -> int:
        """Connect, health, assignment, arm and take off; the tick the take-off ended at."""
        self._enter("connect")
        reached: list[tuple[int, str]] = []
        self._fleet(lambda: reached.extend(self.fleet.connect()))
        for sysid, what in reached:
            self._event("connected", what, sysid)
        self._enter("health")
        self._fleet(self.fleet.wait_healthy)
        self._check_uncertainty_margin(closest_commanded_m)
        self._assign()
        self._enter("arm")
        self._headings = self.fleet.headings()
        self._fleet(self.fleet.arm)
        self._enter("takeoff")
        self._fleet(lambda: self.fleet.take_off(self.mission.takeoff_altitude_m))
        return self._wait_ticks(self.fleet.taken_off, TAKEOFF_TIMEOUT_S, "every vehicle at the take-off altitude")

    def _assign(self) -> None:
        """Before arming: robot k gets the vehicle that makes the least squared horizontal travel
        from where the vehicles stand to ξ_d(0) (assignment.assign); from here on the fleet is in
        formation order."""
        order = assign(self.fleet.observe()[:, :2], self.layer.xi_d[0].reshape(-1, 3)[:, :2])
        ids = self.fleet.sysids
        self.fleet.assign(order)
        self._outcome["assignment"] = {str(k + 1): s for k, s in enumerate(self.fleet.sysids)}
        self._event("assigned", "robots flown by vehicles: "
                    + ", ".join(f"{k + 1} <- {ids[i]}" for k, i in enumerate(order)))

    def _check_uncertainty_margin(self, closest_commanded_m: float) -> None:
        """Refuse to take off when the vehicles do not know where they are well enough for this
        formation (environment.uncertainty_refusal; closest_commanded_m: the mission's closest
        commanded approach)."""
        acc = self.fleet.position_accuracy()
        refusal = None if acc is None else uncertainty_refusal(closest_commanded_m, acc, self.mission.min_separation_m)
        if refusal:
            raise Abort(refusal)

    def _assemble(self, k_takeoff: int) -> int:
        """Offboard from the hover points: hold, assemble ξ_d(0), settle; the mission's first tick."""
        hover = self.fleet.hold_positions()
        self._enter("assemble")
        self._fleet(lambda: self.fleet.start_offboard(self._targets_of(
            [(tuple(p), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for p in hover.tolist()])))
        self._offboard = True
        k = max(k_takeoff, self._tick_of(self.fleet.now()))
        try:
            plan = plan_assembly(hover, self.layer.xi_d[0], k * self.layer.dt, self.mission.assembly_s,
                                 self.config.clearance_m, SETTLE_S)
        except SeparationError as e:
            raise Abort(f"no collision-free assembly from the take-off points: {e}") from None
        self._pads = plan.pads
        k_mission = math.ceil(plan.mission_start / self.layer.dt - 1e-9)
        self._follow(plan.legs, k, k_mission)
        return k_mission

    def _fly_mission(self, k0: int) -> int:
        """The formation layer at every tick from tick k0; returns the first tick after it."""
        self._reach(k0)
        self._enter("mission")
        layer = self.layer
        self._mission_start = k0 * self.layer.dt
        n = layer.n_ticks
        meter = MissionMeter(self.fleet)
        adaptive = (AdaptiveCompensation(len(self.fleet.sysids), self.layer.dt)
                    if self.config.compensation == "adaptive" else None)
        j = 0
        while j < n:
            try:
                j = self._tick(k0 + j, last=k0 + n - 1) - k0
            except VehicleLost as e:
                if self.mission.on_link_loss.action == "wait":
                    j = self._ride_out(e.sysids, k0) - k0
                elif self.mission.on_loss != "land":
                    self.recovery.fly_on_without(e.sysids, j, self._xi)
                    adaptive = None        # what it learned per vehicle belongs to the old assignment
                else:
                    raise
                continue
            w0 = time.perf_counter()
            xi = self.recovery.layer_positions(j, self._xi)
            try:
                q, cmd = layer.step(j, xi)
            except ValueError as e:
                raise Abort(f"measured formation unusable at t = {layer.ts[j]:.2f} s: {e}") from None
            targets = self.recovery.hold_dropped(self._mission_targets(cmd))
            if adaptive is not None:
                adaptive.update(cmd.xi_d.reshape(-1, 3), cmd.xi_dot_r.reshape(-1, 3), cmd.xi_ddot_ff.reshape(-1, 3),
                                self._xi, self.fleet.velocities())
                targets = adaptive.correct(targets)
            meter.formation_wall_s += time.perf_counter() - w0
            self._send(targets)
            meter.setpoints_sent()
            self._notify_mission_tick(j, q, xi, cmd)
            j += 1
        self._outcome["performance"] = meter.summary()
        if adaptive is not None:
            self._outcome["performance"]["compensation"] = adaptive.state()
        return k0 + n

    def _return_and_land(self, k: int) -> None:
        self._reach(k)
        self._enter("return")
        k = self._tick(k)
        try:
            legs = plan_return(self._xi, self._pads, self.mission.takeoff_altitude_m, k * self.layer.dt,
                               self.config.clearance_m, fixed=self.recovery.dropped)
        except SeparationError as e:
            raise Abort(f"no safe way back above the take-off points: {e}") from None
        self._follow(legs, k, math.ceil((legs[-1].t1 + SETTLE_S) / self.layer.dt - 1e-9))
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
        return math.ceil(t / self.layer.dt - 1e-9)

    def _reach(self, k: int) -> None:
        """Wait until tick k's time, checking for faults while waiting."""
        while not self.fleet.wait_until(k * self.layer.dt):
            self._check()
        self._check()

    def _tick(self, k: int, last: int | None = None) -> int:
        """Wait for tick k and return the tick to fly: k, or when late the tick of now (at most
        `last`). Faults are checked while waiting; positions are observed once per tick."""
        self._reach(k)
        now = math.floor(self.fleet.now() / self.layer.dt + 1e-9)
        k = max(k, now if last is None else min(last, now))
        if self._obs_tick != k:
            self._observe(k)
        return k

    def _observe(self, k: int) -> None:
        """Positions at tick k, and the environment layer's separation check while airborne."""
        t = k * self.layer.dt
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
        deadline = k * self.layer.dt + timeout_s
        while True:
            k = self._tick(k)
            if done():
                return k
            if k * self.layer.dt > deadline:
                raise Abort(f"timed out waiting for {what}")
            k += 1

    def _follow(self, legs: list[Leg] | list[Leg | MergeLeg], k_from: int, k_to: int) -> None:
        """Fly planned legs at ticks k_from … k_to − 1 (past the last leg: hold its end)."""
        k = k_from
        while k < k_to:
            k = self._tick(k, last=k_to - 1)
            t = k * self.layer.dt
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
        truth, virtual = self.fleet.truth(), self.recovery.virtual()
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
        gone = self.recovery.newly_lost(self.fleet.lost())
        if gone:
            t = self.fleet.now()
            in_mission = self._mission_start is not None and self.phase == "mission"
            self.recovery.note_lost(gone, self.phase, t, t - self._mission_start if in_mission else None, time.time())
            for s in gone:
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
        """Every vehicle still with us: hold, then land and disarm (flight.abort.land_everyone)."""
        connected = self.phase != "connect"     # every vehicle answered: from here on we may have armed some
        self._offboard = False
        self._enter("safe-state")
        if connected:                           # never connected: nothing was armed, nothing to wait for
            land_everyone(self.fleet, self.recovery.missing, self._event)

    # ----- on_link_loss = "wait:S" ------------------------------------------------------------------
    def _ride_out(self, gone: list[int], k0: int) -> int:
        """on_link_loss = "wait:S": the lost vehicles hold on their own failsafe and the others are
        told to hold; once every lost link is back (heard for RETURN_CONFIRM_S, within S s of the
        loss) the formation re-assembles on ξ_d of the tick it resumes at, so the mission keeps
        its clock (q_d(now)). Returns that tick (k0 + n: the mission's time ran out meanwhile)."""
        policy, dt = self.mission.on_link_loss, self.layer.dt
        names = ", ".join(map(str, gone))
        for s in (s for s in gone if self.fleet.why_lost(s).startswith("restarted")):
            raise Abort(f"vehicle {s} restarted during the mission: it cannot rejoin ({self.fleet.why_lost(s)})")
        self._offboard = False
        self._enter("hold")
        self._event("holding", f"vehicle {names} lost: holding every vehicle up to {policy.wait_s:g} s "
                    f"for its link (on_link_loss = {policy})")
        refused = self.fleet.hold(self.fleet.sysids)
        if refused:
            raise Abort(f"hold while waiting for vehicle {names}: vehicle {refused[0][0]}: {refused[0][1]}")
        t_lost = self.recovery.lost_at(gone)
        k = self._tick_of(self.fleet.now())
        heard_since: float | None = None
        while heard_since is None or k * dt - heard_since < RETURN_CONFIRM_S:
            k = self._tick(k)
            back = not set(gone) & set(self.fleet.lost())
            heard_since = (heard_since if heard_since is not None else k * dt) if back else None
            if k * dt - t_lost > policy.wait_s:
                raise Abort(f"vehicle {names} not heard again within {policy.wait_s:g} s (on_link_loss = {policy})")
            k += 1
        if self.fleet.landed(gone):
            raise Abort(f"vehicle {names} heard again but landed and disarmed: the mission cannot resume")
        t = self.fleet.now()
        self.recovery.heard_again(gone, t)
        self._event("link_restored", f"vehicle {names} heard again after {t - t_lost:.1f} s: "
                    "re-assembling on q_d(now)", gone[0])
        k_resume = self._reassemble(k0)
        self.recovery.resumed(gone, (k_resume - k0) * dt)
        return k_resume

    def _reassemble(self, k0: int) -> int:
        """Offboard again from where everyone holds, hold SETTLE_S, then merge onto the moving ξ_d
        (planner.assembly.MergeLeg, checked at every tick); returns the mission tick it ends at
        (k0 + n if the mission's time is up: return from here)."""
        hover, dt = self.fleet.hold_positions(), self.layer.dt
        self._enter("reassemble")
        self._fleet(lambda: self.fleet.start_offboard(self._targets_of(
            [(tuple(p), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for p in hover.tolist()])))
        self._offboard = True
        k = self._tick_of(self.fleet.now())
        try:
            legs = plan_reassembly(hover, k * dt, lambda t: self.layer.desired_motion(round(t / dt) - k0),
                                   self.config.clearance_m, dt, SETTLE_S, REASSEMBLY_MIN_S, REASSEMBLY_SPEED_M_S)
        except SeparationError as e:
            raise Abort(f"no collision-free re-assembly from where the vehicles held: {e}") from None
        k_resume = self._tick_of(legs[-1].t1)
        if k_resume - k0 >= self.layer.n_ticks:
            self._event("mission_time_up", "the mission's time ran out while waiting: returning from here")
            return k0 + self.layer.n_ticks
        self._follow(legs, k, k_resume)
        self._enter("mission")
        return k_resume

    def _swap_pads(self, a: int, b: int) -> None:
        """The take-off pads of slots a and b change places (a spare handing over: pads follow vehicles)."""
        self._pads[[a, b]] = self._pads[[b, a]]

    # ----- events ---------------------------------------------------------------------------------
    def _enter(self, phase: str) -> None:
        self.phase = phase
        self._event("phase", f"phase {phase}")

    def _event(self, kind: str, message: str, sysid: int | None = None) -> None:
        ev = FlightEvent(t=self.fleet.now(), wall=time.time(), kind=kind, phase=self.phase,
                         message=message, sysid=sysid)
        for o in self._observers:
            o.on_event(ev)
