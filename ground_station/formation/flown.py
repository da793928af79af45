"""The formation as the robots that fly it make it: what a run reports when slots are not flown.

After a loss (on_loss = "reshape" | "spare", docs/design.md §10) the formation layer gives a slot
nobody flies (dropped, or a spare still on its way into it) its desired position: a control
choice, which changes no other robot's command to first order. A report must not do that: the
robot placed perfectly would pass its zero error into the pose and the shape. So what is
reported is measured on the flown slots alone:

- robots 1–3 all flown: the paper's fk (kinematics.forward), as without a loss; an unflown
  further robot's s_k is NaN;
- a corner of the triangle not flown: the pose (x_F … ψ_F) is the rigid fit (Kabsch: least
  squares, no scale) of the flown robots' desired places in the formation frame onto where they
  are, so every flown robot, a further one too, moves it; p_F = |ξ1 − ξ2| and q_F = |ξ1 − ξ3|
  where both robots of that side fly, β_F never (it needs all three); s_k = Rᵀ(ξ_k − c) of each
  flown further robot in the fitted frame;
- fewer than three flown robots, or flown robots in a line (no rotation about it): NaN.
`defined_variables` says which variables the flown slots define; the report counts a variable's
coverage only over the ticks where it is defined.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ground_station.formation import kernels
from ground_station.formation.controller import measure
from ground_station.formation.kinematics import DEGENERATE_TOLERANCE, LOCK_TOLERANCE, rotation_matrix

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def defined_variables(flown: BoolArray) -> BoolArray:
    """(…, 3N) which formation variables the flown slots (…, N) define: the pose with three or
    more flown, p_F with robots 1 and 2, q_F with 1 and 3, β_F with all three, s_k with robot k
    (and a pose to place it in)."""
    flown = np.asarray(flown, dtype=bool)
    pose = flown.sum(axis=-1, keepdims=True) >= 3
    f1, f2, f3 = flown[..., 0:1], flown[..., 1:2], flown[..., 2:3]
    shape = np.concatenate((f1 & f2, f1 & f3, f1 & f2 & f3), axis=-1) & pose
    further = np.repeat(flown[..., 3:] & pose, 3, axis=-1)
    return np.concatenate((np.repeat(pose, 6, axis=-1), shape, further), axis=-1)


def flown_formation(xi: FloatArray, flown: BoolArray, q_d: FloatArray, xi_d: FloatArray) -> FloatArray:
    """q (3N,) measured from the flown slots' positions in ξ (3N,) alone (the module doc), in the
    Euler branch nearest q_d; ξ_d (3N,) = ik(q_d). Unflown slots' rows of ξ are never read; what
    the flown ones cannot define, or a flown position that is not finite, is NaN."""
    flown = np.asarray(flown, dtype=bool)
    rows = np.repeat(flown, 3)
    xi = np.asarray(xi, dtype=float)
    q = np.full(len(xi), np.nan)
    if flown.sum() < 3 or not np.isfinite(xi[rows]).all():
        return q
    if flown[:3].all():
        try:
            q = measure(np.where(rows, xi, xi_d), q_d)       # an unflown further robot moves no other variable
        except ValueError:
            return q                                         # a degenerate triangle
        q[~defined_variables(flown)] = np.nan
        return q
    return _fitted(xi.reshape(-1, 3), flown, np.asarray(q_d, dtype=float), np.asarray(xi_d, dtype=float))


def _fitted(points: FloatArray, flown: BoolArray, q_d: FloatArray, xi_d: FloatArray) -> FloatArray:
    """The fit of the module doc, for a corner of the triangle not flown."""
    q = np.full(3 * len(flown), np.nan)
    rot_d = rotation_matrix(q_d)
    places = (xi_d.reshape(-1, 3) - q_d[0:3]) @ rot_d          # each robot's desired place, formation frame
    p, b = points[flown], places[flown]
    p_mean, b_mean = p.mean(axis=0), b.mean(axis=0)
    u, s, vt = np.linalg.svd((b - b_mean).T @ (p - p_mean))
    if not s[0] > 0.0 or s[1] <= DEGENERATE_TOLERANCE * s[0]:
        return q                                             # in a line: no rotation about it
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag((1.0, 1.0, d)) @ u.T
    centre = p_mean - rot @ b_mean
    q[0:3] = centre
    q[3:6] = kernels.euler_zyx(np.ascontiguousarray(rot), np.ascontiguousarray(q_d[3:6]), True, LOCK_TOLERANCE)
    if flown[0] and flown[1]:
        q[6] = float(np.linalg.norm(points[1] - points[0]))
    if flown[0] and flown[2]:
        q[7] = float(np.linalg.norm(points[2] - points[0]))
    further = (points[3:] - centre) @ rot                      # s_k = Rᵀ(ξ_k − c)
    further[~flown[3:]] = np.nan
    q[9:] = further.reshape(-1)
    return q
