"""Offboard control of the SITL vehicle on the MAVLink wire, as PX4 SITL behaves
(docs/design.md §7): setpoints and their type_mask, the geofence, and the failsafe when the
setpoint stream stops. Real processes (see sitl_wire).
"""

from __future__ import annotations

import math

import pytest

from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import StreamingClient, mav, streaming_client
from vehicle_sitl.testing.sitl_wire import (
    BODY_NED,
    HOME_TOL,
    INT32,
    NAN,
    POS_ONLY,
    POS_YAW,
    SETTLE_WALL_S,
    SETTLED,
    VEL_ONLY,
    K,
    attitude_offboard_as_px4,
    bytewise_int,
    collect,
    enter_offboard,
    force_bit_as_px4,
    global_setpoints_as_px4,
    horizontal,
    manual_control_as_px4,
    reposition_as_px4,
    track,
    wait_disarmed,
)

pytestmark = pytest.mark.usefixtures("split_fleet_lines")


# ----- 6. offboard -------------------------------------------------------------------------------
def _target(c: StreamingClient):
    """The next POSITION_TARGET_LOCAL_NED sent after now."""
    return c.fresh("POSITION_TARGET_LOCAL_NED", 3)


def _stays(c: StreamingClient, n: float, e: float, d: float, tol: float, sim_s: float) -> float:
    """Largest distance from (n, e, d) over the next sim_s of simulation time."""
    msgs = collect(c, {"LOCAL_POSITION_NED"}, sim_s)["LOCAL_POSITION_NED"]
    assert msgs
    worst = max(math.dist((m.x, m.y, m.z), (n, e, d)) for m in msgs)
    assert worst < tol, f"moved {worst:.3f} m from {(n, e, d)}"
    return worst


def _flying(c: StreamingClient, n: float, e: float, d: float) -> None:
    """POSITION_TARGET_LOCAL_NED says this position is what the vehicle flies."""
    pt = _target(c)
    assert pt.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    assert pt.type_mask & 0b111 == 0, pt.type_mask
    assert (round(pt.x, 3), round(pt.y, 3), round(pt.z, 3)) == (n, e, d), pt


def _position_and_nan(c: StreamingClient) -> None:
    """A position setpoint is flown and echoed; NaN in a used field is refused, in an ignored one not."""
    # position setpoint reached (and held), POSITION_TARGET_LOCAL_NED echoes it
    c.stream = dict(n=1.0, e=-0.5, d=-2.5, mask=POS_ONLY)
    assert c.wait_position(1.0, -0.5, -2.5, 0.1, SETTLE_WALL_S, max_speed=SETTLED) is not None
    _stays(c, 1.0, -0.5, -2.5, 0.1, 1.0)
    _flying(c, 1.0, -0.5, -2.5)
    assert _target(c).type_mask & (1 << 10)                      # yaw was ignored: so it says

    # NaN in a used field: rejected, the previous setpoint is still flown
    c.stream = dict(n=NAN, e=0.0, d=-2.0, mask=POS_ONLY)
    _stays(c, 1.0, -0.5, -2.5, 0.1, 2.0)
    _flying(c, 1.0, -0.5, -2.5)
    assert c.custom_mode() == Mode.OFFBOARD.custom_mode
    # NaN in ignored fields (velocity, acceleration, yaw) is fine
    c.stream = dict(n=1.0, e=0.0, d=-2.0, vn=NAN, ve=NAN, vd=NAN, yaw=NAN, mask=POS_ONLY)
    assert c.wait_position(1.0, 0.0, -2.0, 0.1, SETTLE_WALL_S) is not None
    _flying(c, 1.0, 0.0, -2.0)


def _geofence(c: StreamingClient) -> None:
    """Positions outside GF_MAX_HOR_DIST or above GF_MAX_VER_DIST are refused and never flown."""
    # outside the geofence: rejected, never flown
    c.stream = dict(n=1000.0, e=0.0, d=-2.0, mask=POS_ONLY)
    _stays(c, 1.0, 0.0, -2.0, 0.2, 2.0)
    _flying(c, 1.0, 0.0, -2.0)
    assert c.param_set("GF_MAX_HOR_DIST", 2.0).param_value == 2.0
    c.stream = dict(n=2.5, e=0.0, d=-2.0, mask=POS_ONLY)
    _stays(c, 1.0, 0.0, -2.0, 0.2, 1.5)
    _flying(c, 1.0, 0.0, -2.0)
    c.stream = dict(n=1.2, e=1.0, d=-2.0, mask=POS_ONLY)            # 1.56 m from home: inside
    c.sim_sleep(0.5)
    _flying(c, 1.2, 1.0, -2.0)
    assert c.param_set("GF_MAX_HOR_DIST", 100.0).param_value == 100.0
    c.stream = dict(n=1.2, e=1.0, d=-20.5, mask=POS_ONLY)           # above GF_MAX_VER_DIST
    c.sim_sleep(1.0)
    _flying(c, 1.2, 1.0, -2.0)
    assert c.fresh("LOCAL_POSITION_NED").z > -2.3


def _velocity_and_body_frame(c: StreamingClient) -> None:
    """Velocity-only setpoints are followed, in LOCAL_NED and in BODY_NED (rotated by the heading)."""
    # velocity only (position ignored): followed
    c.stream = dict(vn=0.5, ve=0.0, vd=0.0, mask=VEL_ONLY)
    c.sim_sleep(4.0)
    lp = c.fresh("LOCAL_POSITION_NED")
    assert abs(lp.vx - 0.5) < 0.1 and abs(lp.vy) < 0.1 and abs(lp.vz) < 0.1, lp
    assert lp.x > 2.0, lp
    pt = _target(c)
    assert pt.type_mask & 0b111 == 0b111 and pt.type_mask & 0b111000 == 0
    assert (round(pt.vx, 3), round(pt.vy, 3), round(pt.vz, 3)) == (0.5, 0.0, 0.0)

    # turn to face east (position and yaw), then a BODY_NED forward velocity flies east
    c.drain()
    here = c.last["LOCAL_POSITION_NED"]
    c.stream = dict(n=here.x, e=here.y, d=-2.0, yaw=math.pi / 2, mask=POS_YAW)
    assert c.wait("ATTITUDE", lambda a: abs(a.yaw - math.pi / 2) < 0.01 and abs(a.yawspeed) < 0.01,
                  SETTLE_WALL_S) is not None
    c.stream = dict(vn=0.5, ve=0.0, vd=0.0, mask=VEL_ONLY, frame=BODY_NED)
    c.sim_sleep(4.0)
    lp = c.fresh("LOCAL_POSITION_NED")
    assert abs(lp.vy - 0.5) < 0.1 and abs(lp.vx) < 0.1, lp
    pt = _target(c)
    yaw = c.fresh("ATTITUDE").yaw                               # body x rotated by the heading
    assert pt.coordinate_frame == mav.MAV_FRAME_LOCAL_NED
    assert abs(pt.vx - 0.5 * math.cos(yaw)) < 0.02 and abs(pt.vy - 0.5 * math.sin(yaw)) < 0.02, (pt, yaw)
    assert abs(pt.vx) < 0.05 and abs(pt.vy - 0.5) < 0.05, pt


@pytest.mark.timeout(150)
def test_offboard_setpoints(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    c = streaming_client(fleet)
    try:
        assert c.param_set("COM_OF_LOSS_T", 10.0).param_value == 10.0   # a hiccup here must not failsafe
        # nor in the joystick's stream: 0.5 s of vehicle time is 0.1 wall s at x5, which a loaded
        # machine's test thread once missed mid-climb (manual control lost, then RTL)
        assert c.param_set("COM_RC_LOSS_T", 2.5).param_value == 2.5
        assert c.take_off()
        enter_offboard(c, 0.0, 0.0, -2.0)
        _position_and_nan(c)
        _geofence(c)
        _velocity_and_body_frame(c)
        force_bit_as_px4(c, tol=0.1)
        global_setpoints_as_px4(c, tol=0.1)
        attitude_offboard_as_px4(c, tol=0.1)
        reposition_as_px4(c, tol=0.1)
        manual_control_as_px4(c, tol=0.1)
    finally:
        c.stream = None
        c.close()
    fleet.stop()
    report = "".join(fleet.lines)
    for reason in ("non-finite value", "outside geofence", "force setpoints unsupported", "coordinate frame unsupported"):
        assert reason in report, report


# ----- 7. offboard-loss failsafe ------------------------------------------------------------------
def _lose_offboard(c: StreamingClient, expect: Mode, loss_t: float) -> object:
    """Stop the setpoint stream; check the switch to `expect` after loss_t (sim) and a STATUSTEXT."""
    c.drain()
    assert c.last["HEARTBEAT"].custom_mode == Mode.OFFBOARD.custom_mode, "left OFFBOARD too early"
    c.stream = None
    t_stop = c.sp_sent_sim_ms        # the vehicle got the last setpoint at this sim time or later
    texts: list[str] = []

    def note(m) -> None:
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)

    hb = track(c, lambda m: m.get_type() == "HEARTBEAT" and m.custom_mode == expect.custom_mode,
               10 * loss_t / K + 10, note)
    assert hb is not None, f"no switch to {expect.label}"
    lp = track(c, lambda m: m.get_type() == "LOCAL_POSITION_NED", 3, note)   # stamps the switch
    delay = (lp.time_boot_ms - t_stop) / 1000.0
    print(f"offboard loss -> {expect.label} after {delay:.3f} s sim (COM_OF_LOSS_T {loss_t})")
    assert loss_t - 0.03 <= delay <= loss_t + 0.5, delay
    track(c, lambda m: any("offboard" in t.lower() for t in texts), 3, note)
    assert any("offboard" in t.lower() for t in texts), f"no STATUSTEXT on offboard loss: {texts}"
    return lp


@pytest.mark.timeout(180)
def test_offboard_loss_failsafes(fleet_factory):
    speed = 4
    loss_t = 2.0
    fleet = fleet_factory(1, speed_factor=speed)
    c = streaming_client(fleet)
    try:
        assert c.param_set("COM_OF_LOSS_T", loss_t).param_value == loss_t

        # 5 = hold: AUTO.LOITER where it was
        p = c.param_set("COM_OBL_RC_ACT", 5, INT32)
        assert bytewise_int(p.param_value) == 5
        assert c.take_off()
        enter_offboard(c, 0.0, 0.0, -2.0)
        c.stream = dict(n=0.8, e=-0.6, d=-2.0, mask=POS_ONLY)
        assert c.wait_position(0.8, -0.6, -2.0, 0.1, SETTLE_WALL_S, max_speed=0.05) is not None
        lp = _lose_offboard(c, Mode.LOITER, loss_t)
        _stays(c, lp.x, lp.y, lp.z, 0.2, 3.0)

        # 4 = land: AUTO.LAND where it is, lands, disarms
        p = c.param_set("COM_OBL_RC_ACT", 4, INT32)
        assert bytewise_int(p.param_value) == 4
        here = c.fresh("LOCAL_POSITION_NED")
        enter_offboard(c, here.x, here.y, here.z)
        _lose_offboard(c, Mode.LAND, loss_t)
        assert wait_disarmed(c, 40) is not None
        lp = c.fresh("LOCAL_POSITION_NED")
        assert abs(lp.z) < 0.02 and math.hypot(lp.x - here.x, lp.y - here.y) < 0.2, lp

        # 3 = return: AUTO.RTL, back home (1 m away), lands
        p = c.param_set("COM_OBL_RC_ACT", 3, INT32)
        assert bytewise_int(p.param_value) == 3
        assert c.take_off()
        here = c.fresh("LOCAL_POSITION_NED")
        assert horizontal(here) > 0.7
        enter_offboard(c, here.x, here.y, here.z)
        _lose_offboard(c, Mode.RTL, loss_t)
        assert c.wait("LOCAL_POSITION_NED", lambda m: horizontal(m) < 0.1, 30) is not None
        assert wait_disarmed(c, 40) is not None
        lp = c.fresh("LOCAL_POSITION_NED")
        assert horizontal(lp) < HOME_TOL and abs(lp.z) < 0.02, lp
    finally:
        c.stream = None
        c.close()
