"""A formation's shape written as its vertices, turned into the shape variables' time functions.

Mission files for N > 3 robots may give the shape as N points in the formation frame
(`[shape] vertices`) and a common scale s(t) (`[shape.scale]`), instead of 3N − 6 time functions.
The formation frame is the triangle of robots 1–3 (formation.kinematics): their centroid at the
origin, robot 1 on +x, robots 1–3 at z = 0 with 1 → 2 → 3 counter-clockwise. So the vertices must
already sit in that frame; anything else would silently move the point the pose x_F … ψ_F
describes. The shape variables are then p_F, q_F, β_F of the triangle and each further robot's
coordinates, all lengths times s(t) (β_F does not change with scale): exact, closed-form
derivatives, as every other time function.
"""

from __future__ import annotations

import numpy as np

from ground_station.formation.kinematics import forward
from ground_station.planner.trajectory import SHAPE_VARIABLES, VARIABLES, Sinusoid, TimeFunction, variables

FRAME_TOLERANCE_M = 1e-6
"""How far the vertices may be from the formation frame (m, or rad × m for the angles)."""


def scaled(f: TimeFunction, factor: float) -> TimeFunction:
    """factor · f(t), exactly."""
    return TimeFunction(offset=factor * f.offset, rate=factor * f.rate,
                        sinusoids=tuple(Sinusoid(factor * s.amplitude, s.omega, s.phase) for s in f.sinusoids))


def frame_error(vertices: np.ndarray) -> str | None:
    """Why `vertices` (N, 3) are not in the triangle's formation frame, or None if they are."""
    try:
        q = forward(vertices.reshape(-1))
    except ValueError as e:
        return f"vertices 1-3 must span the formation's triangle: {e}"
    scale = max(1.0, float(np.abs(vertices).max()))
    if np.any(np.abs(q[0:3]) > FRAME_TOLERANCE_M * scale):
        return (f"vertices 1-3 must have their centroid at the origin (the formation's x_F, y_F, z_F), "
                f"got ({q[0]:.4g}, {q[1]:.4g}, {q[2]:.4g})")
    if np.any(np.abs(q[3:6]) * scale > FRAME_TOLERANCE_M):
        return ("vertices 1-3 must lie in the z = 0 plane, vertex 1 on the +x axis, 1 -> 2 -> 3 "
                f"counter-clockwise seen from +z (their frame has roll, pitch, yaw "
                f"{np.degrees(q[3]):.3g}, {np.degrees(q[4]):.3g}, {np.degrees(q[5]):.3g} deg)")
    return None


def shape_functions(vertices: np.ndarray, scale: TimeFunction) -> dict[str, TimeFunction]:
    """The shape variables of a formation with these vertices (N, 3) in the formation frame,
    all lengths multiplied by `scale`(t). The caller checks frame_error first."""
    q = forward(np.asarray(vertices, dtype=float).reshape(-1))
    names = variables(len(vertices))
    out = {"beta_F": TimeFunction(offset=float(q[VARIABLES.index("beta_F")]))}
    for k, name in enumerate(names):
        if name in SHAPE_VARIABLES[:2] or k >= len(VARIABLES):
            out[name] = scaled(scale, float(q[k]))
    return out
