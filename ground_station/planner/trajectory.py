"""Desired formation q_d(t) as closed-form time functions, with exact derivatives.

Each of the nine formation variables (paper eqs. 2-4) is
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
    """The nine time functions, evaluated together as arrays for speed."""

    def __init__(self, functions: dict[str, TimeFunction]) -> None:
        self.functions = {v: functions.get(v, TimeFunction()) for v in VARIABLES}
        f = [self.functions[v] for v in VARIABLES]
        self._offset = np.array([fn.offset for fn in f])
        self._rate = np.array([fn.rate for fn in f])
        terms = [(i, s) for i, fn in enumerate(f) for s in fn.sinusoids]
        self._amp = np.array([s.amplitude for _, s in terms])
        self._omega = np.array([s.omega for _, s in terms])
        self._phase = np.array([s.phase for _, s in terms])
        # (M, 9) one-hot: sums each sinusoid into its variable with one matrix product.
        self._to_var = np.zeros((len(terms), len(VARIABLES)))
        for k, (i, _) in enumerate(terms):
            self._to_var[k, i] = 1.0

    def evaluate(self, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, q̈), each (N, 9), at times ts (N,) in seconds; no clamping."""
        t = np.asarray(ts, dtype=float).reshape(-1, 1)
        arg = self._omega * t + self._phase                       # (N, M)
        s, c = np.sin(arg), np.cos(arg)
        q = self._offset + self._rate * t + (self._amp * s) @ self._to_var
        dq = np.broadcast_to(self._rate, q.shape) + (self._amp * self._omega * c) @ self._to_var
        ddq = (-self._amp * self._omega**2 * s) @ self._to_var
        return q, dq, ddq
