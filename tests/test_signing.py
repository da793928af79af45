"""Signing that protects (issue 9): a vehicle with a key acts on nothing unsigned, wrongly signed
or replayed — thousands of forged commands, setpoints, parameter and mission messages against a
real `mlcs sitl`, every one counted as dropped — and one forged frame cannot lock its operator
out; a ground station with the wrong key is refused with a clear error and arms nothing."""

from __future__ import annotations

import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink.px4 import Mode

KEY = bytes(range(1, 33))
SPEED = 4.0
EACH = 100                     # copies of every forged message, per way of forging
UNITS_PER_S = 100_000          # MAVLink 2 timestamps: 10 us since 2015-01-01
EPOCH_2015 = 1420070400


def _now_ts() -> int:
    return int((time.time() - EPOCH_2015) * UNITS_PER_S)


def _encoder(key: bytes | None, link_id: int, timestamp: int | None = None, system: int = 245) -> mav.MAVLink:
    enc = mav.MAVLink(None, srcSystem=system, srcComponent=190)
    if key is not None:
        enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.link_id = key, True, link_id
        enc.signing.timestamp = _now_ts() if timestamp is None else timestamp
    return enc


def _dangerous(target: int = 1) -> list[mav.MAVLink_message]:
    """One of every message that changes what a vehicle does."""
    return [
        mav.MAVLink_command_long_message(target, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0),
        mav.MAVLink_command_long_message(target, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5.0),
        mav.MAVLink_command_long_message(target, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0),
        mav.MAVLink_command_int_message(target, 1, mav.MAV_FRAME_GLOBAL_INT, mav.MAV_CMD_DO_REPOSITION, 0, 0,
                                        -1, 0, 0, 0, 473977420, 85455940, 500.0),
        mav.MAVLink_set_mode_message(target, 1, 6 << 16),
        mav.MAVLink_set_position_target_local_ned_message(0, target, 1, mav.MAV_FRAME_LOCAL_NED, 0b110111111000,
                                                          5.0, 5.0, -5.0, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_set_position_target_global_int_message(0, target, 1, mav.MAV_FRAME_GLOBAL_INT, 0b110111111000,
                                                           473977420, 85455940, 500.0, 0, 0, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_param_set_message(target, 1, b"COM_OF_LOSS_T", 42.0, mav.MAV_PARAM_TYPE_REAL32),
        mav.MAVLink_mission_count_message(target, 1, 3),
        mav.MAVLink_mission_clear_all_message(target, 1),
    ]


def _send(sock: socket.socket, port: int, frames: list[bytes]) -> None:
    """Bounded, paced so the vehicle's socket buffer never overflows (every frame must be counted)."""
    for k, buf in enumerate(frames):
        sock.sendto(buf, ("127.0.0.1", port))
        if k % 50 == 49:
            time.sleep(0.01)


def _dropped(report: str) -> tuple[int, int]:
    """(api unsigned-dropped, gcs unsigned-dropped) from the vehicle's stop report."""
    m = re.search(r"rx api \d+ ok/\d+ bad/(\d+) unsigned, gcs \d+ ok/\d+ bad/(\d+) unsigned", report)
    assert m is not None, report
    return int(m[1]), int(m[2])


@pytest.mark.timeout(90)
def test_thousands_of_forged_messages_are_dropped_and_counted_and_none_is_acted_on(fleet_factory, tmp_path):
    key_file = tmp_path / "fleet.key"
    key_file.write_text(KEY.hex() + "\n")
    key_file.chmod(0o600)
    fleet = fleet_factory(1, speed_factor=SPEED, extra=["--signing-key-file", str(key_file)])
    legit = VehicleLink(f"udpin://127.0.0.1:{fleet.gcs_remote_port}", signing_key=KEY)
    legit.open(timeout=10.0)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert legit.wait_for(lambda m: m.get_type() == "SYS_STATUS" and
                              m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK, 10.0)
        loss_t = legit.get_param("COM_OF_LOSS_T")
        # A genuine signed ARM from a second signer: it works once...
        enc = _encoder(KEY, link_id=7)
        captured = _dangerous()[0].pack(enc)
        _send(sock, fleet.api_port(0), [captured])
        assert legit.wait_armed(True, 3.0)
        assert legit.disarm() == mav.MAV_RESULT_ACCEPTED and legit.wait_armed(False, 3.0)
        # ...then unsigned, wrongly signed, signed too long ago (a new stream a minute behind) and replayed
        forged = []
        for enc in (_encoder(None, 0), _encoder(bytes(32), 3), _encoder(KEY, 9, _now_ts() - 120 * UNITS_PER_S)):
            forged += [m.pack(enc) for m in _dangerous() for _ in range(EACH)]
        forged += [captured] * (5 * EACH)
        _send(sock, fleet.api_port(0), forged)
        # One forged frame in the operator's own stream, from the far future: it must not lock them out.
        future = _encoder(bytes(32), 0, _now_ts() + 10 ** 12, system=255)
        _send(sock, fleet.gcs_port(0), [mav.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(future)])
        time.sleep(1.0)
        assert legit.arm() == mav.MAV_RESULT_ACCEPTED                   # the operator still commands it
        assert legit.wait_armed(True, 3.0) and legit.disarm() == mav.MAV_RESULT_ACCEPTED
        assert legit.wait_armed(False, 3.0)
        assert legit.mode is Mode.LOITER
        assert legit.get_param("COM_OF_LOSS_T") == pytest.approx(loss_t)
    finally:
        legit.close()
        sock.close()
    fleet.stop()
    report = "".join(fleet.lines)
    assert _dropped(report) == (len(forged), 1), report                 # every forgery counted, none missed
    assert "setpoints rejected 0" in report and "offboard 0 setpoints" in report


@pytest.mark.timeout(90)
def test_a_ground_station_with_the_wrong_key_is_refused_and_arms_nothing(fleet_factory, tmp_path):
    fleet = fleet_factory(3, speed_factor=SPEED, extra=["--signing-key", KEY.hex(), "--no-truth"])
    wrong = tmp_path / "wrong.key"
    wrong.write_bytes(bytes(32))                                        # 32 raw bytes: also a key file
    urls = sum((["--vehicle", f"udpin://127.0.0.1:{fleet.api_remote_port(i)}"] for i in range(3)), [])
    r = subprocess.run([sys.executable, "-m", "ground_station.cli.fly", "circle-yaw", *urls,
                        "--speed-factor", str(SPEED), "--connect-timeout", "3", "--signing-key-file", str(wrong),
                        "--runs", str(tmp_path / "runs")], capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode != 0
    out = r.stdout + r.stderr
    assert "never connected" in out and "failed our signature check" in out, out
    assert bytes(32).hex() not in out and KEY.hex() not in out                   # no key is ever printed
    right = [VehicleLink(f"udpin://127.0.0.1:{fleet.api_remote_port(i)}", signing_key=KEY) for i in range(3)]
    try:
        for link in right:
            link.open(timeout=5.0)
            assert not link.armed
    finally:
        for link in right:
            link.close()


def test_key_files_are_read_and_bad_ones_refused_without_quoting_them(tmp_path):
    from bridge.mavlink.signing_key import read_file
    hex_file, raw_file, bad = tmp_path / "a.key", tmp_path / "b.key", tmp_path / "c.key"
    hex_file.write_text("  " + KEY.hex().upper() + "\n")
    raw_file.write_bytes(KEY)
    bad.write_text("secret-but-not-a-key")
    assert read_file(hex_file) == KEY and read_file(raw_file) == KEY
    with pytest.raises(ValueError) as e:
        read_file(bad)
    assert "64 hex digits" in str(e.value) and "secret" not in str(e.value)
    with pytest.raises(ValueError, match="cannot read"):
        read_file(tmp_path / "missing.key")
