"""Forward and inverse kinematics of the triangular formation (paper section IV-A), for N ≥ 3 robots.

q  = [x_F y_F z_F φ_F θ_F ψ_F p_F q_F β_F  x4_F y4_F z4_F … xN_F yN_F zN_F]   (3N variables)
ξ  = [x1 y1 z1 x2 y2 z2 x3 y3 z3  x4 y4 z4 … xN yN zN]                        (robot positions)
World frame ENU, metres, radians.

Robots 1–3 are the paper's triangle: they alone define the formation's pose (centroid, ZYX angles)
and their shape (p_F, q_F, β_F). Every further robot k is placed by its position s_k = [xk_F yk_F
zk_F] in the triangle's frame: ξ_k = c + R·s_k, so s_k = Rᵀ(ξ_k − c) exactly, and J⁻¹ = ∂ξ/∂q is
block lower-triangular with the paper's 9×9 block and a rotation R per further robot on its
diagonal: full rank wherever the paper's is (docs/design.md §5.8). With N = 3 every function here
computes exactly what the paper's three-robot kinematics did.

The inverse map (eq. 4) is the paper's. The forward map is NOT the paper's eq. (2), which is only
right when two of the three angles are zero (docs/design.md §5): it rebuilds the formation rotation from
the triangle and extracts ZYX angles, so that forward(inverse(q)) = q exactly.

Formation body frame (fixed by eq. 4): origin at the centroid, x axis toward robot 1, robot 2 on
the +y side and robot 3 on the −y side, z = x × y. Hence z is along (ξ2 − ξ1) × (ξ3 − ξ1), i.e.
robots 1→2→3 run counter-clockwise seen from +z.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ground_station.formation import kernels

FloatArray = NDArray[np.float64]

ANGLE_INDICES: tuple[int, int, int] = (3, 4, 5)
"""Indices of φ_F, θ_F, ψ_F in q (the components wrapped by error())."""

LOCK_TOLERANCE = 1e-12
"""Rotation residual (Frobenius norm, ≈ rad) within which an Euler triple counts as exact.

Near gimbal lock roll and yaw are separable only to ~1e-16/|cos θ|; a triple keeping φ = φ_near
that reproduces the rotation within this tolerance is then preferred (see kernels.euler_zyx)."""

JACOBIAN_LOCK_TOLERANCE = 1e-9
"""|cos θ_F| below which J(ξ) = ∂q/∂ξ is refused as singular."""

DEGENERATE_TOLERANCE = 1e-9
"""Relative size (distance / largest side, area / largest side²) below which a triangle is degenerate."""

_NO_NEAR = np.zeros(3)


# --------------------------------------------------------------------------------------------
# helpers


def wrap_angle(a: ArrayLike) -> FloatArray:
    """Wrap angles to (−π, π]."""
    a = np.asarray(a, dtype=float)
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    # np.mod can round up to exactly 2π, giving −π; move that to +π to keep the interval half-open.
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def _as_vector(x: ArrayLike, n: int, name: str) -> FloatArray:
    """Validated finite float copy of shape (n,)."""
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape ({n},): {exc}") from exc
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values: {arr}")
    return arr


def robot_count(x: ArrayLike) -> int:
    """N of a formation vector q or ξ of shape (3N,), N ≥ 3; ValueError for any other shape."""
    shape = np.shape(x)
    if len(shape) != 1 or shape[0] < 9 or shape[0] % 3:
        raise ValueError(f"a formation vector must have shape (3N,) with N >= 3 robots, got {shape}")
    return shape[0] // 3


def _as_formation(x: ArrayLike, name: str) -> FloatArray:
    """Validated finite float copy of a q or ξ of shape (3N,), N ≥ 3."""
    try:
        arr = np.array(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape (3N,): {exc}") from exc
    try:
        n = robot_count(arr)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return _as_vector(arr, 3 * n, name)


def _near_angles(near: ArrayLike | None) -> FloatArray | None:
    """Angles [φ θ ψ] of a `near` argument given as a full q (3N,) or as the angles alone (3,)."""
    if near is None:
        return None
    arr = np.asarray(near, dtype=float)
    if arr.ndim == 1 and arr.shape[0] >= 9 and arr.shape[0] % 3 == 0:
        arr = arr[3:6]
    return _as_vector(arr, 3, "near (a q of shape (3N,) or angles of shape (3,))")


def _check_shape(p: float, q: float, beta: float) -> None:
    if not p > 0.0:
        raise ValueError(f"p_F = |R1R2| must be > 0, got {p}")
    if not q > 0.0:
        raise ValueError(f"q_F = |R1R3| must be > 0, got {q}")
    if not 0.0 < beta < math.pi:
        raise ValueError(f"beta_F (angle R2-R1-R3) must be in (0, pi), got {beta}")


def _rotation(phi: float, theta: float, psi: float) -> FloatArray:
    """Rz(ψ)·Ry(θ)·Rx(φ) written out as under the paper's eq. (4) (unvalidated fast path)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array(
        [
            [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
            [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
            [-st, ct * sf, ct * cf],
        ]
    )


def rotation_matrix(angles: ArrayLike) -> FloatArray:
    """R = Rz(ψ)·Ry(θ)·Rx(φ) for angles [φ θ ψ] or a full q (the paper's 𝓡 under eq. 4)."""
    a = np.asarray(angles, dtype=float)
    if a.ndim == 1 and a.shape[0] >= 9 and a.shape[0] % 3 == 0:
        a = a[3:6]
    a = _as_vector(a, 3, "angles")
    return _rotation(*a)


def shape_parameters(p: float, q: float, beta: float) -> tuple[float, float, float, float, float, float]:
    """(r_F, h1, h2, h3, α1, α2) exactly as written under the paper's eq. (4).

    Kept for reference and tests; inverse() uses the algebraically identical closed form in
    _body_offsets, which avoids arccos (ill-conditioned for thin triangles)."""
    _check_shape(p, q, beta)
    r = math.sqrt(p * p + q * q - 2.0 * p * q * math.cos(beta))
    h1 = math.sqrt(0.5 * (p * p + q * q - 0.5 * r * r))
    h2 = math.sqrt(0.5 * (r * r + p * p - 0.5 * q * q))
    h3 = math.sqrt(0.5 * (q * q + r * r - 0.5 * p * p))
    c1 = (4.0 * (h1 * h1 + h2 * h2) - 9.0 * p * p) / (8.0 * h1 * h2)
    c2 = (4.0 * (h1 * h1 + h3 * h3) - 9.0 * q * q) / (8.0 * h1 * h3)
    a1 = math.acos(min(1.0, max(-1.0, c1)))
    a2 = math.acos(min(1.0, max(-1.0, c2)))
    return r, h1, h2, h3, a1, a2


def _body_offsets(p: float, q: float, beta: float) -> tuple[FloatArray, FloatArray]:
    """Robot offsets from the centroid in the formation frame (rows), and their shape derivatives.

    Substituting the paper's r_F, h_i, α_i into eq. (4) gives, with m = 2h1 = √(p²+q²+2pq·cosβ):
        b1 = [m², 0, 0] / 3m
        b2 = [q² − 2p² − pq·cosβ,  3pq·sinβ, 0] / 3m     (= (2h2/3)[cos α1,  sin α1, 0])
        b3 = [p² − 2q² − pq·cosβ, −3pq·sinβ, 0] / 3m     (= (2h3/3)[cos α2, −sin α2, 0])
    which differentiates in closed form. Returns B (3 robots × 3) and dB (3 params p,q,β × 3 × 3).
    """
    c, s = math.cos(beta), math.sin(beta)
    m2 = p * p + q * q + 2.0 * p * q * c
    m = math.sqrt(m2)
    den = 3.0 * m
    num = np.array(
        [
            [m2, 0.0, 0.0],
            [q * q - 2.0 * p * p - p * q * c, 3.0 * p * q * s, 0.0],
            [p * p - 2.0 * q * q - p * q * c, -3.0 * p * q * s, 0.0],
        ]
    )
    dnum = np.array(
        [
            [  # ∂/∂p
                [2.0 * p + 2.0 * q * c, 0.0, 0.0],
                [-4.0 * p - q * c, 3.0 * q * s, 0.0],
                [2.0 * p - q * c, -3.0 * q * s, 0.0],
            ],
            [  # ∂/∂q
                [2.0 * q + 2.0 * p * c, 0.0, 0.0],
                [2.0 * q - p * c, 3.0 * p * s, 0.0],
                [-4.0 * q - p * c, -3.0 * p * s, 0.0],
            ],
            [  # ∂/∂β
                [-2.0 * p * q * s, 0.0, 0.0],
                [p * q * s, 3.0 * p * q * c, 0.0],
                [p * q * s, -3.0 * p * q * c, 0.0],
            ],
        ]
    )
    dm = np.array([(p + q * c) / m, (q + p * c) / m, -p * q * s / m])
    b = num / den
    db = dnum / den - b[None, :, :] * (3.0 * dm / den)[:, None, None]
    return b, db


# --------------------------------------------------------------------------------------------
# inverse kinematics (eq. 4) and its Jacobian


def inverse(q: ArrayLike) -> FloatArray:
    """ξ = ik(q), paper eq. (4): ξ_i = [x_F y_F z_F] + R(φ,θ,ψ)·b_i(p,q,β) for robots 1–3, and
    ξ_k = [x_F y_F z_F] + R·s_k for each further robot k."""
    qv = _as_formation(q, "q")
    _check_shape(*qv[6:9])
    b, _ = _body_offsets(*qv[6:9])
    rot = _rotation(*qv[3:6])
    triangle = (qv[0:3] + b @ rot.T).reshape(9)
    if len(qv) == 9:
        return triangle
    return np.concatenate((triangle, (qv[0:3] + qv[9:].reshape(-1, 3) @ rot.T).reshape(-1)))


def jacobian_inverse(q: ArrayLike) -> FloatArray:
    """J⁻¹(q) = ∂ξ/∂q (3N×3N), analytic; smooth everywhere, including gimbal lock.

    Columns: ∂/∂centroid = I; ∂/∂angle = (∂R/∂angle)·b_i (robots 1–3) or (∂R/∂angle)·s_k;
    ∂/∂shape = R·∂b_i/∂shape; ∂ξ_k/∂s_k = R."""
    qv = _as_formation(q, "q")
    _check_shape(*qv[6:9])
    return kernels.jacobian_inverse(qv)


# --------------------------------------------------------------------------------------------
# forward kinematics (exact inverse of eq. 4; replaces eq. 2, keeps eq. 3's definitions)


def forward(xi: ArrayLike, near: ArrayLike | None = None) -> FloatArray:
    """q = fk(ξ), the exact inverse of inverse() (eq. 4); shape per eq. (3).

    The paper's eq. (2) angles are wrong for combined rotations (docs/design.md §5); here the rotation is
    rebuilt from the triangle: x toward robot 1 from the centroid, z along (ξ2−ξ1)×(ξ3−ξ1)
    (robot 2 on body +y, robot 3 on −y, as in eq. 4), y = z × x. `near` (a q, or its 3 angles)
    picks the Euler branch and unwraps the angles to within π of it — pass the desired q_d
    (kernels.euler_zyx has the rule). β uses atan2(|u×v|, u·v), equal to eq. (3)'s arccos but
    accurate near 0 and π. Robots past the third get s_k = Rᵀ(ξ_k − centroid), R the triangle's rotation.
    """
    xv = _as_formation(xi, "xi")
    near_a = _near_angles(near)
    q, status, i, j, size = kernels.forward(xv, _NO_NEAR if near_a is None else near_a, near_a is not None,
                                            DEGENERATE_TOLERANCE, LOCK_TOLERANCE)
    if status == kernels.COINCIDE:
        raise ValueError(f"degenerate formation: robots {i + 1} and {j + 1} coincide (distance {size:.3g} m)")
    if status == kernels.COLLINEAR:
        raise ValueError(
            f"degenerate formation: robots are collinear (triangle area {0.5 * size:.3g} m²), "
            "orientation undefined"
        )
    return q


def jacobian(xi: ArrayLike, near: ArrayLike | None = None) -> FloatArray:
    """J(ξ) = ∂q/∂ξ (3N×3N), the inverse of J⁻¹(fk(ξ)); raises ValueError at gimbal lock.

    `near` selects the Euler branch as in forward() (the θ column changes sign between branches)."""
    qv = forward(xi, near=near)
    if abs(math.cos(qv[4])) < JACOBIAN_LOCK_TOLERANCE:
        raise ValueError(
            f"J(xi) is singular at gimbal lock (theta_F = {qv[4]:.6f} rad, |cos theta| "
            f"< {JACOBIAN_LOCK_TOLERANCE:g}): roll and yaw rates are not separable"
        )
    return np.linalg.inv(jacobian_inverse(qv))


# --------------------------------------------------------------------------------------------
# errors


def error(q_d: ArrayLike, q: ArrayLike) -> FloatArray:
    """q̃ = q_d − q (eq. 5's formation error) with φ, θ, ψ wrapped to (−π, π]; β is not wrapped."""
    qd = _as_formation(q_d, "q_d")
    e = qd - _as_vector(q, len(qd), "q")
    idx = list(ANGLE_INDICES)
    e[idx] = wrap_angle(e[idx])
    return e


def rotation_error(q_d: ArrayLike, q: ArrayLike) -> float:
    """Angle of R_dᵀR in [0, π] (reported as `rot`): well defined where Euler errors are not.

    atan2(|vee(M − Mᵀ)|/2, (tr M − 1)/2) is accurate at small angles, unlike arccos of the trace,
    and faster than scipy's Rotation.from_matrix(M).magnitude(), which tests compare it with."""
    m = rotation_matrix(q_d).T @ rotation_matrix(q)
    sin_a = 0.5 * math.sqrt((m[2, 1] - m[1, 2]) ** 2 + (m[0, 2] - m[2, 0]) ** 2 + (m[1, 0] - m[0, 1]) ** 2)
    cos_a = 0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0)
    return math.atan2(sin_a, cos_a)
