"""The fleet's speed factor comes from the vehicles (ground_station/fleets/mavlink/clock.py):
a value that differs from what `mlcs sitl` announces is refused before anything arms, naming
both (real `mlcs sitl` processes at x5, real zenoh); test_fly's end-to-end flight flies on auto,
the vehicles' factor."""

from __future__ import annotations

import subprocess

import pytest
from test_fly import _fleet3, fly_cmd, free_tcp_port

from ground_station.fleets.mavlink.clock import FleetClock, SpeedFactorRefusal
from vehicle_sitl.testing.sitl_fleet import MavClient
from vehicle_sitl.testing.zenoh_helpers import ROOT


def _without_speed_factor(cmd: list[str]) -> list[str]:
    k = cmd.index("--speed-factor")
    return cmd[:k] + cmd[k + 2:]


def test_clock_settles_on_what_the_vehicles_announce():
    assert FleetClock(None).resolve({1: 5.0, 2: 5.0}) == 5.0
    assert FleetClock(None).resolve({1: None, 2: None}) == 1.0              # real drones announce nothing
    assert FleetClock(3.0).resolve({1: None}) == 3.0                       # nothing heard: the given one
    given_1 = r"--speed-factor 1 was given but the vehicles announce speed factor 5"
    with pytest.raises(SpeedFactorRefusal, match=given_1):
        FleetClock(1.0).resolve({1: 5.0, 2: 5.0})
    with pytest.raises(SpeedFactorRefusal, match="different speed factors"):
        FleetClock(None).resolve({1: 5.0, 2: 2.0})
    with pytest.raises(SpeedFactorRefusal, match="a real drone flies at x1"):
        FleetClock(None).resolve({1: 5.0, 2: None})
    clock = FleetClock(None)
    clock.resolve({1: 4.0})
    assert (clock.wall_s(2.0), clock.vehicle_s(0.5), clock.wall_rate_hz(10.0)) == (0.5, 2.0, 40.0)
    clock.check_rates({1: 2.5})                  # announced: a SITL falling behind on a loaded machine flies
    unannounced = FleetClock(4.0)
    unannounced.resolve({1: None, 2: None})
    unannounced.check_rates({1: 4.1, 2: None})                             # TIMESYNC agrees, or not measured yet
    with pytest.raises(SpeedFactorRefusal, match=r"TIMESYNC measures vehicle 2: x1.00"):
        unannounced.check_rates({1: 4.0, 2: 1.0})
    with pytest.raises(ValueError):
        FleetClock(0.0)


@pytest.mark.sitl
@pytest.mark.parametrize("theirs, given", [(5.0, 1.0), (1.0, 5.0)])     # a SITL fleet at x5, and at x1 as drones fly
def test_fly_refuses_a_speed_factor_the_vehicles_do_not_run_at(fleet_factory, tmp_path, theirs, given):
    fleet = _fleet3(fleet_factory, theirs)
    cmd = _without_speed_factor(fly_cmd(fleet, tmp_path, "circle-yaw", "--no-mcap"))
    refused = subprocess.run(cmd + ["--speed-factor", f"{given:g}"], cwd=ROOT, capture_output=True, text=True,
                             timeout=120)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "refused before anything was armed" in refused.stderr
    assert (f"--speed-factor {given:g} was given but the vehicles announce speed factor {theirs:g}"
            in refused.stderr), refused.stderr
    for i in range(3):
        c = MavClient(fleet.api_remote_port(i), sysid=i + 1)
        assert c.armed(timeout=5) is False
        c.close()


@pytest.mark.sitl
def test_fly_on_auto_refuses_vehicles_that_announce_nothing_but_run_faster(fleet_factory, tmp_path):
    """`mlcs sitl --no-truth` announces no speed factor, like a real drone: auto takes 1, and the
    vehicles' TIMESYNC clocks, five times faster, make mlcs fly refuse before arming."""
    fleet = fleet_factory(3, speed_factor=5.0, extra=["--no-truth"])
    fleet.zenoh_port = free_tcp_port()
    cmd = _without_speed_factor(fly_cmd(fleet, tmp_path, "circle-yaw", "--no-mcap"))
    refused = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "the vehicles' clocks run at another speed than the fleet's x1" in refused.stderr, refused.stderr
    assert "give --speed-factor" in refused.stderr
    for i in range(3):
        c = MavClient(fleet.api_remote_port(i), sysid=i + 1)
        assert c.armed(timeout=5) is False
        c.close()
