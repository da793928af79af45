"""bridge.link.vehicle_link against a scripted fake autopilot (tests/sitl_fleet.FakeAutopilot), for what a
real vehicle will not do on demand: heartbeats of other systems on the link, commands never
ACKed or answered IN_PROGRESS, ACKs for somebody else, no vehicle at all."""

from __future__ import annotations

import re
import time

import pytest
from test_link import HOST, NAN, until

from bridge.link.errors import CommandError, LinkError
from bridge.link.offboard import NedSetpoint
from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import FakeAutopilot, free_udp_port, mav


@pytest.mark.sitl
@pytest.mark.timeout(20)
def test_sysid_discovery_ignores_gcs_and_companion_heartbeats_and_no_ack_retries():
    in_progress, accepted = mav.MAV_RESULT_IN_PROGRESS, mav.MAV_RESULT_ACCEPTED
    replies = {mav.MAV_CMD_DO_SET_MODE: [(0.0, in_progress, None), (0.6, accepted, None)],
               mav.MAV_CMD_NAV_LAND: [(0.0, accepted, 42)]}          # ACK for somebody else
    with FakeAutopilot(sysid=5, replies=replies) as fake:
        link = VehicleLink(f"udpout://{HOST}:{fake.port}")
        try:
            link.open(timeout=3.0)              # our heartbeat starts the conversation
            assert link.sysid == 5, "adopted a GCS or companion heartbeat"
            assert link.mode is Mode.LOITER and not link.armed and link.alive()
            assert link.stats.rx_other > 0      # the GCS and companion were seen and ignored

            t0 = time.monotonic()
            with pytest.raises(CommandError) as e:
                link.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout=0.2, retries=2)
            assert 0.55 < time.monotonic() - t0 < 2.0
            assert e.value.result is None and e.value.command == mav.MAV_CMD_COMPONENT_ARM_DISARM
            assert re.search(r"vehicle 5 \(udpout://127\.0\.0\.1:\d+\): ARM_DISARM: no COMMAND_ACK after 3",
                             str(e.value)), str(e.value)
            assert link.stats.commands_retried == 2

            def arms() -> list:
                return [m for m in fake.of_type("COMMAND_LONG") if m.command == mav.MAV_CMD_COMPONENT_ARM_DISARM]
            assert until(lambda: len(arms()) >= 3, 5.0)           # the fake has read the last one
            sent = arms()
            assert [m.confirmation for m in sent] == [0, 1, 2]
            assert {(m.target_system, m.target_component) for m in sent} == {(5, 1)}

            # IN_PROGRESS keeps waiting past the timeout, without re-sending
            assert link.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3, timeout=0.3, retries=0) == accepted
            assert len([m for m in fake.of_type("COMMAND_LONG") if m.command == mav.MAV_CMD_DO_SET_MODE]) == 1

            # an ACK addressed to another system is not ours
            with pytest.raises(CommandError) as e:
                link.command(mav.MAV_CMD_NAV_LAND, timeout=0.3, retries=0)
            assert e.value.result is None

            # a listener that blocks on a command would deadlock the reader: refused at once
            errors: list = []

            def commanding_listener(m):
                if m.get_type() == "HEARTBEAT" and not errors:
                    try:
                        link.arm()
                    except LinkError as exc:
                        errors.append(exc)
            link.add_listener(commanding_listener)
            assert until(lambda: bool(errors), 5.0)               # at the fake's next heartbeat (10 Hz)
            assert "deadlock" in str(errors[0]) and link.alive()
        finally:
            link.close()


@pytest.mark.sitl
@pytest.mark.timeout(20)
def test_a_mode_change_never_acked_is_taken_from_the_heartbeat_only_when_it_reports_that_mode():
    """Every ACK lost (the fake answers no DO_SET_MODE) while its heartbeat says AUTO.LOITER:
    asking for AUTO.LOITER succeeds on the heartbeat, asking for OFFBOARD still fails."""
    with FakeAutopilot(sysid=5) as fake:
        link = VehicleLink(f"udpout://{HOST}:{fake.port}", command_timeout_s=0.2, command_retries=2)
        try:
            link.open(timeout=3.0)
            assert link.hold() == mav.MAV_RESULT_ACCEPTED
            assert link.stats.modes_seen_not_acked == 1 and link.stats.commands_retried == 2
            with pytest.raises(CommandError) as e:
                link.start_offboard()
            assert e.value.result is None and e.value.command == mav.MAV_CMD_DO_SET_MODE
            assert link.stats.modes_seen_not_acked == 1

            def mode_commands() -> int:
                return len([m for m in fake.of_type("COMMAND_LONG") if m.command == mav.MAV_CMD_DO_SET_MODE])
            assert until(lambda: mode_commands() >= 6, 5.0) and mode_commands() == 6   # three attempts each
        finally:
            link.close()


@pytest.mark.sitl
@pytest.mark.timeout(20)
def test_nan_setpoint_sends_nothing_and_valid_one_is_px4_shaped():
    with FakeAutopilot(sysid=3) as fake:
        link = VehicleLink(f"udpout://{HOST}:{fake.port}", sysid=3)
        try:
            link.open(timeout=3.0)
            with pytest.raises(ValueError):
                link.send_setpoint(NedSetpoint(position=(0.0, NAN, -1.0)))
            with pytest.raises(TypeError):
                link.send_setpoint((0.0, 0.0, -1.0))  # type: ignore[arg-type]
            time.sleep(0.3)
            assert link.setpoints_sent == 0 and link.last_setpoint is None
            assert fake.of_type("SET_POSITION_TARGET_LOCAL_NED") == []

            sp = NedSetpoint(position=(1.0, 2.0, -3.0), velocity=(0.1, 0.2, 0.3), yaw=0.25)
            link.send_setpoint(sp, time_boot_ms=1234)
            assert until(lambda: fake.of_type("SET_POSITION_TARGET_LOCAL_NED"), 5.0)
            (m,) = fake.of_type("SET_POSITION_TARGET_LOCAL_NED")
            assert (m.target_system, m.target_component, m.coordinate_frame) == (3, 1, mav.MAV_FRAME_LOCAL_NED)
            assert m.type_mask == sp.type_mask() == 0b1001_1100_0000   # PX4 docs pos+vel 0x0DC0, with yaw
            assert (m.x, m.y, m.z, m.yaw, m.time_boot_ms) == pytest.approx((1.0, 2.0, -3.0, 0.25, 1234))

            # keep-alive: re-sends the last setpoint at the rate, and stops when told
            link.keep_streaming(20.0)
            time.sleep(0.5)                       # the keep-alive's rate is of the wall clock
            link.stop_streaming()
            assert until(lambda: len(fake.of_type("SET_POSITION_TARGET_LOCAL_NED")) == link.setpoints_sent, 5.0)
            n = len(fake.of_type("SET_POSITION_TARGET_LOCAL_NED"))
            assert 6 <= n <= 14, n
            assert link.stats.setpoints_resent == link.setpoints_sent - 1
            time.sleep(0.2)
            assert len(fake.of_type("SET_POSITION_TARGET_LOCAL_NED")) == n

            # max_stale_s: a dead control loop lets PX4's offboard-loss failsafe take over
            link.keep_streaming(20.0, max_stale_s=0.3)
            time.sleep(0.6)
            link.stop_streaming()
            assert len(fake.of_type("SET_POSITION_TARGET_LOCAL_NED")) == n  # last fresh one was > 0.3 s ago
        finally:
            link.close()


@pytest.mark.sitl
@pytest.mark.timeout(10)
def test_open_without_vehicle_names_url():
    port = free_udp_port()
    link = VehicleLink(f"udpin://{HOST}:{port}", sysid=4)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match=rf"vehicle 4 \(udpin://127.0.0.1:{port}\): no heartbeat .* within 0.5s"):
        link.open(timeout=0.5)
    assert time.monotonic() - t0 < 1.5
    with pytest.raises(LinkError, match="not open"):
        link.arm()
