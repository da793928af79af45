"""Formation control law (paper section IV-B, eq. 5, with the group's tanh saturation).

    q̃   = q_d − q                       (angles wrapped, kinematics.error)
    q̇_r = q̇_d + K1·tanh(K2·q̃)           (eq. 5; K1·K2 plays the role of κ for small errors)
    ξ̇_r = J⁻¹(q)·q̇_r                    (J⁻¹ = ∂ξ/∂q at the MEASURED formation)

With perfect velocity tracking q̇ = q̇_r, so dq̃/dt = −K1·tanh(K2·q̃) and V = ½q̃ᵀq̃ has
V̇ = −q̃ᵀK1·tanh(K2·q̃) < 0 for q̃ ≠ 0 (the paper's Lyapunov argument; saturation keeps the sign).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ground_station.formation.kinematics import (
    _as_formation,
    _as_vector,
    error,
    forward,
    inverse,
    jacobian_inverse,
    rotation_error,
)

FloatArray = NDArray[np.float64]

FD_STEP = 1e-5
"""Norm of the q-step used to differentiate J⁻¹ along q̇_d (central difference, error ~1e-10)."""


def _gain_size(*values: ArrayLike) -> int:
    """3N of gains given as scalars (broadcast: the paper's nine) or vectors of 3N, N ≥ 3."""
    sizes = {np.shape(v)[0] for v in values if np.ndim(v) == 1}
    if len(sizes) == 1:
        (size,) = sizes
        if size >= 9 and size % 3 == 0:
            return size
    return 9          # scalars; anything else _gain_vector refuses, naming the shape it needs


def _gain_vector(value: ArrayLike, name: str, size: int) -> FloatArray:
    try:
        vec = np.array(np.broadcast_to(np.asarray(value, dtype=float), (size,)))
    except ValueError as exc:
        raise ValueError(f"gain {name} must be a scalar or have shape (3N,), N >= 3: {exc}") from exc
    if not np.all(np.isfinite(vec)) or np.any(vec <= 0.0):
        raise ValueError(f"gain {name} must be finite and > 0 (positive definite), got {vec}")
    vec.setflags(write=False)
    return vec


@dataclass(frozen=True, eq=False)
class Gains:
    """Diagonal gains of eq. (5): K1 (rate limit per variable, unit/s) and K2 (1/unit). Scalars
    broadcast to the paper's nine variables; `for_variables` sizes them for N robots."""

    k1: FloatArray
    k2: FloatArray

    def __post_init__(self) -> None:
        size = _gain_size(self.k1, self.k2)
        object.__setattr__(self, "k1", _gain_vector(self.k1, "k1", size))
        object.__setattr__(self, "k2", _gain_vector(self.k2, "k2", size))

    def for_variables(self, n: int) -> "Gains":
        """These gains for a formation of n = 3N variables: a further robot's coordinates in the
        formation frame (metres, like p_F and q_F) take p_F's gains unless given."""
        size = len(self.k1)
        if size == n:
            return self
        if size != 9 or n < 9 or n % 3:
            raise ValueError(f"gains for {size} variables cannot serve a formation of {n}")
        extend = np.full(n - 9, 1.0)
        return Gains(np.concatenate((self.k1, self.k1[6] * extend)), np.concatenate((self.k2, self.k2[6] * extend)))


@dataclass(frozen=True, eq=False)
class FormationCommand:
    """Per-robot setpoints for the robot layer, plus the formation-level diagnostics."""

    xi_d: FloatArray  # (3N,) position setpoints ik(q_d)
    xi_dot_r: FloatArray  # (3N,) velocity references J⁻¹(q)·q̇_r
    xi_ddot_ff: FloatArray  # (3N,) acceleration feed-forward d²/dt² ik(q_d(t))
    q_dot_r: FloatArray  # (3N,) formation rate reference of eq. (5)
    q_tilde: FloatArray  # (3N,) formation error, angles wrapped
    lyapunov: float  # V = ½ q̃ᵀq̃
    rot_error: float  # angle of R_dᵀR (rad): judge orientation by this near gimbal lock


def measure(xi: ArrayLike, q_d: ArrayLike) -> FloatArray:
    """Measured formation q = fk(ξ) in the Euler branch nearest the desired q_d (docs/design.md §5)."""
    return forward(xi, near=q_d)


def _jinv_rate(q_d: FloatArray, qd_dot: FloatArray) -> FloatArray:
    """(dJ⁻¹/dt)·q̇_d = second directional derivative of ik along q̇_d, by central difference of
    the analytic J⁻¹ (step of norm FD_STEP, shrunk so the shape stays valid)."""
    speed = float(np.linalg.norm(qd_dot))
    if speed == 0.0:
        return np.zeros(len(q_d))
    h = FD_STEP / speed
    # Keep p, q > 0 and β inside (0, π) at both evaluation points.
    margins = np.array([q_d[6], q_d[7], q_d[8], math.pi - q_d[8]])
    rates = np.abs(qd_dot[[6, 7, 8, 8]])
    with np.errstate(divide="ignore"):
        limits = np.where(rates > 0.0, 0.5 * margins / rates, np.inf)
    h = min(h, float(limits.min()))
    dj = (jacobian_inverse(q_d + h * qd_dot) - jacobian_inverse(q_d - h * qd_dot)) / (2.0 * h)
    return dj @ qd_dot


def control(
    q_d: ArrayLike,
    qd_dot: ArrayLike,
    qd_ddot: ArrayLike,
    q: ArrayLike,
    gains: Gains,
) -> FormationCommand:
    """One step of the formation control layer (eq. 5); pure function of its inputs.

    q is the measured formation, from measure(ξ_measured, q_d). The feed-forward is
    ξ̈_ff = J⁻¹(q_d)·q̈_d + (dJ⁻¹(q_d)/dt)·q̇_d, the exact second derivative of ik(q_d(t)) up to the
    ~1e-10 central-difference error of its second term."""
    qd = _as_formation(q_d, "q_d")
    n = len(qd)
    qd1 = _as_vector(qd_dot, n, "qd_dot")
    qd2 = _as_vector(qd_ddot, n, "qd_ddot")
    qm = _as_vector(q, n, "q")
    gains = gains.for_variables(n)

    q_tilde = error(qd, qm)
    q_dot_r = qd1 + gains.k1 * np.tanh(gains.k2 * q_tilde)
    xi_dot_r = jacobian_inverse(qm) @ q_dot_r
    xi_ddot_ff = jacobian_inverse(qd) @ qd2 + _jinv_rate(qd, qd1)
    return FormationCommand(
        xi_d=inverse(qd),
        xi_dot_r=xi_dot_r,
        xi_ddot_ff=xi_ddot_ff,
        q_dot_r=q_dot_r,
        q_tilde=q_tilde,
        lyapunov=0.5 * float(q_tilde @ q_tilde),
        rot_error=rotation_error(qd, qm),
    )
