"""What outside clients get from `mlcs sitl` and from PX4 SIH, measured side by side (issue 10).

Issue 10, item 3: the figures behind the shared expectations of
vehicle_sitl/testing/mission_wire.py and vehicle_sitl/testing/sitl_wire.py, on one vehicle of
each, as their estimates report them.

- mission: AUTO.MISSION from the ground (take-off, a waypoint, DO_CHANGE_SPEED 0.6 m/s, a
  waypoint, land): closest pass to each waypoint, the second leg's speed, where it landed;
- attitude: SET_ATTITUDE_TARGET 5 deg nose down, then body rates 30 deg/s in yaw;
- joystick: MANUAL_CONTROL in POSCTL (forward, stop, climb, turn).

    .venv/bin/python -m benchmarks outside_clients [--speed-factor 5] [--csv PATH]    # PX4 too with PX4_DIR set
"""

from __future__ import annotations

import math
import os
import sys

from benchmarks import common
from vehicle_sitl.testing.mission_wire import mission_flight_as_px4
from vehicle_sitl.testing.sitl_fleet import StreamingClient
from vehicle_sitl.testing.sitl_wire import attitude_offboard_as_px4, enter_offboard, manual_control_as_px4

ROWS = [("mission", "closest to waypoint 1, m", lambda o: o["mission"]["near"][1]),
        ("mission", "closest to waypoint 2, m", lambda o: o["mission"]["near"][3]),
        ("mission", "leg at 0.6 m/s: median speed, m/s", lambda o: _median(o["mission"]["leg2_speeds"])),
        ("mission", "leg at 0.6 m/s: peak speed, m/s", lambda o: max(o["mission"]["leg2_speeds"])),
        ("attitude", "hover thrust (ATTITUDE_TARGET)", lambda o: o["attitude"]["hover_thrust"]),
        ("attitude", "pitch after 1.5 s at -5 deg, deg", lambda o: o["attitude"]["pitch_deg"]),
        ("attitude", "forward speed gained, m/s", lambda o: o["attitude"]["forward_gain"]),
        ("attitude", "yaw rate asked 30 deg/s, deg/s", lambda o: o["attitude"]["yaw_rate_deg_s"]),
        ("joystick", "drift, sticks at rest 2 s, m", lambda o: o["joystick"]["rest_drift"]),
        ("joystick", "forward, stick 0.6 for 3 s, m", lambda o: o["joystick"]["forward"]),
        ("joystick", "climbed, throttle 0.8 for 1.5 s, m", lambda o: o["joystick"]["climbed"]),
        ("joystick", "turned, yaw stick 0.5 for 2 s, deg", lambda o: o["joystick"]["turned_deg"])]


def _median(values: list[float]) -> float:
    return sorted(values)[len(values) // 2] if values else math.nan


def measure(c: StreamingClient, tol: float) -> dict:
    """The three sessions on one vehicle, on the ground and disarmed to start with; tol is only
    a sanity bound here (the tests hold each autopilot to its own), the table gives the figures."""
    out = {"mission": mission_flight_as_px4(c, tol=tol, land_tol=2 * tol)}
    assert c.take_off(timeout=60.0), "no take-off"
    start = c.fresh("LOCAL_POSITION_NED")
    enter_offboard(c, start.x, start.y, start.z)
    out["attitude"] = attitude_offboard_as_px4(c, tol=tol)
    c.stream = None
    assert c.set_mode(4, 3) == 0
    out["joystick"] = manual_control_as_px4(c, tol=tol)
    return out


def on_sitl(speed_factor: float) -> dict:
    with common.sitl_fleet(1, speed_factor, truth=False) as (fleet, _):
        c = StreamingClient(fleet.api_remote_port(0), sysid=1)
        try:
            return measure(c, tol=1.0)
        finally:
            c.stream = None
            c.close()


def on_px4() -> dict:
    from vehicle_sitl.px4.sih import Px4SihFleet, px4_dir
    with Px4SihFleet(count=1, root=px4_dir()) as fleet:
        inst = fleet.instances[0]
        c = StreamingClient(inst.api_port, sysid=inst.sysid)
        try:
            return measure(c, tol=1.0)
        finally:
            c.stream = None
            c.close()


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--speed-factor", type=float, default=5.0, help="mlcs sitl's (PX4 SIH runs at x1)")
    a = p.parse_args(argv)
    with common.start(a) as run:
        results = {"mlcs sitl": on_sitl(a.speed_factor)}
        if os.environ.get("PX4_DIR"):
            results["PX4 SIH (GPS)"] = on_px4()
        names = list(results)
        table = common.Table("figures", ["session", "figure", *names])
        for session, figure, get in ROWS:
            table.add(session, figure, *(f"{get(results[n]):.2f}" for n in names))
        run.show(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
