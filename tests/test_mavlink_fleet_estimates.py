"""What mlcs fly's fleet reads at every tick but the vehicles report slowly (ground_station.
mavlink_fleet): each estimate's σ comes from the newest ESTIMATOR_STATUS (1 Hz) and the link
delays are taken again every DELAYS_EVERY_WALL_S, against a real `mlcs sitl` vehicle."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from ground_station.fleets.mavlink import fleet as mavlink_fleet
from ground_station.fleets.mavlink.fleet import MavlinkFleet
from vehicle_sitl.testing.zenoh_helpers import open_router


def _until(cond, wall_s: float) -> bool:
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.timeout(60)
def test_estimates_follow_the_newest_reports(fleet_factory, tmp_path):
    router, _ = open_router()
    sitl = fleet_factory(1, speed_factor=2.0)
    fleet = MavlinkFleet(router, [f"udpin://127.0.0.1:{sitl.api_remote_port(0)}"], tmp_path, 50.0,
                         speed_factor=2.0, count=1)
    try:
        fleet.connect()
        link = fleet.links[0]
        assert _until(lambda: fleet.position_accuracy() is not None, 5.0)
        for _ in range(2):                           # two reports in turn: each one's σ, not the first's
            report = link.latest("ESTIMATOR_STATUS")
            acc = fleet.position_accuracy()
            assert acc is fleet.position_accuracy()          # kept while the report is the same
            assert acc.tolist() == [math.hypot(report.pos_horiz_accuracy, report.pos_vert_accuracy)]
            assert _until(lambda: link.latest("ESTIMATOR_STATUS") is not report, 3.0)
            assert fleet.position_accuracy() is not acc

        # the delays: taken at an observe once DELAYS_EVERY_WALL_S has passed, not at every one
        assert _until(lambda: link.round_trip.median_s() is not None, 5.0)
        fleet.observe()
        # exactly speed x median / 2, the median as that observe read it: TIMESYNC answers come at
        # 4 Hz, so it seldom moves between the two reads here; when it did, the next period
        for _ in range(5):
            time.sleep(mavlink_fleet.DELAYS_EVERY_WALL_S + 0.1)
            median = link.round_trip.median_s()
            fleet.observe()
            if link.round_trip.median_s() == median:
                break
        taken = fleet.uplink_delay_s()
        assert taken == pytest.approx(2.0 * median / 2.0, rel=1e-12)
        assert 0.0 < taken < 0.05                         # loopback: well under 50 ms of vehicle time
        fleet.view.set_delay(link.sysid, 0.2)             # what an observe within the period leaves alone
        fleet.observe()
        assert fleet.view.delay(link.sysid) == 0.2
        time.sleep(mavlink_fleet.DELAYS_EVERY_WALL_S + 0.1)
        fleet.observe()
        assert fleet.view.delay(link.sysid) < 0.05        # measured again
        assert np.isfinite(fleet.observe()).all()
    finally:
        fleet.close()
        router.close()
