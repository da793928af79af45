"""What a flight does when vehicles are lost in the mission phase, per the mission's policy.

`on_link_loss = "wait:S"`: everyone holds while the lost links may come back, then the formation
re-assembles on q_d(now) and the mission goes on (docs/design.md §10). `Flight` mixes this in:
it is the flight sequence's, split out so each part stays readable; the methods use the flight's
ticks, events and fleet.
"""

from __future__ import annotations

from ground_station.environment import SeparationError
from ground_station.planner.assembly import plan_reassembly

SETTLE_S = 1.0               # hold after take-off, after assembly, before landing and before re-assembly
RETURN_CONFIRM_S = 0.5       # on_link_loss = wait: vehicle time a returned link must stay up before re-assembly
REASSEMBLY_MIN_S = 8.0       # the shortest re-assembly leg (s)
REASSEMBLY_SPEED_M_S = 0.3   # its peak speed relative to the moving formation (m/s)


class Abort(Exception):
    """Ends the flight early; the message is the reason the run folder and the CLI show."""


class VehicleLost(Abort):
    """An Abort because vehicles stopped being heard; the mission's on_link_loss may ride it out."""

    def __init__(self, message: str, sysids: list[int]) -> None:
        super().__init__(message)
        self.sysids = sysids


class LossRecovery:
    """The recovery half of `flight.Flight` (a mixin: it has no state of its own)."""

    def _ride_out(self, gone: list[int], k0: int) -> int:
        """on_link_loss = "wait:S": the lost vehicles hold on their own failsafe and the others are
        told to hold; once every lost link is back (heard for RETURN_CONFIRM_S, within S s of the
        loss) the formation re-assembles on ξ_d of the tick it resumes at, so the mission keeps
        its clock (q_d(now)). Returns that tick (k0 + n: the mission's time ran out meanwhile)."""
        policy = self.mission.on_link_loss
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
        t_lost = max(d["t_s"] for d in self._lost if d["sysid"] in gone)
        k = self._tick_of(self.fleet.now())
        heard_since: float | None = None
        while heard_since is None or k * self._dt - heard_since < RETURN_CONFIRM_S:
            k = self._tick(k)
            back = not set(gone) & set(self.fleet.lost())
            heard_since = (heard_since if heard_since is not None else k * self._dt) if back else None
            if k * self._dt - t_lost > policy.wait_s:
                raise Abort(f"vehicle {names} not heard again within {policy.wait_s:g} s (on_link_loss = {policy})")
            k += 1
        if self.fleet.landed(gone):
            raise Abort(f"vehicle {names} heard again but landed and disarmed: the mission cannot resume")
        self._missing -= set(gone)
        t = self.fleet.now()
        for d in self._lost:
            if d["sysid"] in gone and "restored_t_s" not in d:
                d["restored_t_s"] = round(t, 3)
        self._event("link_restored", f"vehicle {names} heard again after {t - t_lost:.1f} s: "
                    "re-assembling on q_d(now)", gone[0])
        k_resume = self._reassemble(k0)
        for d in self._lost:
            if d["sysid"] in gone and "resumed_mission_time_s" not in d:
                d["resumed_mission_time_s"] = round((k_resume - k0) * self._dt, 3)
        return k_resume

    def _reassemble(self, k0: int) -> int:
        """Offboard again from where everyone holds, hold SETTLE_S, then merge onto the moving ξ_d
        (planner.assembly.MergeLeg, checked at every tick); returns the mission tick it ends at
        (k0 + n if the mission's time is up: return from here)."""
        hover = self.fleet.hold_positions()
        self._enter("reassemble")
        self._fleet(lambda: self.fleet.start_offboard(self._targets_of(
            [(tuple(p), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for p in hover.tolist()])))
        self._offboard = True
        k = self._tick_of(self.fleet.now())
        try:
            legs = plan_reassembly(hover, k * self._dt, lambda t: self.layer.desired_motion(round(t / self._dt) - k0),
                                   self._clearance, self._dt, SETTLE_S, REASSEMBLY_MIN_S, REASSEMBLY_SPEED_M_S)
        except SeparationError as e:
            raise Abort(f"no collision-free re-assembly from where the vehicles held: {e}") from None
        k_resume = self._tick_of(legs[-1].t1)
        if k_resume - k0 >= self.layer.n_ticks:
            self._event("mission_time_up", "the mission's time ran out while waiting: returning from here")
            return k0 + self.layer.n_ticks
        self._follow(legs, k, k_resume)
        self._enter("mission")
        return k_resume
