"""Dryden turbulence (vehicle_sitl.dynamics.turbulence): the standard's intensities and scales, the forming
filters' statistics, seeding, and the wind each vehicle flies in."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import welch

from vehicle_sitl.dynamics.model import vehicle_wind
from vehicle_sitl.dynamics.turbulence import DrydenParameters, DrydenTurbulence

DT = 0.005


def _series(t: DrydenTurbulence, n: int) -> np.ndarray:
    return np.array([t.step() for _ in range(n)])


def test_low_altitude_parameters_are_the_standards():
    # MIL-F-8785C at h = 10 ft (our floor) with W20 = 15 kt (light): sigma_w = 0.1 W20 = 1.5 kt,
    # sigma_u = sigma_w / (0.177 + 0.00823)^0.4, L_u = 10 ft / (0.18523)^1.2, L_w = 10 ft.
    kt = 0.514444
    p = DrydenParameters.low_altitude(15 * kt, 2.0)
    assert p.sigma_w == pytest.approx(1.5 * kt)
    assert p.sigma_u == p.sigma_v == pytest.approx(1.5 * kt / 0.18523 ** 0.4, rel=1e-4)
    assert p.length_w == pytest.approx(3.048) and p.length_u == pytest.approx(3.048 / 0.18523 ** 1.2, rel=1e-4)
    high = DrydenParameters.low_altitude(15 * kt, 100 * 0.3048)      # 100 ft: larger scales, smaller ratio
    assert high.length_w == pytest.approx(30.48) and high.sigma_u / high.sigma_w < p.sigma_u / p.sigma_w


def test_each_component_has_the_standards_intensity_and_correlation():
    t = DrydenTurbulence("light", (3.0, 0.0, 0.0), DT, seed=1)
    g = _series(t, 400_000)                                            # 2000 s
    p = t.params
    np.testing.assert_allclose(g.std(axis=0), [p.sigma_u, p.sigma_v, p.sigma_w], rtol=0.075)
    u = g[:, 0] - g[:, 0].mean()
    lag = round(p.length_u / 3.0 / DT)                                  # T_u = L_u / V
    assert np.mean(u[:-lag] * u[lag:]) / u.var() == pytest.approx(math.exp(-1), abs=0.05)


def test_vertical_spectrum_has_drydens_shape():
    t = DrydenTurbulence("moderate", (2.0, 0.0, 0.0), DT, seed=2)
    w = _series(t, 400_000)[:, 2]
    f, psd = welch(w, fs=1 / DT, nperseg=8192)
    big_l, v = t.params.length_w, 2.0
    om = 2 * math.pi * f
    shape = (1 + 3 * (big_l * om / v) ** 2) / (1 + (big_l * om / v) ** 2) ** 2     # Dryden's Φ_w(ω) shape
    band = (f > 0.02) & (f < 5.0)
    ratio = psd[band] / shape[band]
    assert np.std(np.log(ratio)) < 0.15                                 # the measured PSD follows the shape
    assert np.exp(np.log(ratio).mean()) * np.trapezoid(shape, f) == pytest.approx(w.var(), rel=0.15)


def test_gusts_are_developed_from_the_start_and_seeded():
    first = np.array([DrydenTurbulence("light", (3.0, 0.0, 0.0), DT, seed=s).step() for s in range(1500)])
    p = DrydenParameters.low_altitude(3.0, 2.0)
    assert first.std(axis=0) == pytest.approx([p.sigma_u, p.sigma_v, p.sigma_w], rel=0.11)
    a = _series(DrydenTurbulence("light", (3.0, 0.0, 0.0), DT, seed=7), 100)
    b = _series(DrydenTurbulence("light", (3.0, 0.0, 0.0), DT, seed=7), 100)
    c = _series(DrydenTurbulence("light", (3.0, 0.0, 0.0), DT, seed=8), 100)
    assert np.array_equal(a, b) and not np.allclose(a, c)


def test_along_wind_component_follows_the_wind_direction():
    north = _series(DrydenTurbulence("light", (0.0, 3.0, 0.0), DT, seed=3), 20_000)
    east = _series(DrydenTurbulence("light", (3.0, 0.0, 0.0), DT, seed=3), 20_000)
    np.testing.assert_allclose(north[:, 1], east[:, 0], atol=1e-12)    # u: along the wind
    np.testing.assert_allclose(north[:, 0], -east[:, 1], atol=1e-12)   # v: 90° to its left


def test_levels_scale_with_the_mean_wind_and_bad_input_is_refused():
    light = DrydenTurbulence("light", (2.0, 0.0, 0.0), DT, seed=0).params
    severe = DrydenTurbulence("severe", (2.0, 0.0, 0.0), DT, seed=0).params
    assert severe.sigma_w == pytest.approx(3 * light.sigma_w) and severe.length_u == light.length_u
    with pytest.raises(ValueError, match="needs a mean wind"):
        DrydenTurbulence("light", (0.0, 0.0, 0.0), DT, seed=0)
    with pytest.raises(ValueError, match="none, light, moderate, severe"):
        DrydenTurbulence("gale", (2.0, 0.0, 0.0), DT, seed=0)


def test_each_vehicle_flies_its_own_wind_unless_shared():
    def series(sysid: int, shared: bool) -> np.ndarray:
        w = vehicle_wind(5, sysid, shared, (1.0, 0.0, 0.0), 0.5, 2.0, "light", DT)
        return np.array([w.step(DT) for _ in range(400)])
    assert not np.allclose(series(1, False), series(2, False))
    assert np.array_equal(series(1, True), series(2, True))
    assert np.array_equal(series(2, False), series(2, False))           # the same seed, the same wind
    calm = vehicle_wind(5, 1, False, (1.0, 0.0, 0.0), 0.0, 2.0, "none", DT)
    assert calm.turbulence is None and calm.step(DT) == (1.0, 0.0, 0.0)
