"""A flying SITL vehicle survives hostile MAVLink input on both of its links.

~3000 seeded random datagrams (garbage, truncated and corrupted frames, MAVLink 1 frames, huge
and empty datagrams, valid commands and setpoints with random and non-finite fields) go to the
API and GCS ports of a vehicle hovering in AUTO.LOITER. It must keep hovering where it was,
keep answering, and count what it dropped.
"""

from __future__ import annotations

import math
import random
import re
import socket
import struct
import time

import pytest

from bridge.mavlink.px4 import Mode
from vehicle_sitl.testing.sitl_fleet import HOST, mav, streaming_client
from vehicle_sitl.testing.sitl_wire import SETTLE_WALL_S, SETTLED

SEED = 20240611
DATAGRAMS = 3000
MAX_FUZZ_WALL_S = 20.0
SPECIALS = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -0.0, 0.0, 1.0, -1.0]
# commands that legitimately change what a hovering vehicle flies: only sent to other sysids
FLIGHT_COMMANDS = [mav.MAV_CMD_NAV_LAND, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, mav.MAV_CMD_NAV_TAKEOFF,
                   mav.MAV_CMD_DO_SET_MODE]
HARMLESS_COMMANDS = [mav.MAV_CMD_COMPONENT_ARM_DISARM, mav.MAV_CMD_REQUEST_MESSAGE,
                     mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_GET_HOME_POSITION,
                     mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_NAV_LOITER_UNLIM, 31000]


def rand_float(rng: random.Random) -> float:
    r = rng.random()
    if r < 0.4:
        return rng.choice(SPECIALS)
    if r < 0.7:
        return rng.uniform(-1e6, 1e6)
    return struct.unpack("<f", rng.randbytes(4))[0]   # any bit pattern, NaN payloads included


class Fuzzer:
    """Builds seeded hostile datagrams for vehicle `sysid`."""

    def __init__(self, seed: int, sysid: int) -> None:
        self.rng = random.Random(seed)
        self.sysid = sysid
        self.enc = mav.MAVLink(None, srcSystem=245, srcComponent=190)

    def _command(self) -> mav.MAVLink_message:
        rng = self.rng
        params = [rand_float(rng) for _ in range(7)]
        if rng.random() < 0.5:
            cmd = rng.choice(HARMLESS_COMMANDS)
            target = rng.choice([self.sysid, 0])
            if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
                # arm (already armed), or disarm without the force magic: refused in the air
                params[0] = rng.choice([1.0, 0.0, math.nan, 2.0])
                while params[1] == 21196.0:
                    params[1] = rand_float(rng)
            if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:   # never a real stream: it would stop it
                params[0] = rng.choice([math.nan, math.inf, -math.inf, 1e30, float(rng.randrange(60000, 70000))])
        elif rng.random() < 0.5:
            cmd = rng.choice(FLIGHT_COMMANDS)
            target = rng.choice([self.sysid + 1, 99, 255])
        else:
            cmd = rng.randrange(0, 65536)
            target = rng.choice([self.sysid + 1, 200])
            if rng.random() < 0.5 and cmd not in (16, 17, 19, 20, 21, 22, 84, 85, 176, 178, 300, 400, 2500):
                target = self.sysid                                  # unknown-to-us ids: UNSUPPORTED
        comp = rng.choice([1, 0, 1, 190])
        if rng.random() < 0.2:
            x, y = rng.randrange(-2**31, 2**31), rng.randrange(-2**31, 2**31)
            return mav.MAVLink_command_int_message(target, comp, rng.randrange(0, 20), cmd,
                                                   rng.randrange(0, 256), rng.randrange(0, 256),
                                                   *params[:4], x, y, params[6])
        return mav.MAVLink_command_long_message(target, comp, cmd, rng.randrange(0, 256), *params)

    def _setpoint(self) -> mav.MAVLink_message:
        rng = self.rng
        vals = [rand_float(rng) for _ in range(11)]
        mask = rng.choice([rng.randrange(0, 65536), 0b110111111000, 0b110111000111, 0, 0xFFFF])
        frame = rng.choice([mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_NED, rng.randrange(0, 256)])
        return mav.MAVLink_set_position_target_local_ned_message(
            rng.randrange(0, 2**32), rng.choice([self.sysid, 0, 7]), rng.choice([1, 0]), frame, mask, *vals)

    def _other(self) -> mav.MAVLink_message:
        rng = self.rng
        kind = rng.randrange(6)
        if kind == 0:
            return mav.MAVLink_heartbeat_message(rng.randrange(0, 256), rng.randrange(0, 256),
                                                 rng.randrange(0, 256), rng.randrange(0, 2**32),
                                                 rng.randrange(0, 256), 3)
        if kind == 1:
            return mav.MAVLink_ping_message(rng.randrange(0, 2**64), rng.randrange(0, 2**32),
                                            rng.choice([0, self.sysid]), rng.choice([0, 1]))
        if kind == 2:
            return mav.MAVLink_timesync_message(rng.randrange(-2**63, 2**63), rng.randrange(-2**63, 2**63))
        if kind == 3:
            return mav.MAVLink_param_request_read_message(self.sysid, 1, rng.randbytes(16),
                                                          rng.randrange(-2**15, 2**15))
        if kind == 4:   # PARAM_SET of names the vehicle does not have (never changes a real one)
            name = b"FZ_" + bytes(rng.choice(b"ABCDEFGHIJKLMNOP_") for _ in range(rng.randrange(1, 13)))
            return mav.MAVLink_param_set_message(self.sysid, 1, name, rand_float(rng), rng.randrange(0, 12))
        return mav.MAVLink_statustext_message(rng.randrange(0, 8), rng.randbytes(50))

    def valid(self) -> mav.MAVLink_message:
        r = self.rng.random()
        if r < 0.4:
            return self._command()
        if r < 0.75:
            return self._setpoint()
        return self._other()

    def frame(self, mavlink1: bool = False) -> bytes:
        self.enc.seq = self.rng.randrange(256)
        return self.valid().pack(self.enc, force_mavlink1=mavlink1)

    def datagram(self) -> bytes:
        rng = self.rng
        r = rng.random()
        if r < 0.15:                                   # random bytes
            return rng.randbytes(rng.randrange(1, 300))
        if r < 0.25:                                   # garbage that looks like a frame start
            return bytes([rng.choice([0xFD, 0xFE])]) + rng.randbytes(rng.randrange(0, 280))
        if r < 0.37:                                   # truncated valid frame
            f = self.frame()
            return f[:rng.randrange(1, len(f))]
        if r < 0.49:                                   # valid frame, corrupted CRC or payload
            f = bytearray(self.frame(mavlink1=rng.random() < 0.3))
            i = rng.choice([len(f) - 1, len(f) - 2, rng.randrange(1, len(f))])
            f[i] ^= rng.randrange(1, 256)
            return bytes(f)
        if r < 0.59:                                   # MAVLink 1 frames
            return self.frame(mavlink1=True)
        if r < 0.62:                                   # huge: random, or many frames back to back
            if rng.random() < 0.5:
                return rng.randbytes(rng.randrange(4000, 65000))
            return b"".join(self.frame() for _ in range(rng.randrange(20, 120)))
        if r < 0.65:                                   # empty
            return b""
        if r < 0.70:                                   # frames glued to garbage
            return rng.randbytes(rng.randrange(1, 40)) + self.frame() + rng.randbytes(rng.randrange(0, 40))
        return self.frame()                            # valid MAVLink 2


@pytest.mark.timeout(120)
def test_flying_vehicle_survives_fuzzing_on_both_links(fleet_factory):
    fleet = fleet_factory(1, speed_factor=4)
    c = streaming_client(fleet)
    socks = []
    try:
        assert c.take_off()
        # hovering: stopped at MIS_TAKEOFF_ALT (1 s after the LOITER heartbeat it is still in its
        # 0.18 m overshoot; tests/test_sitl_commands.py measures this settling)
        here = c.wait_position(0.0, 0.0, -2.0, 0.006, SETTLE_WALL_S, max_speed=SETTLED)
        assert here is not None, c.fresh("LOCAL_POSITION_NED")

        fuzz = Fuzzer(SEED, sysid=1)
        targets = [(HOST, fleet.api_port(0)), (HOST, fleet.gcs_port(0))]
        for _ in targets:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((HOST, 0))
            s.setblocking(False)
            socks.append(s)
        worst = 0.0
        sent = {t: 0 for t in targets}
        t0 = time.monotonic()
        for k in range(DATAGRAMS):
            if time.monotonic() - t0 > MAX_FUZZ_WALL_S:
                break
            j = k % 2
            try:
                socks[j].sendto(fuzz.datagram(), targets[j])
                sent[targets[j]] += 1
            except OSError:          # e.g. the kernel buffer is full, or ICMP reported back
                pass
            if k % 25 == 24:         # watch the vehicle while it is being fuzzed; pace the sender
                c.drain()
                m = c.last.get("LOCAL_POSITION_NED")
                if m is not None:
                    worst = max(worst, math.dist((m.x, m.y, m.z), (here.x, here.y, here.z)))
                time.sleep(0.03)
        fuzz_wall = time.monotonic() - t0
        assert all(n >= DATAGRAMS // 2 - 1 for n in sent.values()), (sent, fuzz_wall)

        # still alive, still hovering where it was, still armed in AUTO.LOITER
        assert fleet.proc.poll() is None, "".join(fleet.lines)
        c.sim_sleep(1.0)
        after = c.fresh("LOCAL_POSITION_NED")
        assert after is not None, "no telemetry after fuzzing"
        worst = max(worst, math.dist((after.x, after.y, after.z), (here.x, here.y, here.z)))
        assert worst < 0.015, f"moved {worst:.3f} m while fuzzed"    # 4 mm every run, with a CPU hog too
        hb = c.fresh("HEARTBEAT")
        assert hb.custom_mode == Mode.LOITER.custom_mode and hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED

        # still answering
        c.drain()
        c.mav.ping_send(777, 4242, 0, 0)
        assert c.wait("PING", lambda p: p.seq == 4242, 3) is not None
        c.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
        p = c.wait("PARAM_VALUE", lambda p: p.param_id == "MIS_TAKEOFF_ALT", 3)
        assert p is not None and p.param_value == 2.0
        assert c.command(mav.MAV_CMD_GET_HOME_POSITION) == mav.MAV_RESULT_ACCEPTED
    finally:
        for s in socks:
            s.close()
        c.close()

    assert fleet.stop() == 0
    report = "".join(fleet.lines)
    print(f"fuzz: {sent} datagrams in {fuzz_wall:.1f} s, worst deviation {worst:.3f} m; {report}")
    m = re.search(r"rx api (\d+) ok/(\d+) bad/\d+ unsigned, gcs (\d+) ok/(\d+) bad", report)
    assert m, report
    api_ok, api_bad, gcs_ok, gcs_bad = map(int, m.groups())
    assert api_bad > 0 and gcs_bad > 0, report
    assert api_ok > 100 and gcs_ok > 100, report
    assert "handler errors 0" in report, report
