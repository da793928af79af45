"""What a flight does when vehicles are lost in the mission phase, per the mission's policy.

`on_link_loss = "wait:S"`: everyone holds while the lost links may come back, then the formation
re-assembles on q_d(now) and the mission goes on. `on_loss = "reshape" | "spare"`: the lost
vehicles are retired (kept as obstacles where they were last seen), their slots dropped, and
the others fly on at once; a spare takes a lost slot when its way is clear (planner.reshape,
docs/design.md §10). `Flight` mixes this in: it is the flight sequence's, split out so
each part stays readable; the methods use the flight's ticks, events and fleet.
"""

from __future__ import annotations

import numpy as np

from ground_station.environment import SeparationError
from ground_station.flight.fleet import Target
from ground_station.planner.assembly import plan_reassembly
from ground_station.planner.reshape import Transfer, keep_out_violation, plan_transfer_of_spare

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
    """The recovery half of `flight.Flight` (a mixin: the flight holds its state: `_dropped`,
    slot → where its lost vehicle was last seen; `_transfers`, spares on their way; `_j`, the
    mission tick being flown; `_pending`, transfers planned but not begun)."""

    # ----- slots nobody flies (on_loss) ------------------------------------------------------------
    def _virtual(self) -> list[int]:
        """Slots the layer is given their desired position for: dropped, or being taken by a spare."""
        return sorted(set(self._dropped) | {tr.to for tr in self._transfers if tr.j0 <= self._j <= tr.j1})

    def _layer_positions(self, j: int) -> np.ndarray:
        """ξ (3N,) for the formation layer at mission tick j (planner.reshape: a virtual slot is
        given its desired position, so it adds no error and moves no other robot)."""
        self._j = j
        for tr in [tr for tr in self._pending if tr.j0 <= j]:
            self._hand_over(tr)
        xi = self._xi.reshape(-1).copy()
        for k in self._virtual():
            xi[3 * k:3 * k + 3] = self.layer.xi_d[j][3 * k:3 * k + 3]
        return xi

    def _hold_dropped(self, targets: list[Target]) -> list[Target]:
        """A dropped slot's target is where its lost vehicle was last seen (never sent: retired);
        a spare on its way flies the transfer's blend; a transfer that ends hands over the slot."""
        for k, p in self._dropped.items():
            targets[k] = Target(position=tuple(p), velocity=(0.0, 0.0, 0.0), acceleration=None, yaw=targets[k].yaw)
        for tr in list(self._transfers):
            if tr.j0 <= self._j <= tr.j1:
                motion = self.layer.desired_motion(self._j)
                p, v, a = tr.blend(self._j, self._dt, tuple(m[tr.spare] for m in motion),
                                   tuple(m[tr.to] for m in motion))
                targets[tr.to] = Target(position=tuple(p), velocity=tuple(v), yaw=targets[tr.to].yaw,
                                        acceleration=tuple(a) if self.layer.feedforward else None)
            if self._j >= tr.j1:
                self._transfers.remove(tr)
                self._event("spare_in_place", f"vehicle {self.fleet.sysids[tr.to]} flies robot {tr.to + 1}",
                            self.fleet.sysids[tr.to])
        return targets

    def _fly_on_without(self, gone: list[int], j: int) -> None:
        """on_loss = "reshape" | "spare" at mission tick j: retire the lost vehicles and drop their
        slots (the others fly on at once); with "spare" a spare takes each lost slot as soon as its
        way there is clear (planner.reshape). Aborts, and everyone lands, when that cannot be safe."""
        policy, names = self.mission.on_loss, ", ".join(map(str, gone))
        self.fleet.retire(gone)
        ids = self.fleet.sysids
        lost_slots = [ids.index(s) for s in gone]
        for k in lost_slots:
            self._dropped[k] = self._xi[k].copy()
        if len(set(range(len(ids))) - set(self._dropped)) < 3:
            raise Abort(f"vehicle {names} lost: fewer than three vehicles left to fly the formation")
        keep_out = list(self._dropped.values())
        flown = set(range(len(ids))) - set(self._dropped)
        busy = {t.spare for t in self._pending + self._transfers}
        spares = [k for k in self._spare_slots() if k in flown and k not in busy]
        record = {"t_s": round(self.fleet.now(), 3), "mission_time_s": round(float(self.layer.ts[j]), 3),
                  "lost": list(gone), "policy": policy, "robots_left": [k + 1 for k in lost_slots]}
        transfers = []
        for k in lost_slots if policy == "spare" else ():
            if k in self._spare_slots() or not spares:
                continue                                 # a spare lost, or none left: fly on without the slot
            spare = min(spares, key=lambda s: float(np.linalg.norm(self._xi[s] - self._xi[k])))
            tr = plan_transfer_of_spare(self.layer.xi_d, self._dt, j + 1, spare, k, flown, keep_out, self._clearance)
            if tr is None:
                self._event("spare_blocked", f"no clear way for a spare into robot {k + 1} before the mission ends")
                continue
            spares.remove(spare)
            transfers.append(tr)
        self._check_keep_out(j, flown, transfers, keep_out)
        self._pending += transfers
        record["spares"] = [{"robot": tr.to + 1, "vehicle": self.fleet.sysids[tr.spare],
                             "from_mission_time_s": round(float(self.layer.ts[tr.j0]), 3),
                             "until_mission_time_s": round(float(self.layer.ts[tr.j1]), 3)} for tr in transfers]
        self._reshapes.append(record)
        self._event(policy, f"vehicle {names} lost: flying on with {len(flown)} (on_loss = {policy})"
                    + "".join(f"; vehicle {r['vehicle']} takes robot {r['robot']} from mission time "
                              f"{r['from_mission_time_s']:g} s" for r in record["spares"]))

    def _check_keep_out(self, j: int, flown: set[int], transfers: list[Transfer], keep_out: list[np.ndarray]) -> None:
        """Refuse to fly on when a robot's desired path passes where a lost vehicle was seen."""
        xi_d, ts, r = self.layer.xi_d, self.layer.ts, self.mission.min_separation_m
        moving = {tr.spare for tr in transfers}
        why = keep_out_violation(xi_d, ts, j, flown - moving, keep_out, r)
        for tr in transfers:
            why = (why or keep_out_violation(xi_d[:tr.j0 + 1], ts, j, {tr.spare}, keep_out, r)
                   or keep_out_violation(xi_d, ts, tr.j1, {tr.to}, keep_out, r))
        if why:
            raise Abort(f"cannot fly on without the lost vehicle: {why}")

    def _hand_over(self, tr: Transfer) -> None:
        """At the transfer's start the spare's vehicle takes slot tr.to (flying the transfer
        first), the lost one the spare's slot, which is dropped; pads follow their vehicles."""
        self._pending.remove(tr)
        order = self.fleet.order
        order[tr.spare], order[tr.to] = order[tr.to], order[tr.spare]
        self._pads[[tr.spare, tr.to]] = self._pads[[tr.to, tr.spare]]
        self.fleet.assign(order)
        self._dropped[tr.spare] = self._dropped.pop(tr.to)
        self._transfers.append(tr)

    def _spare_slots(self) -> list[int]:
        n = self.mission.vehicles
        return list(range(n - self.mission.spares, n))

    def _landed_without_the_dropped(self) -> bool:
        """Every vehicle still flying the formation landed and disarmed, when the only vehicles
        missing are those the formation went on without."""
        gone = {self.fleet.sysids[k] for k in self._dropped}
        return bool(self._dropped) and self._missing <= gone and self.fleet.landed(
            [s for s in self.fleet.sysids if s not in gone])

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
