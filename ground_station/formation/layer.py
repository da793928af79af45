"""The formation control layer on a mission's control-tick grid (paper section IV-B, docs/design.md §5).

Every tick j (time t_j = j / rate_hz of mission time) the layer turns measured robot positions ξ
into per-robot setpoints:

    q   = fk(ξ) in the Euler branch nearest q_d(t_j)        (controller.measure)
    q̃   = q_d − q (angles wrapped)                           (kinematics.error)
    q̇_r = q̇_d + K1·tanh(K2·q̃)                                (eq. 5, saturated)
    ξ̇_r = J⁻¹(q)·q̇_r                                          (velocity setpoints)
    ξ_d = ik(q_d),  ξ̈_ff = d²/dt² ik(q_d(t))                  (position, acceleration setpoints)

With jacobian="measured" (default) this is exactly controller.control (a test checks it tick by
tick). jacobian="desired" splits ξ̇_r = J⁻¹(q_d)·q̇_d + J⁻¹(q)·K1·tanh(K2·q̃): the feed-forward
part becomes the exact desired robot velocity d/dt ik(q_d(t)), the feedback part is unchanged.
The two agree to O(|q̃|·|q̇_d|), but near θ_F = ±90° only the second is well conditioned: there
the split of the measured rotation between φ and ψ is unobservable, so with any position noise
the measured φ, ψ jump between ticks by angles far above the noise, and ∂ξ/∂θ at the measured q
(the direction J⁻¹(q)·θ̇_d pushes the robots) turns with them — a one-tick velocity spike of
~|b|·θ̇_d (on line-pitch with millimetre noise). The φ̃ and ψ̃ feedback terms cancel each other
there, as they should.

The only other difference from controller.control is that
the parts that depend on the mission alone (q_d, q̇_d, q̈_d, ξ_d, ξ̈_ff) are evaluated for all ticks
before flight in one vectorised pass, and the rest of a tick (fk, q̃, eq. 5, J⁻¹) is one
compiled call (formation.kernels.layer_tick). Nothing here knows whether the robots
are simulated.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from ground_station.formation import kernels
from ground_station.formation.batch import feedforward_many, inverse_many, jacobian_inverse_many
from ground_station.formation.controller import FormationCommand, Gains, measure
from ground_station.formation.flown import flown_formation
from ground_station.formation.kinematics import DEGENERATE_TOLERANCE, LOCK_TOLERANCE, jacobian_inverse


class DesiredFormation(Protocol):
    """What the layer needs of a mission (planner.mission.Mission has it): q_d(t) and its
    derivatives, the gains and the rates. A protocol, so the formation layer does not depend on
    the planner."""

    duration_s: float
    control_rate_hz: float
    gains: Gains

    def desired_many(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


class FormationLayer:
    """Formation control of one mission on the tick grid t_j = j·dt, j = 0 … n_ticks − 1.

    `gains` overrides the mission's; `feedforward`
    False sends no acceleration (the paper's plain law: ξ_d and ξ̇_r only); `jacobian` chooses
    where the feed-forward q̇_d is mapped to robot velocities ("measured": eq. 5 as written,
    J⁻¹(q)·q̇_d; "desired": J⁻¹(q_d)·q̇_d, smooth through gimbal lock — see the module doc)."""

    JACOBIANS = ("measured", "desired")

    def __init__(self, mission: DesiredFormation, rate_hz: float | None = None, duration_s: float | None = None,
                 feedforward: bool = True, gains: Gains | None = None,
                 jacobian: str = "measured") -> None:
        if jacobian not in self.JACOBIANS:
            raise ValueError(f"jacobian must be one of {self.JACOBIANS}, got {jacobian!r}")
        self.mission = mission
        self.jacobian = jacobian
        self.rate_hz = float(rate_hz or mission.control_rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.duration_s = float(mission.duration_s if duration_s is None else duration_s)
        self.feedforward = feedforward
        g = gains if gains is not None else mission.gains
        self.k1, self.k2 = g.k1, g.k2
        self.n_ticks = int(math.floor(self.duration_s * self.rate_hz + 1e-9)) + 1
        self.ts = np.arange(self.n_ticks) * self.dt
        self.q_d, self.qd_dot, self.qd_ddot = mission.desired_many(self.ts)
        self.xi_d = inverse_many(self.q_d)
        self.xi_ddot_ff = (feedforward_many(self.q_d, self.qd_dot, self.qd_ddot) if feedforward
                           else np.zeros_like(self.xi_d))
        self.xi_dot_d = (np.einsum("nij,nj->ni", jacobian_inverse_many(self.q_d), self.qd_dot)
                         if jacobian == "desired" else None)

    def formation(self, j: int, xi: np.ndarray) -> np.ndarray:
        """q = fk(ξ) in the branch nearest q_d at tick j (for evaluation from other positions)."""
        return measure(xi, self.q_d[j])

    def desired_motion(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ξ_d, ξ̇_d, ξ̈_d), each (n, 3), at tick j (clamped to the mission; zero rates past its
        end): where each vehicle should be and how it should move, to join the mission there."""
        j_c = min(max(j, 0), self.n_ticks - 1)
        inside = 0 <= j < self.n_ticks
        xi_dot = jacobian_inverse(self.q_d[j_c]) @ self.qd_dot[j_c] if inside else np.zeros_like(self.xi_d[j_c])
        acc = self.xi_ddot_ff[j_c] if inside else np.zeros_like(self.xi_d[j_c])
        return self.xi_d[j_c].reshape(-1, 3), xi_dot.reshape(-1, 3), acc.reshape(-1, 3)

    def step(self, j: int, xi: np.ndarray) -> tuple[np.ndarray, FormationCommand]:
        """(q, command) at tick j from measured positions ξ (3N,); ValueError if ξ is degenerate.

        One compiled call (formation.kernels.layer_tick); when it finds ξ unusable,
        kinematics.forward says why."""
        q_d = self.q_d[j]
        xi = np.asarray(xi, dtype=float)
        split = self.xi_dot_d is not None
        ok, q, q_tilde, q_dot_r, xi_dot_r, lyapunov, rot = kernels.layer_tick(
            xi, q_d, self.qd_dot[j], self.k1, self.k2, self.xi_dot_d[j] if split else self.xi_d[j], split,
            DEGENERATE_TOLERANCE, LOCK_TOLERANCE) if xi.shape == q_d.shape else (False,) + (None,) * 6
        if not ok:
            measure(xi, q_d)                    # raises, naming what is wrong with ξ
            raise ValueError(f"robot positions at tick {j} are not a formation")
        return q, FormationCommand(
            xi_d=self.xi_d[j],
            xi_dot_r=xi_dot_r,
            xi_ddot_ff=self.xi_ddot_ff[j],
            q_dot_r=q_dot_r,
            q_tilde=q_tilde,
            lyapunov=lyapunov,
            rot_error=rot,
        )

    def warm_up(self) -> None:
        """Compile the formation kernels (or load them from numba's cache) before a flight's clock
        starts: a first compile holds the GIL for seconds, and met at the mission's first tick it
        once stopped mlcs fly's setpoints, keep-alive included, that long."""
        self.step(0, self.xi_d[0])
        measure(self.xi_d[0], self.q_d[0])
        jacobian_inverse(self.q_d[0])
        robots = len(self.xi_d[0]) // 3
        if robots > 3:                      # a corner lost, the rest flying on: the report's fit
            flown_formation(self.xi_d[0], np.arange(robots) > 0, self.q_d[0], self.xi_d[0])
