"""Between the formation layer and the vehicles: corrections to what is sent (docs/design.md §5.5).

Two parts: the latency lead (always) and, with `--compensation adaptive`, a per-vehicle
adaptive compensation of its tracking bias and lag.

A setpoint leaves the ground station now and acts one uplink delay τ later; leading it by τ to
first order — position + velocity·τ, velocity + acceleration·τ — makes it right for the moment
it arrives (the error left is ½·a·τ², 0.05 mm at 50 ms on the paper's missions). τ is what
the fleet estimates of the way to the vehicles from what it received.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ground_station.flight.fleet import Target


def lead(targets: list[Target], tau_s: float) -> list[Target]:
    """Targets for `tau_s` seconds from now (unchanged when tau_s is 0)."""
    if tau_s <= 0.0:
        return targets
    out = []
    for tg in targets:
        acc = tg.acceleration or (0.0, 0.0, 0.0)
        out.append(Target(position=tuple(p + v * tau_s for p, v in zip(tg.position, tg.velocity)),
                          velocity=tuple(v + a * tau_s for v, a in zip(tg.velocity, acc)),
                          acceleration=tg.acceleration, yaw=tg.yaw))
    return out


# ----- adaptive dynamic compensation (the paper's future work) --------------------------------------
@dataclass(frozen=True)
class AdaptationGains:
    """λ (1/s) mixes position into the tracking error s = ė + λ·e; γ_b (1/s²·… ) and γ_τ set how
    fast the bias and the lag are learned; the bounds keep both physical (projection)."""

    lam: float = 1.0
    gamma_bias: float = 0.3
    gamma_lag: float = 2.0
    max_bias_m_s2: float = 2.0      # ≈ g·tan(11.5°): a quadrotor's tilt authority, with margin
    max_lag_s: float = 0.5


class AdaptiveCompensation:
    """Per vehicle and axis, learns what its closed loop does to the references it gets and
    corrects them (the adaptive dynamic compensation the paper names as future work, §V–VI).

    Model, seen from the ground station: the vehicle tracks its references with an unknown
    acceleration bias b (drag, wind, thrust error) and an unknown lag τ. Sent instead of
    (p, v, a): (p + τ̂·v, v + τ̂·a, a + b̂). With s = (v_ref − v) + λ·(p_ref − p) the
    parameters follow the gradient rule of model-reference adaptive control, θ̂' = γ·φ·s
    (φ = 1 for b, φ = a_ref for τ), projected onto their bounds, so they stay bounded whatever
    the vehicle does; for a vehicle that tracks acceleration with a PD loop (k_p, k_d) the error
    dynamics with the bias rule are s³ + k_d·s² + (k_p + γ)·s + γ·λ, stable for
    λ < k_d·(1 + k_p/γ) (Routh) — the tests check it on the simulated fleet."""

    def __init__(self, n: int, dt: float, gains: AdaptationGains = AdaptationGains()) -> None:
        self.g, self.dt = gains, dt
        self.bias = np.zeros((n, 3))
        self.lag = np.zeros((n, 3))

    def update(self, p_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray, p: np.ndarray, v: np.ndarray) -> None:
        """One mission tick: references as the formation layer made them, measured p and v (n, 3).
        A component that is not finite (a vehicle not heard this tick) teaches nothing."""
        g = self.g
        s = (v_ref - v) + g.lam * (p_ref - p)
        s = np.where(np.isfinite(s) & np.isfinite(a_ref), s, 0.0)
        a_ref = np.where(np.isfinite(a_ref), a_ref, 0.0)
        self.bias = np.clip(self.bias + g.gamma_bias * s * self.dt, -g.max_bias_m_s2, g.max_bias_m_s2)
        self.lag = np.clip(self.lag + g.gamma_lag * s * a_ref * self.dt, 0.0, g.max_lag_s)

    def correct(self, targets: list[Target]) -> list[Target]:
        """The targets to send instead: (p + τ̂·v, v + τ̂·a, a + b̂) per vehicle."""
        out = []
        for tg, b, tau in zip(targets, self.bias.tolist(), self.lag.tolist()):
            acc = tg.acceleration or (0.0, 0.0, 0.0)
            out.append(Target(position=tuple(p + t * v for p, v, t in zip(tg.position, tg.velocity, tau)),
                              velocity=tuple(v + t * a for v, a, t in zip(tg.velocity, acc, tau)),
                              acceleration=tuple(a + bb for a, bb in zip(acc, b)), yaw=tg.yaw))
        return out

    def state(self) -> dict[str, list]:
        """What was learned, per vehicle (for the report)."""
        return {"bias_m_s2": np.round(self.bias, 4).tolist(), "lag_s": np.round(self.lag, 4).tolist()}
