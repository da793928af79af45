"""SIH's link of each PX4 SITL instance (127.0.0.1:19450+i → 19410+i): its ground truth on zenoh
(vehicle_sitl.px4.sih, `mlcs px4-sih --truth`), and a motion-capture system (`--navigation mocap`).

SIH sends its true state there as HIL_STATE_QUATERNION. A flight is judged on ground truth, so
it is republished as mlcs/sim/<id>/truth like `mlcs sitl`'s. The formation labs the paper's
scheme is flown in navigate on motion capture, not GPS: `Mocap` turns the same truth, plus a
Vicon-class millimetre of noise, into the ODOMETRY (estimator type VISION) a mocap bridge sends
PX4, on the same link, after setting the EKF's origin at the instance's home.
"""

from __future__ import annotations

import math
import random
import selectors
import socket
import threading
import time
from collections import deque

import zenoh
from pymavlink.dialects.v20 import common as mav

from bridge.mavlink.frames import attitude_ned_to_enu, body_rates_flu_to_frd, geodetic_to_ned, ned_to_enu
from bridge.mavlink.px4 import AUTOPILOT_COMPID
from bridge.zenoh import keys, publishing, schemas, sessions
from bridge.zenoh.resolution import METRES, RADIANS, rounded

SIH_TRUTH_BASE = 19410              # where SIH's link sends HIL_STATE_QUATERNION
SIH_LINK_BASE = 19450               # that link's own port
ORIGIN_S = 1.0                      # wall s of SET_GPS_GLOBAL_ORIGIN before the first ODOMETRY
ORIGIN_PERIOD_S = 0.2
MOCAP_COMPID = mav.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
MOCAP_VELOCITY_NOISE_M_S = 0.01     # a mocap's velocity is differentiated position (assumed)


def truth_from_hil(msg: mav.MAVLink_hil_state_quaternion_message, sysid: int,
                   home: tuple[float, float, float], t: float, wall: float) -> schemas.Truth:
    """SIH's true state (HIL_STATE_QUATERNION: NED, FRD body) as mlcs.Truth in the home's ENU frame.
    Its position is in 1e-7 deg and mm, so truth is good to about a centimetre horizontally."""
    n, e, d = geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, *home)
    w, x, y, z = msg.attitude_quaternion
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    rates_flu = body_rates_flu_to_frd(msg.rollspeed, msg.pitchspeed, msg.yawspeed)   # its own inverse
    return schemas.Truth(sysid=sysid, t=t, wall=wall, origin=home,
                    local_position=rounded(ned_to_enu(n, e, d), METRES),
                    velocity=rounded(ned_to_enu(msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01), METRES),
                    attitude=rounded(attitude_ned_to_enu(roll, pitch, yaw), RADIANS),
                    body_rates=rounded(rates_flu, METRES), wind=None, motor_speeds=None)


class _VehicleClock:
    """The vehicle time (PX4's boot clock) of a wall instant on one SIH link. HIL_STATE_QUATERNION
    carries no time (PX4 v1.17 leaves time_usec 0), so the relay asks that link for SYSTEM_TIME
    (10 Hz) and maps arrival instants through boot time - speed factor × wall. Each SYSTEM_TIME
    arrives a little late, by a varying amount, so the offset is the largest of the last WINDOW
    (the least delayed), and the times given out never go back: truth_view takes a time that
    goes back for a restarted vehicle and drops what it had (a clock reset at every SYSTEM_TIME
    cost one flight nearly all of its truth)."""

    WINDOW = 20

    def __init__(self, speed_factor: float) -> None:
        self.speed_factor = speed_factor
        self._offsets: deque[float] = deque(maxlen=self.WINDOW)
        self._last = -math.inf

    @property
    def known(self) -> bool:
        return bool(self._offsets)

    def heard(self, time_boot_ms: int, wall: float) -> None:
        self._offsets.append(time_boot_ms * 1e-3 - wall * self.speed_factor)

    def at(self, wall: float) -> float | None:
        if not self._offsets:
            return None
        self._last = max(max(self._offsets) + wall * self.speed_factor, self._last + 1e-6)
        return self._last


class Mocap:
    """A motion-capture system for one PX4: SIH's truth + white noise as ODOMETRY (LOCAL_NED,
    estimator VISION: PX4 sends MOCAP-typed odometry to a topic EKF2 never reads), after a second
    of SET_GPS_GLOBAL_ORIGIN at its home (without GPS the EKF has no origin; set once EV is fused
    it would move the vehicle). PX4 v1.17's EKF2 takes the EV height, as its height reference, for
    minus the altitude (it resets the altitude to -z), so z is sent as minus the altitude AMSL."""

    def __init__(self, sysid: int, home: tuple[float, float, float], noise_m: float, seed: int = 0) -> None:
        self.sysid = sysid
        self.home = home
        self.noise_m = noise_m
        self.sent = 0
        self._rng = random.Random(seed + sysid)
        self._out = mav.MAVLink(None, srcSystem=sysid, srcComponent=MOCAP_COMPID)
        self._first: float | None = None
        self._origin_at = -math.inf

    def answer(self, m: mav.MAVLink_hil_state_quaternion_message, now: float) -> bytes | None:
        """What to send SIH's link for this truth sample (now: monotonic s), if anything."""
        if self._first is None:
            self._first = now
        if now - self._first < ORIGIN_S:
            if now - self._origin_at < ORIGIN_PERIOD_S:
                return None
            self._origin_at = now
            lat, lon, alt = self.home
            return self._out.set_gps_global_origin_encode(self.sysid, round(lat * 1e7), round(lon * 1e7),
                                                          round(alt * 1000), 0).pack(self._out)
        n, e, _ = geodetic_to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, *self.home)
        jitter = [self._rng.gauss(0.0, self.noise_m) for _ in range(3)]
        var = self.noise_m ** 2
        pose_cov = [0.0] * 21
        pose_cov[0] = pose_cov[6] = pose_cov[11] = var
        pose_cov[15] = pose_cov[18] = pose_cov[20] = 1e-4              # 0.01 rad, about 0.6 degrees
        vel_cov = [0.0] * 21
        vel_cov[0] = vel_cov[6] = vel_cov[11] = 1e-4
        self.sent += 1
        return self._out.odometry_encode(
            int(now * 1e6), mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_LOCAL_NED,
            n + jitter[0], e + jitter[1], -m.alt * 1e-3 + jitter[2], list(m.attitude_quaternion),
            *(v * 0.01 + self._rng.gauss(0.0, MOCAP_VELOCITY_NOISE_M_S) for v in (m.vx, m.vy, m.vz)), math.nan, math.nan, math.nan, pose_cov, vel_cov, 0,
            mav.MAV_ESTIMATOR_TYPE_VISION, 100).pack(self._out)


class SihRelay:
    """The SIH link of each instance (127.0.0.1:19450+i → 19410+i), from one thread: its
    HIL_STATE_QUATERNION is SIH's truth, published as mlcs/sim/<sysid>/truth stamped with the
    vehicle time of its arrival (loopback: well under a millisecond after SIH sent it), at the
    25 Hz PX4 streams it (asked for 50 Hz, many of the fly test's ticks lost their truth:
    the arrival-stamped clock then runs backwards now and then). The relay asks the link for
    SYSTEM_TIME. Like `mlcs sitl`'s truth, the zenoh session waits for a router: PX4 is usually
    started before `mlcs fly`, which is one."""

    def __init__(self, vehicles: list[tuple[int, tuple[float, float, float]]], endpoint: str | None,
                 speed_factor: float = 1.0, truth: bool = True, mocap_noise_m: float | None = None) -> None:
        """truth: publish mlcs/sim/<id>/truth (to the router at endpoint); mocap_noise_m: also be
        every vehicle's motion capture (Mocap), with that white noise (None: no mocap)."""
        self.endpoint = endpoint
        self.mocap = {sysid: Mocap(sysid, home, mocap_noise_m) for sysid, home in vehicles} \
            if mocap_noise_m is not None else {}
        self.published = 0
        self._pubs: publishing.Publishers | None = None
        self._session: zenoh.Session | None = None
        self._selector = selectors.DefaultSelector()
        self._gcs = mav.MAVLink(None, srcSystem=255, srcComponent=mav.MAV_COMP_ID_MISSIONPLANNER)
        for sysid, home in vehicles:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", SIH_TRUTH_BASE + sysid - 1))
            sock.setblocking(False)
            self._selector.register(sock, selectors.EVENT_READ,
                                    (sysid, home, mav.MAVLink(None), _VehicleClock(speed_factor)))
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._run, name="sih-relay", daemon=True)]
        if truth:
            self._threads.append(threading.Thread(target=self._connect, name="sih-truth-session", daemon=True))
        for t in self._threads:
            t.start()

    def _connect(self) -> None:
        while not self._stop.is_set():
            try:
                self._session = sessions.open_session("client", endpoint=self.endpoint)
                self._pubs = publishing.Publishers(self._session)
                return
            except (zenoh.ZError, sessions.ConfigError):
                self._stop.wait(1.0)

    def _ask(self) -> None:
        """SET_MESSAGE_INTERVAL(SYSTEM_TIME, 10 Hz) to every link whose clock is not known yet."""
        for key in self._selector.get_map().values():
            sysid, clock = key.data[0], key.data[3]
            if not clock.known:
                cmd = self._gcs.command_long_encode(sysid, AUTOPILOT_COMPID, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    mav.MAVLINK_MSG_ID_SYSTEM_TIME, 100_000, 0, 0, 0, 0, 0)
                key.fileobj.sendto(cmd.pack(self._gcs), ("127.0.0.1", SIH_LINK_BASE + sysid - 1))

    def _run(self) -> None:
        asked = 0.0
        while not self._stop.is_set():
            if time.monotonic() - asked > 1.0:
                self._ask()
                asked = time.monotonic()
            for key, _ in self._selector.select(0.2):
                self._relay(key.fileobj, *key.data)

    def _relay(self, sock: socket.socket, sysid: int, home: tuple[float, float, float], parser: mav.MAVLink,
               clock: _VehicleClock) -> None:
        try:
            data = sock.recv(4096)
            wall = time.time()
            msgs = parser.parse_buffer(data) or []
        except (OSError, mav.MAVError):
            return
        for m in msgs:
            if m.get_type() == "SYSTEM_TIME":
                clock.heard(m.time_boot_ms, wall)
                continue
            if m.get_type() != "HIL_STATE_QUATERNION":
                continue
            mocap = self.mocap.get(sysid)
            if mocap is not None and (out := mocap.answer(m, time.monotonic())) is not None:
                try:
                    sock.sendto(out, ("127.0.0.1", SIH_LINK_BASE + sysid - 1))
                except OSError:
                    pass
            if (t := clock.at(wall)) is not None:
                truth = truth_from_hil(m, sysid, home, t, wall)
                pubs = self._pubs
                if pubs is not None and pubs.put(keys.sim_truth(sysid), truth):
                    self.published += 1

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        for key in list(self._selector.get_map().values()):
            key.fileobj.close()
        self._selector.close()
        if self._pubs is not None:
            self._pubs.close()
        if self._session is not None:
            self._session.close()
