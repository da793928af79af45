"""The real MAVSDK client (mavsdk 4.1) flies our SITL vehicles exactly as it flies PX4 SITL.

One Mavsdk instance, three vehicle processes on free loopback ports: every vehicle connects,
reports healthy and PX4, arms, takes off to MIS_TAKEOFF_ALT, enters offboard with a position
setpoint and gets within 0.1 m, follows a velocity setpoint, flies MAVSDK's set_attitude and
set_attitude_rate (attitude offboard), loses its setpoint stream and holds, lands and disarms.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.info import InfoAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import Attitude, AttitudeRate, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState

from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import MavClient

SPEED = 2.0          # simulation runs 2x faster than the wall clock
COUNT = 3


async def until(probe, timeout: float, period: float = 0.05):
    """Poll an async probe until it returns something truthy (bounded in wall time)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = await probe()
        if value:
            return value
        await asyncio.sleep(period)
    return None


class Drone:
    """The MAVSDK plugins of one discovered system."""

    def __init__(self, system) -> None:
        self.system = system
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.param = ParamAsync(system)
        self.info = InfoAsync(system)

    async def ned(self):
        return (await self.telemetry.position_velocity_ned())


async def fly_one(d: Drone, takeoff_alt: float) -> dict:
    """The whole sequence for one vehicle; returns what was measured, for the assertions."""
    out: dict = {}
    out["healthy"] = await until(d.telemetry.health_all_ok, 20.0)
    await d.action.set_takeoff_altitude(takeoff_alt)
    out["takeoff_alt_param"] = await d.action.get_takeoff_altitude()
    await d.action.arm()
    out["armed"] = await until(d.telemetry.armed, 5.0)
    await d.action.takeoff()

    async def at_altitude():
        p = (await d.ned()).position
        return abs(-p.down_m - takeoff_alt) < 0.1 and await d.telemetry.flight_mode() == FlightMode.HOLD
    out["took_off"] = await until(at_altitude, 30.0)
    out["in_air"] = await d.telemetry.in_air()

    target = PositionNedYaw(1.0, -0.5, -takeoff_alt - 0.5, 90.0)
    await d.offboard.set_position_ned(target)
    await d.offboard.start()
    out["offboard_mode"] = await until(
        lambda: _is(d.telemetry.flight_mode(), FlightMode.OFFBOARD), 5.0)

    async def at_target():
        p = (await d.ned()).position
        return math.dist((p.north_m, p.east_m, p.down_m),
                         (target.north_m, target.east_m, target.down_m)) < 0.1
    out["reached"] = await until(at_target, 40.0)
    p = (await d.ned()).position
    out["position_error"] = math.dist((p.north_m, p.east_m, p.down_m),
                                      (target.north_m, target.east_m, target.down_m))

    await d.offboard.set_velocity_ned(VelocityNedYaw(0.3, 0.2, 0.0, 90.0))

    async def at_velocity():
        v = (await d.ned()).velocity
        return math.hypot(v.north_m_s - 0.3, v.east_m_s - 0.2) < 0.03
    out["velocity_followed"] = await until(at_velocity, 30.0)

    # Back to a position setpoint and hover there, so the stream can be lost from a hover.
    hover = PositionNedYaw(0.5, 0.5, -takeoff_alt, 90.0)
    await d.offboard.set_position_ned(hover)

    async def hovering():
        p, v = (await d.ned()).position, (await d.ned()).velocity
        return math.dist((p.north_m, p.east_m, p.down_m), (hover.north_m, hover.east_m, hover.down_m)) < 0.1 \
            and math.hypot(v.north_m_s, v.east_m_s, v.down_m_s) < 0.05
    out["hovering"] = await until(hovering, 40.0)

    # Attitude offboard as MAVSDK sends it (SET_ATTITUDE_TARGET): 5 deg nose down at the thrust
    # that hovers, level, then 30 deg/s of yaw rate; then back to the hover setpoint.
    hover_thrust = await d.param.get_param_float("MPC_THR_HOVER")
    yaw0 = (await d.telemetry.attitude_euler()).yaw_deg
    await d.offboard.set_attitude(Attitude(0.0, -5.0, yaw0, hover_thrust / math.cos(math.radians(5.0))))

    async def pitched():
        return abs((await d.telemetry.attitude_euler()).pitch_deg + 5.0) < 1.5
    out["attitude_flown"] = await until(pitched, 10.0)
    await d.offboard.set_attitude(Attitude(0.0, 0.0, yaw0, hover_thrust))
    await asyncio.sleep(1.0 / SPEED)
    await d.offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 30.0, hover_thrust))

    async def turning():
        return abs(math.degrees((await d.telemetry.attitude_angular_velocity_body()).yaw_rad_s) - 30.0) < 6.0
    out["rate_flown"] = await until(turning, 10.0)
    await d.offboard.set_position_ned(hover)
    out["back"] = await until(hovering, 40.0)
    return out


def _all_holding(fleet, timeout: float) -> bool:
    """Until every vehicle's heartbeat on the GCS port says AUTO.LOITER (the offboard-loss
    failsafe, COM_OF_LOSS_T of vehicle time after its last setpoint): the event, not a delay."""
    c = MavClient(fleet.gcs_remote_port, sysid=0)
    holding: set[int] = set()
    deadline = time.monotonic() + timeout
    try:
        while len(holding) < COUNT and time.monotonic() < deadline:
            m = c.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.1)
            if m is not None and m.custom_mode == Mode.LOITER.custom_mode:
                holding.add(m.get_srcSystem())
            elif m is not None:
                holding.discard(m.get_srcSystem())
    finally:
        c.close()
    return len(holding) == COUNT


async def _is(coro, expected) -> bool:
    return (await coro) == expected


@pytest.mark.timeout(240)
def test_mavsdk_flies_three_sitl_vehicles(fleet_factory):
    fleet = fleet_factory(COUNT, speed_factor=SPEED)
    asyncio.run(_three_vehicles(fleet))


async def _three_vehicles(fleet) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        handles = [await mavsdk.add_any_connection(f"udpin://127.0.0.1:{fleet.api_remote_port(i)}")
                   for i in range(COUNT)]

        async def all_systems():
            systems = await mavsdk.get_systems()
            return systems if len(systems) == COUNT else None
        systems = await until(all_systems, 15.0, 0.2)
        assert systems, "MAVSDK did not discover every vehicle"
        drones = {await s.get_system_id(): Drone(s) for s in systems}
        assert sorted(drones) == [1, 2, 3]
        for sysid, d in drones.items():
            assert await until(d.system.is_connected, 5.0)
            assert await d.system.has_autopilot()
            assert await d.system.autopilot_type() == Autopilot.PX4
            version = await d.info.get_version()
            assert version.flight_sw_major == 1, version  # identifies as PX4 v1.x
            assert await d.param.get_param_int("MAV_SYS_ID") == sysid

        alts = {sysid: 1.5 + 0.25 * sysid for sysid in drones}
        results = await asyncio.gather(*(fly_one(d, alts[s]) for s, d in drones.items()))
        for sysid, r in zip(drones, results):
            assert r["healthy"], f"vehicle {sysid} never reported healthy"
            assert r["takeoff_alt_param"] == pytest.approx(alts[sysid])
            assert r["armed"], f"vehicle {sysid} did not arm"
            assert r["took_off"], f"vehicle {sysid} did not reach MIS_TAKEOFF_ALT and hold"
            assert r["in_air"]
            assert r["offboard_mode"], f"vehicle {sysid} did not enter offboard"
            assert r["reached"], f"vehicle {sysid} did not get within 0.1 m: {r['position_error']:.3f} m"
            assert r["velocity_followed"], f"vehicle {sysid} did not follow the velocity setpoint"
            assert r["hovering"], f"vehicle {sysid} did not settle on its hover setpoint"
            assert r["attitude_flown"], f"vehicle {sysid} did not pitch to MAVSDK's set_attitude"
            assert r["rate_flown"], f"vehicle {sysid} did not turn at MAVSDK's set_attitude_rate"
            assert r["back"], f"vehicle {sysid} did not return to its hover setpoint after attitude offboard"

        # Setpoint stream lost: drop MAVSDK's links (its setpoint stream stops with them), let
        # COM_OF_LOSS_T pass, reconnect, and see every vehicle holding (COM_OBL_RC_ACT = 5).
        before = {s: (await d.ned()).position for s, d in drones.items()}
        for h in handles:
            await mavsdk.remove_connection(h)
        assert await asyncio.to_thread(_all_holding, fleet, 30.0), "the vehicles did not hold without setpoints"
        for i in range(COUNT):
            await mavsdk.add_any_connection(f"udpin://127.0.0.1:{fleet.api_remote_port(i)}")
        for sysid, d in drones.items():
            assert await until(lambda d=d: _is(d.telemetry.flight_mode(), FlightMode.HOLD), 10.0), \
                f"vehicle {sysid} did not hold after losing its setpoints"
            p = (await d.ned()).position
            b = before[sysid]
            assert math.dist((p.north_m, p.east_m, p.down_m), (b.north_m, b.east_m, b.down_m)) < 0.15

        for d in drones.values():
            await d.action.land()
        for sysid, d in drones.items():
            async def disarmed(d=d):
                return not await d.telemetry.armed()
            assert await until(disarmed, 60.0), f"vehicle {sysid} did not land and disarm"
            assert await d.telemetry.landed_state() == LandedState.ON_GROUND
            assert -(await d.ned()).position.down_m < 0.05
