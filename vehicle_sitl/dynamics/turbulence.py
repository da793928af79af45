"""Dryden turbulence, low-altitude form (MIL-F-8785C §3.7.2; MIL-HDBK-1797 §3.7.1.2).

Gust velocities along the mean wind (u), across it (v) and vertical (w) come from white noise
through Dryden's forming filters, with the standard's low-altitude intensities and scales:

    σ_w = 0.1·W20,   σ_u = σ_v = σ_w / (0.177 + 0.000823·h)^0.4
    L_w = h,          L_u = L_v = h / (0.177 + 0.000823·h)^1.2          (h in ft, 10 ≤ h ≤ 1000)
    H_u(s) ∝ 1 / (1 + (L_u/V)·s),   H_v,w(s) ∝ (1 + √3·(L/V)·s) / (1 + (L/V)·s)²

W20 is the wind speed at 20 ft. The standard names light, moderate and severe turbulence by
W20 = 15, 30 and 45 kt; a quadrotor flies in far lighter winds, so the levels here keep that
1 : 2 : 3 ratio but scale from the mean wind the user gives (`--wind`): W20 = level × |mean|.
Below 10 ft (our 2 m missions) the 10-ft values hold, as the standard's floor. V, the speed at
which the frozen turbulence field passes a hovering vehicle, is the mean wind speed (Taylor's
hypothesis). Each filter is discretised exactly at the physics step and normalised so that its
output has exactly the standard's σ; all arithmetic per step is scalar (no numpy on the hot
path). docs/design.md §6.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_discrete_lyapunov

LEVELS = {"none": 0.0, "light": 1.0, "moderate": 2.0, "severe": 3.0}
"""W20 as a multiple of the mean wind speed (the standard's 15 : 30 : 45 kt ratio)."""

FT = 0.3048
MIN_ALTITUDE_FT = 10.0
MIN_AIRSPEED_M_S = 0.5     # below it the frozen-field time scales L/V would be unbounded


@dataclass(frozen=True)
class DrydenParameters:
    """Intensities (m/s) and scale lengths (m) of the three gust components."""

    sigma_u: float
    sigma_v: float
    sigma_w: float
    length_u: float
    length_v: float
    length_w: float

    @classmethod
    def low_altitude(cls, w20_m_s: float, altitude_m: float) -> "DrydenParameters":
        h = max(MIN_ALTITUDE_FT, altitude_m / FT)
        k = 0.177 + 0.000823 * h
        sigma_w = 0.1 * w20_m_s
        sigma_uv = sigma_w / k ** 0.4
        length_uv = h / k ** 1.2 * FT
        return cls(sigma_uv, sigma_uv, sigma_w, length_uv, length_uv, h * FT)

    def as_dict(self) -> dict[str, float]:
        return {k: round(v, 4) for k, v in self.__dict__.items()}


class _Filter:
    """One forming filter y = C·x, x' = A·x + B·n (n unit white noise), exactly discretised:
    x_{k+1} = Φ·x_k + L·n_k with L·Lᵀ the integrated noise covariance (Van Loan), C scaled so
    that the stationary output standard deviation is `sigma`."""

    def __init__(self, a: np.ndarray, b: np.ndarray, c: np.ndarray, sigma: float, dt: float) -> None:
        n = len(a)
        m = np.zeros((2 * n, 2 * n))                   # Van Loan: expm([[-A, BBᵀ], [0, Aᵀ]]·dt)
        m[:n, :n], m[:n, n:], m[n:, n:] = -a, np.outer(b, b), a.T
        e = expm(m * dt)
        phi = e[n:, n:].T
        q = phi @ e[:n, n:]
        p = solve_discrete_lyapunov(phi, q)
        c = c * (sigma / math.sqrt(float(c @ p @ c))) if sigma > 0 else c * 0.0
        self.phi = phi.tolist()
        self.low = np.linalg.cholesky(q).tolist()
        self.c = c.tolist()
        self._p_low = np.linalg.cholesky(p).tolist()
        self.x = [0.0] * n

    def start(self, rng: random.Random) -> None:
        """A state drawn from the stationary distribution: the gusts are already developed at t = 0."""
        z = [rng.gauss(0.0, 1.0) for _ in self.x]
        self.x = [sum(r[j] * z[j] for j in range(len(z))) for r in self._p_low]

    def step(self, gauss) -> float:
        """Advance one step with unit normal draws from `gauss()`; the output (m/s). Unrolled for
        the one- and two-state filters: this runs every physics step."""
        x, phi, low, c = self.x, self.phi, self.low, self.c
        if len(x) == 1:
            x0 = phi[0][0] * x[0] + low[0][0] * gauss()
            self.x = [x0]
            return c[0] * x0
        z0, z1 = gauss(), gauss()
        x0 = phi[0][0] * x[0] + phi[0][1] * x[1] + low[0][0] * z0
        x1 = phi[1][0] * x[0] + phi[1][1] * x[1] + low[1][0] * z0 + low[1][1] * z1
        self.x = [x0, x1]
        return c[0] * x0 + c[1] * x1


def _first_order(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.array([[-1.0 / t]]), np.array([1.0 / t]), np.array([1.0])


def _second_order(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(1 + √3·T·s) / (1 + T·s)² in controllable canonical form."""
    a = np.array([[0.0, 1.0], [-1.0 / t ** 2, -2.0 / t]])
    return a, np.array([0.0, 1.0 / t ** 2]), np.array([1.0, math.sqrt(3.0) * t])


class DrydenTurbulence:
    """Seeded Dryden gusts in ENU (m/s) for one vehicle, one physics step at a time."""

    def __init__(self, level: str, mean_wind_enu: tuple[float, float, float], dt: float, seed: int | str,
                 altitude_m: float = 2.0) -> None:
        if level not in LEVELS:
            raise ValueError(f"turbulence must be one of {', '.join(LEVELS)}, got {level!r}")
        speed = math.hypot(mean_wind_enu[0], mean_wind_enu[1])
        if LEVELS[level] > 0 and speed <= 0:
            raise ValueError(f"turbulence {level!r} needs a mean wind: Dryden's low-altitude intensities "
                             "scale with the wind speed at 20 ft (give --wind MEAN > 0)")
        self.level = level
        self.params = DrydenParameters.low_altitude(LEVELS[level] * speed, altitude_m)
        v = max(speed, MIN_AIRSPEED_M_S)
        p = self.params
        self._along = (mean_wind_enu[0] / speed, mean_wind_enu[1] / speed) if speed > 0 else (1.0, 0.0)
        self._rng = random.Random(seed)
        self._gauss = lambda: self._rng.gauss(0.0, 1.0)
        self._u = _Filter(*_first_order(p.length_u / v), p.sigma_u, dt)
        self._v = _Filter(*_second_order(p.length_v / v), p.sigma_v, dt)
        self._w = _Filter(*_second_order(p.length_w / v), p.sigma_w, dt)
        for f in (self._u, self._v, self._w):
            f.start(self._rng)

    @property
    def active(self) -> bool:
        return LEVELS[self.level] > 0

    def step(self) -> tuple[float, float, float]:
        """The gust velocity (ENU, m/s) for the next physics step."""
        gauss = self._gauss
        u, v, w = self._u.step(gauss), self._v.step(gauss), self._w.step(gauss)
        cx, cy = self._along
        return cx * u - cy * v, cy * u + cx * v, w
