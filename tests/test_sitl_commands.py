"""Commands, modes and the parameter protocol of the SITL vehicle on the MAVLink wire, as PX4
SITL behaves (docs/design.md §7), with real processes (see sitl_wire).
"""

from __future__ import annotations

import math
import time

import pytest

from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import StreamingClient, mav, streaming_client
from vehicle_sitl.testing.sitl_wire import (
    ACCEPTED,
    ARM,
    CENTRED,
    DENIED,
    HOME_TOL,
    IN_AIR,
    INT32,
    LANDING,
    NAN,
    ON_GROUND,
    POS_ONLY,
    REAL32,
    SETTLE_WALL_S,
    SETTLED,
    TAKEOFF,
    TEMP_REJECTED,
    K,
    bytewise_int,
    enter_offboard,
    horizontal,
    is_armed,
    track,
    wait_disarmed,
)

pytestmark = pytest.mark.usefixtures("split_fleet_lines")


# ----- 3. commands and their ACKs --------------------------------------------------------------
def _early_arm(c: StreamingClient) -> None:
    """ARM before the estimator warmed up (1 s sim): TEMPORARILY_REJECTED, if we are in time."""
    first = c.wait("LOCAL_POSITION_NED", timeout=5)
    assert first is not None
    if first.time_boot_ms < 600:
        r = c.command(ARM, 1)
        after = c.wait("LOCAL_POSITION_NED", timeout=3)
        print(f"early ARM at <= {after.time_boot_ms} ms sim: result {r}")
        if after.time_boot_ms < 1000:
            assert r == TEMP_REJECTED
        if r == ACCEPTED:
            assert c.command(ARM, 0) == ACCEPTED


def _on_the_ground(c: StreamingClient) -> None:
    """Arm and disarm; take-off disarmed and mode requests on the ground are refused."""
    assert c.wait_healthy(10)
    assert c.command(ARM, 1) == ACCEPTED
    assert c.armed() is True
    assert c.command(ARM, 0) == ACCEPTED
    assert c.armed() is False

    # take-off disarmed: refused, stays on the ground
    assert c.command(TAKEOFF, *[NAN] * 7) == TEMP_REJECTED
    c.sim_sleep(1.0)
    assert c.armed() is False
    assert abs(c.fresh("LOCAL_POSITION_NED").z) < 0.02

    # mode requests on the ground
    assert c.set_mode(6) == TEMP_REJECTED                       # OFFBOARD without setpoints
    assert c.set_mode(9) == DENIED                               # no such main mode
    assert c.custom_mode() == Mode.LOITER.custom_mode


def _take_off_and_change_modes(c: StreamingClient) -> None:
    """NAV_TAKEOFF, disarm without force refused in the air, DO_SET_MODE to each mode; ends hovering."""
    # take-off armed, NaN altitude: MIS_TAKEOFF_ALT
    assert c.command(ARM, 1) == ACCEPTED
    assert c.command(TAKEOFF, *[NAN] * 7) == ACCEPTED
    assert c.wait_mode(Mode.TAKEOFF, 5) is not None
    assert c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_TAKEOFF, 5)
    assert c.wait_mode(Mode.LOITER, 20) is not None
    # AUTO.LOITER comes while still climbing (0.8 m/s at 2.01 m): it overshoots to 2.18 m and
    # settles 2 s of vehicle time later, so a sample 1 s after the heartbeat sat on the bound
    # (100.8 mm against 100 once). Waited for: stopped there (the first sample under SETTLED:
    # 1.9 mm off, every run, with and without a CPU hog; the bound is 3x that)
    lp = c.wait_position(0.0, 0.0, -2.0, 0.006, SETTLE_WALL_S, max_speed=SETTLED)
    assert lp is not None, c.fresh("LOCAL_POSITION_NED")
    assert c.fresh("EXTENDED_SYS_STATE").landed_state == IN_AIR

    # disarm in the air without force: refused
    assert c.command(ARM, 0) == TEMP_REJECTED
    assert c.armed() is True

    # DO_SET_MODE to each mode
    c.stream = dict(sticks=CENTRED)                              # POSCTL needs a joystick (sitl_wire.manual_control_as_px4)
    assert c.set_mode(3) == ACCEPTED and c.wait_mode(Mode.POSCTL, 5)
    assert c.set_mode(4, 3) == ACCEPTED and c.wait_mode(Mode.LOITER, 5)
    c.stream = None
    assert c.set_mode(4, 5) == ACCEPTED and c.wait_mode(Mode.RTL, 5)
    assert c.set_mode(4, 3) == ACCEPTED and c.wait_mode(Mode.LOITER, 5)
    assert c.set_mode(4, 6) == ACCEPTED and c.wait_mode(Mode.LAND, 5)
    assert c.set_mode(4, 3) == ACCEPTED and c.wait_mode(Mode.LOITER, 5)
    assert c.set_mode(6) == TEMP_REJECTED                       # still no setpoint stream
    assert c.fresh("LOCAL_POSITION_NED").z < -1.0


def _land(c: StreamingClient) -> None:
    """NAV_LAND: lands, landed state IN_AIR -> LANDING -> ON_GROUND, disarms by itself."""
    states: list[int] = []

    def note(m):
        if m.get_type() == "EXTENDED_SYS_STATE" and (not states or states[-1] != m.landed_state):
            states.append(m.landed_state)

    assert c.fresh("EXTENDED_SYS_STATE").landed_state == IN_AIR
    assert c.command(mav.MAV_CMD_NAV_LAND) == ACCEPTED
    assert c.wait_mode(Mode.LAND, 5) is not None
    hb = track(c, lambda m: m.get_type() == "HEARTBEAT" and not is_armed(m), 30, note)
    assert hb is not None, "did not disarm after landing"
    track(c, lambda m: m.get_type() == "EXTENDED_SYS_STATE", 5, note)
    assert states == [IN_AIR, LANDING, ON_GROUND] or states == [LANDING, ON_GROUND], states
    assert abs(c.fresh("LOCAL_POSITION_NED").z) < 0.02


def _return_to_launch(c: StreamingClient) -> None:
    """NAV_RETURN_TO_LAUNCH from an offboard position away from home: back home, lands, disarms."""
    assert c.take_off()
    enter_offboard(c, 0.0, 0.0, -2.0)
    c.stream = dict(n=2.0, e=1.0, d=-2.0, mask=POS_ONLY)
    assert c.wait_position(2.0, 1.0, -2.0, 0.1, 20, max_speed=0.1) is not None
    assert c.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == ACCEPTED
    assert c.wait_mode(Mode.RTL, 5) is not None
    c.stream = None
    assert c.wait("LOCAL_POSITION_NED", lambda m: horizontal(m) < 0.1, 30) is not None
    assert wait_disarmed(c, 40) is not None
    lp = c.fresh("LOCAL_POSITION_NED")
    assert horizontal(lp) < HOME_TOL and abs(lp.z) < 0.02, lp


@pytest.mark.timeout(150)
def test_commands_modes_and_acks(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    c = streaming_client(fleet)
    try:
        _early_arm(c)
        assert c.param_set("COM_OF_LOSS_T", 10.0).param_value == 10.0   # no spurious failsafe here
        _on_the_ground(c)
        _take_off_and_change_modes(c)
        _land(c)
        _return_to_launch(c)
    finally:
        c.close()


# ----- 4. parameters ---------------------------------------------------------------------------
@pytest.mark.timeout(90)
def test_parameter_protocol(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    c = streaming_client(fleet)
    try:
        assert c.wait("HEARTBEAT", timeout=5) is not None
        c.drain()
        c.mav.param_request_list_send(1, 1)
        got: dict[int, object] = {}
        count = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (count is None or len(got) < count):
            p = c.wait("PARAM_VALUE", timeout=1)
            if p is None:
                continue
            assert count is None or p.param_count == count
            count = p.param_count
            assert p.param_index not in got, f"index {p.param_index} sent twice"
            got[p.param_index] = p
        assert count is not None and sorted(got) == list(range(count))
        by_name = {p.param_id: p for p in got.values()}
        assert len(by_name) == count
        for name in ("MAV_SYS_ID", "MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT",
                     "COM_DL_LOSS_T", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"):
            assert name in by_name, name
        sysid = by_name["MAV_SYS_ID"]
        assert sysid.param_type == INT32 and bytewise_int(sysid.param_value) == 1
        assert by_name["MIS_TAKEOFF_ALT"].param_type == REAL32 and by_name["MIS_TAKEOFF_ALT"].param_value == 2.0
        obl = by_name["COM_OBL_RC_ACT"]
        assert obl.param_type == INT32 and bytewise_int(obl.param_value) == 5

        # PARAM_REQUEST_READ by name and by index
        c.drain()
        c.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
        p = c.wait("PARAM_VALUE", lambda p: p.param_id == "COM_OF_LOSS_T", 3)
        assert p is not None and p.param_value == 1.0 and p.param_index == by_name["COM_OF_LOSS_T"].param_index
        idx = by_name["MIS_TAKEOFF_ALT"].param_index
        c.mav.param_request_read_send(1, 1, b"", idx)
        p = c.wait("PARAM_VALUE", lambda p: p.param_index == idx, 3)
        assert p is not None and p.param_id == "MIS_TAKEOFF_ALT" and p.param_count == count

        # PARAM_SET float: echoed; out of range and NaN refused (echo keeps the old value)
        p = c.param_set("MIS_TAKEOFF_ALT", 3.5)
        assert p is not None and p.param_value == 3.5 and p.param_type == REAL32
        for bad in (1000.0, NAN, -math.inf):
            p = c.param_set("MIS_TAKEOFF_ALT", bad)
            assert p is not None and p.param_value == 3.5, (bad, p)

        # PARAM_SET int32: PX4 bytewise encoding both ways
        p = c.param_set("COM_OBL_RC_ACT", 4, INT32)
        assert p is not None and p.param_type == INT32
        assert bytewise_int(p.param_value) == 4 and p.param_value != 4.0
        p = c.param_set("COM_OBL_RC_ACT", 99, INT32)                  # out of range
        assert p is not None and bytewise_int(p.param_value) == 4
        c.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
        p = c.wait("PARAM_VALUE", lambda p: p.param_id == "COM_OBL_RC_ACT", 3)
        assert p is not None and bytewise_int(p.param_value) == 4

        # the new take-off altitude is the one flown
        assert c.take_off()
        # as in _take_off_and_change_modes: stopped there (1.4 mm off when it first stops; 3x)
        lp = c.wait_position(0.0, 0.0, -3.5, 0.0045, SETTLE_WALL_S, max_speed=SETTLED)
        assert lp is not None, c.fresh("LOCAL_POSITION_NED")
    finally:
        c.close()
