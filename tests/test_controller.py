"""Underactuated position controller (docs/design.md §6) flown on the real SimVehicle.

Physics and firmware at 200 Hz, controller every 7th step (28.6 Hz, the ArDrone's ~30 Hz
command rate). The only stand-in used is a *wrapper* around the real control() that flips one
command sign, to show that the sign convention of docs/design.md §6 matters.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import vehicle_sitl.vehicle as vehicle_mod
from vehicle_sitl.control.controller import DEFAULT_GAINS, AxisGains, Gains, Setpoint, control
from vehicle_sitl.dynamics.model import ArDroneParams, State, hover_state
from vehicle_sitl.vehicle import SimVehicle

P = ArDroneParams()
# the paper's law alone (docs/design.md §6 gains, no integral term): the "ideal simulation" baseline
NO_INTEGRAL = Gains(x=AxisGains(0.5, 2.0), y=AxisGains(0.5, 2.0), z=AxisGains(5.0, 2.0),
                    psi=AxisGains(1.0, 2.5), disturbance_tau_s=0.0)
GAIN_SETS = {"default": DEFAULT_GAINS, "no_integral": NO_INTEGRAL}


def fly(state: State, setpoint, seconds: float, gains: Gains = DEFAULT_GAINS):
    """Fly a SimVehicle; setpoint is a Setpoint or a function of time. Returns (vehicle, t, states, commands)."""
    v = SimVehicle(state=state, gains=gains)
    v.arm(True)
    fn = setpoint if callable(setpoint) else (lambda _t: setpoint)
    t, rows, cmds = [], [], []
    while v.time + 0.5 * v.rates.physics_dt < seconds:
        v.setpoint = fn(v.time)
        v.step()
        t.append(v.time)
        rows.append(tuple(v.state))
        cmds.append(v.commands)
    return v, np.array(t), np.array(rows), np.array(cmds)


def wrap(a):
    return (np.asarray(a) + math.pi) % (2.0 * math.pi) - math.pi


# --------------------------------------------------------------------------- convergence

@pytest.mark.parametrize("gains", list(GAIN_SETS), ids=list(GAIN_SETS))
def test_setpoint_tracking_converges(gains):
    target = (2.0, -1.0, 3.0)
    v, t, rows, _ = fly(hover_state(), Setpoint(position=target, yaw=1.0), 20.0, GAIN_SETS[gains])
    err = math.dist(v.state[:3], target)
    yaw_err = abs(float(wrap(v.state.psi - 1.0)))
    overshoot_x = rows[:, 0].max() - target[0]
    print(f"\n[{gains}] after 20 s: position error {err * 1e3:.3f} mm, yaw error {yaw_err:.2e} rad, "
          f"x overshoot {overshoot_x:.3f} m")
    assert yaw_err < 0.01
    assert err < 5e-3
    assert overshoot_x < 0.2 * target[0]  # no large windup overshoot on a 2 m step


def test_position_only_setpoint_stops_the_vehicle():
    w0 = P.w0
    moving = State(x=0.5, y=0.2, z=5.0, vx=0.5, vy=-0.3, vz=0.2, w1=w0, w2=w0, w3=w0, w4=w0)
    v, _, rows, _ = fly(moving, Setpoint(position=(1.0, 0.0, 5.0)), 20.0)
    speed = np.linalg.norm(rows[:, 3:6], axis=1)
    assert speed[-1] < 1e-3
    assert np.abs(speed[-200:]).max() < 2e-3           # it stays stopped
    assert math.dist(v.state[:3], (1.0, 0.0, 5.0)) < 0.01


@pytest.mark.parametrize("gains", list(GAIN_SETS), ids=list(GAIN_SETS))
def test_velocity_only_setpoint_tracks_velocity_and_drifts(gains):
    want = np.array([0.5, -0.3, 0.2])
    v, t, rows, _ = fly(hover_state(z=5.0), Setpoint(velocity=tuple(want)), 10.0, GAIN_SETS[gains])
    vel = rows[-1, 3:6]
    print(f"\n[{gains}] velocity-only after 10 s: {vel}")
    assert np.all(np.abs(vel - want) <= 0.05 * np.abs(want)), vel
    # position is not held: it keeps moving at the commanded velocity
    k5 = int(np.searchsorted(t, 5.0))
    travelled = rows[-1, 0:3] - rows[k5, 0:3]
    assert np.all(np.abs(travelled - want * (t[-1] - t[k5])) < 0.25 * np.abs(want) * (t[-1] - t[k5]))
    assert np.all(np.sign(rows[-1, 0:3] - np.array([0.0, 0.0, 5.0])) == np.sign(want))


@pytest.mark.parametrize("gains", list(GAIN_SETS), ids=list(GAIN_SETS))
def test_mixed_position_xy_velocity_z(gains):
    sp = Setpoint(position=(1.0, 1.0, None), velocity=(None, None, 0.3))
    v, t, rows, _ = fly(hover_state(z=5.0), sp, 20.0, GAIN_SETS[gains])
    print(f"\n[{gains}] xy error after 20 s {math.dist(v.state[:2], (1.0, 1.0)) * 1e3:.2f} mm, vz {v.state.vz:.4f}")
    assert math.dist(v.state[:2], (1.0, 1.0)) < 0.01
    assert abs(v.state.vz - 0.3) < 0.05 * 0.3
    k10 = int(np.searchsorted(t, 10.0))
    assert rows[-1, 2] - rows[k10, 2] == pytest.approx(0.3 * (t[-1] - t[k10]), rel=0.05)  # climbing


# --------------------------------------------------------------------------- limits

# (start altitudes keep the vehicle clear of the ground for the 15 s runs)
AGGRESSIVE = [
    ("20 m step up", hover_state(z=1.0), Setpoint(position=(20.0, -20.0, 21.0), yaw=3.0)),
    ("20 m step down", hover_state(z=50.0), Setpoint(position=(-20.0, 20.0, 30.0), yaw=-3.0)),
    ("fast velocity", hover_state(z=50.0), Setpoint(velocity=(15.0, -15.0, -5.0))),
    ("fast velocity fixed yaw", hover_state(z=50.0, psi=1.0), Setpoint(velocity=(-15.0, 15.0, 5.0), yaw=1.0)),
    ("big acceleration", hover_state(z=50.0), Setpoint(position=(None, None, 50.0), acceleration=(8.0, -8.0, None))),
]


@pytest.mark.parametrize("gains", list(GAIN_SETS), ids=list(GAIN_SETS))
@pytest.mark.parametrize("start,sp", [a[1:] for a in AGGRESSIVE], ids=[a[0] for a in AGGRESSIVE])
def test_limits_honoured_during_aggressive_setpoints(start, sp, gains):
    _, _, rows, cmds = fly(start, sp, 15.0, GAIN_SETS[gains])
    tilt = np.degrees(np.abs(rows[:, 6:8])).max()
    vz = np.abs(rows[:, 5]).max()
    print(f"\nmax tilt {tilt:.2f} deg, max |vz| {vz:.4f} m/s, max |Ud| {np.abs(cmds).max(axis=0)}")
    assert np.all(np.isfinite(rows))
    assert tilt <= 15.0 + 1.0
    assert vz <= P.max_vz * 1.05
    assert np.all(np.abs(cmds) <= 1.0)


def test_acceleration_setpoint_saturates_tilt_at_15_degrees():
    # 8 m/s^2 asks for ~39 deg of tilt: the command clips to 1 and the firmware flies 15 deg
    _, _, rows, cmds = fly(hover_state(z=30.0),
                           Setpoint(position=(None, None, 30.0), acceleration=(8.0, 0.0, None)), 8.0)
    assert cmds[-1, 1] == -1.0                                   # Ud2 = -theta_d/15deg, clipped
    assert math.degrees(rows[-1, 7]) == pytest.approx(15.0, abs=0.5)


finite = st.floats(-1e4, 1e4, allow_nan=False)
opt = st.one_of(st.none(), finite)
states = st.builds(
    State,
    x=finite, y=finite, z=st.floats(0.0, 1e3), vx=st.floats(-50, 50), vy=st.floats(-50, 50),
    vz=st.floats(-50, 50), phi=st.floats(-1.5, 1.5), theta=st.floats(-1.5, 1.5),
    psi=st.floats(-20.0, 20.0), p=st.floats(-20, 20), q=st.floats(-20, 20), r=st.floats(-20, 20),
    w1=st.floats(0, 800), w2=st.floats(0, 800), w3=st.floats(0, 800), w4=st.floats(0, 800))
setpoints = st.builds(
    Setpoint,
    position=st.tuples(opt, opt, opt), velocity=st.tuples(opt, opt, opt),
    acceleration=st.tuples(opt, opt, opt), yaw=opt, yaw_rate=opt)


@settings(max_examples=50, deadline=None)
@given(s=states, sp=setpoints)
def test_control_outputs_finite_and_in_range(s, sp):
    ud = control(s, sp, DEFAULT_GAINS, P)
    assert len(ud) == 4
    assert all(math.isfinite(u) and -1.0 <= u <= 1.0 for u in ud), ud


def test_control_is_zero_at_the_setpoint():
    s = hover_state(1.0, 2.0, 3.0, psi=0.5)
    assert control(s, Setpoint(position=(1.0, 2.0, 3.0), yaw=0.5)) == pytest.approx((0.0,) * 4, abs=1e-15)
    # a small +x world error at psi = 0.5: eta_x > 0 gives theta_d > 0 (Ud2 = -theta_d/15deg < 0)
    # and, since +x world has a -y body component, phi_d > 0 (positive roll accelerates to -y body)
    u = control(s, Setpoint(position=(1.1, 2.0, 3.0), yaw=0.5))
    assert u[1] < 0.0 and u[0] > 0.0 and u[2] == pytest.approx(0.0, abs=1e-12) and u[3] == 0.0
    u = control(s, Setpoint(position=(1.0, 2.1, 3.0), yaw=0.5))  # +y world: theta_d > 0, phi_d < 0
    assert u[1] < 0.0 and u[0] < 0.0
    u = control(s, Setpoint(position=(1.0, 2.0, 3.2), yaw=0.6))
    assert u[2] > 0.0 and u[3] < 0.0  # climb; yaw left (+psi) means Ud4 < 0


# --------------------------------------------------------------------------- feed-forward

def test_acceleration_feed_forward_reduces_circle_error():
    radius, omega, height = 2.0, 0.3, 5.0

    def circle(with_acc):
        def sp(t):
            c, s = math.cos(omega * t), math.sin(omega * t)
            acc = (-radius * omega ** 2 * c, -radius * omega ** 2 * s, 0.0) if with_acc else (None, None, None)
            return Setpoint(position=(radius * c, radius * s, height),
                            velocity=(-radius * omega * s, radius * omega * c, 0.0), acceleration=acc)
        return sp

    rms = {}
    for with_acc in (False, True):
        _, t, rows, _ = fly(hover_state(x=radius, z=height), circle(with_acc), 60.0)
        late = t > 30.0  # steady state (transient from rest is over)
        ref = np.stack([radius * np.cos(omega * t), radius * np.sin(omega * t), np.full_like(t, height)], axis=1)
        rms[with_acc] = float(np.sqrt(np.mean(np.sum((rows[late, 0:3] - ref[late]) ** 2, axis=1))))
    print(f"\ncircle r=2 m, 0.3 rad/s: RMS pos+vel {rms[False] * 1e3:.2f} mm, pos+vel+acc {rms[True] * 1e3:.2f} mm")
    assert rms[True] < rms[False]
    assert rms[True] < 0.5 * rms[False]


# --------------------------------------------------------------------------- sign conventions

def _flipped(index):
    real = vehicle_mod.control

    def flipped(*args, **kwargs):
        ud = list(real(*args, **kwargs))
        ud[index] = -ud[index]
        return tuple(ud)
    return flipped


@pytest.mark.parametrize("gains", list(GAIN_SETS), ids=list(GAIN_SETS))
@pytest.mark.parametrize("index,axis", [(1, 0), (0, 1)], ids=["Ud2-pitch-x", "Ud1-roll-y"])
def test_flipping_one_command_sign_diverges(monkeypatch, index, axis, gains):
    target = (1.0, 1.0, 5.0)
    sp = Setpoint(position=target, yaw=0.0)
    _, _, good, _ = fly(hover_state(z=5.0), sp, 20.0, GAIN_SETS[gains])
    monkeypatch.setattr(vehicle_mod, "control", _flipped(index))
    _, _, bad, _ = fly(hover_state(z=5.0), sp, 20.0, GAIN_SETS[gains])
    good_err = abs(good[-1, axis] - target[axis])
    bad_err = np.abs(bad[:, axis] - target[axis])
    other = 1 - axis
    print(f"\n[{gains}] flip Ud{index + 1}: error on axis {'xy'[axis]} {bad_err[-1]:.1f} m "
          f"(correct sign {good_err * 1e3:.3f} mm)")
    assert good_err < 0.05
    assert np.all(np.isfinite(bad))
    assert bad_err[-1] > 10.0 and bad_err[-1] > bad_err[len(bad_err) // 2] > 1.0  # runaway, growing
    # the other horizontal axis is unaffected by the flipped command
    assert abs(bad[-1, other] - target[other]) < 0.05


# --------------------------------------------------------------------------- yaw

def test_yaw_turns_the_short_way_through_pi():
    start, goal = -math.pi + 0.1, math.pi - 0.1
    s0 = hover_state(z=5.0, psi=start)
    ud = control(s0, Setpoint(position=(0.0, 0.0, 5.0), yaw=goal))
    assert ud[3] > 0.0  # Ud4 > 0 <=> psi' command < 0 (psi_rate_ref = -Ud4 * 100 deg/s)
    _, _, rows, _ = fly(s0, Setpoint(position=(0.0, 0.0, 5.0), yaw=goal), 10.0)
    psi = rows[:, 8]  # integrated, not wrapped
    assert psi.max() <= start + 1e-9          # never turned toward 0
    assert psi.min() < -math.pi               # crossed +-pi
    assert psi.min() > -math.pi - 0.2 - 0.02  # 0.2 rad turn, at most a small overshoot
    assert abs(float(wrap(psi[-1] - goal))) < 0.01


@pytest.mark.parametrize("start,goal", [(0.0, 3.0), (3.0, -3.0), (-3.0, 3.0), (1.0, 1.0 + 2 * math.pi)])
def test_yaw_command_sign_follows_wrapped_error(start, goal):
    ud = control(hover_state(psi=start), Setpoint(yaw=goal))
    err = float(wrap(goal - start))
    if abs(err) < 1e-9:
        assert abs(ud[3]) < 1e-8
    else:
        assert (ud[3] < 0.0) == (err > 0.0)  # psi'_cmd has the sign of the wrapped error


# --------------------------------------------------------------------------- Setpoint validation

FIELDS = ["position0", "position1", "position2", "velocity0", "velocity1", "velocity2",
          "acceleration0", "acceleration1", "acceleration2", "yaw", "yaw_rate"]


def _setpoint_with(field: str, value: float, base: float = 1.0) -> Setpoint:
    kw = {"position": [base] * 3, "velocity": [base] * 3, "acceleration": [base] * 3, "yaw": base, "yaw_rate": base}
    if field[-1].isdigit():
        kw[field[:-1]][int(field[-1])] = value
    else:
        kw[field] = value
    return Setpoint(position=tuple(kw["position"]), velocity=tuple(kw["velocity"]),
                    acceleration=tuple(kw["acceleration"]), yaw=kw["yaw"], yaw_rate=kw["yaw_rate"])


@settings(max_examples=50, deadline=None)
@given(field=st.sampled_from(FIELDS), bad=st.sampled_from([math.nan, math.inf, -math.inf]),
       good=st.floats(-1e6, 1e6))
def test_setpoint_is_finite(field, bad, good):
    assert _setpoint_with(field, good).is_finite()
    assert not _setpoint_with(field, bad).is_finite()
    assert not _setpoint_with(field, bad, base=None).is_finite()


def test_setpoint_none_components_are_finite():
    assert Setpoint().is_finite()
    assert Setpoint(position=(1.0, None, None), yaw_rate=0.2).is_finite()
