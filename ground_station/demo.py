"""`make demo`: start three SITL vehicles and fly them with the real MAVSDK client.

Until the ground station's `mlcs fly` exists, this is the main job's smoke flight: the three
vehicles take off, fly in offboard to the corners of the circle-yaw mission's starting
triangle, hold there, land and disarm. It proves the SITL fleet works with stock tooling.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import subprocess
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import PositionNedYaw

from ground_station.formation.kinematics import inverse
from ground_station.planner.mission import load_mission

SPACING_M = 3.0       # mlcs sitl default: instance i starts i*3 m east of the fleet home
API_REMOTE = 14540


async def _until(probe, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if await probe():
            return True
        await asyncio.sleep(0.05)
    return False


async def _fly(count: int, timeout: float) -> list[str]:
    mission = load_mission("circle-yaw")
    q0, _, _ = mission.desired(0.0)
    xi0 = inverse(q0).reshape(3, 3)           # fleet ENU, metres from vehicle 1's start
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    lines: list[str] = []
    async with Mavsdk(cfg) as mavsdk:
        for i in range(count):
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{API_REMOTE + i}")

        async def everyone():
            return len(await mavsdk.get_systems()) == count
        if not await _until(everyone, 20.0):
            raise RuntimeError("not every vehicle connected")
        systems = {await s.get_system_id(): s for s in await mavsdk.get_systems()}

        async def one(sysid: int) -> str:
            s = systems[sysid]
            tel, act, off = TelemetryAsync(s), ActionAsync(s), OffboardAsync(s)
            if not await _until(tel.health_all_ok, 20.0):
                return f"vehicle {sysid}: never healthy"
            await act.arm()
            await act.takeoff()
            east0 = (sysid - 1) * SPACING_M        # this vehicle's own origin in the fleet frame
            x, y, z = xi0[sysid - 1]
            target = PositionNedYaw(y, x - east0, -z, 0.0)
            await off.set_position_ned(target)
            await off.start()

            async def there():
                p = (await tel.position_velocity_ned()).position
                return math.dist((p.north_m, p.east_m, p.down_m),
                                 (target.north_m, target.east_m, target.down_m)) < 0.1
            ok = await _until(there, timeout)
            p = (await tel.position_velocity_ned()).position
            err = math.dist((p.north_m, p.east_m, p.down_m), (target.north_m, target.east_m, target.down_m))
            await act.land()

            async def down():
                return not await tel.armed()
            landed = await _until(down, timeout)
            return (f"vehicle {sysid}: corner ({x:+.2f}, {y:+.2f}, {z:.2f}) m ENU "
                    f"{'reached' if ok else 'NOT reached'} (error {err * 1000:.0f} mm), "
                    f"{'landed and disarmed' if landed else 'did NOT land'}")
        lines = list(await asyncio.gather(*(one(i) for i in sorted(systems))))
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="mlcs demo", description=__doc__)
    ap.add_argument("--speed-factor", type=float, default=5.0)
    a = ap.parse_args(argv)
    count = 3
    print(f"mlcs demo: starting {count} SITL vehicles at speed factor x{a.speed_factor:g} "
          f"(simulation runs {a.speed_factor:g}x faster than the wall clock)", flush=True)
    sitl = subprocess.Popen([sys.executable, "-m", "vehicle_sitl", "--count", str(count),
                             "--speed-factor", str(a.speed_factor)], stderr=subprocess.DEVNULL)
    try:
        lines = asyncio.run(_fly(count, timeout=120.0 / a.speed_factor + 30.0))
    finally:
        sitl.send_signal(signal.SIGTERM)
        sitl.wait(timeout=10)
    for ln in lines:
        print(ln)
    ok = all("reached" in ln and "NOT" not in ln and "landed" in ln for ln in lines)
    print("mlcs demo: " + ("all vehicles flew and landed" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
