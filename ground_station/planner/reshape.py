"""Flying on after vehicles are lost: the mission's `on_loss = "reshape" | "spare"`.

The formation keeps its N robots (slots) and their kinematics. A slot whose vehicle is lost is
*dropped*: the formation layer is given its desired position as if it were flown. With the
mission's scalar gains that changes nothing for the others: to first order q̃ = J·e (e the
robots' position errors, 0 for a dropped slot) and ξ̇ = J⁻¹·K·q̃ = K·e robot by robot, so every
flown robot still converges on its own vertex, the triangle's two remaining ones included. So
`reshape` flies on at once on the mission's shape without the lost vertex, nobody moving out of
turn, and `spare` does the same until a spare (one of the mission's last `spares` robots, flying
its own place in the formation) can take the lost vertex: a *transfer* blends the spare's setpoint
from its own moving place to the lost one's, p = (1 − σ)·P(t) + σ·T(t) with the quintic σ.

The lost vehicle may still hover where it was last seen (PX4's failsafe holds), so that point is
kept clear: a transfer starts only when its whole path keeps `clearance` from it and from every
flown robot (never closer than they are at its ends), and the rest of the mission is refused if
a flown robot's desired path comes within the keep-out radius of it.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from ground_station.planner.assembly import QUINTIC_PEAK_SPEED, quintic

TRANSFER_MIN_S = 8.0          # the shortest transfer of a spare (s)
TRANSFER_SPEED_M_S = 0.3      # its peak speed relative to the formation (m/s)
TRANSFER_SEARCH_STEP_S = 1.0  # how often a later start is tried when a transfer is not yet clear


@dataclass(frozen=True)
class Transfer:
    """A spare flying from slot `spare` to slot `to` during mission ticks [j0, j1]."""

    spare: int
    to: int
    j0: int
    j1: int

    def blend(self, j: int, dt: float, start: tuple[np.ndarray, ...], goal: tuple[np.ndarray, ...]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity, acceleration at tick j, from the spare's own place `start` (p, v,
        a of its slot) to `goal` (those of the slot it takes)."""
        dur = (self.j1 - self.j0) * dt
        s, ds, dds = quintic((j - self.j0) / (self.j1 - self.j0))
        (p0, v0, a0), (p1, v1, a1) = start, goal
        d, dv = p1 - p0, v1 - v0
        return (p0 + s * d, v0 + s * dv + ds / dur * d,
                a0 + s * (a1 - a0) + 2.0 * ds / dur * dv + dds / (dur * dur) * d)


def _blend_positions(xi_d: np.ndarray, spare: int, to: int, j0: int, j1: int) -> np.ndarray:
    """The transfer's positions (ticks j0…j1, 3) on the desired positions xi_d (ticks, 3N)."""
    s = np.array([quintic(k / (j1 - j0))[0] for k in range(j1 - j0 + 1)])[:, None]
    p0 = xi_d[j0:j1 + 1, 3 * spare:3 * spare + 3]
    p1 = xi_d[j0:j1 + 1, 3 * to:3 * to + 3]
    return p0 + s * (p1 - p0)


def plan_transfer_of_spare(xi_d: np.ndarray, dt: float, j_from: int, spare: int, to: int,
                           flown: Collection[int], keep_out: Collection[np.ndarray], clearance: float
                           ) -> Transfer | None:
    """The first transfer of slot `spare` into slot `to` starting at or after tick j_from that
    ends inside the mission, keeps `clearance` from every keep-out point (where lost vehicles were
    last seen) and from every other `flown` slot (or their distance at its ends, if less);
    None if there is none."""
    n = len(xi_d)
    others = [k for k in flown if k not in (spare, to)]
    step = max(1, round(TRANSFER_SEARCH_STEP_S / dt))
    for j0 in range(j_from, n, step):
        gap = float(np.linalg.norm(xi_d[j0, 3 * to:3 * to + 3] - xi_d[j0, 3 * spare:3 * spare + 3]))
        j1 = j0 + math.ceil(max(TRANSFER_MIN_S, QUINTIC_PEAK_SPEED * gap / TRANSFER_SPEED_M_S) / dt)
        if j1 >= n:
            return None
        path = _blend_positions(xi_d, spare, to, j0, j1)
        if any(np.linalg.norm(path - p, axis=1).min() < clearance for p in keep_out):
            continue
        ok = True
        for k in others:
            d = np.linalg.norm(path - xi_d[j0:j1 + 1, 3 * k:3 * k + 3], axis=1)
            if d.min() < min(clearance, d[0], d[-1]) - 1e-9:
                ok = False
                break
        if ok:
            return Transfer(spare=spare, to=to, j0=j0, j1=j1)
    return None


def keep_out_violation(xi_d: np.ndarray, ts: np.ndarray, j_from: int, flown: Collection[int],
                       keep_out: Collection[np.ndarray], radius: float) -> str | None:
    """Why the rest of the mission (ticks j_from…) is unsafe: a flown slot's desired position
    within `radius` of a keep-out point, or None."""
    for p in keep_out:
        for k in sorted(flown):
            d = np.linalg.norm(xi_d[j_from:, 3 * k:3 * k + 3] - p, axis=1)
            if d.size and d.min() < radius:
                i = int(np.argmin(d))
                return (f"robot {k + 1} would pass {d[i]:.2f} m from where a lost vehicle was last seen "
                        f"(keep-out {radius:g} m) at mission time {ts[j_from + i]:.1f} s")
    return None
