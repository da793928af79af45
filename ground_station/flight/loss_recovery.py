"""What a flight knows of its lost vehicles and does about them in the mission phase, per the
mission's policy.

`on_loss = "reshape" | "spare"`: the lost vehicles are retired (kept as obstacles where they were
last seen), their slots dropped, and the others fly on at once; a spare takes a lost slot when its
way is clear (planner.reshape, docs/design.md §10). `on_link_loss = "wait:S"`: everyone holds
while the lost links may come back, then the formation re-assembles on q_d(now); that part ticks
with the flight, so `flight.sequence.Flight` flies it and this keeps its records. A
`LossRecovery` owns the slot state (dropped slots, spares on their way, the reshapes, every
loss); the flight calls it at each mission tick.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ground_station.flight.abort import Abort, EventSink
from ground_station.flight.assignment import AssignedFleet
from ground_station.flight.fleet import Target
from ground_station.formation.layer import FormationLayer
from ground_station.planner.mission import Mission
from ground_station.planner.reshape import Transfer, keep_out_violation, plan_transfer_of_spare

SETTLE_S = 1.0               # hold after take-off, after assembly, before landing and before re-assembly
RETURN_CONFIRM_S = 0.5       # on_link_loss = wait: vehicle time a returned link must stay up before re-assembly
REASSEMBLY_MIN_S = 8.0       # the shortest re-assembly leg (s)
REASSEMBLY_SPEED_M_S = 0.3   # its peak speed relative to the moving formation (m/s)


class LossRecovery:
    """The flight's losses and the slots they leave: `dropped`, slot → where its lost vehicle was
    last seen; spares on their way (and those yet to begin); `reshapes` and `lost`, for
    report.json; `missing`, the vehicles lost and not heard again since. `swap_pads(a, b)` is the
    flight's: the take-off pads follow their vehicles when a spare hands over."""

    def __init__(self, fleet: AssignedFleet, mission: Mission, layer: FormationLayer, clearance_m: float,
                 event: EventSink, swap_pads: Callable[[int, int], None]) -> None:
        self.fleet = fleet
        self.mission = mission
        self.layer = layer
        self._clearance = clearance_m
        self._event = event
        self._swap_pads = swap_pads
        self.lost: list[dict] = []                  # every loss, in order (report.json's vehicles_lost)
        self.missing: set[int] = set()              # vehicles lost and not heard again since
        self.dropped: dict[int, np.ndarray] = {}    # slot nobody flies -> where its lost vehicle was seen
        self.reshapes: list[dict] = []              # report.json's reshapes
        self._transfers: list[Transfer] = []        # spares on their way into a lost vehicle's slot
        self._pending: list[Transfer] = []          # ... and those yet to begin
        self._j = 0                                 # the mission tick being flown

    # ----- the record of losses --------------------------------------------------------------------
    def newly_lost(self, lost_now: list[int]) -> list[int]:
        """Of the vehicles the fleet reports lost, those not already missing."""
        return [s for s in lost_now if s not in self.missing]

    def note_lost(self, gone: list[int], phase: str, t: float, mission_time_s: float | None,
                  wall: float) -> None:
        self.missing.update(gone)
        for s in gone:
            self.lost.append({"sysid": s, "phase": phase, "t_s": round(t, 3),
                              "mission_time_s": None if mission_time_s is None else round(mission_time_s, 3),
                              "wall": wall})

    def lost_at(self, gone: list[int]) -> float:
        """The flight time the latest of `gone` was lost at."""
        return max(d["t_s"] for d in self.lost if d["sysid"] in gone)

    def heard_again(self, gone: list[int], t: float) -> None:
        self.missing -= set(gone)
        for d in self.lost:
            if d["sysid"] in gone and "restored_t_s" not in d:
                d["restored_t_s"] = round(t, 3)

    def resumed(self, gone: list[int], mission_time_s: float) -> None:
        for d in self.lost:
            if d["sysid"] in gone and "resumed_mission_time_s" not in d:
                d["resumed_mission_time_s"] = round(mission_time_s, 3)

    # ----- slots nobody flies (on_loss) ------------------------------------------------------------
    def virtual(self) -> list[int]:
        """Slots the layer is given their desired position for: dropped, or being taken by a spare."""
        return sorted(set(self.dropped) | {tr.to for tr in self._transfers if tr.j0 <= self._j <= tr.j1})

    def layer_positions(self, j: int, xi: np.ndarray) -> np.ndarray:
        """ξ (3N,) for the formation layer at mission tick j from the observed (N, 3) `xi`
        (planner.reshape: a virtual slot is given its desired position, so it adds no error and
        moves no other robot)."""
        self._j = j
        for tr in [tr for tr in self._pending if tr.j0 <= j]:
            self._hand_over(tr)
        out = xi.reshape(-1).copy()
        for k in self.virtual():
            out[3 * k:3 * k + 3] = self.layer.xi_d[j][3 * k:3 * k + 3]
        return out

    def hold_dropped(self, targets: list[Target]) -> list[Target]:
        """A dropped slot's target is where its lost vehicle was last seen (never sent: retired);
        a spare on its way flies the transfer's blend; a transfer that ends hands over the slot."""
        for k, p in self.dropped.items():
            targets[k] = Target(position=tuple(p), velocity=(0.0, 0.0, 0.0), acceleration=None, yaw=targets[k].yaw)
        for tr in list(self._transfers):
            if tr.j0 <= self._j <= tr.j1:
                motion = self.layer.desired_motion(self._j)
                p, v, a = tr.blend(self._j, self.layer.dt, tuple(m[tr.spare] for m in motion),
                                   tuple(m[tr.to] for m in motion))
                targets[tr.to] = Target(position=tuple(p), velocity=tuple(v), yaw=targets[tr.to].yaw,
                                        acceleration=tuple(a) if self.layer.feedforward else None)
            if self._j >= tr.j1:
                self._transfers.remove(tr)
                self._event("spare_in_place", f"vehicle {self.fleet.sysids[tr.to]} flies robot {tr.to + 1}",
                            self.fleet.sysids[tr.to])
        return targets

    def fly_on_without(self, gone: list[int], j: int, xi: np.ndarray) -> None:
        """on_loss = "reshape" | "spare" at mission tick j, the vehicles last seen at `xi` (N, 3):
        retire the lost vehicles and drop their slots (the others fly on at once); with "spare" a
        spare takes each lost slot as soon as its way there is clear (planner.reshape). Aborts,
        and everyone lands, when that cannot be safe."""
        policy, names = self.mission.on_loss, ", ".join(map(str, gone))
        self.fleet.retire(gone)
        ids = self.fleet.sysids
        lost_slots = [ids.index(s) for s in gone]
        for k in lost_slots:
            self.dropped[k] = xi[k].copy()
        if len(set(range(len(ids))) - set(self.dropped)) < 3:
            raise Abort(f"vehicle {names} lost: fewer than three vehicles left to fly the formation")
        keep_out = list(self.dropped.values())
        flown = set(range(len(ids))) - set(self.dropped)
        busy = {t.spare for t in self._pending + self._transfers}
        spares = [k for k in self._spare_slots() if k in flown and k not in busy]
        record = {"t_s": round(self.fleet.now(), 3), "mission_time_s": round(float(self.layer.ts[j]), 3),
                  "lost": list(gone), "policy": policy, "robots_left": [k + 1 for k in lost_slots]}
        transfers = []
        for k in lost_slots if policy == "spare" else ():
            if k in self._spare_slots() or not spares:
                continue                                 # a spare lost, or none left: fly on without the slot
            spare = min(spares, key=lambda s: float(np.linalg.norm(xi[s] - xi[k])))
            tr = plan_transfer_of_spare(self.layer.xi_d, self.layer.dt, j + 1, spare, k, flown, keep_out,
                                        self._clearance)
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
        self.reshapes.append(record)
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
        self._swap_pads(tr.spare, tr.to)
        self.fleet.assign(order)
        self.dropped[tr.spare] = self.dropped.pop(tr.to)
        self._transfers.append(tr)

    def _spare_slots(self) -> list[int]:
        n = self.mission.vehicles
        return list(range(n - self.mission.spares, n))

    def landed_without_the_dropped(self) -> bool:
        """Every vehicle still flying the formation landed and disarmed, when the only vehicles
        missing are those the formation went on without."""
        gone = {self.fleet.sysids[k] for k in self.dropped}
        return bool(self.dropped) and self.missing <= gone and self.fleet.landed(
            [s for s in self.fleet.sysids if s not in gone])
