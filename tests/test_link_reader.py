"""The link reader over UDP, against a vehicle that is a plain socket: what arrives in one datagram."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from bridge.link.vehicle_link import VehicleLink
from vehicle_sitl.testing.sitl_fleet import free_udp_port, mav

HOST = "127.0.0.1"
HOLD_S = 0.3      # how long a listener holds the reader up in the arrival tests


def _plain_vehicle(port: int) -> tuple[socket.socket, mav.MAVLink, threading.Event]:
    """A vehicle that is a plain socket, announcing itself to the udpin `port` (at most 15
    heartbeats over 3 s, until the returned event is set)."""
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind((HOST, 0))
    vehicle.settimeout(0.2)
    enc = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    heartbeat = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0,
                                              mav.MAV_STATE_STANDBY, 3).pack(enc)
    stop = threading.Event()

    def announce() -> None:
        for _ in range(15):
            if stop.wait(0.2):
                return
            vehicle.sendto(heartbeat, (HOST, port))
    threading.Thread(target=announce, daemon=True).start()
    return vehicle, enc, stop


def _needs_kernel_stamps() -> None:
    from bridge.link.connection import _kernel_stamps
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        if not _kernel_stamps(s):
            pytest.skip("this platform gives no kernel arrival stamps (the read's time is used)")


def test_udp_reader_takes_every_frame_of_a_packed_datagram_and_answers_the_peer():
    """PX4 packs several frames into one UDP datagram; the reader parses each datagram itself
    (not through mavfile), so every frame of it, a corrupt stretch counted as bad, and our
    heartbeat still reaching the vehicle that spoke first (udpin)."""
    port = free_udp_port()
    vehicle, enc, stop = _plain_vehicle(port)
    link = VehicleLink(f"udpin://{HOST}:{port}")
    seen: list[str] = []
    try:
        link.open(timeout=3.0)
        stop.set()
        link.add_listener(lambda m: seen.append(m.get_type()))
        packed = (mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(enc)
                  + mav.MAVLink_attitude_message(1000, 0.01, 0.02, 0.5, 0.0, 0.0, 0.0).pack(enc)
                  + b"\x00\x01\x02"
                  + mav.MAVLink_system_time_message(0, 1000).pack(enc))
        vehicle.sendto(packed, (HOST, port))
        deadline = time.monotonic() + 2.0
        while "SYSTEM_TIME" not in seen and time.monotonic() < deadline:
            time.sleep(0.01)
        assert [k for k in seen if k != "HEARTBEAT"] == ["LOCAL_POSITION_NED", "ATTITUDE", "SYSTEM_TIME"]
        assert link.latest("LOCAL_POSITION_NED").x == 1.0 and link.latest("ATTITUDE").yaw == pytest.approx(0.5)
        assert link.stats.rx_bad == 1          # the three stray bytes, and nothing lost after them
        got = []
        deadline = time.monotonic() + 2.5      # our GCS heartbeat goes out at 1 Hz
        while time.monotonic() < deadline and not got:
            try:
                data = vehicle.recv(1024)
            except TimeoutError:
                continue
            got = [m for m in (mav.MAVLink(None).parse_buffer(data) or [])
                   if m.get_type() == "HEARTBEAT" and m.type == mav.MAV_TYPE_GCS]
        assert got, "our heartbeat never reached the vehicle that spoke to the udpin port"
    finally:
        stop.set()
        link.close()
        vehicle.close()


def test_frames_are_checked_with_the_compiled_crc_and_it_agrees_with_mavlinks():
    """Every frame we and the SITL vehicles parse or pack is CRC'd; pymavlink takes fastcrc's
    compiled CRC-16/MCRF4XX when it is installed (2-4x cheaper frames, docs/design.md §8) and
    falls back, silently, to a Python loop — so its presence is checked, and its answers
    against that loop's."""
    import random

    from pymavlink.dialects.v20 import common

    from bridge.mavlink.dialect import mavlink

    assert mavlink.x25crc is mavlink._x25crc_fast and common.x25crc is common._x25crc_fast
    rng = random.Random(11)
    for n in (0, 1, 9, 40, 255, 280):
        data = bytes(rng.randrange(256) for _ in range(n))
        fast, slow = mavlink.x25crc(data), mavlink._x25crc_slow(data)
        fast.accumulate(b"\x59")               # a message's CRC_EXTRA goes in after its bytes
        slow.accumulate(b"\x59")
        assert fast.crc == slow.crc


def test_a_datagram_read_late_is_stamped_with_its_arrival_not_its_read():
    """A reader held up (here by a listener that sleeps; in a flight by the GIL or a busy core)
    reads a datagram late: its frames carry the kernel's arrival time, so the state's age and
    the report's latency include that wait instead of hiding it."""
    _needs_kernel_stamps()
    port = free_udp_port()
    vehicle, enc, stop = _plain_vehicle(port)
    link = VehicleLink(f"udpin://{HOST}:{port}")
    held, seen = threading.Event(), {}

    def listener(m) -> None:
        if m.get_type() == "LOCAL_POSITION_NED":
            held.set()
            time.sleep(HOLD_S)
        elif m.get_type() == "ATTITUDE":
            seen.update(stamp=m._timestamp, read=time.time())
    try:
        link.open(timeout=3.0)
        stop.set()
        link.add_listener(listener)
        vehicle.sendto(mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0, 0, 0).pack(enc), (HOST, port))
        assert held.wait(2.0)
        sent = time.time()
        vehicle.sendto(mav.MAVLink_attitude_message(1000, 0.0, 0.0, 0.5, 0, 0, 0).pack(enc), (HOST, port))
        deadline = time.monotonic() + 2.0
        while not seen and time.monotonic() < deadline:
            time.sleep(0.01)
        assert seen, "the attitude never reached the listener"
        assert seen["read"] - sent > HOLD_S / 2          # it was read late ...
        assert abs(seen["stamp"] - sent) < 0.05          # ... and stamped when it came
    finally:
        stop.set()
        link.close()
        vehicle.close()


def test_a_timesync_answer_read_late_does_not_lengthen_the_round_trip():
    """The round trip ends when the vehicle's answer arrives, not when a held-up reader gets to
    it: an answer sent at once but read HOLD_S late is a round trip of milliseconds."""
    _needs_kernel_stamps()
    port = free_udp_port()
    vehicle, enc, stop = _plain_vehicle(port)
    link = VehicleLink(f"udpin://{HOST}:{port}")
    link.add_listener(lambda m: time.sleep(HOLD_S) if m.get_type() == "SYSTEM_TIME" else None)
    try:
        link.open(timeout=3.0)
        stop.set()
        request = None
        deadline = time.monotonic() + 3.0     # the link asks at 4 Hz
        while request is None and time.monotonic() < deadline:
            try:
                data = vehicle.recv(1024)
            except TimeoutError:
                continue
            request = next((m for m in (mav.MAVLink(None).parse_buffer(data) or [])
                            if m.get_type() == "TIMESYNC" and m.tc1 == 0), None)
        assert request is not None, "the link sent no TIMESYNC request"
        answer = mav.MAVLink_timesync_message(123_000_000, request.ts1).pack(enc)
        vehicle.sendto(mav.MAVLink_system_time_message(0, 1000).pack(enc) + answer, (HOST, port))
        deadline = time.monotonic() + HOLD_S + 2.0
        while link.round_trip.samples() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert link.round_trip.samples() == 1
        assert link.round_trip.median_s() < 0.05         # not the HOLD_S the reader was held up
    finally:
        stop.set()
        link.close()
        vehicle.close()


def test_a_datagram_of_one_frame_is_decoded_as_parse_buffer_decodes_it():
    """What PX4 sends, one frame per datagram, skips parse_buffer's framing (mavlink_connection.
    _whole_frame): the same message, the same BAD_DATA for a bad CRC or signature, the same
    parser counters and signing state; anything else goes to parse_buffer."""
    from bridge.link.connection import _whole_frame
    from bridge.mavlink import signature_check
    from bridge.mavlink.dialect import mavlink as mav  # the dialect the links parse with

    key = bytes(range(32))

    def parser(signed: bool) -> mav.MAVLink:
        p = mav.MAVLink(None)
        p.robust_parsing = True
        if signed:
            p.signing.secret_key = key
            p.signing.sign_outgoing = False
            signature_check.install(p)
        return p

    plain = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    signer = mav.MAVLink(None, srcSystem=7, srcComponent=1)
    signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.link_id = key, True, 1
    signer.signing.timestamp = 10_000_000
    lpn = mav.MAVLink_local_position_ned_message(1000, 1.0, 2.0, -3.0, 0.1, 0.0, 0.0)   # trailing zeros trimmed
    frames = [lpn.pack(plain), mav.MAVLink_attitude_message(1000, 0.01, 0.02, 0.5, 0.0, 0.0, 0.0).pack(plain)]
    bad_crc = bytearray(frames[0])
    bad_crc[-1] ^= 0xFF
    signed = [lpn.pack(signer), lpn.pack(signer)]
    forged = bytearray(signed[1])
    forged[-1] ^= 0xFF
    for signing, datagrams in ((False, [*frames, bytes(bad_crc)]), (True, [signed[0], bytes(forged), signed[0], signed[1]])):
        fast, slow = parser(signing), parser(signing)
        kinds = []
        for data in datagrams:
            got, want = _whole_frame(fast, data), slow.parse_buffer(data) or []
            assert got is not None and len(want) == 1
            kinds.append(got[0].get_type())
            assert got[0].get_type() == want[0].get_type()
            if want[0].get_type() != "BAD_DATA":
                assert got[0].to_dict() == want[0].to_dict() and got[0].get_msgbuf() == want[0].get_msgbuf()
            for counter in ("total_packets_received", "total_receive_errors", "total_bytes_received"):
                assert getattr(fast, counter) == getattr(slow, counter), counter
            assert fast.signing.stream_timestamps == slow.signing.stream_timestamps
        assert kinds == (["LOCAL_POSITION_NED", "ATTITUDE", "BAD_DATA"] if not signing else   # the bad CRC
                         ["LOCAL_POSITION_NED", "BAD_DATA", "BAD_DATA", "LOCAL_POSITION_NED"])  # forged, replayed

    p = parser(False)
    other_flags = bytearray(frames[0])
    other_flags[2] = 0x02
    for data in (frames[0] + frames[1], frames[0][:-1], bytes(other_flags), b"\x00\x01\x02"):
        assert _whole_frame(p, data) is None         # parse_buffer's: several, cut short, unknown flags, junk
    p.parse_buffer(frames[0][:5])                      # the parser now holds part of a frame
    assert _whole_frame(p, frames[1]) is None


def test_a_read_times_out_in_the_kernel_rounded_up_to_whole_steps_never_zero():
    """Over UDP the reader's socket blocks and the kernel ends a read (SO_RCVTIMEO: one syscall
    a datagram, not an ioctl and a poll as well); the timeout is the wait rounded up to
    READ_TIMEOUT_STEP_S, at least one step (0 would block for ever) and at most READER_POLL_S."""
    import struct
    import sys

    from bridge.link.connection import READ_TIMEOUT_STEP_S, READER_POLL_S, SEND_TIMEOUT_S, _read_timeout
    if sys.platform != "linux":
        pytest.skip("SO_RCVTIMEO is used on Linux only (elsewhere Python's own timeout)")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((HOST, 0))
        set_timeout = _read_timeout(s)
        assert s.gettimeout() is None                           # blocking: no poll before a read
        sec, usec = struct.unpack("@ll", s.getsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, 16))
        assert SEND_TIMEOUT_S - 1e-6 <= sec + usec * 1e-6 < SEND_TIMEOUT_S + 0.011   # a send never blocks longer

        def kernel_timeout() -> float:
            sec, usec = struct.unpack("@ll", s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, 16))
            return sec + usec * 1e-6
        for wait, want in ((0.023, 0.03), (0.0, READ_TIMEOUT_STEP_S), (-1.0, READ_TIMEOUT_STEP_S),
                           (7.0, READER_POLL_S), (0.01, 0.01)):
            set_timeout(wait)
            assert want - 1e-6 <= kernel_timeout() < want + 0.011, wait    # the kernel keeps it in ticks (HZ >= 100)
        set_timeout(0.03)
        t0 = time.monotonic()
        with pytest.raises(BlockingIOError):                    # EAGAIN once the timeout ran out
            s.recvmsg(2048)
        assert 0.025 <= time.monotonic() - t0 < 0.5


def test_a_silent_vehicle_still_gets_our_heartbeat_and_timesync_requests_and_the_reader_stops():
    """The reader's timers run between the kernel's timeouts when no frame comes: our 1 Hz
    heartbeat and the 4 Hz TIMESYNC requests keep reaching a vehicle that went quiet, and
    closing the link ends the reader within a poll."""
    from bridge.link.connection import READER_POLL_S
    port = free_udp_port()
    vehicle, _enc, stop = _plain_vehicle(port)
    link = VehicleLink(f"udpin://{HOST}:{port}")
    try:
        link.open(timeout=3.0)
        stop.set()                                              # the vehicle says nothing more
        time.sleep(0.3)
        vehicle.setblocking(False)
        while True:                                             # what was sent before it went quiet
            try:
                vehicle.recv(1024)
            except BlockingIOError:
                break
        vehicle.settimeout(0.2)
        kinds: list[str] = []
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            try:
                data = vehicle.recv(1024)
            except TimeoutError:
                continue
            kinds += [m.get_type() for m in mav.MAVLink(None).parse_buffer(data) or []]
        assert 1 <= kinds.count("HEARTBEAT") <= 3                  # 1 Hz over 2 s
        assert 6 <= kinds.count("TIMESYNC") <= 10                  # 4 Hz over 2 s
        reader = link._wire._wire.reader
        t0 = time.monotonic()
        link.close()
        assert not reader.is_alive() and time.monotonic() - t0 < READER_POLL_S + 0.5
    finally:
        stop.set()
        link.close()
        vehicle.close()
