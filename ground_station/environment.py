"""The environment layer (paper, section III): inter-vehicle safety checks beside the formation layer.

The paper names three layers: the planner, the formation control and the environment, which
here keeps the vehicles apart. It checks
- a mission's commanded positions ξ_d(t) = ik(q_d(t)) for all time before anything arms:
  every pair apart and every vehicle above the floor and inside the fence, from one sampling
  (`check_commanded`; `check_mission` is the separation part); the loader and every flight call it,
- measured positions at every control tick (`min_separation`, `check_separation`),
- straight moves of the whole fleet on one shared time profile, exactly and without sampling
  (`move_clearance`, `move_violation`; the planner's take-off, assembly and landing legs).
Vehicles are numbered from 1, as in the paper; positions are fleet ENU, metres
(docs/design.md §5).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from ground_station.formation.batch import inverse_many

CHECK_STEP_S = 0.01
"""Sampling step of the whole-mission check of commanded positions."""


class SeparationError(ValueError):
    """Two vehicles closer than the safety radius; names the pair, distance and (if given) time."""

    def __init__(self, pair: tuple[int, int], distance: float, radius: float, t: float | None = None) -> None:
        self.pair = pair
        self.distance = distance
        self.radius = radius
        self.t = t
        when = "" if t is None else f" at t = {t:.3f} s"
        super().__init__(
            f"robots {pair[0]} and {pair[1]} are {distance:.3f} m apart{when}, "
            f"closer than the safety radius {radius:.3f} m"
        )


class AirspaceError(ValueError):
    """A commanded position below the floor or outside the fence; names the vehicle and time."""

    def __init__(self, what: str, vehicle: int, t: float, value: float, limit: float) -> None:
        self.what, self.vehicle, self.t, self.value, self.limit = what, vehicle, t, value, limit
        text = (f"vehicle {vehicle} at z = {value:.2f} m, below the floor of {limit:g} m" if what == "floor" else
                f"vehicle {vehicle} {value:.1f} m from the origin, outside the fence of {limit:g} m")
        super().__init__(f"{text} at t = {t:.2f} s")


class CommandedFormation(Protocol):
    """What the mission checks need of a mission (planner.mission.Mission has it)."""

    min_separation_m: float
    min_altitude_m: float
    max_distance_m: float
    duration_s: float

    def desired_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _positions(xi: ArrayLike) -> np.ndarray:
    """(n, 3) positions from ξ = [x1 y1 z1 x2 ...] (flat, length 3n) or an (n, 3) array, n ≥ 2."""
    arr = np.asarray(xi, dtype=float)
    if arr.ndim == 1 and arr.size % 3 == 0:
        arr = arr.reshape(-1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.shape[0] < 2:
        raise ValueError(f"xi must hold at least two 3-D positions (flat 3n or (n, 3)), got shape {np.shape(xi)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"xi contains non-finite values: {arr}")
    return arr


def min_separation(xi: ArrayLike) -> tuple[float, tuple[int, int]]:
    """Smallest pairwise distance and its 1-based pair (i, j), i < j; first pair wins ties.
    Plain floats, not numpy: it runs at every control tick, for a handful of vehicles."""
    pts = _positions(xi).tolist()
    best = (math.inf, (0, 0))
    for i in range(len(pts)):
        for j in range(i + 1, len(pts)):
            d = math.dist(pts[i], pts[j])
            if d < best[0]:
                best = (d, (i + 1, j + 1))
    return best



SEPARATION_CONFIDENCE = 2.0
"""The margin, in σ of two vehicles' position estimates, kept beyond the safety radius."""


def closest_pair(xi: ArrayLike, accuracy: np.ndarray | None) -> tuple[float, tuple[int, int], float]:
    """(distance, pair, margin) of the pair nearest the safety radius: by distance, or where the
    vehicles report their estimates' σ (`accuracy`, (n,)), by distance less
    SEPARATION_CONFIDENCE·σ of the pair (the margin)."""
    if accuracy is None:
        return (*min_separation(xi), 0.0)
    pts = _positions(xi).tolist()
    n = len(pts)
    _, d, pair, margin = min(
        (math.dist(pts[i], pts[j]) - m, math.dist(pts[i], pts[j]), (i + 1, j + 1), m)
        for i in range(n) for j in range(i + 1, n)
        for m in (SEPARATION_CONFIDENCE * math.hypot(accuracy[i], accuracy[j]),))
    return d, pair, margin


def uncertainty_refusal(closest_m: float, accuracy: np.ndarray, min_separation_m: float) -> str | None:
    """Why a formation whose commanded positions come `closest_m` close cannot be flown on
    estimates this uncertain (its two worst σ, at SEPARATION_CONFIDENCE, eat the safety radius),
    or None."""
    worst = np.sort(np.asarray(accuracy, dtype=float))[-2:]
    margin = SEPARATION_CONFIDENCE * float(np.sqrt(worst @ worst))
    if closest_m - margin >= min_separation_m:
        return None
    return (f"position estimates too uncertain for this formation (σ up to {worst.max():.3g} m): "
            f"its vehicles come {closest_m:.2f} m close, which leaves less than the safety radius "
            f"{min_separation_m:g} m beyond a {SEPARATION_CONFIDENCE:g}σ margin of {margin:.2f} m")

def check_separation(xi: ArrayLike, radius: float, t: float | None = None) -> tuple[float, tuple[int, int]]:
    """Raise SeparationError if any two vehicles are closer than `radius` (m); else return min_separation."""
    if not (math.isfinite(radius) and radius > 0.0):
        raise ValueError(f"safety radius must be finite and > 0, got {radius}")
    distance, pair = min_separation(xi)
    if distance < radius:
        raise SeparationError(pair, distance, radius, t)
    return distance, pair


def check_commanded(mission: CommandedFormation, dt: float = CHECK_STEP_S) -> tuple[float, tuple[int, int], float]:
    """Before flight: the separation of check_mission and the floor and fence (AirspaceError),
    from one sampling of the commanded positions; returns check_mission's closest approach."""
    ts, pts = commanded_positions(mission, dt)
    closest = _check_pairs(mission, ts, pts)
    _check_volume(mission, ts, pts)
    return closest


def check_mission(mission: CommandedFormation, dt: float = CHECK_STEP_S) -> tuple[float, tuple[int, int], float]:
    """Refuse a mission before flight if its commanded positions ξ_d(t) = ik(q_d(t)) bring two
    vehicles closer than mission.min_separation_m at any t in [0, duration_s], sampled every `dt`
    seconds (and at duration_s). Raises SeparationError naming the first such time and pair;
    otherwise returns the closest approach (distance m, pair, time s)."""
    return _check_pairs(mission, *commanded_positions(mission, dt))


def _check_pairs(mission: CommandedFormation, ts: np.ndarray, pts: np.ndarray) -> tuple[float, tuple[int, int], float]:
    radius = float(mission.min_separation_m)
    n = pts.shape[1]
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    dist = np.stack([np.linalg.norm(pts[:, i] - pts[:, j], axis=1) for i, j in pairs], axis=1)
    bad = dist < radius
    if bad.any():
        k = int(np.argmax(bad.any(axis=1)))
        m = int(np.argmax(bad[k]))
        i, j = pairs[m]
        raise SeparationError((i + 1, j + 1), float(dist[k, m]), radius, float(ts[k]))
    k, m = np.unravel_index(int(np.argmin(dist)), dist.shape)
    i, j = pairs[m]
    return float(dist[k, m]), (i + 1, j + 1), float(ts[k])


def _check_volume(mission: CommandedFormation, ts: np.ndarray, pts: np.ndarray) -> None:
    """Refuse commanded positions that ever go below mission.min_altitude_m or farther than
    mission.max_distance_m horizontally from the origin (AirspaceError naming the first vehicle
    and time)."""
    for what, excess, value, limit in (
            ("floor", mission.min_altitude_m - pts[:, :, 2], pts[:, :, 2], mission.min_altitude_m),
            ("fence", np.hypot(pts[:, :, 0], pts[:, :, 1]) - mission.max_distance_m,
             np.hypot(pts[:, :, 0], pts[:, :, 1]), mission.max_distance_m)):
        bad = excess > 0.0
        if bad.any():
            k = int(np.argmax(bad.any(axis=1)))
            i = int(np.argmax(bad[k]))
            raise AirspaceError(what, i + 1, float(ts[k]), float(value[k, i]), float(limit))


def commanded_positions(mission: CommandedFormation, dt: float = CHECK_STEP_S) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (every dt and at the end) and the commanded positions (N, n, 3) at them."""
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"sampling step dt must be finite and > 0, got {dt}")
    duration = float(mission.duration_s)
    ts = np.append(np.arange(0.0, duration, dt), duration)
    q_d, _, _ = mission.desired_many(ts)
    return ts, inverse_many(q_d).reshape(len(ts), -1, 3)


# ----- straight moves on one shared time profile ----------------------------------------------------
# When every vehicle moves from p0_i to p1_i with the same profile σ(t) ∈ [0, 1], the distance of
# a pair is |(1 − σ)·D0 + σ·D1| (D = difference of their positions): its minimum is exact.


def _pair_minimum(d0: np.ndarray, d1: np.ndarray) -> tuple[float, float]:
    """min over σ ∈ [0, 1] of |(1 − σ)·d0 + σ·d1|, and the σ where it occurs."""
    dd = d1 - d0
    den = float(dd @ dd)
    s = 0.0 if den == 0.0 else min(1.0, max(0.0, -float(d0 @ dd) / den))
    return float(np.linalg.norm(d0 + s * dd)), s


def move_clearance(start: np.ndarray, end: np.ndarray) -> tuple[float, tuple[int, int], float]:
    """Smallest pairwise distance during a shared-profile straight move from `start` to `end`
    (n, 3): (distance, pair, σ at it)."""
    best = (math.inf, (0, 0), 0.0)
    n = len(start)
    for i in range(n):
        for j in range(i + 1, n):
            dist, s = _pair_minimum(start[i] - start[j], end[i] - end[j])
            if dist < best[0]:
                best = (dist, (i + 1, j + 1), s)
    return best


def move_violation(start: np.ndarray, end: np.ndarray, clearance: float
                   ) -> tuple[tuple[int, int], float, float, float] | None:
    """The first pair that comes closer during the move than min(clearance, its distance at the
    start, at the end) — a move may end in a tight formation but never cuts a corner:
    (pair, distance, required distance, σ at it), or None."""
    n = len(start)
    for i in range(n):
        for j in range(i + 1, n):
            d0, d1 = start[i] - start[j], end[i] - end[j]
            need = min(clearance, float(np.linalg.norm(d0)), float(np.linalg.norm(d1)))
            dist, s = _pair_minimum(d0, d1)
            if dist < need - 1e-9:
                return (i + 1, j + 1), dist, need, s
    return None
