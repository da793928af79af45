"""What outside clients send, answered by real PX4 SITL (SIH) as by `mlcs sitl` (issue 10, item 3):
the same expectations (vehicle_sitl/testing/sitl_wire.py) run against both. Marked px4: `make test-px4`."""

from __future__ import annotations

import asyncio
import math
from contextlib import contextmanager

import pytest
from pymavlink.dialects.v20 import common as mav
from test_px4_sih import needs_px4

from vehicle_sitl.px4.sih import Px4SihFleet, px4_dir
from vehicle_sitl.testing.mission_wire import mavsdk_mission_as_px4, mission_flight_as_px4, mission_protocol_as_px4
from vehicle_sitl.testing.sitl_fleet import StreamingClient
from vehicle_sitl.testing.sitl_wire import (
    ACCEPTED,
    attitude_offboard_as_px4,
    enter_offboard,
    force_bit_as_px4,
    global_setpoints_as_px4,
    manual_control_as_px4,
    reposition_as_px4,
    wait_disarmed,
)


@pytest.fixture(scope="module")
def px4_fleet():
    """One fresh PX4 SIH instance (a PX4 that has just landed can take longer to re-arm than a
    test waits, so not test_px4_sih's fleet)."""
    with Px4SihFleet(count=1, root=px4_dir()) as fleet:
        yield fleet


@contextmanager
def client(fleet):
    """A pymavlink ground station on the instance's API link, its setpoint stream stopped at the end."""
    inst = fleet.instances[0]
    c = StreamingClient(inst.api_port, sysid=inst.sysid)
    try:
        yield c
    finally:
        c.stream = None
        c.close()


def land(c: StreamingClient) -> None:
    c.stream = None
    assert c.command(mav.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == ACCEPTED
    assert wait_disarmed(c, timeout=60.0) is not None


@pytest.mark.px4
@needs_px4
def test_px4_answers_dronekit_mavsdk_and_qgc_setpoints_as_mlcs_sitl_does(px4_fleet):
    """tests/test_sitl_offboard.py holds `mlcs sitl` to the same expectations (force_bit_as_px4,
    global_setpoints_as_px4, reposition_as_px4)."""
    with client(px4_fleet) as c:
        assert c.take_off(timeout=40.0), "PX4 did not take off"
        start = c.fresh("LOCAL_POSITION_NED")
        enter_offboard(c, start.x, start.y, start.z)
        force_bit_as_px4(c, tol=0.5)                   # GPS: PX4's estimate holds to a few decimetres
        global_setpoints_as_px4(c, tol=0.5)
        attitude_offboard_as_px4(c, tol=0.5)
        reposition_as_px4(c, tol=0.5)
        land(c)


@pytest.mark.px4
@needs_px4
def test_px4_answers_the_mission_protocol_and_flies_a_mission_as_mlcs_sitl_does(px4_fleet):
    """tests/test_sitl_mission.py holds `mlcs sitl` to the same expectations (mission_wire)."""
    with client(px4_fleet) as c:
        mission_protocol_as_px4(c)
        mission_flight_as_px4(c, tol=0.5, land_tol=1.0)   # GPS: PX4's estimate holds to a few decimetres


@pytest.mark.px4
@needs_px4
def test_px4_answers_mavsdk_mission_raw_as_mlcs_sitl_does(px4_fleet):
    """tests/test_sitl_mission.py runs the same MAVSDK session against `mlcs sitl`."""
    inst = px4_fleet.instances[0]
    asyncio.run(mavsdk_mission_as_px4(inst.api_port, inst.sysid, tol=1.0))   # GPS: lands within ~0.5 m


@pytest.mark.px4
@needs_px4
def test_px4_flies_qgroundcontrol_virtual_joystick_as_mlcs_sitl_does(px4_fleet):
    """tests/test_sitl_offboard.py holds `mlcs sitl` to the same expectations (manual_control_as_px4)."""
    with client(px4_fleet) as c:
        assert c.take_off(timeout=40.0), "PX4 did not take off"
        manual_control_as_px4(c, tol=0.5)             # GPS: PX4's estimate holds to a few decimetres
        land(c)
