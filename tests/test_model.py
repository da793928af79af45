"""ArDrone model (docs/design.md §6): hover equilibrium, integrator, motors, firmware loops, ground, wind.

Everything here runs the real pure functions of vehicle_sitl.dynamics.model / vehicle_sitl.vehicle; the
expected values are derived from the physical constants (or an independent reference
integrator), never copied from a previous run.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from vehicle_sitl.control.controller import DEFAULT_GAINS, AxisGains, Gains, Setpoint
from vehicle_sitl.dynamics.model import (
    ArDroneParams,
    Firmware,
    G,
    ModelError,
    State,
    Wind,
    derivative,
    ground_contact,
    hover_state,
    model_error_percent,
    rk4_step,
    with_drag,
)
from vehicle_sitl.vehicle import SimVehicle

P = ArDroneParams()
NO_WIND = (0.0, 0.0, 0.0)
# docs/design.md §6 gains without the controller's integral term
NO_INTEGRAL = Gains(x=AxisGains(0.5, 2.0), y=AxisGains(0.5, 2.0), z=AxisGains(5.0, 2.0),
                    psi=AxisGains(1.0, 2.5), disturbance_tau_s=0.0)
FW_HZ = 200.0


# --------------------------------------------------------------------------- helpers

def motor_coeffs(pp: ArDroneParams = P) -> tuple[float, float, float]:
    """(a, b, c) of Jm W' = -a W + b V - c W^2, written out from docs/design.md §6."""
    return pp.bm + pp.km * pp.kb / pp.res, pp.km / pp.res, pp.ct / pp.gear


def motor_steady_state(v: float, pp: ArDroneParams = P) -> float:
    """Positive root of -a W + b V - c W^2 = 0."""
    a, b, c = motor_coeffs(pp)
    return (-a + math.sqrt(a * a + 4.0 * c * b * v)) / (2.0 * c)


def firmware_run(ud, seconds: float, start: State | None = None, pp: ArDroneParams = P) -> np.ndarray:
    """Firmware loops + RK4 physics at 200 Hz with constant commands; rows are states (t = k/200)."""
    fw = Firmware(pp, rate_hz=FW_HZ)
    s = start or hover_state(z=20.0, params=pp)
    h = 1.0 / FW_HZ
    rows = [tuple(s)]
    for _ in range(round(seconds * FW_HZ)):
        v = fw.voltages(s, ud)
        s = State(*rk4_step(s, h, v, NO_WIND, pp))
        rows.append(tuple(s))
    return np.array(rows)


def first_crossing(t: np.ndarray, x: np.ndarray, level: float) -> float:
    """First time x reaches level (linear interpolation between samples)."""
    k = int(np.argmax(x >= level))
    assert x[k] >= level, "level never reached"
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - x[k - 1]) / (x[k] - x[k - 1]) * (t[k] - t[k - 1]))


def sim_vehicle(state: State, sp: Setpoint | None, seconds: float, *, armed: bool = True,
                wind: Wind | None = None, params: ArDroneParams | None = None,
                gains: Gains = DEFAULT_GAINS) -> tuple[SimVehicle, np.ndarray]:
    v = SimVehicle(state=state, params=params, wind=wind, gains=gains)
    v.arm(armed)
    v.setpoint = sp
    rows = []
    while v.time + 0.5 * v.rates.physics_dt < seconds:
        v.step()
        rows.append((v.time, *v.state))
    return v, np.array(rows)


# --------------------------------------------------------------------------- hover

def test_hover_constants_from_params():
    w0 = P.w0
    assert w0 == pytest.approx(math.sqrt(P.m * G / (4.0 * P.cf)), rel=1e-15)
    assert abs(w0 - 361.4) < 0.1
    # four rotors carry the weight
    assert 4.0 * P.cf * w0 ** 2 == pytest.approx(P.m * G, rel=1e-12)
    # V0 solves the motor equation Jm W' = -(Bm + Km Kb/R) W + (Km/R) V - (Ct/r) W^2 = 0 at W0
    a, b, c = motor_coeffs()
    assert P.v0 == pytest.approx((a * w0 + c * w0 * w0) / b, rel=1e-12)
    assert motor_steady_state(P.v0) == pytest.approx(w0, rel=1e-10)
    assert 0.0 < P.v0 < P.v_bat


@pytest.mark.parametrize("psi", [0.0, 1.0, -2.5])
def test_hover_is_an_equilibrium(psi):
    s = hover_state(x=1.0, y=-2.0, z=3.0, psi=psi)
    d = derivative(s, (P.v0,) * 4, NO_WIND, P)
    assert len(d) == 16
    assert max(abs(x) for x in d) < 1e-9, d
    # and one off-hover voltage breaks it (the test can fail)
    d2 = derivative(s, (P.v0 + 0.1, P.v0, P.v0, P.v0), NO_WIND, P)
    assert abs(d2[12]) > 1.0


def test_firmware_zero_command_at_hover_gives_v0():
    fw = Firmware(P, rate_hz=FW_HZ)
    s = hover_state(z=2.0, psi=0.3)
    for _ in range(5):  # first call primes the derivative memory, later ones use it
        assert fw.voltages(s, (0.0, 0.0, 0.0, 0.0)) == pytest.approx((P.v0,) * 4, abs=1e-12)


def test_sim_vehicle_holds_hover_for_10s():
    x0 = (1.5, -0.7, 4.0)
    v, rows = sim_vehicle(hover_state(*x0), Setpoint(position=x0), 10.0)
    assert v.time == pytest.approx(10.0, abs=1e-9)
    err = np.linalg.norm(rows[:, 1:4] - np.array(x0), axis=1)
    assert err.max() < 1e-3, err.max()


# --------------------------------------------------------------------------- integrator

W0 = P.w0
S_TUMBLE = State(x=0.3, y=-0.2, z=5.0, vx=0.4, vy=-0.1, vz=0.2,
                 phi=0.15, theta=-0.1, psi=0.7, p=0.3, q=-0.2, r=0.4,
                 w1=W0 - 10.0, w2=W0 + 5.0, w3=W0 - 3.0, w4=W0 + 8.0)
V_UNEQUAL = (P.v0 + 0.010, P.v0 - 0.005, P.v0 + 0.004, P.v0 - 0.008)
T_INT = 2.0


def _reference(h: float, rtol: float, atol: float, method: str = "DOP853") -> np.ndarray:
    n = round(T_INT / h)
    sol = solve_ivp(lambda t, y: derivative(y, V_UNEQUAL, NO_WIND, P), (0.0, T_INT), list(S_TUMBLE),
                    method=method, rtol=rtol, atol=atol, t_eval=np.arange(n + 1) * h)
    assert sol.success
    return sol.y.T


def _fixed_step(h: float, euler: bool = False) -> np.ndarray:
    s = list(S_TUMBLE)
    rows = [s]
    for _ in range(round(T_INT / h)):
        if euler:
            s = [a + h * b for a, b in zip(s, derivative(s, V_UNEQUAL, NO_WIND, P))]
        else:
            s = rk4_step(s, h, V_UNEQUAL, NO_WIND, P)
        rows.append(s)
    return np.array(rows)


def _errors(traj: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    e = np.abs(traj - ref)
    return {"pos": float(e[:, 0:3].max()), "ang": float(e[:, 6:9].max()), "w": float(e[:, 12:16].max())}


def test_rk4_matches_high_accuracy_reference():
    h = 1.0 / 200.0
    ref = _reference(h, 1e-10, 1e-12)
    # the manoeuvre is non-trivial: it tumbles and travels metres in 2 s
    assert np.abs(ref[-1, 6:9] - np.array(S_TUMBLE[6:9])).max() > 0.3
    assert np.linalg.norm(ref[-1, 0:3] - np.array(S_TUMBLE[0:3])) > 1.0
    # the reference itself is far more accurate than the bounds (checked against a tighter one)
    tight = _reference(h, 1e-13, 1e-14)
    ref_err = np.abs(tight - ref)
    assert ref_err[:, :12].max() < 1e-7 and ref_err[:, 12:].max() < 1e-5
    rk4 = _errors(_fixed_step(h), ref)
    euler = _errors(_fixed_step(h, euler=True), ref)
    print(f"\nRK4 h=5ms errors: {rk4}\nEuler h=5ms errors: {euler}")
    assert rk4["pos"] < 1e-6
    assert rk4["ang"] < 1e-6
    assert rk4["w"] < 1e-4
    # forward Euler at the same step is orders of magnitude worse (why the model uses RK4)
    assert euler["pos"] > 1e3 * rk4["pos"]
    assert euler["ang"] > 1e3 * rk4["ang"]
    assert euler["w"] > 1e3 * rk4["w"]


def test_rk4_is_fourth_order():
    # a tighter reference so that its own error does not mask the h/2 run
    errs = []
    for h in (1.0 / 200.0, 1.0 / 400.0):
        errs.append(_errors(_fixed_step(h), _reference(h, 1e-13, 1e-14)))
    ratios = {k: errs[0][k] / errs[1][k] for k in errs[0]}
    print(f"\nRK4 errors h=5ms {errs[0]}, h=2.5ms {errs[1]}, ratios {ratios}")
    for k, ratio in ratios.items():
        assert 8.0 < ratio < 32.0, (k, ratio)


# --------------------------------------------------------------------------- motors

def test_motor_voltage_step_time_constant():
    v1 = P.v0 + 0.5
    w_ss = motor_steady_state(v1)
    a, _, _ = motor_coeffs()
    tau = P.jm / a
    assert tau == pytest.approx(0.03, abs=0.002)
    h = 1e-3
    s = list(hover_state(z=10.0))
    t, w = [0.0], [s[12]]
    for k in range(1, 501):
        s = rk4_step(s, h, (v1,) * 4, NO_WIND, P)
        t.append(k * h)
        w.append(s[12])
    t, w = np.array(t), np.array(w)
    assert w_ss > P.w0 + 10.0
    frac = (w - P.w0) / (w_ss - P.w0)
    t63 = first_crossing(t, frac, 1.0 - math.exp(-1.0))
    print(f"\nmotor step: W_ss={w_ss:.3f} rad/s, tau={tau:.4f} s, 63% at {t63:.4f} s")
    assert abs(t63 - tau) < 0.2 * tau
    assert abs(w[-1] - w_ss) < 1e-3          # 0.5 s = 16 tau
    assert np.all(np.diff(w) >= 0.0)         # first-order, no overshoot
    assert np.allclose(s[12:16], [w[-1]] * 4)


# --------------------------------------------------------------------------- firmware loops

@pytest.mark.parametrize("axis", ["roll", "pitch"])
def test_attitude_loop_step(axis):
    ref = math.radians(7.5)
    ud = (0.5, 0.0, 0.0, 0.0) if axis == "roll" else (0.0, -0.5, 0.0, 0.0)
    idx, other = (6, 7) if axis == "roll" else (7, 6)
    rows = firmware_run(ud, 8.0)
    t = np.arange(len(rows)) / FW_HZ
    ang = rows[:, idx]
    t63 = first_crossing(t, ang, (1.0 - math.exp(-1.0)) * ref)
    print(f"\n{axis}: 63% of 7.5 deg at {t63:.3f} s, final {math.degrees(ang[-1]):.4f} deg, "
          f"peak {math.degrees(ang.max()):.4f} deg")
    assert 0.7 <= t63 <= 1.4
    assert abs(ang[-1] / ref - 1.0) < 0.1
    assert np.abs(rows[:, other]).max() < 1e-6  # no cross-coupling into the other tilt axis
    vx, vy = rows[-1, 3], rows[-1, 4]
    if axis == "pitch":
        # +theta accelerates toward +x (ENU); y stays put
        assert vx > 1.0 and rows[-1, 0] > 1.0
        assert abs(vy) < 1e-6
    else:
        # +phi accelerates toward -y
        assert vy < -1.0 and rows[-1, 1] < -1.0
        assert abs(vx) < 1e-6


def test_attitude_loop_sign_is_symmetric():
    up = firmware_run((0.5, -0.5, 0.0, 0.0), 4.0)
    down = firmware_run((-0.5, 0.5, 0.0, 0.0), 4.0)
    assert up[-1, 6] > 0.0 and up[-1, 7] > 0.0
    assert np.allclose(up[:, 6:8], -down[:, 6:8], atol=1e-9)


def test_vertical_speed_loop():
    rows = firmware_run((0.0, 0.0, 0.5, 0.0), 5.0)
    print(f"\nUd3=0.5: vz final {rows[-1, 5]:.5f}, peak {rows[:, 5].max():.5f}")
    assert abs(rows[-1, 5] - 0.5) < 0.05 * 0.5
    for u3 in (1.0, -1.0):
        full = firmware_run((0.0, 0.0, u3, 0.0), 5.0)
        peak = np.abs(full[:, 5]).max()
        print(f"Ud3={u3}: |vz| peak {peak:.5f}")
        assert abs(full[-1, 5] - u3 * P.max_vz) < 0.05 * P.max_vz
        assert peak <= 1.05 * P.max_vz  # the PD + motor lag overshoots only a little
        # commands beyond the range are clipped: Ud3 = 3 flies exactly like Ud3 = 1
        beyond = firmware_run((0.0, 0.0, 3.0 * u3, 0.0), 5.0)
        assert np.array_equal(beyond, full)


@pytest.mark.parametrize("u4", [-0.5, 0.5])
def test_yaw_rate_loop(u4):
    rows = firmware_run((0.0, 0.0, 0.0, u4), 10.0)
    rates = np.array([State(*r).euler_rates()[2] for r in rows])
    want = -u4 * P.max_yaw_rate  # psi_rate_ref = -Ud4 * 100 deg/s
    print(f"\nUd4={u4}: yaw rate final {math.degrees(rates[-1]):.3f} deg/s")
    assert abs(rates[-1] - want) < 0.05 * abs(want)
    assert np.sign(rows[-1, 8]) == np.sign(want)
    assert np.abs(rows[:, 6:8]).max() < 1e-6


# --------------------------------------------------------------------------- ground

def test_ground_contact_clamps_only_when_descending():
    below = [0.0] * 16
    below[2], below[5], below[6], below[11] = -0.01, -0.3, 0.2, 0.5
    out, on = ground_contact(below)
    assert on and out[2] == 0.0 and out[5] == 0.0 and out[6] == 0.0 and out[11] == 0.0
    airborne = list(below)
    airborne[2] = 0.01
    out, on = ground_contact(airborne)
    assert not on and out == airborne


def test_disarmed_vehicle_rests_on_ground():
    v, rows = sim_vehicle(State(), None, 3.0, armed=False)
    assert v.on_ground
    assert np.all(rows[:, 3] == 0.0)
    # even with rotors spinning at hover speed when power is cut
    v, rows = sim_vehicle(hover_state(), Setpoint(position=(0.0, 0.0, 1.0)), 3.0, armed=False)
    assert np.all(rows[:, 3] == 0.0) and v.on_ground
    assert v.state.w1 < 0.2 * P.w0  # the rotors spun down


def test_armed_idle_stays_on_ground_and_setpoint_lifts_off():
    v, rows = sim_vehicle(State(), None, 2.0)
    assert np.all(rows[:, 3] == 0.0) and v.on_ground
    v, rows = sim_vehicle(State(), Setpoint(position=(0.0, 0.0, 1.0)), 10.0)
    assert rows[:, 3].min() >= 0.0
    assert not v.on_ground
    assert rows[:, 3].max() > 0.95
    assert abs(v.state.z - 1.0) < 0.05


# --------------------------------------------------------------------------- wind

def _wind_series(w: Wind, n: int, dt: float = 0.005) -> np.ndarray:
    return np.array([w.step(dt) for _ in range(n)])


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2 ** 31), sigma=st.floats(0.05, 3.0))
def test_gusts_reproducible_per_seed(seed, sigma):
    a = _wind_series(Wind(mean=(1.0, 0.0, 0.0), gust_sigma=sigma, seed=seed), 200)
    b = _wind_series(Wind(mean=(1.0, 0.0, 0.0), gust_sigma=sigma, seed=seed), 200)
    c = _wind_series(Wind(mean=(1.0, 0.0, 0.0), gust_sigma=sigma, seed=seed + 1), 200)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert np.abs(a - np.array([1.0, 0.0, 0.0])).max() > 0.0


def test_gust_statistics_match_sigma():
    sigma = 0.8
    g = _wind_series(Wind(gust_sigma=sigma, tau_s=2.0, seed=7), 40000, dt=0.05)  # 2000 s
    assert np.abs(g.mean(axis=0)).max() < 0.25 * sigma
    assert np.allclose(g.std(axis=0), sigma, rtol=0.15)
    # first-order Gauss-Markov: correlation after tau is about 1/e
    lag = round(2.0 / 0.05)
    corr = np.corrcoef(g[:-lag, 0], g[lag:, 0])[0, 1]
    assert abs(corr - math.exp(-1.0)) < 0.15
    assert _wind_series(Wind(mean=(0.3, -0.2, 0.1)), 10).tolist() == [[0.3, -0.2, 0.1]] * 10


@pytest.mark.parametrize("gains", ["observer", "integral", "no_integral"])
def test_mean_wind_pushes_downwind_with_drag(gains):
    drag, wx = 0.17, 0.5
    pp = with_drag(P, drag)
    x0 = (0.0, 0.0, 5.0)
    g = {"observer": DEFAULT_GAINS, "integral": dataclasses.replace(DEFAULT_GAINS, disturbance_tau_s=0.0),
         "no_integral": NO_INTEGRAL}[gains]
    v, rows = sim_vehicle(hover_state(*x0, params=pp), Setpoint(position=x0), 40.0,
                          wind=Wind(mean=(wx, 0.0, 0.0)), params=pp, gains=g)
    dev = rows[:, 1:4] - np.array(x0)
    peak = dev[np.argmax(np.linalg.norm(dev, axis=1))]
    offset = dev[-1, 0]
    # without an integral term the P term k1 tanh(k2 e) must supply drag*wind/m (x gains 0.5, 2)
    predicted = math.atanh(drag * wx / (pp.m * 0.5)) / 2.0
    print(f"\n[{gains}] mean wind {wx} m/s, drag {drag}: peak {peak[0]:.4f} m, steady x offset "
          f"{offset:.5f} m (P-only prediction {predicted:.4f})")
    assert np.linalg.norm(dev, axis=1).max() < 0.3
    assert abs(rows[-1, 4]) < 1e-3 and abs(dev[-1, 1]) < 1e-3   # settled, no cross-wind drift
    if gains == "observer":                                    # the drag is measured and fed forward
        assert 0.0 < peak[0] < 0.04 and abs(offset) < 1e-3       # only the first second of it shows
        return
    assert peak[0] > 0.05                                     # pushed downwind
    if gains == "no_integral":
        assert offset == pytest.approx(predicted, rel=0.2)     # steady offset downwind
    else:
        assert 0.0 <= offset < 0.01                            # the integral term removes the bias


def test_wind_has_no_effect_without_drag():
    x0 = (0.0, 0.0, 5.0)
    sp = Setpoint(position=(1.0, -1.0, 6.0))
    _, calm = sim_vehicle(hover_state(*x0), sp, 5.0)
    _, windy = sim_vehicle(hover_state(*x0), sp, 5.0, wind=Wind(mean=(3.0, -2.0, 0.5), gust_sigma=2.0, seed=3))
    assert np.array_equal(calm, windy)
    # ... while with drag the same wind does change the flight
    pp = with_drag(P, 0.17)
    _, dragged = sim_vehicle(hover_state(*x0, params=pp), sp, 5.0, params=pp,
                             wind=Wind(mean=(3.0, -2.0, 0.5), gust_sigma=2.0, seed=3))
    assert np.abs(dragged[:, 1:4] - calm[:, 1:4]).max() > 0.01


def test_a_vehicle_at_rest_disarmed_stays_bit_for_bit_and_flies_when_armed():
    """Disarmed on the ground with its rotors stopped, a step leaves the state exactly as it was,
    so SimVehicle skips the arithmetic (docs/design.md §6): time still advances, nothing else
    moves; disarmed in the air it falls; armed it flies as a vehicle that never rested."""
    resting, fresh = SimVehicle(hover_state(x=1.0, y=2.0)), SimVehicle(hover_state(x=1.0, y=2.0))
    for v in (resting, fresh):
        v.state = v.state._replace(w1=0.0, w2=0.0, w3=0.0, w4=0.0)
    start = resting.state
    resting.advance(2002)                    # whole controller periods (7 steps), as `fresh` starts at one
    assert resting.state == start and resting.time == pytest.approx(10.01)
    for v in (resting, fresh):
        v.arm(True)
        v.setpoint = Setpoint(position=(1.0, 2.0, 1.0), velocity=(0.0, 0.0, 0.0), yaw=0.0)
        v.advance(1400)
    assert resting.state == fresh.state and resting.state.z == pytest.approx(1.0, abs=0.05)
    falling = SimVehicle(hover_state(z=5.0))
    falling.advance(100)
    assert falling.state.z < 4.9


def test_model_errors_are_seeded_per_vehicle_and_bounded():
    """Each of mass, thrust and drag uniform in ±PCT (1000 vehicles span it and average 0); the
    same seed draws the same plant; 0 % is the nominal model; a bad percentage is refused."""
    draws = np.array([dataclasses.astuple(ModelError.drawn(5.0, seed)) for seed in range(1000)])
    assert np.abs(draws).max() <= 0.05 and np.abs(draws).max() > 0.049
    assert np.abs(draws.mean(axis=0)).max() < 4 * 0.05 / math.sqrt(3 * 1000)
    assert ModelError.drawn(5.0, 7) == ModelError.drawn(5.0, 7) != ModelError.drawn(5.0, 8)
    assert ModelError.drawn(0.0, 7) == ModelError() and ModelError().plant(P) == P
    for bad in (-1.0, 100.0, math.nan):
        with pytest.raises(ValueError, match="model error"):
            ModelError.drawn(bad, 0)
    assert model_error_percent(None, ideal_sensors=True) == 0.0
    assert model_error_percent(None, ideal_sensors=False) == 5.0 and model_error_percent(2.0, True) == 2.0


def test_the_physics_flies_the_erred_plant_and_the_autopilot_keeps_the_nominal_model():
    """+5 % mass, −5 % thrust coefficient: the firmware's hover voltage is the nominal one, so
    the vehicle sinks until its loops make up the 10 % of thrust it lacks; the disturbance
    observer finds it as a downward disturbance of 1.05/0.95 − 1 of g; it still holds its
    altitude."""
    err = ModelError(mass=0.05, thrust=-0.05, drag=0.1)
    plant = err.plant(with_drag(P, 0.17))
    assert (plant.m, plant.cf, plant.drag) == pytest.approx((P.m * 1.05, P.cf * 0.95, 0.17 * 1.1))
    v = SimVehicle(hover_state(z=1.0), params=with_drag(P, 0.17), model_error=err)
    nominal = SimVehicle(hover_state(z=1.0), params=with_drag(P, 0.17))
    assert v.params == nominal.params and v._firmware.constants == nominal._firmware.constants
    for u in (v, nominal):
        u.arm(True)
        u.setpoint = Setpoint(position=(0.0, 0.0, 1.0), velocity=(0.0, 0.0, 0.0), yaw=0.0)
    v.advance(200)
    nominal.advance(200)
    assert v.state.z < nominal.state.z - 0.005                     # it sank first
    v.advance(4000)
    lacking = 1.05 / 0.95 - 1.0          # what the nominal model's thrust misses of the weight it lifts
    assert v.observer.value[2] == pytest.approx(-lacking * G, rel=0.02)
    assert v.state.z == pytest.approx(1.0, abs=0.005)
