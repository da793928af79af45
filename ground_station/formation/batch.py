"""Vectorised kinematics over many formations at once (T × 3N arrays), for whole-mission work.

The desired part of the formation layer depends on the mission alone: ξ_d(t) = ik(q_d(t)) and the
acceleration feed-forward ξ̈_ff(t) = d²/dt² ik(q_d(t)). Evaluating them for every control tick of a
mission in one numpy pass costs a small fraction of what the per-tick scalar path
(kinematics.inverse, controller._jinv_rate) costs over all its ticks (benchmarks/sim_speed.py
times both). The functions here are the same formulas as kinematics.inverse / jacobian_inverse /
rotation_matrix / rotation_error and controller.control's feed-forward; tests check them against
those, sample by sample.

Shapes: Q (T, 3N) formations [x_F y_F z_F φ_F θ_F ψ_F p_F q_F β_F x4_F … zN_F]; ξ (T, 3N)
[x1 y1 z1 … zN] (N ≥ 3 robots, kinematics' module doc). ENU, m, rad. (Below, N counts rows.)
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ground_station.formation.controller import FD_STEP
from ground_station.formation.kinematics import wrap_angle

FloatArray = NDArray[np.float64]


def _as_rows(x: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] < 9 or arr.shape[1] % 3:
        raise ValueError(f"{name} must have shape (T, 3N) with N >= 3 robots, got {np.shape(x)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _check_shapes(q: FloatArray) -> None:
    p, qq, beta = q[:, 6], q[:, 7], q[:, 8]
    bad = ~((p > 0) & (qq > 0) & (beta > 0) & (beta < np.pi))
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"row {i}: invalid shape p_F={p[i]:.4g}, q_F={qq[i]:.4g}, beta_F={beta[i]:.4g} "
                         "(need p_F, q_F > 0 and beta_F in (0, pi))")


def rotations(angles: ArrayLike) -> FloatArray:
    """R = Rz(ψ)·Ry(θ)·Rx(φ) for rows of [φ θ ψ] (N, 3) → (N, 3, 3)."""
    a = np.asarray(angles, dtype=float)
    cf, sf = np.cos(a[:, 0]), np.sin(a[:, 0])
    ct, st = np.cos(a[:, 1]), np.sin(a[:, 1])
    cp, sp = np.cos(a[:, 2]), np.sin(a[:, 2])
    r = np.empty((len(a), 3, 3))
    r[:, 0, 0] = cp * ct
    r[:, 0, 1] = cp * st * sf - sp * cf
    r[:, 0, 2] = cp * st * cf + sp * sf
    r[:, 1, 0] = sp * ct
    r[:, 1, 1] = sp * st * sf + cp * cf
    r[:, 1, 2] = sp * st * cf - cp * sf
    r[:, 2, 0] = -st
    r[:, 2, 1] = ct * sf
    r[:, 2, 2] = ct * cf
    return r


def _rotation_partials(angles: FloatArray) -> FloatArray:
    """∂R/∂φ, ∂R/∂θ, ∂R/∂ψ for rows of [φ θ ψ] → (N, 3, 3, 3) (angle index second)."""
    n = len(angles)
    cf, sf = np.cos(angles[:, 0]), np.sin(angles[:, 0])
    ct, st = np.cos(angles[:, 1]), np.sin(angles[:, 1])
    cp, sp = np.cos(angles[:, 2]), np.sin(angles[:, 2])
    o, z = np.ones(n), np.zeros(n)

    def m(rows: list[list[np.ndarray]]) -> FloatArray:
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    rx = m([[o, z, z], [z, cf, -sf], [z, sf, cf]])
    ry = m([[ct, z, st], [z, o, z], [-st, z, ct]])
    rz = m([[cp, -sp, z], [sp, cp, z], [z, z, o]])
    drx = m([[z, z, z], [z, -sf, -cf], [z, cf, -sf]])
    dry = m([[-st, z, ct], [z, z, z], [-ct, z, -st]])
    drz = m([[-sp, -cp, z], [cp, -sp, z], [z, z, z]])
    return np.stack((rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx), axis=1)


def _body_offsets(shape: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Batched kinematics._body_offsets: B (N, 3 robots, 3) and dB (N, 3 params, 3 robots, 3)."""
    p, q, beta = shape[:, 0], shape[:, 1], shape[:, 2]
    c, s = np.cos(beta), np.sin(beta)
    n = len(p)
    zero = np.zeros(n)
    m2 = p * p + q * q + 2.0 * p * q * c
    mm = np.sqrt(m2)
    den = 3.0 * mm
    num = np.stack(
        [
            np.stack([m2, zero, zero], -1),
            np.stack([q * q - 2.0 * p * p - p * q * c, 3.0 * p * q * s, zero], -1),
            np.stack([p * p - 2.0 * q * q - p * q * c, -3.0 * p * q * s, zero], -1),
        ],
        axis=1,
    )
    dnum = np.stack(
        [
            np.stack([np.stack([2.0 * p + 2.0 * q * c, zero, zero], -1),
                      np.stack([-4.0 * p - q * c, 3.0 * q * s, zero], -1),
                      np.stack([2.0 * p - q * c, -3.0 * q * s, zero], -1)], axis=1),
            np.stack([np.stack([2.0 * q + 2.0 * p * c, zero, zero], -1),
                      np.stack([2.0 * q - p * c, 3.0 * p * s, zero], -1),
                      np.stack([-4.0 * q - p * c, -3.0 * p * s, zero], -1)], axis=1),
            np.stack([np.stack([-2.0 * p * q * s, zero, zero], -1),
                      np.stack([p * q * s, 3.0 * p * q * c, zero], -1),
                      np.stack([p * q * s, -3.0 * p * q * c, zero], -1)], axis=1),
        ],
        axis=1,
    )
    dm = np.stack([(p + q * c) / mm, (q + p * c) / mm, -p * q * s / mm], axis=-1)
    b = num / den[:, None, None]
    db = dnum / den[:, None, None, None] - b[:, None, :, :] * (3.0 * dm / den[:, None])[:, :, None, None]
    return b, db


def _further_robots(qv: FloatArray) -> FloatArray:
    """s_k of the robots past the third, (N, robots − 3, 3)."""
    return qv[:, 9:].reshape(len(qv), -1, 3)


def inverse_many(q: ArrayLike) -> FloatArray:
    """ξ = ik(q) (paper eq. 4; ξ_k = c + R·s_k past the third robot) for each row of q (N, 3M) → (N, 3M)."""
    qv = _as_rows(q, "q")
    _check_shapes(qv)
    b, _ = _body_offsets(qv[:, 6:9])
    rot = rotations(qv[:, 3:6])
    pts = qv[:, None, 0:3] + np.einsum("nij,nkj->nki", rot, b)
    triangle = pts.reshape(len(qv), 9)
    if qv.shape[1] == 9:
        return triangle
    further = qv[:, None, 0:3] + np.einsum("nij,nkj->nki", rot, _further_robots(qv))
    return np.concatenate((triangle, further.reshape(len(qv), -1)), axis=1)


def jacobian_inverse_many(q: ArrayLike) -> FloatArray:
    """J⁻¹(q) = ∂ξ/∂q for each row of q (N, 3M) → (N, 3M, 3M)."""
    qv = _as_rows(q, "q")
    _check_shapes(qv)
    n, size = qv.shape
    robots = size // 3
    rot = rotations(qv[:, 3:6])
    d_rot = _rotation_partials(qv[:, 3:6])          # (N, 3 angles, 3, 3)
    b, db = _body_offsets(qv[:, 6:9])                 # (N, 3, 3), (N, 3 params, 3 robots, 3)
    jac = np.zeros((n, robots, 3, size))              # (N, robot, xyz, q)
    jac[:, :, :, 0:3] = np.eye(3)
    jac[:, :3, :, 3:6] = np.einsum("nkij,nrj->nrik", d_rot, b)
    jac[:, :3, :, 6:9] = np.einsum("nij,nkrj->nrik", rot, db)
    if robots > 3:
        jac[:, 3:, :, 3:6] = np.einsum("nkij,nrj->nrik", d_rot, _further_robots(qv))
        for r in range(3, robots):
            jac[:, r, :, 3 * r:3 * r + 3] = rot
    return jac.reshape(n, size, size)


def feedforward_many(q_d: ArrayLike, qd_dot: ArrayLike, qd_ddot: ArrayLike) -> FloatArray:
    """ξ̈_ff = J⁻¹(q_d)·q̈_d + (dJ⁻¹(q_d)/dt)·q̇_d for each row (N, 3M) → (N, 3M).

    Same formula and central-difference step as controller.control (error ~1e-10 m/s²)."""
    qd = _as_rows(q_d, "q_d")
    v = _as_rows(qd_dot, "qd_dot")
    a = _as_rows(qd_ddot, "qd_ddot")
    out = np.einsum("nij,nj->ni", jacobian_inverse_many(qd), a)
    speed = np.linalg.norm(v, axis=1)
    moving = speed > 0.0
    if moving.any():
        qm, vm = qd[moving], v[moving]
        h = FD_STEP / speed[moving]
        margins = np.stack([qm[:, 6], qm[:, 7], qm[:, 8], np.pi - qm[:, 8]], axis=1)
        rates = np.abs(vm[:, [6, 7, 8, 8]])
        with np.errstate(divide="ignore", invalid="ignore"):
            limits = np.where(rates > 0.0, 0.5 * margins / rates, np.inf)
        h = np.minimum(h, limits.min(axis=1))
        dj = (jacobian_inverse_many(qm + h[:, None] * vm) - jacobian_inverse_many(qm - h[:, None] * vm))
        out[moving] += np.einsum("nij,nj->ni", dj, vm) / (2.0 * h[:, None])
    return out


def errors_many(q_d: ArrayLike, q: ArrayLike) -> FloatArray:
    """q̃ = q_d − q per row with φ, θ, ψ wrapped to (−π, π] (kinematics.error) → (N, 3M)."""
    e = np.asarray(q_d, dtype=float) - np.asarray(q, dtype=float)
    e = np.array(e, ndmin=2)
    e[:, 3:6] = wrap_angle(e[:, 3:6])
    return e


def rotation_errors_many(q_d: ArrayLike, q: ArrayLike) -> FloatArray:
    """Angle of R_dᵀR per row (kinematics.rotation_error) → (N,), rad in [0, π]."""
    qd = np.array(q_d, dtype=float, ndmin=2)
    qm = np.array(q, dtype=float, ndmin=2)
    m = np.einsum("nji,njk->nik", rotations(qd[:, 3:6]), rotations(qm[:, 3:6]))
    sin_a = 0.5 * np.sqrt((m[:, 2, 1] - m[:, 1, 2]) ** 2 + (m[:, 0, 2] - m[:, 2, 0]) ** 2
                          + (m[:, 1, 0] - m[:, 0, 1]) ** 2)
    cos_a = 0.5 * (m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2] - 1.0)
    return np.arctan2(sin_a, cos_a)
