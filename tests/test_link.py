"""bridge.link.vehicle_link against real SITL vehicle processes (test_link_scripted: against a scripted fake).

Vehicles run K times faster than real time; the link's own timeouts and heartbeats are in wall
time, as they would be against a real PX4.
"""

from __future__ import annotations

import asyncio
import math
import re
import threading
import time

import pytest

from bridge.link.errors import CommandError, LinkError, command_name
from bridge.link.offboard import NedSetpoint
from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink.px4 import Mode, message_interval_us
from bridge.mavlink.url import parse_url
from vehicle_sitl.testing.sitl_fleet import mav

K = 4                                  # simulation speed factor
NAN = float("nan")
HOST = "127.0.0.1"
KEY = bytes(range(1, 33))



# ----- helpers -------------------------------------------------------------------------------
def api_link(fleet, i: int = 0, **kw) -> VehicleLink:
    """Our link where MAVSDK would listen for vehicle i (PX4's udpin://:14540+i)."""
    link = VehicleLink(f"udpin://{HOST}:{fleet.api_remote_port(i)}", **kw)
    link.open(timeout=5.0)
    return link


def wait_healthy(link: VehicleLink, timeout: float = 10.0) -> bool:
    return link.wait_for(lambda m: m.get_type() == "SYS_STATUS"
                         and m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK,
                         timeout) is not None


def wait_position(link: VehicleLink, ned, tol: float, timeout: float):
    return link.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED"
                         and math.dist((m.x, m.y, m.z), ned) < tol, timeout)


def until(cond, timeout: float) -> bool:
    """Poll cond until it holds (True) or the timeout (False): for what another thread delivers."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


SETTLED = 0.02              # m/s: hovering, not passing through the take-off's overshoot


def fly_offboard(link: VehicleLink, target, takeoff_alt: float | None = None) -> dict:
    """Arm, take off, stream, enter offboard, fly to target, follow a velocity, hold, land."""
    out: dict = {}
    assert wait_healthy(link), f"{link.name} never healthy"
    assert link.arm() == mav.MAV_RESULT_ACCEPTED
    assert link.wait_armed(True, 5.0)
    link.takeoff(takeoff_alt)
    out["loiter"] = link.wait_mode(Mode.LOITER, 30.0)
    # AUTO.LOITER comes while still climbing and overshoots by ~0.18 m: the altitude it hovers
    # at is the first stopped sample within 0.1 m of MIS_TAKEOFF_ALT (2 m) or takeoff_alt
    alt = 2.0 if takeoff_alt is None else takeoff_alt
    p = link.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and abs(m.z + alt) < 0.1
                      and math.dist((m.vx, m.vy, m.vz), (0.0, 0.0, 0.0)) < SETTLED, 30.0)
    out["takeoff_alt"] = None if p is None else -p.z
    p = p or link.latest("LOCAL_POSITION_NED")
    link.send_setpoint(NedSetpoint(position=(p.x, p.y, p.z), yaw=0.0))
    link.keep_streaming(10.0 * K)
    time.sleep(1.0)                             # setpoints stream for 1 s before OFFBOARD
    out["streamed"] = link.setpoints_sent
    link.start_offboard()
    out["offboard"] = link.wait_mode(Mode.OFFBOARD, 3.0)
    link.send_setpoint(NedSetpoint(position=target, yaw=0.0))
    out["reached"] = wait_position(link, target, 0.1, 30.0)
    link.send_setpoint(NedSetpoint(velocity=(0.3, 0.2, 0.0), yaw=0.0))
    out["velocity"] = link.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED"
                                    and math.hypot(m.vx - 0.3, m.vy - 0.2) < 0.03, 20.0)
    link.hold()
    out["held"] = link.wait_mode(Mode.LOITER, 3.0)
    link.stop_streaming()
    link.land()
    out["disarmed"] = link.wait_armed(False, 40.0)
    return out


def check_flight(out: dict, takeoff_alt: float) -> None:
    assert out["loiter"], "never reached AUTO.LOITER after take-off"
    # first stopped: 1.9 mm off at 2 m, 2.8 mm at 1.5 m (the same every run, with or without a
    # CPU hog: the take-off is the same in vehicle time); the bound is 3x the larger
    assert out["takeoff_alt"] is not None and out["takeoff_alt"] == pytest.approx(takeoff_alt, abs=0.0085)
    assert out["streamed"] >= 2 * K, "keep-alive did not stream"
    assert out["offboard"], "OFFBOARD not entered"
    assert out["reached"] is not None, "did not get within 0.1 m of the target"
    assert out["velocity"] is not None, "did not follow the velocity setpoint"
    assert out["held"], "hold() did not switch to AUTO.LOITER"
    assert out["disarmed"], "did not land and disarm"


# ----- pure parts ----------------------------------------------------------------------------
def test_parse_url():
    assert parse_url("udpin://0.0.0.0:14540") == "udpin:0.0.0.0:14540"
    assert parse_url("udpin://:14540") == "udpin:0.0.0.0:14540"
    assert parse_url("udpout://192.168.1.5:14580") == "udpout:192.168.1.5:14580"
    assert parse_url("tcp://localhost:5760") == "tcp:localhost:5760"
    assert parse_url("serial:///dev/ttyUSB0:57600") == "/dev/ttyUSB0,57600"
    assert parse_url("serial:///dev/ttyACM0") == "/dev/ttyACM0,57600"
    for bad in ["udp://:14540", "udpin:0.0.0.0:14540", "udpout://:14580", "tcp://host", "udpin://h:99999",
                "", "14540", "serial://"]:
        with pytest.raises(ValueError, match="udpin://HOST:PORT.*serial:///dev/ttyUSB0:57600"):
            parse_url(bad)


def test_setpoint_type_mask_and_validation():
    assert NedSetpoint(position=(1, 2, -3)).type_mask() == 0b1101_1111_1000        # PX4 docs: 0x0DF8
    assert NedSetpoint(position=(1, 2, -3), yaw=0.5).type_mask() == 0b1001_1111_1000
    assert NedSetpoint(velocity=(1, 0, 0)).type_mask() == 0x0DC7
    assert NedSetpoint(acceleration=(0, 0, 1)).type_mask() == 0x0C3F
    assert NedSetpoint(position=(0, 0, -2), velocity=(1, 0, 0), acceleration=(0, 0, 0),
                       yaw=0, yaw_rate=0).type_mask() == 0
    assert NedSetpoint(yaw_rate=0.1).type_mask() == 0x05FF
    for bad in [dict(position=(NAN, 0, 0)), dict(velocity=(0, math.inf, 0)), dict(yaw=NAN),
                dict(yaw_rate=-math.inf), dict(acceleration=(0, 0)), dict(position="abc"), {}]:
        with pytest.raises(ValueError):
            NedSetpoint(**bad)
    assert NedSetpoint(position=[1, 2, 3]).position == (1.0, 2.0, 3.0)   # lists become tuples



def test_command_names():
    assert command_name(mav.MAV_CMD_COMPONENT_ARM_DISARM) == "ARM_DISARM"
    assert command_name(mav.MAV_CMD_NAV_TAKEOFF) == "NAV_TAKEOFF"


def test_a_message_rate_becomes_set_message_intervals_interval_and_0_hz_stops_the_stream():
    assert message_interval_us(50.0) == 20_000.0
    assert message_interval_us(0.0) == -1.0                # MAVLink's 0 would restore the default rate
    for bad in (-1.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="message rate"):
            message_interval_us(bad)


# ----- against real SITL vehicles --------------------------------------------------------------
@pytest.mark.timeout(30)
def test_open_udpin_and_udpout_discover_sysid(fleet_factory):
    # one vehicle process as instance 1 (sysid 2, ports of index 1): the last --instance wins
    fleet = fleet_factory(1, speed_factor=K, extra=["--instance", "1"])
    inbound = VehicleLink(f"udpin://{HOST}:{fleet.api_remote_port(1)}")
    outbound = VehicleLink(f"udpout://{HOST}:{fleet.api_port(1)}")
    try:
        inbound.open(timeout=5.0)
        outbound.open(timeout=5.0)          # the vehicle only answers once it heard our heartbeat
        seen: list = []
        outbound.add_listener(lambda m: 1 / 0)            # a broken listener never stops the reader
        outbound.add_listener(seen.append)
        for link in (inbound, outbound):
            assert link.sysid == 2
            assert link.mode is Mode.LOITER and link.armed is False
            assert link.heartbeat_age() < 1.5 and link.alive()
            assert link.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", 2.0) is not None
            assert link.heard_age() < 0.1          # any message counts: the 50 Hz state just arrived
        assert until(lambda: len(seen) > 50, 5.0)          # the listener after the broken one was called
        n = len(seen)                                       # before the errors: the reader goes on meanwhile
        assert all(m.get_srcSystem() == 2 for m in seen[:n])
        assert outbound.stats.listener_errors >= n
        assert outbound.stats.rx_messages > 50 and outbound.stats.rx_bad == 0
        with pytest.raises(LinkError, match="vehicle 2"):
            outbound.open()
    finally:
        inbound.close()
        outbound.close()
    assert math.isinf(VehicleLink("udpin://:1").heartbeat_age()) and math.isinf(VehicleLink("udpin://:1").heard_age())


@pytest.mark.timeout(40)
def test_commands_acks_and_params(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K)
    link = api_link(fleet)
    try:
        url = link.url
        with pytest.raises(CommandError) as e:
            link.takeoff()                                   # disarmed: PX4 says TEMPORARILY_REJECTED
        assert e.value.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        assert str(e.value) == f"vehicle 1 ({url}): NAV_TAKEOFF refused: TEMPORARILY_REJECTED"
        with pytest.raises(CommandError, match=r"ARM_DISARM refused: DENIED") as e:
            link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 7)
        assert e.value.result == mav.MAV_RESULT_DENIED and e.value.result_name == "DENIED"
        with pytest.raises(CommandError, match="UNSUPPORTED") as e:
            link.command(mav.MAV_CMD_DO_SET_SERVO, 1, 1500)
        assert e.value.result == mav.MAV_RESULT_UNSUPPORTED

        home = link.request_message(mav.MAVLINK_MSG_ID_HOME_POSITION)
        assert home is not None and home.altitude == 488000
        assert link.set_message_interval(mav.MAVLINK_MSG_ID_ALTITUDE, 20.0) == mav.MAV_RESULT_ACCEPTED

        # commands from several threads at once, two of them with the same command id
        results: dict[str, object] = {}

        def run(tag, fn):
            try:
                results[tag] = fn()
            except Exception as exc:  # noqa: BLE001
                results[tag] = exc
        jobs = {"home": lambda: link.request_message(mav.MAVLINK_MSG_ID_HOME_POSITION),
                "version": lambda: link.request_message(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                "rate1": lambda: link.set_message_interval(mav.MAVLINK_MSG_ID_ATTITUDE, 10.0),
                "rate2": lambda: link.set_message_interval(mav.MAVLINK_MSG_ID_ATTITUDE, 25.0),
                "mode": lambda: link.hold()}
        threads = [threading.Thread(target=run, args=(k, f)) for k, f in jobs.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10.0)
        assert results["home"].get_type() == "HOME_POSITION"
        assert results["version"].get_type() == "AUTOPILOT_VERSION"
        assert results["rate1"] == results["rate2"] == results["mode"] == mav.MAV_RESULT_ACCEPTED

        # parameters: float and PX4's bytewise int32
        assert link.get_param("MIS_TAKEOFF_ALT") == pytest.approx(2.0)
        assert link.set_param("MIS_TAKEOFF_ALT", 1.75) == 1.75
        assert link.get_param("MIS_TAKEOFF_ALT") == 1.75
        assert link.get_param("COM_OBL_RC_ACT") == 5
        assert link.set_param("COM_OBL_RC_ACT", 4) == 4
        assert link.get_param("COM_OBL_RC_ACT") == 4
        assert link.get_param("MAV_SYS_ID") == 1
        with pytest.raises(LinkError, match=r"vehicle 1 .*COM_OBL_RC_ACT set to 99 but the vehicle kept 4"):
            link.set_param("COM_OBL_RC_ACT", 99)
        with pytest.raises(ValueError):
            link.set_param("COM_OBL_RC_ACT", 4.5)
        with pytest.raises(LinkError, match="no PARAM_VALUE for NO_SUCH_PARAM"):
            link.get_param("NO_SUCH_PARAM", timeout=0.3)
        # several at once, as the pre-flight audit reads them: the same values, None for an unknown
        names = ["MIS_TAKEOFF_ALT", "COM_OBL_RC_ACT", "MAV_SYS_ID", "COM_OF_LOSS_T", "NO_SUCH_PARAM"]
        got = link.get_params(names, timeout=0.6)
        assert got == {"MIS_TAKEOFF_ALT": 1.75, "COM_OBL_RC_ACT": 4, "MAV_SYS_ID": 1,
                       "COM_OF_LOSS_T": link.get_param("COM_OF_LOSS_T"), "NO_SUCH_PARAM": None}, got
        # stream rates, several at once: a stream the vehicle does not know is refused, the rest set
        assert link.set_message_intervals({mav.MAVLINK_MSG_ID_ALTITUDE: 0.0, mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
                                           999_999: 1.0}) == [999_999]

        assert wait_healthy(link)
        assert link.arm() == mav.MAV_RESULT_ACCEPTED
        assert link.wait_armed(True, 3.0) and link.armed
        assert link.disarm() == mav.MAV_RESULT_ACCEPTED
        assert link.wait_armed(False, 3.0)
        assert link.stats.commands_retried == 0
    finally:
        link.close()


@pytest.mark.timeout(60)
def test_full_flight_through_the_link_and_tlog(fleet_factory, tmp_path):
    from pymavlink import mavutil
    fleet = fleet_factory(1, speed_factor=K)
    tlog = tmp_path / "v1.tlog"
    link = api_link(fleet, tlog_path=tlog)
    try:
        out = fly_offboard(link, (1.0, -0.5, -2.0), takeoff_alt=1.5)
        check_flight(out, 1.5)
        assert link.stats.listener_errors == 0 and link.stats.rx_bad == 0
        sent = link.setpoints_sent
    finally:
        link.close()

    log = mavutil.mavlink_connection(str(tlog))
    kinds: dict[tuple[str, int], int] = {}
    links: set[int] = set()
    for _ in range(1_000_000):
        m = log.recv_match()
        if m is None:
            break
        key = (m.get_type(), m.get_srcSystem())
        kinds[key] = kinds.get(key, 0) + 1
        if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
            links.add(m._link)
    assert kinds.get(("HEARTBEAT", 1), 0) >= 5             # the vehicle's
    assert kinds.get(("HEARTBEAT", 255), 0) >= 5           # ours
    assert kinds.get(("SET_POSITION_TARGET_LOCAL_NED", 255)) == sent
    assert kinds.get(("COMMAND_ACK", 1), 0) >= 5 and kinds.get(("COMMAND_LONG", 255), 0) >= 5
    assert kinds.get(("LOCAL_POSITION_NED", 1), 0) > 100
    assert links == {3}                                    # MAVProxy's "sent by us" mark


@pytest.mark.timeout(40)
def test_signing(fleet_factory):
    fleet = fleet_factory(1, speed_factor=K, extra=["--signing-key", KEY.hex()])
    signed = api_link(fleet, signing_key=KEY)
    try:
        assert wait_healthy(signed)
        assert signed.arm() == mav.MAV_RESULT_ACCEPTED        # our signed command was accepted
        assert signed.wait_armed(True, 3.0)
        assert signed.disarm() == mav.MAV_RESULT_ACCEPTED
        assert signed.stats.unsigned_dropped == 0

        # No key: pymavlink parses signed frames without checking them, so telemetry arrives,
        # but the vehicle drops our unsigned commands.
        unsigned = VehicleLink(f"udpin://{HOST}:{fleet.gcs_remote_port}")
        try:
            unsigned.open(timeout=5.0)
            assert unsigned.sysid == 1 and unsigned.mode is Mode.LOITER
            assert unsigned.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED" and m._signed is False,
                                     2.0) is not None
            with pytest.raises(CommandError) as e:
                unsigned.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.3, retries=1)
            assert e.value.result is None
        finally:
            unsigned.close()

        # A wrong key: every frame from the vehicle fails its signature check and is dropped.
        wrong = VehicleLink(f"udpin://{HOST}:{fleet.gcs_remote_port}", signing_key=bytes(32))
        with pytest.raises(LinkError, match="no heartbeat"):
            wrong.open(timeout=1.0)
        assert wrong.stats.unsigned_dropped > 0 and wrong.stats.rx_messages == 0

        # Unsigned udpout: the vehicle drops our heartbeat, so it never starts talking to us.
        with pytest.raises(LinkError, match="no heartbeat"):
            VehicleLink(f"udpout://{HOST}:{fleet.api_port(0)}").open(timeout=1.0)
        assert not signed.armed
    finally:
        signed.close()
    fleet.stop()
    report = "".join(fleet.lines)
    m = re.search(r"rx api (\d+) ok/\d+ bad/(\d+) unsigned, gcs (\d+) ok/\d+ bad/(\d+) unsigned", report)
    assert m, report
    api_ok, api_unsigned, gcs_ok, gcs_unsigned = map(int, m.groups())
    assert api_ok > 0 and api_unsigned > 0            # the unsigned udpout link's heartbeats
    assert gcs_unsigned > 0                           # the unsigned and wrong-key links' traffic


@pytest.mark.timeout(60)
def test_coexists_with_mavsdk_on_the_gcs_port(fleet_factory):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.telemetry import FlightMode

    fleet = fleet_factory(1, speed_factor=K)
    link = api_link(fleet)
    target = (1.5, 0.5, -2.0)

    async def main() -> tuple[dict, list, list]:
        cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        async with Mavsdk(cfg) as m:
            await m.add_any_connection(f"udpin://{HOST}:{fleet.gcs_remote_port}")
            systems = []
            deadline = time.monotonic() + 10.0
            while not systems and time.monotonic() < deadline:
                systems = await m.get_systems()
                await asyncio.sleep(0.1)
            assert systems, "MAVSDK did not discover the vehicle"
            telemetry = TelemetryAsync(systems[0])
            modes, positions = [], []
            flight = asyncio.ensure_future(asyncio.to_thread(fly_offboard, link, target))
            deadline = time.monotonic() + 50.0
            while not flight.done() and time.monotonic() < deadline:
                modes.append(await telemetry.flight_mode())
                p = (await telemetry.position_velocity_ned()).position
                positions.append((p.north_m, p.east_m, p.down_m))
                await asyncio.sleep(0.1)
            return await flight, modes, positions

    try:
        out, modes, positions = asyncio.run(main())
    finally:
        link.close()
    check_flight(out, 2.0)                                        # NaN take-off: MIS_TAKEOFF_ALT
    assert FlightMode.OFFBOARD in modes, set(modes)
    assert FlightMode.HOLD in modes and FlightMode.LAND in modes, set(modes)
    seen = [p for p in positions if all(math.isfinite(c) for c in p)]   # NaN until its first sample
    assert len(seen) > 10
    assert min(math.dist(p, target) for p in seen) < 0.2          # MAVSDK saw it get there
    assert max(-p[2] for p in seen) > 1.8 and seen[-1][2] > -0.1  # ... climb and land again
