"""fk and J⁻¹ of `kinematics`, compiled (numba) for the formation tick (docs/design.md §5.8).

A formation tick is one fk and one J⁻¹ of 3N variables; written with numpy's small-array calls
their cost is mostly per-call overhead, which capped `mlcs sim`'s speed (benchmarks/sim_speed.py
times a tick). These are the same formulas written out as scalar loops. They take validated arrays
(`kinematics` checks shapes, finiteness and the shape's range, and turns the status codes here
into its ValueErrors) and agree with the numpy formulation to rounding (≈ 1e-16; tests compare
them on random formations), not to the bit: numpy's products go through BLAS.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

OK, COINCIDE, COLLINEAR = 0, 1, 2
"""fk's status: a formation, two robots that coincide, or three on a line."""


@njit(cache=True)
def wrap(a):  # type: ignore[no-untyped-def]
    """An angle wrapped to (−π, π], as kinematics.wrap_angle."""
    w = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    return w + 2.0 * np.pi if w <= -np.pi else w


@njit(cache=True)
def rotation(phi, theta, psi):  # type: ignore[no-untyped-def]
    """Rz(ψ)·Ry(θ)·Rx(φ) (kinematics._rotation)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    rot = np.empty((3, 3))
    rot[0, 0], rot[0, 1], rot[0, 2] = cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf
    rot[1, 0], rot[1, 1], rot[1, 2] = sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf
    rot[2, 0], rot[2, 1], rot[2, 2] = -st, ct * sf, ct * cf
    return rot


@njit(cache=True)
def _norm3(x, y, z):  # type: ignore[no-untyped-def]
    return math.sqrt(x * x + y * y + z * z)


@njit(cache=True)
def _fixed_roll(rot, phi):  # type: ignore[no-untyped-def]
    """(θ, ψ) with Rz(ψ)Ry(θ)Rx(φ) = rot for a given φ: rot·Rx(φ)ᵀ = Rz(ψ)Ry(θ) =
    [[cψcθ, −sψ, cψsθ], [sψcθ, cψ, sψsθ], [−sθ, 0, cθ]]."""
    c, s = math.cos(phi), math.sin(phi)
    m20 = rot[2, 0]
    m22 = rot[2, 1] * s + rot[2, 2] * c           # rot·Rx(φ)ᵀ, its entries that are needed
    m01 = rot[0, 1] * c - rot[0, 2] * s
    m11 = rot[1, 1] * c - rot[1, 2] * s
    return math.atan2(-m20, m22), math.atan2(-m01, m11)


@njit(cache=True)
def _residual(angles, rot):  # type: ignore[no-untyped-def]
    r = rotation(angles[0], angles[1], angles[2])
    total = 0.0
    for i in range(3):
        for j in range(3):
            d = r[i, j] - rot[i, j]
            total += d * d
    return math.sqrt(total)


@njit(cache=True)
def euler_zyx(rot, near, has_near, lock_tolerance):  # type: ignore[no-untyped-def]
    """ZYX angles [φ θ ψ] with Rz(ψ)Ry(θ)Rx(φ) = rot, in the branch nearest `near`.

    Two triples give the same rotation: (φ, θ, ψ) and (φ+π, π−θ, ψ+π). Near gimbal lock only ψ∓φ is
    observable, so a third candidate keeps φ = φ_near and solves θ, ψ exactly (docs/design.md §5). Rule:
    among the candidates that reproduce rot within lock_tolerance (or the best one, if none does),
    take the one nearest `near` (squared wrapped distance), each angle unwrapped to within π of
    near's, so the output is continuous through θ = ±90°. At exact lock only the φ_near candidate
    reproduces rot. Without `near` (has_near False): principal branch, θ ∈ [−π/2, π/2], φ = 0 at
    gimbal lock.
    """
    cos_t = math.hypot(rot[0, 0], rot[1, 0])
    theta0 = math.atan2(-rot[2, 0], cos_t)
    phi0 = math.atan2(rot[2, 1], rot[2, 2])
    psi0 = math.atan2(rot[1, 0], rot[0, 0])
    out = np.empty(3)
    if not has_near:
        if cos_t < lock_tolerance:
            theta, psi = _fixed_roll(rot, 0.0)
            out[0], out[1], out[2] = wrap(0.0), wrap(theta), wrap(psi)
        else:
            out[0], out[1], out[2] = phi0, theta0, psi0
        return out
    cands = np.empty((3, 3))
    cands[0, 0], cands[0, 1], cands[0, 2] = phi0, theta0, psi0
    cands[1, 0], cands[1, 1], cands[1, 2] = phi0 + math.pi, math.pi - theta0, psi0 + math.pi
    theta, psi = _fixed_roll(rot, near[0])
    cands[2, 0], cands[2, 1], cands[2, 2] = near[0], theta, psi
    residuals = np.empty(3)
    for c in range(3):
        for k in range(3):
            cands[c, k] = near[k] + wrap(cands[c, k] - near[k])
    cands[2, 0] = near[0]
    for c in range(3):
        residuals[c] = _residual(cands[c], rot)
    admissible = max(lock_tolerance, residuals.min())
    best, best_d = -1, 0.0
    for c in range(3):
        if residuals[c] <= admissible:
            d = 0.0
            for k in range(3):
                d += (cands[c, k] - near[k]) ** 2
            if best < 0 or d < best_d:
                best, best_d = c, d
    out[:] = cands[best]
    return out


@njit(cache=True)
def forward(xv, near, has_near, degenerate_tolerance, lock_tolerance):  # type: ignore[no-untyped-def]
    """(q, status, i, j, size) of kinematics.forward for a validated ξ: status OK with q, or
    COINCIDE with robots i, j at distance `size`, or COLLINEAR with the triangle's |u×v|."""
    n = xv.shape[0]
    q = np.empty(n)
    pairs = ((0, 1), (0, 2), (1, 2))
    dists = np.empty(3)
    for k in range(3):
        i, j = pairs[k]
        dists[k] = _norm3(xv[3 * i] - xv[3 * j], xv[3 * i + 1] - xv[3 * j + 1], xv[3 * i + 2] - xv[3 * j + 2])
    scale = dists.max()
    for k in range(3):
        if dists[k] <= degenerate_tolerance * scale or scale == 0.0:
            return q, COINCIDE, pairs[k][0], pairs[k][1], dists[k]
    ux, uy, uz = xv[3] - xv[0], xv[4] - xv[1], xv[5] - xv[2]
    vx, vy, vz = xv[6] - xv[0], xv[7] - xv[1], xv[8] - xv[2]
    nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
    n_norm = _norm3(nx, ny, nz)
    if n_norm <= degenerate_tolerance * scale * scale:
        return q, COLLINEAR, 0, 0, n_norm
    cx, cy, cz = (xv[0] + xv[3] + xv[6]) / 3.0, (xv[1] + xv[4] + xv[7]) / 3.0, (xv[2] + xv[5] + xv[8]) / 3.0
    zx, zy, zz = nx / n_norm, ny / n_norm, nz / n_norm
    ex, ey, ez = xv[0] - cx, xv[1] - cy, xv[2] - cz
    along = ex * zx + ey * zy + ez * zz
    ex, ey, ez = ex - along * zx, ey - along * zy, ez - along * zz
    e_norm = _norm3(ex, ey, ez)
    ex, ey, ez = ex / e_norm, ey / e_norm, ez / e_norm
    rot = np.empty((3, 3))
    rot[0, 0], rot[1, 0], rot[2, 0] = ex, ey, ez
    rot[0, 1], rot[1, 1], rot[2, 1] = zy * ez - zz * ey, zz * ex - zx * ez, zx * ey - zy * ex
    rot[0, 2], rot[1, 2], rot[2, 2] = zx, zy, zz
    angles = euler_zyx(rot, near, has_near, lock_tolerance)
    q[0], q[1], q[2] = cx, cy, cz
    q[3], q[4], q[5] = angles[0], angles[1], angles[2]
    q[6], q[7] = dists[0], dists[1]
    q[8] = math.atan2(n_norm, ux * vx + uy * vy + uz * vz)
    for r in range(9, n, 3):
        dx, dy, dz = xv[r] - cx, xv[r + 1] - cy, xv[r + 2] - cz
        for k in range(3):
            q[r + k] = dx * rot[0, k] + dy * rot[1, k] + dz * rot[2, k]
    return q, OK, 0, 0, 0.0


@njit(cache=True)
def body_offsets(p, q, beta):  # type: ignore[no-untyped-def]
    """B (robots × xyz) and dB (p, q, β × robots × xyz) of kinematics._body_offsets."""
    c, s = math.cos(beta), math.sin(beta)
    m2 = p * p + q * q + 2.0 * p * q * c
    m = math.sqrt(m2)
    den = 3.0 * m
    num = np.zeros((3, 3))
    num[0, 0] = m2
    num[1, 0], num[1, 1] = q * q - 2.0 * p * p - p * q * c, 3.0 * p * q * s
    num[2, 0], num[2, 1] = p * p - 2.0 * q * q - p * q * c, -3.0 * p * q * s
    dnum = np.zeros((3, 3, 3))
    dnum[0, 0, 0] = 2.0 * p + 2.0 * q * c
    dnum[0, 1, 0], dnum[0, 1, 1] = -4.0 * p - q * c, 3.0 * q * s
    dnum[0, 2, 0], dnum[0, 2, 1] = 2.0 * p - q * c, -3.0 * q * s
    dnum[1, 0, 0] = 2.0 * q + 2.0 * p * c
    dnum[1, 1, 0], dnum[1, 1, 1] = 2.0 * q - p * c, 3.0 * p * s
    dnum[1, 2, 0], dnum[1, 2, 1] = -4.0 * q - p * c, -3.0 * p * s
    dnum[2, 0, 0] = -2.0 * p * q * s
    dnum[2, 1, 0], dnum[2, 1, 1] = p * q * s, 3.0 * p * q * c
    dnum[2, 2, 0], dnum[2, 2, 1] = p * q * s, -3.0 * p * q * c
    dm = ((p + q * c) / m, (q + p * c) / m, -p * q * s / m)
    b = num / den
    db = np.empty((3, 3, 3))
    for k in range(3):
        f = 3.0 * dm[k] / den
        for i in range(3):
            for j in range(3):
                db[k, i, j] = dnum[k, i, j] / den - b[i, j] * f
    return b, db


@njit(cache=True)
def _matmul3(a, b):  # type: ignore[no-untyped-def]
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@njit(cache=True)
def jacobian_inverse(qv):  # type: ignore[no-untyped-def]
    """J⁻¹(q) = ∂ξ/∂q (3N × 3N) of kinematics.jacobian_inverse, for a validated q."""
    phi, theta, psi = qv[3], qv[4], qv[5]
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cf, -sf], [0.0, sf, cf]])
    ry = np.array([[ct, 0.0, st], [0.0, 1.0, 0.0], [-st, 0.0, ct]])
    rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    drx = np.array([[0.0, 0.0, 0.0], [0.0, -sf, -cf], [0.0, cf, -sf]])
    dry = np.array([[-st, 0.0, ct], [0.0, 0.0, 0.0], [-ct, 0.0, -st]])
    drz = np.array([[-sp, -cp, 0.0], [cp, -sp, 0.0], [0.0, 0.0, 0.0]])
    rzy = _matmul3(rz, ry)
    rot = _matmul3(rzy, rx)
    d_rot = (_matmul3(rzy, drx), _matmul3(_matmul3(rz, dry), rx), _matmul3(_matmul3(drz, ry), rx))
    b, db = body_offsets(qv[6], qv[7], qv[8])
    n = qv.shape[0]
    jac = np.zeros((n, n))
    for i in range(3):
        for a in range(3):
            row = 3 * i + a
            jac[row, a] = 1.0
            for k in range(3):
                jac[row, 3 + k] = d_rot[k][a, 0] * b[i, 0] + d_rot[k][a, 1] * b[i, 1] + d_rot[k][a, 2] * b[i, 2]
                jac[row, 6 + k] = rot[a, 0] * db[k, i, 0] + rot[a, 1] * db[k, i, 1] + rot[a, 2] * db[k, i, 2]
    for r in range(9, n, 3):
        for a in range(3):
            jac[r + a, a] = 1.0
            for k in range(3):
                jac[r + a, 3 + k] = d_rot[k][a, 0] * qv[r] + d_rot[k][a, 1] * qv[r + 1] + d_rot[k][a, 2] * qv[r + 2]
                jac[r + a, r + k] = rot[a, k]
    return jac


@njit(cache=True)
def rotation_error(q_d, q):  # type: ignore[no-untyped-def]
    """Angle of R_dᵀR in [0, π] (kinematics.rotation_error)."""
    r_d, r = rotation(q_d[3], q_d[4], q_d[5]), rotation(q[3], q[4], q[5])
    m = _matmul3(r_d.T.copy(), r)
    sin_a = 0.5 * math.sqrt((m[2, 1] - m[1, 2]) ** 2 + (m[0, 2] - m[2, 0]) ** 2 + (m[1, 0] - m[0, 1]) ** 2)
    cos_a = 0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0)
    return math.atan2(sin_a, cos_a)


@njit(cache=True)
def layer_tick(xi, q_d, qd_dot, k1, k2, xi_dot_d, split,  # type: ignore[no-untyped-def]
               degenerate_tolerance, lock_tolerance):
    """One tick of formation.layer (eq. 5) from measured positions ξ: (ok, q, q̃, q̇_r, ξ̇_r, V, rot).

    ok is False when ξ is not finite or not a formation; the layer then asks kinematics.forward
    why. With `split` the feed-forward is the given ξ̇_d and J⁻¹(q) maps the feedback alone."""
    n = xi.shape[0]
    empty = np.empty(0)
    for k in range(n):
        if not math.isfinite(xi[k]):
            return False, empty, empty, empty, empty, 0.0, 0.0
    q, status, _, _, _ = forward(xi, q_d[3:6], True, degenerate_tolerance, lock_tolerance)
    if status != OK:
        return False, empty, empty, empty, empty, 0.0, 0.0
    q_tilde = q_d - q
    for k in range(3, 6):
        q_tilde[k] = wrap(q_tilde[k])
    feedback = k1 * np.tanh(k2 * q_tilde)
    q_dot_r = qd_dot + feedback
    jac = jacobian_inverse(q)
    mapped = feedback if split else q_dot_r
    xi_dot_r = np.empty(n)
    for r in range(n):
        total = 0.0
        for c in range(n):
            total += jac[r, c] * mapped[c]
        xi_dot_r[r] = total + xi_dot_d[r] if split else total
    lyapunov = 0.0
    for k in range(n):
        lyapunov += q_tilde[k] * q_tilde[k]
    return True, q, q_tilde, q_dot_r, xi_dot_r, 0.5 * lyapunov, rotation_error(q_d, q)
