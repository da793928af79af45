"""Desired formation q_d(t) as closed-form time functions, with exact derivatives.

Each of the 3N formation variables (paper eqs. 2-4, and each further robot's place in the
formation frame, formation.kinematics) is
    offset + rate·t + Σ A·sin(ω t + φ),
which writes every paper mission (section V) exactly and differentiates in closed form, so the
formation layer's feed-forward q̇_d (eq. 5) never carries finite-difference noise.
Units: metres for x_F y_F z_F p_F q_F, radians for φ_F θ_F ψ_F β_F, seconds, rad/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VARIABLES: tuple[str, ...] = (
    "x_F", "y_F", "z_F", "phi_F", "theta_F", "psi_F", "p_F", "q_F", "beta_F",
)
"""Order of q = [x_F y_F z_F φ_F θ_F ψ_F p_F q_F β_F] in every array."""

SHAPE_VARIABLES: tuple[str, ...] = ("p_F", "q_F", "beta_F")

MAX_ROBOTS = 32
"""The largest formation a mission may name (the fleet's sysids and ports are sized for it)."""


def variables(robots: int = 3) -> tuple[str, ...]:
    """Names of q for a formation of `robots` ≥ 3: VARIABLES, then x4_F y4_F z4_F … zN_F (robot k's
    position in the formation frame, m)."""
    if not 3 <= robots <= MAX_ROBOTS:
        raise ValueError(f"a formation has 3 to {MAX_ROBOTS} robots, got {robots}")
    return VARIABLES + tuple(f"{axis}{k}_F" for k in range(4, robots + 1) for axis in "xyz")




@dataclass(frozen=True)
class Sinusoid:
    """A·sin(ω t + φ): amplitude (variable's unit), omega (rad/s), phase (rad)."""

    amplitude: float
    omega: float
    phase: float = 0.0


@dataclass(frozen=True)
class TimeFunction:
    """offset + rate·t + Σ sinusoids, for one formation variable."""

    offset: float = 0.0
    rate: float = 0.0
    sinusoids: tuple[Sinusoid, ...] = ()


class FormationTrajectory:
    """The 3N time functions, evaluated together as arrays for speed."""

    def __init__(self, functions: dict[str, TimeFunction], robots: int = 3) -> None:
        self.robots = robots
        self.variables = variables(robots)
        unknown = set(functions) - set(self.variables)
        if unknown:
            raise ValueError(f"not variables of a {robots}-robot formation: {', '.join(sorted(unknown))}")
        self.functions = {v: functions.get(v, TimeFunction()) for v in self.variables}
        f = [self.functions[v] for v in self.variables]
        self._offset = np.array([fn.offset for fn in f])
        self._rate = np.array([fn.rate for fn in f])
        terms = [(i, s) for i, fn in enumerate(f) for s in fn.sinusoids]
        self._amp = np.array([s.amplitude for _, s in terms])
        self._omega = np.array([s.omega for _, s in terms])
        self._phase = np.array([s.phase for _, s in terms])
        # (M, 3N) one-hot: sums each sinusoid into its variable with one matrix product.
        self._to_var = np.zeros((len(terms), len(self.variables)))
        for k, (i, _) in enumerate(terms):
            self._to_var[k, i] = 1.0

    def evaluate(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈), each (T, 3N), at times ts (T,) in seconds; no clamping."""
        t = np.asarray(ts, dtype=float).reshape(-1, 1)
        arg = self._omega * t + self._phase                       # (N, M)
        s, c = np.sin(arg), np.cos(arg)
        q = self._offset + self._rate * t + (self._amp * s) @ self._to_var
        dq = np.broadcast_to(self._rate, q.shape) + (self._amp * self._omega * c) @ self._to_var
        ddq = (-self._amp * self._omega**2 * s) @ self._to_var
        return q, dq, ddq
