"""The mission protocol and AUTO.MISSION of `mlcs sitl`, held to what PX4 SIH answers (issue 10,
item 3): vehicle_sitl/testing/mission_wire.py's expectations, which tests/test_px4_clients.py runs against PX4."""

from __future__ import annotations

import asyncio

import pytest

from vehicle_sitl.testing.mission_wire import (
    LEG2_SPEED,
    mavsdk_mission_as_px4,
    mission_flight_as_px4,
    mission_protocol_as_px4,
)
from vehicle_sitl.testing.sitl_fleet import streaming_client
from vehicle_sitl.testing.sitl_wire import K

pytestmark = pytest.mark.usefixtures("split_fleet_lines")


@pytest.mark.timeout(120)
def test_mission_protocol_and_flight_as_px4(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    c = streaming_client(fleet)
    try:
        mission_protocol_as_px4(c)
        out = mission_flight_as_px4(c, tol=0.1, land_tol=0.1)
        assert max(out["leg2_speeds"]) < 1.2 * LEG2_SPEED, out      # our leg's reference cruises at it
    finally:
        c.close()
    fleet.stop()
    assert "handler errors 0" in "".join(fleet.lines)


@pytest.mark.timeout(120)
def test_mavsdk_mission_raw_round_trip_and_flight_as_px4(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    asyncio.run(mavsdk_mission_as_px4(fleet.api_remote_port(0), 1, tol=0.15))
