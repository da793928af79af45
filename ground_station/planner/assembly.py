"""Pre- and post-mission motion: take-off pads, take-off, assembly, return and landing legs.

Every motion here is a *leg*: all vehicles move at once on straight lines from p0_i to p1_i with
the same quintic (minimum-jerk) time profile s(t), so rest-to-rest with continuous velocity and
acceleration setpoints. Because all vehicles share s, the distance between two of them is
|(1 − s)·D0 + s·D1| (D = difference of their positions), and its minimum over the leg is exact
(the environment layer's `move_clearance`) — no sampling. A plan is accepted only if no pair
ever comes closer during a leg than min(clearance, its distance at the leg's start, at its end)
(`leg_violation`): legs may end in a formation tighter than `clearance` (never tighter than the
mission's min_separation_m, which the mission loader checks) but never cut a corner on the way.

Assembly from hover-above-pads to the formation's first positions ξ_d(0):
1. direct — one straight leg, if it keeps the clearance;
2. layered — otherwise: climb (or descend) vertically to one altitude layer per vehicle, fly
   horizontally inside the layers, then move vertically to the targets. Safe by construction when
   the pads are `clearance` apart horizontally and the layers are ordered like the targets'
   altitudes: vertical moves keep horizontal distances, layers are `clearance` apart in height,
   and in the last leg the height differences never change sign.
Landing is the same plan reversed (formation → above pads), then a vertical descent.
Re-assembly after an outage (`MergeLeg`) blends from the holding points onto the *moving*
desired positions, so the mission resumes on q_d(now) with its velocity and no step; having no
straight lines, it is checked pair by pair at every control tick (`merge_violation`).

World ENU, metres, seconds. Vehicles numbered from 1 in messages.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass

import numpy as np

from ground_station.environment import SeparationError, move_violation


def quintic(s: float) -> tuple[float, float, float]:
    """Minimum-jerk profile on s ∈ [0, 1]: (σ, dσ/ds, d²σ/ds²), σ(0)=0, σ(1)=1, rest at both ends."""
    s = min(1.0, max(0.0, s))
    s2, s3 = s * s, s * s * s
    return (10 * s3 - 15 * s3 * s + 6 * s3 * s2,
            30 * s2 - 60 * s3 + 30 * s3 * s,
            60 * s - 180 * s2 + 120 * s3)


QUINTIC_PEAK_SPEED = 1.875
"""Peak of dσ/ds: a leg of length L in time T peaks at 1.875·L/T."""


@dataclass(frozen=True)
class Leg:
    """All vehicles from start (n, 3) to end (n, 3) during [t0, t1], quintic profile."""

    name: str
    t0: float
    t1: float
    start: np.ndarray
    end: np.ndarray

    def setpoints(self, t: float) -> list[tuple[tuple[float, float, float], ...]]:
        """Per vehicle ((x, y, z), (vx, vy, vz), (ax, ay, az)) at time t (held outside the leg)."""
        dur = self.t1 - self.t0
        if dur <= 0.0:
            return [(tuple(e), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) for e in self.end.tolist()]
        sg, ds, dds = quintic((t - self.t0) / dur)
        if t <= self.t0 or t >= self.t1:
            ds = dds = 0.0
        k1, k2 = ds / dur, dds / (dur * dur)
        out = []
        for a, b in zip(self.start.tolist(), self.end.tolist()):
            d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
            out.append(((a[0] + sg * d[0], a[1] + sg * d[1], a[2] + sg * d[2]),
                        (k1 * d[0], k1 * d[1], k1 * d[2]),
                        (k2 * d[0], k2 * d[1], k2 * d[2])))
        return out


Motion = tuple[np.ndarray, np.ndarray, np.ndarray]
"""Positions, velocities and accelerations (each (n, 3)) of every vehicle at one time."""


@dataclass(frozen=True)
class MergeLeg:
    """From `start` (n, 3), at rest, onto the moving `target(t)` during [t0, t1]:
    p = start + σ(t)·(target(t) − start) with the quintic σ, so at t1 it is on the target with
    the target's velocity and acceleration (continuous setpoints, no step when a mission resumes)."""

    name: str
    t0: float
    t1: float
    start: np.ndarray
    target: Callable[[float], Motion]

    def motion(self, t: float) -> Motion:
        dur = self.t1 - self.t0
        p, v, a = self.target(max(t, self.t0))
        if t >= self.t1 or dur <= 0.0:
            return p, v, a
        sg, ds, dds = quintic((t - self.t0) / dur)
        if t <= self.t0:
            ds = dds = 0.0
        d = p - self.start
        return (self.start + sg * d, ds / dur * d + sg * v,
                dds / (dur * dur) * d + 2.0 * ds / dur * v + sg * a)

    def setpoints(self, t: float) -> list[tuple[tuple[float, float, float], ...]]:
        """Per vehicle ((x, y, z), (vx, vy, vz), (ax, ay, az)) at time t."""
        p, v, a = self.motion(t)
        return [(tuple(pi), tuple(vi), tuple(ai)) for pi, vi, ai in zip(p.tolist(), v.tolist(), a.tolist())]


def merge_violation(leg: MergeLeg, clearance: float, dt: float) -> SeparationError | None:
    """As leg_violation for a merge, checked at every tick of dt from t0 to t1: the first pair
    closer than min(clearance, its distance at the start, at the end)."""
    ends = (leg.start, leg.motion(leg.t1)[0])
    n = len(leg.start)
    need = {(i, j): min(clearance, *(float(np.linalg.norm(e[i] - e[j])) for e in ends))
            for i in range(n) for j in range(i + 1, n)}
    for k in range(int(math.ceil((leg.t1 - leg.t0) / dt)) + 1):
        t = min(leg.t1, leg.t0 + k * dt)
        p = leg.motion(t)[0]
        for (i, j), limit in need.items():
            d = float(np.linalg.norm(p[i] - p[j]))
            if d < limit - 1e-9:
                return SeparationError((i + 1, j + 1), d, limit, t)
    return None


def leg_violation(leg: "Leg", clearance: float) -> SeparationError | None:
    """The first pair that comes closer during the leg than min(clearance, its distance at the
    start, at the end) (environment.move_violation), with the time it happens."""
    found = move_violation(leg.start, leg.end, clearance)
    if found is None:
        return None
    pair, dist, need, s = found
    return SeparationError(pair, dist, need, leg.t0 + s * (leg.t1 - leg.t0))


def takeoff_pads(xi: np.ndarray, spacing: float) -> np.ndarray:
    """Ground positions (n, 2) below the positions ξ (flat 3n or (n, 3)), spread out about their
    centroid until every pair is at least `spacing` apart horizontally. If the horizontal
    projection is too degenerate to spread (two robots one above the other), an equilateral
    triangle of side `spacing` about the projected centroid, robot 1 toward +x."""
    pts = np.asarray(xi, dtype=float).reshape(-1, 3)[:, :2]
    c = pts.mean(axis=0)
    rel = pts - c
    dmin = min(float(np.linalg.norm(pts[i] - pts[j]))
               for i in range(len(pts)) for j in range(i + 1, len(pts)))
    if dmin >= spacing:
        return pts.copy()
    if dmin > 1e-3 * spacing:
        return c + rel * (spacing / dmin)
    r = spacing / math.sqrt(3.0)
    ang = [2.0 * math.pi * k / len(pts) for k in range(len(pts))]
    return c + r * np.array([[math.cos(a), math.sin(a)] for a in ang])


TOUCHDOWN_Z_M = -0.2
"""A descent leg ends this far below the ground, so every vehicle really touches down."""


def default_clearance(min_separation_m: float) -> float:
    """The legs' corner-cutting limit (and the layers' spacing) when none is given: twice the
    safety radius, at least 1 m. At the radius itself a layered plan passes two vehicles exactly
    that far apart, and any tracking error is a separation violation."""
    return max(1.0, 2.0 * min_separation_m)


def leg_duration(start: np.ndarray, end: np.ndarray, min_time: float, speed: float) -> float:
    """Time for a leg whose longest move peaks at `speed` (m/s), at least `min_time` (s)."""
    dist = float(np.max(np.linalg.norm(end - start, axis=1))) if len(start) else 0.0
    return max(min_time, QUINTIC_PEAK_SPEED * dist / speed)


def active_leg(legs: list[Leg] | list[Leg | MergeLeg], t: float) -> Leg | MergeLeg:
    """The leg flown at time t: the first not yet finished (the last one holds its end)."""
    for leg in legs:
        if t < leg.t1:
            return leg
    return legs[-1]


def plan_transfer(start: np.ndarray, end: np.ndarray, t0: float, duration: float,
                  clearance: float, name: str = "assemble", fixed: Collection[int] = ()) -> list[Leg]:
    """Legs taking all vehicles from `start` to `end` (n, 3) in `duration` s, every pair at least
    never closer than min(clearance, their distance at the start, at the end) (leg_violation).
    The layered fallback needs `start` `clearance` apart horizontally (pads); it raises
    SeparationError otherwise. Rows in `fixed` stand still at their start throughout (a lost
    vehicle where it was last seen): an obstacle the others keep the clearance from."""
    start = np.asarray(start, dtype=float).reshape(-1, 3)
    end = np.asarray(end, dtype=float).reshape(-1, 3).copy()
    still = sorted(fixed)
    end[still] = start[still]
    direct = Leg(name, t0, t0 + duration, start, end)
    if leg_violation(direct, clearance) is None:
        return [direct]
    # Layered: layer altitude order follows the targets' altitudes (see module doc).
    order = np.argsort(end[:, 2], kind="stable")
    top = max(float(start[:, 2].max()), float(end[:, 2].max())) + clearance
    layer_z = np.empty(len(end))
    layer_z[order] = top + clearance * np.arange(len(end))
    up = np.column_stack((start[:, :2], layer_z))
    across = np.column_stack((end[:, :2], layer_z))
    up[still] = across[still] = start[still]
    t1, t2 = t0 + 0.3 * duration, t0 + 0.7 * duration
    legs = [Leg(f"{name}:layer", t0, t1, start, up), Leg(f"{name}:across", t1, t2, up, across),
            Leg(f"{name}:settle", t2, t0 + duration, across, end)]
    for leg in legs:
        err = leg_violation(leg, clearance)
        if err is not None:
            raise err
    return legs


@dataclass(frozen=True)
class FlightPlan:
    """The offboard time line before the mission (flight time, s): hold the hover points, assemble
    ξ_d(0), settle; the mission starts at `mission_start`. Both fleets fly it (flight.Flight)."""

    pads: np.ndarray            # (n, 2) ground positions below the hover points
    legs: list[Leg]             # in time order
    mission_start: float

    def setpoints(self, t: float) -> list[tuple[tuple[float, float, float], ...]]:
        """Setpoints of the leg active at t."""
        return active_leg(self.legs, t).setpoints(t)

    def phase(self, t: float) -> str:
        return active_leg(self.legs, t).name


def takeoff_legs(pads: np.ndarray, altitude: float, t0: float, idle_s: float = 0.5,
                 climb_speed: float = 0.75) -> list[Leg]:
    """Rotors idle on the pads for `idle_s`, then a minimum-jerk climb to `altitude`: what the
    in-process fleet flies where PX4 would run AUTO.TAKEOFF."""
    pads = np.asarray(pads, dtype=float).reshape(-1, 2)
    ground = np.column_stack((pads, np.zeros(len(pads))))
    hover = np.column_stack((pads, np.full(len(pads), altitude)))
    t = t0 + idle_s
    dur = leg_duration(ground, hover, 3.0, climb_speed)
    return [Leg("idle", t0, t, ground, ground), Leg("takeoff", t, t + dur, ground, hover)]


def plan_assembly(hover: np.ndarray, xi0: np.ndarray, t0: float, assembly_s: float, clearance: float,
                  settle_s: float = 1.0) -> FlightPlan:
    """From the hover points (n, 3) at t0: hold `settle_s`, assemble ξ0 = ik(q_d(0)) in
    `assembly_s` (0: no assembly, the formation layer converges from the hover points), then
    hold `settle_s` before mission time 0. Raises SeparationError if no leg plan keeps the
    clearance (leg_violation)."""
    hover = np.asarray(hover, dtype=float).reshape(-1, 3)
    xi0 = np.asarray(xi0, dtype=float).reshape(-1, 3)
    legs = [Leg("hover", t0, t0 + settle_s, hover, hover)]
    t = t0 + settle_s
    if assembly_s > 0.0:
        legs += plan_transfer(hover, xi0, t, assembly_s, clearance)
        t += assembly_s
        legs.append(Leg("settle", t, t + settle_s, xi0, xi0))
        t += settle_s
    for leg in legs:
        err = leg_violation(leg, clearance)
        if err is not None:
            raise err
    return FlightPlan(pads=hover[:, :2].copy(), legs=legs, mission_start=t)


def plan_return(xi_end: np.ndarray, pads: np.ndarray, altitude: float, t0: float, clearance: float,
                return_speed: float = 1.0, fixed: Mapping[int, np.ndarray] | None = None) -> list[Leg]:
    """From the formation's last positions back above the pads at `altitude`: the assembly plan
    reversed, so equally safe. `fixed` rows (a lost vehicle's last position) stand still."""
    xi_end = np.asarray(xi_end, dtype=float).reshape(-1, 3).copy()
    hover = np.column_stack((pads, np.full(len(pads), altitude)))
    for k, p in (fixed or {}).items():
        xi_end[k] = hover[k] = p
    moving = [k for k in range(len(hover)) if k not in (fixed or {})]
    dur = leg_duration(xi_end[moving], hover[moving], 3.0, return_speed)
    forward = plan_transfer(hover, xi_end, 0.0, dur, clearance, name="return", fixed=tuple(fixed or ()))
    return [Leg(leg.name, t0 + dur - leg.t1, t0 + dur - leg.t0, leg.end, leg.start)
            for leg in reversed(forward)]


def descent_leg(hover: np.ndarray, t0: float, descend_speed: float) -> Leg:
    """Straight down from the hover points (n, 3) at `descend_speed` to just below the ground:
    what the in-process fleet flies where PX4 would run AUTO.LAND."""
    hover = np.asarray(hover, dtype=float).reshape(-1, 3)
    ground = np.column_stack((hover[:, :2], np.full(len(hover), TOUCHDOWN_Z_M)))
    return Leg("land", t0, t0 + leg_duration(hover, ground, 3.0, descend_speed), hover, ground)


def plan_reassembly(hover: np.ndarray, t0: float, target: Callable[[float], Motion], clearance: float,
                    dt: float, settle_s: float, min_s: float, speed: float) -> list[Leg | MergeLeg]:
    """From the holding points (n, 3) at t0: hold `settle_s`, then merge onto the moving target
    (MergeLeg), ending on the tick grid of dt. Relative to the target the merge is a straight
    quintic leg, p − target = (1 − σ)(start − target): it lasts at least `min_s` and long enough
    to peak at `speed` relative to the formation for the offset at its start (the vehicles' own
    speed adds at most 2.875 × the formation's). Raises SeparationError if a pair comes closer
    than merge_violation allows."""
    hover = np.asarray(hover, dtype=float).reshape(-1, 3)
    t_merge = t0 + settle_s
    duration = leg_duration(hover, target(t_merge)[0], min_s, speed)
    t_end = math.ceil((t_merge + duration) / dt - 1e-9) * dt
    merge = MergeLeg("reassemble", t_merge, t_end, hover, target)
    err = merge_violation(merge, clearance, dt)
    if err is not None:
        raise err
    return [Leg("hover", t0, t_merge, hover, hover), merge]
