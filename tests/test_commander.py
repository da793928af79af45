"""PX4's commander behaviour of the SITL vehicle (docs/design.md §7), without sockets.

A SimVehicle and its Commander are stepped in-process exactly as the SITL runner steps them
(physics at 200 Hz, the commander every COMMANDER_EVERY steps), so each test is a flight of a
few simulated seconds that runs in a fraction of a wall second. Requests are the commander's
own calls; what the MAVLink wire adds on top is tested with real processes elsewhere.
"""

from __future__ import annotations

import math
from typing import Callable

import pytest
from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.px4 import OBL_HOLD, OBL_LAND, OBL_POSITION, OBL_RETURN, OFFBOARD_ENTRY_MAX_AGE_S, Mode
from vehicle_sitl.autopilot.commander import HEALTH_WARMUP_S, LANDED_DWELL_S, Commander, Home
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.control.controller import Setpoint
from vehicle_sitl.dynamics.model import State
from vehicle_sitl.runner import COMMANDER_EVERY
from vehicle_sitl.vehicle import SimVehicle

ACCEPTED = mav.MAV_RESULT_ACCEPTED
TEMP_REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mav.MAV_RESULT_DENIED
HOME = Home(47.397742, 8.545594, 488.0)
PERIOD = COMMANDER_EVERY / 200.0     # one commander update, s of simulation time
SLACK = PERIOD + 1e-6                # a decision is taken at the first update after its moment


class Rig:
    """One vehicle and its commander, stepped like the runner steps them.

    `stream`, when set, is offered to the commander before every update, like a client's
    setpoint stream at the commander rate; `last_sent` is when it was last offered. `sticks`,
    when set, are MANUAL_CONTROL's x, y, z, r, offered the same way (a joystick).
    """

    def __init__(self, **params: float) -> None:
        self.params = Params(1)
        for name, value in params.items():
            self.params.set(name, value)
        self.vehicle = SimVehicle(state=State(psi=math.pi / 2))
        self.commander = Commander(self.vehicle, self.params, HOME)
        self.stream: Setpoint | None = None
        self.sticks: tuple[int, int, int, int] | None = None
        self.last_sent = -math.inf
        self._steps = 0

    @property
    def now(self) -> float:
        return self.vehicle.time

    @property
    def position(self) -> tuple[float, float, float]:
        s = self.vehicle.state
        return s.x, s.y, s.z

    def step(self) -> None:
        self.vehicle.step()
        self._steps += 1
        if self._steps % COMMANDER_EVERY == 0:
            if self.stream is not None:
                assert self.commander.accept_setpoint(self.stream) is None
                self.last_sent = self.now
            if self.sticks is not None:
                self.commander.manual_input(*self.sticks)
            self.commander.update()

    def run(self, seconds: float) -> None:
        end = self.now + seconds
        while self.now < end - 1e-9:
            self.step()

    def run_until(self, cond: Callable[[], bool], timeout: float, each: Callable[[], None] | None = None
                  ) -> float | None:
        """Step until cond() holds; the simulation time it first held, or None after timeout.
        `each` runs after every step (to record a trace)."""
        end = self.now + timeout
        while self.now < end:
            self.step()
            if each is not None:
                each()
            if cond():
                return self.now
        return None

    def texts(self) -> list[str]:
        return [text for _, text in self.commander.statustexts]

    def hovering(self) -> "Rig":
        """Warm up, arm and take off to MIS_TAKEOFF_ALT; returns once in AUTO.LOITER."""
        c = self.commander
        assert self.run_until(lambda: c.healthy, 2.0) is not None
        assert c.arm() == ACCEPTED
        assert c.takeoff() == ACCEPTED
        assert self.run_until(lambda: c.mode is Mode.LOITER, 20.0) is not None
        return self

    def offboard_at(self, sp: Setpoint) -> None:
        """Stream sp, switch to OFFBOARD and wait until the vehicle is there and stopped."""
        self.stream = sp
        self.run(0.1)
        assert self.commander.request_mode(Mode.OFFBOARD) == ACCEPTED
        assert self.run_until(lambda: self.near(sp.position, 0.05) and self.speed() < 0.05, 20.0) is not None

    def near(self, target: tuple, tol: float) -> bool:
        return math.dist(self.position, target) < tol

    def speed(self) -> float:
        s = self.vehicle.state
        return math.sqrt(s.vx ** 2 + s.vy ** 2 + s.vz ** 2)


def horizontal(p: tuple[float, float, float]) -> float:
    return math.hypot(p[0], p[1])


# ----- arming -------------------------------------------------------------------------------
def test_arming_is_refused_until_the_estimator_has_warmed_up():
    rig = Rig()
    c = rig.commander
    rig.run(0.5)
    assert c.arm() == TEMP_REJECTED
    assert not c.armed
    assert "Arming denied: preflight checks not passed" in rig.texts()
    t = rig.run_until(lambda: c.healthy, 2.0)
    assert t is not None and abs(t - HEALTH_WARMUP_S) <= 1e-6
    assert c.arm() == ACCEPTED
    assert c.armed and c.changed


def test_gps_failure_injection_needs_sys_failure_en_and_blocks_arming():
    rig = Rig()
    c = rig.commander
    rig.run(1.5)
    assert c.healthy
    assert c.inject_gps_failure(True) == DENIED          # SYS_FAILURE_EN = 0 by default
    assert c.healthy and not c.gps_failed
    rig.params.set("SYS_FAILURE_EN", 1)
    assert c.inject_gps_failure(True) == ACCEPTED
    assert not c.healthy
    assert c.arm() == TEMP_REJECTED and not c.armed
    assert c.inject_gps_failure(False) == ACCEPTED
    assert c.healthy
    assert c.arm() == ACCEPTED and c.armed


def test_disarm_preflight_after_com_disarm_prflt_without_take_off():
    rig = Rig(COM_DISARM_PRFLT=3.0)
    c = rig.commander
    rig.run(1.5)
    assert c.arm() == ACCEPTED
    t_arm = rig.now
    t_off = rig.run_until(lambda: not c.armed, 10.0)
    assert t_off is not None and 3.0 < t_off - t_arm <= 3.0 + SLACK, t_off - t_arm
    assert "Disarmed: no take-off after arming" in rig.texts()

    never = Rig(COM_DISARM_PRFLT=0.0)      # 0 disables it
    never.run(1.5)
    assert never.commander.arm() == ACCEPTED
    never.run(15.0)
    assert never.commander.armed


def test_disarm_in_the_air_is_refused_unless_forced():
    rig = Rig().hovering()
    c = rig.commander
    assert c.disarm() == TEMP_REJECTED
    assert c.armed
    assert "Disarming denied: not landed" in rig.texts()
    assert c.disarm(force=True) == ACCEPTED
    assert not c.armed and c.active_setpoint() is None
    assert "Disarmed: commanded" in rig.texts()
    z0 = rig.position[2]
    rig.run(0.6)
    assert rig.position[2] < z0 - 0.5        # motors off: it falls


def test_mode_requests_on_the_ground():
    rig = Rig()
    c = rig.commander
    rig.run(1.5)
    assert c.request_mode(Mode.RTL) == TEMP_REJECTED
    assert c.request_mode(Mode.TAKEOFF) == TEMP_REJECTED
    assert c.takeoff() == TEMP_REJECTED
    assert c.request_mode(Mode.LAND) == ACCEPTED       # already down: nothing to do
    assert c.mode is Mode.LOITER


# ----- take-off -----------------------------------------------------------------------------
def test_takeoff_climbs_to_mis_takeoff_alt_then_loiters():
    rig = Rig(MIS_TAKEOFF_ALT=3.0)
    c = rig.commander
    rig.run(1.5)
    assert c.arm() == ACCEPTED
    t0 = rig.now
    assert c.takeoff() == ACCEPTED
    assert c.mode is Mode.TAKEOFF
    states: set[int] = set()
    t = rig.run_until(lambda: c.mode is Mode.LOITER, 20.0, each=lambda: states.add(c.landed_state()))
    assert t is not None
    assert t - t0 >= 3.0 / rig.params["MPC_TKO_SPEED"]   # climbed at MPC_TKO_SPEED, not faster
    assert mav.MAV_LANDED_STATE_TAKEOFF in states
    assert abs(rig.position[2] - 3.0) < 0.05
    rig.run(2.0)
    assert abs(rig.position[2] - 3.0) < 0.05 and horizontal(rig.position) < 0.05, rig.position
    assert c.landed_state() == mav.MAV_LANDED_STATE_IN_AIR
    assert c.mode is Mode.LOITER and c.armed


def test_takeoff_altitude_yaw_and_fence():
    rig = Rig(GF_MAX_VER_DIST=10.0)
    c = rig.commander
    rig.run(1.5)
    assert c.arm() == ACCEPTED
    assert c.takeoff(altitude=10.5) == DENIED              # above GF_MAX_VER_DIST
    assert c.takeoff(altitude=0.1) == DENIED               # too low to be a take-off
    assert c.mode is Mode.LOITER
    assert c.takeoff(altitude=1.5, yaw=0.0) == ACCEPTED    # 1.5 m, facing east
    assert rig.run_until(lambda: c.mode is Mode.LOITER, 20.0) is not None
    rig.run(6.0)                                           # the yaw loop overshoots, then settles
    assert abs(rig.position[2] - 1.5) < 0.05
    assert abs(rig.vehicle.state.psi) < 0.02, rig.vehicle.state.psi   # turned from north (pi/2)


# ----- offboard -----------------------------------------------------------------------------
def test_offboard_is_refused_without_a_fresh_setpoint_and_accepted_with_one():
    rig = Rig().hovering()
    c = rig.commander
    assert c.request_mode(Mode.OFFBOARD) == TEMP_REJECTED
    assert "Switching to Offboard denied: no setpoint stream" in rig.texts()
    sp = Setpoint(position=(1.0, -0.5, 2.5))
    assert c.accept_setpoint(sp) is None
    rig.run(OFFBOARD_ENTRY_MAX_AGE_S + 0.05)               # that setpoint is now stale
    assert c.request_mode(Mode.OFFBOARD) == TEMP_REJECTED
    assert c.mode is Mode.LOITER
    assert c.accept_setpoint(sp) is None
    c.changed = False
    assert c.request_mode(Mode.OFFBOARD) == ACCEPTED
    assert c.mode is Mode.OFFBOARD and c.changed
    rig.stream = sp
    assert rig.run_until(lambda: rig.near(sp.position, 0.05), 15.0) is not None
    assert c.active_setpoint() == sp


@pytest.mark.parametrize("action, sticks, expected", [
    (OBL_HOLD, None, Mode.LOITER), (OBL_LAND, None, Mode.LAND), (OBL_RETURN, None, Mode.RTL),
    (OBL_POSITION, (0, 0, 500, 0), Mode.POSCTL),
    (OBL_POSITION, None, Mode.RTL)],            # PX4: position mode needs manual control, else NAV_RCL_ACT (2)
    ids=["hold", "land", "return", "position", "position without a joystick"])
def test_offboard_setpoint_loss_runs_com_obl_rc_act(action, sticks, expected):
    loss_t = 1.5
    rig = Rig(COM_OBL_RC_ACT=action, COM_OF_LOSS_T=loss_t).hovering()
    rig.sticks = sticks
    c = rig.commander
    target = (1.0, 1.0, 2.0)
    rig.offboard_at(Setpoint(position=target))
    rig.run(2 * loss_t)
    assert c.mode is Mode.OFFBOARD                        # a live stream never trips it
    rig.stream = None
    t = rig.run_until(lambda: c.mode is not Mode.OFFBOARD, 3 * loss_t)
    assert t is not None and c.mode is expected, c.mode
    assert loss_t < t - rig.last_sent <= loss_t + SLACK, t - rig.last_sent
    assert f"Failsafe: offboard setpoints lost, {expected.label}" in rig.texts()
    here = rig.position
    rig.run(3.0)
    if expected in (Mode.LOITER, Mode.POSCTL):            # holds where it was
        assert rig.near(here, 0.05), rig.position
    elif expected is Mode.LAND:                            # goes straight down
        assert rig.position[2] < here[2] - 1.0 and horizontal(
            (rig.position[0] - here[0], rig.position[1] - here[1], 0.0)) < 0.1, rig.position
    else:                                                  # climbs to RTL_RETURN_ALT first
        assert rig.position[2] > here[2] + 0.5, rig.position


@pytest.mark.parametrize("action, expected", [(1, Mode.LOITER), (2, Mode.RTL), (3, Mode.LAND)],
                         ids=["hold", "return", "land"])
def test_data_link_loss_runs_nav_dll_act(action, expected):
    rig = Rig(NAV_DLL_ACT=action, COM_DL_LOSS_T=5).hovering()
    rig.sticks = (0, 0, 500, 0)
    c = rig.commander
    rig.run(0.1)
    assert c.request_mode(Mode.POSCTL) == ACCEPTED
    c.gcs_heartbeat()
    rig.run(4.0)
    c.gcs_heartbeat()                                      # a heartbeat restarts the timer
    t_hb = rig.now
    t = rig.run_until(lambda: c.mode is not Mode.POSCTL, 10.0)
    assert t is not None and c.mode is expected, c.mode
    assert 5.0 < t - t_hb <= 5.0 + SLACK, t - t_hb
    assert f"Failsafe: data link lost, {expected.label}" in rig.texts()


def test_data_link_loss_needs_nav_dll_act_and_a_ground_station():
    disabled = Rig(NAV_DLL_ACT=0, COM_DL_LOSS_T=5).hovering()
    disabled.commander.gcs_heartbeat()
    no_gcs = Rig(NAV_DLL_ACT=2, COM_DL_LOSS_T=5).hovering()   # never heard a GCS: no link to lose
    for rig in (disabled, no_gcs):
        rig.sticks = (0, 0, 500, 0)
        rig.run(0.1)
        assert rig.commander.request_mode(Mode.POSCTL) == ACCEPTED
        rig.run(8.0)
        assert rig.commander.mode is Mode.POSCTL
        assert not any("data link" in t for t in rig.texts())


# ----- landing and return -------------------------------------------------------------------
def test_land_then_auto_disarm_after_com_disarm_land():
    delay = 3.0
    rig = Rig(COM_DISARM_LAND=delay).hovering()
    c = rig.commander
    assert c.request_mode(Mode.LAND) == ACCEPTED
    rig.run(1.0)
    assert c.landed_state() == mav.MAV_LANDED_STATE_LANDING
    assert abs(rig.vehicle.state.vz + rig.params["MPC_LAND_SPEED"]) < 0.05, rig.vehicle.state.vz
    t_landed = rig.run_until(lambda: c.landed, 15.0)
    assert t_landed is not None and c.armed
    t_off = rig.run_until(lambda: not c.armed, 2 * delay)
    assert t_off is not None
    # landed = on the ground for LANDED_DWELL_S; the delay counts from touch-down
    assert abs(t_off - t_landed - (delay - LANDED_DWELL_S)) <= SLACK, t_off - t_landed
    assert "Disarmed: landed" in rig.texts()
    assert c.mode is Mode.LOITER and c.landed_state() == mav.MAV_LANDED_STATE_ON_GROUND


def test_com_disarm_land_negative_keeps_it_armed_after_landing():
    rig = Rig(COM_DISARM_LAND=-1.0).hovering()
    c = rig.commander
    assert c.request_mode(Mode.LAND) == ACCEPTED
    assert rig.run_until(lambda: c.landed, 15.0) is not None
    rig.run(5.0)
    assert c.armed and c.landed_state() == mav.MAV_LANDED_STATE_ON_GROUND


def test_rtl_climbs_then_returns_then_lands_at_home():
    rig = Rig(RTL_RETURN_ALT=4.0).hovering()
    c = rig.commander
    start = (3.0, -2.0, 2.0)
    rig.offboard_at(Setpoint(position=start))
    rig.stream = None
    assert c.request_mode(Mode.RTL) == ACCEPTED
    trace: list[tuple[tuple[float, float, float], int]] = []
    t = rig.run_until(lambda: not c.armed, 60.0, each=lambda: trace.append((rig.position, c.landed_state())))
    assert t is not None, "did not land and disarm"
    at_alt = next(i for i, (p, _) in enumerate(trace) if p[2] > 4.0 - 0.1)
    over_home = next(i for i, (p, _) in enumerate(trace) if horizontal(p) < 0.1)
    descending = next(i for i, (_, s) in enumerate(trace) if s == mav.MAV_LANDED_STATE_LANDING)
    assert at_alt < over_home <= descending
    # climb where it was, then fly home at the return altitude, then descend
    assert max(math.dist(p[:2], start[:2]) for p, _ in trace[:at_alt]) < 0.1
    assert min(p[2] for p, _ in trace[at_alt:descending]) > 4.0 - 0.2
    assert rig.position[2] < 0.02 and horizontal(rig.position) < 0.25, rig.position
    assert "Disarmed: landed" in rig.texts()


# ----- setpoints and geofence ---------------------------------------------------------------
def test_geofence_refuses_positions_outside_it():
    rig = Rig(GF_MAX_HOR_DIST=5.0, GF_MAX_VER_DIST=10.0)
    c = rig.commander
    rig.run(0.1)
    assert c.accept_setpoint(Setpoint(position=(3.0, 4.01, 2.0))) == "outside geofence"
    assert c.accept_setpoint(Setpoint(position=(0.0, 0.0, 10.1))) == "outside geofence"
    assert c.accept_setpoint(Setpoint(position=(0.0, 0.0, -0.6))) == "outside geofence"   # below ground
    assert not c.offboard_available                        # a refused setpoint is no stream
    assert c.accept_setpoint(Setpoint(position=(3.0, 4.0, 9.9))) is None   # on the fence is inside
    assert c.accept_setpoint(Setpoint(position=(None, None, 9.9), velocity=(20.0 ** 0.5, 0.0, None))) is None
    assert c.offboard_available
    rig.params.set("GF_MAX_HOR_DIST", 0.0)                 # 0 disables the horizontal fence
    assert c.accept_setpoint(Setpoint(position=(1000.0, 0.0, 2.0))) is None


def test_a_setpoint_outside_the_geofence_is_never_flown():
    rig = Rig(GF_MAX_HOR_DIST=3.0).hovering()
    c = rig.commander
    inside = Setpoint(position=(1.0, 1.0, 2.0))
    rig.offboard_at(inside)
    rig.stream = None
    assert c.accept_setpoint(Setpoint(position=(3.0, 1.0, 2.0))) == "outside geofence"
    rig.run(0.5)
    assert c.active_setpoint() == inside and rig.near(inside.position, 0.05)


def test_setpoints_out_of_range_or_not_finite_are_refused():
    rig = Rig()
    c = rig.commander
    assert c.accept_setpoint(Setpoint(velocity=(8.0, 6.01, None))) == "velocity out of range"
    assert c.accept_setpoint(Setpoint(acceleration=(None, 0.0, -20.01))) == "acceleration out of range"
    assert c.accept_setpoint(Setpoint(position=(math.nan, 0.0, 2.0))) == "non-finite value"
    assert c.accept_setpoint(Setpoint(position=(0.0, 0.0, 2.0), yaw=math.inf)) == "non-finite value"
    assert not c.offboard_available
    assert c.accept_setpoint(Setpoint(velocity=(8.0, 6.0, None), acceleration=(20.0, None, None))) is None


# ----- POSCTL from MANUAL_CONTROL -----------------------------------------------------------------
def test_posctl_waits_for_a_joystick_flies_its_sticks_and_fails_safe_when_it_goes():
    rig = Rig(COM_FAIL_ACT_T=2.0).hovering()
    c = rig.commander
    assert c.request_mode(Mode.POSCTL) == ACCEPTED and c.mode is Mode.LOITER   # no joystick: holds
    rig.sticks = (0, 0, 500, 0)
    assert rig.run_until(lambda: c.mode is Mode.POSCTL, 1.0) is not None         # it comes: POSCTL
    rig.run(2.0)                                                                  # the climb brakes, locks
    start, heading = rig.position, rig.vehicle.state.psi                         # pi/2: facing north
    rig.sticks = (600, 0, 500, 0)                                                 # pitch stick forward
    rig.run(3.0)
    moved = (rig.position[0] - start[0], rig.position[1] - start[1])
    forward = moved[0] * math.cos(heading) + moved[1] * math.sin(heading)
    assert forward > 1.0 and abs(moved[0]) < 0.1 * forward, moved
    rig.sticks = (0, 0, 500, 0)                                                   # let go: brakes, locks
    rig.run(4.0)
    here = rig.position
    rig.run(2.0)
    assert rig.near(here, 0.1) and abs(rig.position[2] - start[2]) < 0.05, (here, rig.position)
    rig.sticks = None                                                             # the joystick goes
    t = rig.run_until(lambda: c.mode is not Mode.POSCTL, 2.0)
    assert t is not None and c.mode is Mode.LOITER and "Failsafe: manual control lost, AUTO.LOITER" in rig.texts()
    t_rtl = rig.run_until(lambda: c.mode is Mode.RTL, 4.0)                        # NAV_RCL_ACT = 2 after the hold
    assert t_rtl is not None and 1.9 < t_rtl - t < 2.1, (t, t_rtl)


def test_manual_control_is_ignored_when_com_rc_in_mode_says_rc_only():
    rig = Rig(COM_RC_IN_MODE=0).hovering()
    rig.sticks = (0, 0, 500, 0)
    assert rig.commander.request_mode(Mode.POSCTL) == ACCEPTED
    rig.run(1.0)
    assert rig.commander.mode is Mode.LOITER
