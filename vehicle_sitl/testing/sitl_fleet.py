"""Test helpers: start real `mlcs sitl` processes on free loopback ports, talk to them with pymavlink."""

from __future__ import annotations

import os
import random
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from vehicle_sitl.peer import die_with_parent  # noqa: E402

HOST = "127.0.0.1"
LOCAL_NED = mav.MAV_FRAME_LOCAL_NED
GLOBAL_INT = mav.MAV_FRAME_GLOBAL_INT


die_with_tests = die_with_parent
"""preexec_fn: a killed pytest run leaves no vehicle flying."""


def _ports_free(ports: list[int]) -> bool:
    socks = []
    try:
        for p in ports:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind((HOST, p))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


@dataclass
class Fleet:
    """N SITL vehicles started by one `python -m vehicle_sitl --count N` (or --instance) process."""

    count: int
    speed_factor: float = 1.0
    extra: list[str] = field(default_factory=list)
    base: int = 0
    proc: subprocess.Popen | None = None
    lines: list[str] = field(default_factory=list)
    drainer: threading.Thread | None = field(default=None, repr=False)

    def api_port(self, i: int) -> int:          # the vehicle binds this
        return self.base + i

    def api_remote_port(self, i: int) -> int:   # a client listens here (PX4's 14540+i)
        return self.base + 100 + i

    def gcs_port(self, i: int) -> int:
        return self.base + 200 + i

    @property
    def gcs_remote_port(self) -> int:          # PX4's 14550
        return self.base + 300

    def start(self, timeout: float = 30.0, attempts: int = 3) -> "Fleet":
        """Start on a free port block; retry elsewhere if another test took the block meanwhile."""
        for attempt in range(attempts):
            try:
                return self._start_once(timeout)
            except RuntimeError:
                if attempt == attempts - 1:
                    raise
                self.lines.clear()
        raise AssertionError("unreachable")

    def _start_once(self, timeout: float) -> "Fleet":
        for _ in range(50):
            self.base = random.randrange(20000, 60000, 10)
            ports = [self.api_port(i) for i in range(self.count)] + \
                    [self.api_remote_port(i) for i in range(self.count)] + \
                    [self.gcs_port(i) for i in range(self.count)] + [self.gcs_remote_port]
            if _ports_free(ports):
                break
        args = [sys.executable, "-m", "vehicle_sitl",
                *(["--count", str(self.count)] if self.count > 1 else ["--instance", "0"]),
                "--api-port", str(self.api_port(0)), "--api-remote-port", str(self.api_remote_port(0)),
                "--gcs-port", str(self.gcs_port(0)), "--gcs-remote-port", str(self.gcs_remote_port),
                "--speed-factor", str(self.speed_factor), *self.extra]
        if not any(x.split("=")[0] in ("--zenoh", "--no-truth") for x in self.extra):
            args.append("--no-truth")   # hermetic: no truth into whatever router listens on the default port
        self.proc = subprocess.Popen(args, stderr=subprocess.PIPE, text=True, start_new_session=True,
                                     preexec_fn=die_with_tests)
        self.drainer = threading.Thread(target=self._drain, daemon=True)
        self.drainer.start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if sum("API udp" in ln for ln in self.lines) >= self.count:
                return self
            if self.proc.poll() is not None:
                break
            time.sleep(0.05)
        self.stop()
        raise RuntimeError(f"SITL did not start: {''.join(self.lines)}")

    def _drain(self) -> None:
        assert self.proc is not None and self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line)

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        return self.proc.returncode

    def stopped_lines(self, timeout: float = 10.0) -> list[str]:
        """Stop the vehicles and return every line they printed, their stop reports included
        (once their stderr has been read to its end)."""
        self.stop(timeout)
        if self.drainer is not None:
            self.drainer.join(timeout)
        return list(self.lines)

    def client(self, i: int = 0, gcs: bool = False) -> "MavClient":
        port = self.gcs_remote_port if gcs else self.api_remote_port(i)
        return MavClient(port, sysid=i + 1)


OFFBOARD_REPORT = re.compile(r"vehicle (\d+): .*offboard (\d+) setpoints in ([\d.]+) s")


def offboard_received(lines: list[str]) -> dict[int, float]:
    """Offboard setpoints each vehicle received per second of its own time in OFFBOARD, from its
    stop report (vehicle_sitl.runner: what the link let through, not what was sent)."""
    found = (OFFBOARD_REPORT.search(line) for line in lines)
    return {int(m[1]): int(m[2]) / float(m[3]) for m in found if m and float(m[3]) > 0}


class MavClient:
    """A pymavlink ground station on one port: commands with ACK matching, fresh telemetry."""

    def __init__(self, port: int, sysid: int = 1, source_system: int = 245) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:{HOST}:{port}", source_system=source_system,
                                               source_component=190)
        self.sysid = sysid
        self.last: dict[str, object] = {}

    def close(self) -> None:
        self.conn.close()

    @property
    def mav(self):
        return self.conn.mav

    def _pump(self, timeout: float):
        m = self.conn.recv_match(blocking=True, timeout=timeout)
        if m is not None and m.get_srcSystem() == self.sysid:
            self.last[m.get_type()] = m
            return m
        return None

    def wait(self, kind: str, cond=lambda m: True, timeout: float = 5.0):
        """The next message of this type from our vehicle that satisfies cond (or None)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self._pump(0.1)
            if m is not None and m.get_type() == kind and cond(m):
                return m
        return None

    def fresh(self, kind: str, timeout: float = 3.0):
        """A message of this type sent after now (drains what was queued)."""
        while self.conn.recv_match(blocking=False) is not None:
            pass
        return self.wait(kind, timeout=timeout)

    def command(self, cmd: int, *params: float, timeout: float = 3.0, target: int | None = None) -> int | None:
        """Send COMMAND_LONG, return the MAV_RESULT of its ACK (None if none came)."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.sysid if target is None else target, 1, cmd, 0, *p)
        ack = self.wait("COMMAND_ACK", lambda a: a.command == cmd, timeout)
        return None if ack is None else ack.result

    def set_mode(self, main: int, sub: int = 0) -> int | None:
        return self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def setpoint(self, n=0.0, e=0.0, d=0.0, vn=0.0, ve=0.0, vd=0.0, mask=0b110111111000, yaw=0.0,
                 frame=LOCAL_NED) -> None:
        self.mav.set_position_target_local_ned_send(0, self.sysid, 1, frame, mask, n, e, d, vn, ve, vd,
                                                    0, 0, 0, yaw, 0)

    def attitude_target(self, q: list[float], thrust: float, mask: int, rates=(0.0, 0.0, 0.0)) -> None:
        """SET_ATTITUDE_TARGET (MAVSDK's set_attitude / set_attitude_rate): q = w, x, y, z (NED/FRD)."""
        self.mav.set_attitude_target_send(0, self.sysid, 1, mask, q, *rates, thrust)

    def global_setpoint(self, lat: float, lon: float, alt: float, frame: int = GLOBAL_INT,
                        mask: int = 0b110111111000) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT (MAVSDK's set_position_global): lat/lon in degrees."""
        self.mav.set_position_target_global_int_send(0, self.sysid, 1, frame, mask, round(lat * 1e7), round(lon * 1e7),
                                                     alt, 0, 0, 0, 0, 0, 0, 0, 0)

    def custom_mode(self, timeout: float = 3.0) -> int | None:
        hb = self.fresh("HEARTBEAT", timeout)
        return None if hb is None else hb.custom_mode

    def armed(self, timeout: float = 3.0) -> bool | None:
        hb = self.fresh("HEARTBEAT", timeout)
        return None if hb is None else bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def wait_healthy(self, timeout: float = 10.0) -> bool:
        m = self.wait("SYS_STATUS", lambda s: s.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK,
                      timeout)
        return m is not None


# ----- helpers for the autopilot / fuzz tests (appended) --------------------------------------
class StreamingClient(MavClient):
    """MavClient that keeps an offboard setpoint stream going while it waits (one thread).

    `stream` is None or the keyword arguments of `setpoint()` (of `global_setpoint()` when it has
    `lat`, of `attitude_target()` when it has `q`; MANUAL_CONTROL x, y, z, r with `sticks`); it is re-sent every `period`
    wall seconds from inside every wait. `sim_ms` is the newest time_boot_ms seen (sim time).
    Commands drain the socket first, so an ACK is never lost to a full receive buffer.
    """

    def __init__(self, port: int, sysid: int = 1, source_system: int = 245, period: float = 0.02) -> None:
        super().__init__(port, sysid, source_system)
        self.stream: dict | None = None
        self.period = period
        self.sim_ms = 0
        self.sp_sent_sim_ms = 0
        self._next_sp = 0.0

    def _tick(self) -> None:
        if self.stream is not None and time.monotonic() >= self._next_sp:
            self._next_sp = time.monotonic() + self.period
            if "sticks" in self.stream:        # MANUAL_CONTROL: QGroundControl's virtual joystick
                self.mav.manual_control_send(self.sysid, *self.stream["sticks"], 0)
                return
            send = self.global_setpoint if "lat" in self.stream else self.attitude_target if "q" in self.stream \
                else self.setpoint
            send(**self.stream)
            self.sp_sent_sim_ms = self.sim_ms   # newest vehicle time known when it was sent

    def _note(self, m) -> None:
        if m is not None and m.get_srcSystem() == self.sysid:
            self.last[m.get_type()] = m
            t = getattr(m, "time_boot_ms", None)
            if isinstance(t, int) and t > self.sim_ms:
                self.sim_ms = t

    def _pump(self, timeout: float):
        self._tick()
        m = self.conn.recv_match(blocking=True, timeout=min(timeout, self.period))
        self._note(m)
        return m if m is not None and m.get_srcSystem() == self.sysid else None

    def ensure_peer(self, timeout: float = 5.0) -> None:
        """A udpin connection can only send once it has heard the vehicle: wait for that."""
        deadline = time.monotonic() + timeout
        while not (getattr(self.conn, "clients", None) or getattr(self.conn, "last_address", None)) \
                and time.monotonic() < deadline:
            self._note(self.conn.recv_match(blocking=True, timeout=0.1))

    def drain(self, max_messages: int = 100000) -> None:
        """Read everything queued (keeps `last` and `sim_ms` current)."""
        self.ensure_peer()
        for _ in range(max_messages):
            self._tick()
            m = self.conn.recv_match(blocking=False)
            if m is None:
                return
            self._note(m)

    def fresh(self, kind: str, timeout: float = 3.0):
        self.drain()
        return self.wait(kind, timeout=timeout)

    def command(self, cmd: int, *params: float, timeout: float = 3.0, target: int | None = None) -> int | None:
        self.drain()
        return super().command(cmd, *params, timeout=timeout, target=target)

    def sleep(self, seconds: float) -> None:
        """Wait `seconds` of wall time while reading (and streaming)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._pump(min(0.05, max(0.0, deadline - time.monotonic())))

    def sim_sleep(self, seconds: float, wall_timeout: float = 30.0) -> None:
        """Wait `seconds` of simulation time (as seen in time_boot_ms) while reading."""
        self.drain()
        end = self.sim_ms + int(seconds * 1000)
        deadline = time.monotonic() + wall_timeout
        while self.sim_ms < end and time.monotonic() < deadline:
            self._pump(0.05)

    def wait_mode(self, mode, timeout: float = 10.0):
        """The next HEARTBEAT reporting `mode` (a bridge.mavlink.px4.Mode), or None."""
        return self.wait("HEARTBEAT", lambda h: h.custom_mode == mode.custom_mode, timeout)

    def position(self, timeout: float = 3.0):
        """Fresh LOCAL_POSITION_NED as (n, e, d), or None."""
        m = self.fresh("LOCAL_POSITION_NED", timeout)
        return None if m is None else (m.x, m.y, m.z)

    def wait_position(self, n: float, e: float, d: float, tol: float, timeout: float = 15.0,
                      max_speed: float | None = None):
        """The first LOCAL_POSITION_NED within tol (m) of (n, e, d) (and slower than max_speed)."""
        def near(m) -> bool:
            if max_speed is not None and (m.vx ** 2 + m.vy ** 2 + m.vz ** 2) ** 0.5 >= max_speed:
                return False
            return ((m.x - n) ** 2 + (m.y - e) ** 2 + (m.z - d) ** 2) ** 0.5 < tol
        return self.wait("LOCAL_POSITION_NED", near, timeout)

    def param_set(self, name: str, value: float, kind: int = mav.MAV_PARAM_TYPE_REAL32, timeout: float = 3.0):
        """PARAM_SET (int kinds packed bytewise, as PX4 expects); returns the PARAM_VALUE echo."""
        import struct
        wire = value
        if kind != mav.MAV_PARAM_TYPE_REAL32:
            wire = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        self.drain()
        self.mav.param_set_send(self.sysid, 1, name.encode(), wire, kind)
        return self.wait("PARAM_VALUE", lambda p: p.param_id == name, timeout)

    def take_off(self, timeout: float = 30.0) -> bool:
        """Wait for health, arm, NAV_TAKEOFF to MIS_TAKEOFF_ALT; True once hovering in AUTO.LOITER."""
        from bridge.mavlink.px4 import Mode
        if not self.wait_healthy(timeout):
            return False
        if self.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) != mav.MAV_RESULT_ACCEPTED:
            return False
        nan = float("nan")
        if self.command(mav.MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan) != mav.MAV_RESULT_ACCEPTED:
            return False
        if self.wait_mode(Mode.TAKEOFF, timeout) is None:
            return False
        return self.wait_mode(Mode.LOITER, timeout) is not None


def streaming_client(fleet: Fleet, i: int = 0) -> StreamingClient:
    """A StreamingClient on vehicle i's API link (the port PX4 SITL calls 14540+i)."""
    return StreamingClient(fleet.api_remote_port(i), sysid=i + 1)


# ----- helpers for the link tests (appended) ------------------------------------------------
class FakeAutopilot:
    """A scripted 'vehicle' on a loopback UDP port, for what a real one will not do on demand.

    It sends PX4-style autopilot heartbeats (sysid, compid 1) at `rate_hz`, preceded in every
    round by heartbeats of a GCS (sysid 7) and a companion computer (sysid 8, compid 191) that a
    link must not mistake for the vehicle. It never answers a command unless `replies` says so:
    replies[cmd] = [(delay_s, result, target_system or None = the sender), ...].
    Everything it receives is kept in `received` (bounded). It sends to `remote_port` if given
    and to every address that sent it something (like PX4 and our SITL).
    """

    def __init__(self, sysid: int = 5, remote_port: int | None = None, rate_hz: float = 10.0,
                 replies: dict[int, list[tuple[float, int, int | None]]] | None = None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peers: set[tuple[str, int]] = set()
        if remote_port is not None:
            self.peers.add((HOST, remote_port))
        self.sysid = sysid
        self.vehicle = mav.MAVLink(self, srcSystem=sysid, srcComponent=1)
        self.gcs = mav.MAVLink(self, srcSystem=7, srcComponent=190)
        self.companion = mav.MAVLink(self, srcSystem=8, srcComponent=191)
        self.parser = mav.MAVLink(None)
        self.parser.robust_parsing = True
        self.rate_hz = rate_hz
        self.replies = {k: list(v) for k, v in (replies or {}).items()}
        self.received: list = []
        self._pending: list[tuple[float, object]] = []   # (monotonic due, message)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> "FakeAutopilot":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()

    def write(self, buf: bytes) -> None:
        for addr in list(self.peers):
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                pass

    def of_type(self, kind: str) -> list:
        return [m for m in list(self.received) if m.get_type() == kind]

    def _run(self) -> None:
        import select as _select
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + 1.0 / self.rate_hz
                self.gcs.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
                self.companion.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_PX4, 0, 0,
                                              mav.MAV_STATE_ACTIVE)
                self.vehicle.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4,
                                            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (3 << 24),
                                            mav.MAV_STATE_STANDBY)
            for due, msg in [p for p in self._pending if p[0] <= now]:
                self._pending.remove((due, msg))
                self.vehicle.send(msg)
            ready, _, _ = _select.select([self.sock], [], [], 0.01)
            if not ready:
                continue
            for _ in range(100):
                try:
                    data, addr = self.sock.recvfrom(4096)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue
                self.peers.add(addr)
                for m in self.parser.parse_buffer(data) or []:
                    if m.get_type() == "BAD_DATA":
                        continue
                    if len(self.received) < 10000:
                        self.received.append(m)
                    if m.get_type() == "COMMAND_LONG" and self.replies.get(m.command):
                        t0 = time.monotonic()
                        for delay, result, target in self.replies.pop(m.command):
                            ack = mav.MAVLink_command_ack_message(
                                m.command, result, 0, 0,
                                m.get_srcSystem() if target is None else target, m.get_srcComponent())
                            self._pending.append((t0 + delay, ack))


def free_udp_port() -> int:
    """A loopback UDP port nobody is bound to right now."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((HOST, 0))
    port = s.getsockname()[1]
    s.close()
    return port


# ----- helpers for the zenoh telemetry tests (appended) ---------------------------------------
def free_tcp_port() -> int:
    """A loopback TCP port that was free a moment ago (for a test's zenoh router; never 7447)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((HOST, 0))
            port = s.getsockname()[1]
        if port != 7447:
            return port


def zenoh_endpoint() -> str:
    """tcp/127.0.0.1:<free port>: an endpoint for a test's own zenoh router."""
    return f"tcp/{HOST}:{free_tcp_port()}"


def gcs_messages(fleet: Fleet, seconds: float):
    """Every message the vehicles send to the GCS port for `seconds` of wall time, as a pymavlink
    GCS on it hears them (sysid 0: listens to all)."""
    c = MavClient(fleet.gcs_remote_port, sysid=0)
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            m = c.conn.recv_match(blocking=True, timeout=0.1)
            if m is not None:
                yield m
    finally:
        c.close()
