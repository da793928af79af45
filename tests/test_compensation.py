"""The ground station's compensation layer: the latency lead and the adaptive compensation's
boundedness, learning and stability (the Routh bound in its docstring), on a PD vehicle model."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground_station.flight.compensation import AdaptationGains, AdaptiveCompensation, lead
from ground_station.flight.fleet import Target

DT = 0.02      # the formation layer's 50 Hz tick
KP, KD = 1.0, 2.0


def test_lead_is_first_order_in_the_delay_and_zero_delay_changes_nothing():
    tg = [Target((1.0, 2.0, 3.0), (0.5, -1.0, 0.0), (0.2, 0.0, -0.4), 0.3),
          Target((0.0, 0.0, 2.0), (1.0, 0.0, 0.0), None, -1.0)]
    assert lead(tg, 0.0) is tg
    out = lead(tg, 0.05)
    assert out[0].position == pytest.approx((1.025, 1.95, 3.0)) and out[0].velocity == pytest.approx((0.51, -1.0, -0.02))
    assert out[0].acceleration == tg[0].acceleration and out[0].yaw == 0.3
    assert out[1].position == pytest.approx((0.05, 0.0, 2.0)) and out[1].velocity == (1.0, 0.0, 0.0)


def _fly(comp: AdaptiveCompensation | None, seconds: float, disturbance=(0.3, -0.2, 0.1), lag_s: float = 0.0,
         reference=None, e0: float = 0.0):
    """One vehicle that tracks what it is sent with a PD loop on acceleration (k_p, k_d) under a
    constant disturbance acceleration, seeing its references `lag_s` late. Returns the
    position errors against the unsent reference at every tick, (ticks, 3)."""
    reference = reference or (lambda t: (np.zeros(3), np.zeros(3), np.zeros(3)))
    d = np.array(disturbance)
    p, v = np.full(3, e0), np.zeros(3)
    delay = max(0, round(lag_s / DT))
    sent: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    errors = []
    sub = 10
    for k in range(round(seconds / DT)):
        pr, vr, ar = reference(k * DT)
        errors.append(pr - p)
        if comp is not None:
            comp.update(pr[None], vr[None], ar[None], p[None], v[None])
            tg = comp.correct([Target(tuple(pr), tuple(vr), tuple(ar), 0.0)])[0]
            sent.append((np.array(tg.position), np.array(tg.velocity), np.array(tg.acceleration)))
        else:
            sent.append((pr, vr, ar))
        ps, vs, as_ = sent[max(0, len(sent) - 1 - delay)]
        for _ in range(sub):
            a = as_ + KP * (ps - p) + KD * (vs - v) + d
            v = v + a * DT / sub
            p = p + v * DT / sub
    return np.array(errors)


def test_a_constant_disturbance_is_learned_and_its_offset_vanishes():
    d = (0.3, -0.2, 0.1)
    bare = _fly(None, 30.0, d)
    comp = AdaptiveCompensation(1, DT)
    adapted = _fly(comp, 30.0, d)
    np.testing.assert_allclose(bare[-1], np.array(d) / -KP, rtol=1e-3)     # a PD loop's offset: d / k_p
    assert np.max(np.abs(adapted[-1])) < 0.01 * np.max(np.abs(bare[-1]))
    np.testing.assert_allclose(comp.bias[0], -np.array(d), atol=2e-3)


@pytest.mark.parametrize("gamma", [0.3, 3.0])
def test_the_routh_bound_separates_convergence_from_growth(gamma):
    """Error dynamics with the bias rule: s³ + k_d·s² + (k_p + γ)·s + γ·λ, stable iff
    λ < k_d·(1 + k_p/γ). Just inside the bound a start error decays, just outside it grows
    (until the projection bounds the bias: the parameters never leave their bounds)."""
    bound = KD * (1.0 + KP / gamma)
    ends = {}
    for lam in (0.8 * bound, 1.25 * bound):
        comp = AdaptiveCompensation(1, DT, AdaptationGains(lam=lam, gamma_bias=gamma, gamma_lag=0.0))
        e = _fly(comp, 120.0, disturbance=(0.0, 0.0, 0.0), e0=0.01)
        ends[lam] = np.max(np.abs(e[-500:, 0]))
        assert np.all(np.abs(comp.bias) <= comp.g.max_bias_m_s2)
    inside, outside = ends[0.8 * bound], ends[1.25 * bound]
    assert inside < 1e-2 * 0.01 and outside > 10 * 0.01, ends   # measured ≈ 2e-5 and 0.4-0.8 m


def test_a_lag_is_learned_and_lowers_the_tracking_error_of_a_moving_reference():
    w = 2 * math.pi / 10.0

    def circle(t):
        return (np.array([math.cos(w * t), math.sin(w * t), 0.0]),
                np.array([-w * math.sin(w * t), w * math.cos(w * t), 0.0]),
                np.array([-w * w * math.cos(w * t), -w * w * math.sin(w * t), 0.0]))

    bare = _fly(None, 120.0, (0.0, 0.0, 0.0), lag_s=0.2, reference=circle)
    comp = AdaptiveCompensation(1, DT)
    adapted = _fly(comp, 120.0, (0.0, 0.0, 0.0), lag_s=0.2, reference=circle)
    rms = lambda e: float(np.sqrt(np.mean(e[-1500:, :2] ** 2)))  # noqa: E731  (the last 30 s)
    assert rms(adapted) < 0.6 * rms(bare), (rms(adapted), rms(bare))          # measured 0.48
    assert np.all(np.abs(comp.lag[0, :2] - 0.2) < 0.06), comp.lag        # 0.25, 0.20: the bias takes a part


def test_parameters_stay_bounded_whatever_the_vehicle_does_and_bad_samples_teach_nothing():
    rng = np.random.default_rng(7)
    comp = AdaptiveCompensation(3, DT)
    g = comp.g
    for _ in range(5000):
        big = lambda: rng.normal(0.0, 50.0, (3, 3))  # noqa: E731  (a vehicle far off and flung about)
        comp.update(big(), big(), big(), big(), big())
        assert np.all(np.abs(comp.bias) <= g.max_bias_m_s2) and np.all((comp.lag >= 0) & (comp.lag <= g.max_lag_s))
    before_bias, before_lag = comp.bias.copy(), comp.lag.copy()
    v = np.zeros((3, 3))
    v[1] = math.nan                                   # vehicle 2's velocity is unknown this tick
    comp.update(np.ones((3, 3)), np.ones((3, 3)), np.ones((3, 3)), np.zeros((3, 3)), v)
    assert np.all(np.isfinite(comp.bias)) and np.all(np.isfinite(comp.lag))
    np.testing.assert_array_equal(comp.bias[1], before_bias[1])
    np.testing.assert_array_equal(comp.lag[1], before_lag[1])
    assert not np.array_equal(comp.bias[0], before_bias[0])   # the others still learn
