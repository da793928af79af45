"""Offboard control of one vehicle: setpoints in its local NED frame and the stream PX4 needs.

PX4 flies OFFBOARD only while SET_POSITION_TARGET_LOCAL_NED keeps arriving (> 2 Hz, or it
falls back to its offboard-loss failsafe; docs/design.md §7). `NedSetpoint` checks a setpoint
before it can reach the wire and says which fields PX4 must use; `SetpointStream` sends
setpoints and, while its keep-alive runs, re-sends the last one whenever the control loop is
late, so a stalled loop does not drop the vehicle out of offboard.

Frames and units: the vehicle's own local NED (m, m/s, m/s^2, rad, rad/s); converting from the
ground station's ENU fleet frame is `bridge.mavlink.frames`' job.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from bridge.link.errors import LinkError, VehicleAddress
from bridge.link.stats import LinkStats
from bridge.mavlink.dialect import MAVLinkMessage, mavlink
from bridge.mavlink.px4 import AUTOPILOT_COMPID, TypeMask

Vec3 = tuple[float, float, float]


def _check_vec(name: str, v: Any) -> Vec3 | None:
    if v is None:
        return None
    try:
        x, y, z = v
        vals = (float(x), float(y), float(z))
    except (TypeError, ValueError):
        try:
            n = len(v)
        except TypeError:
            n = None
        got = f"{n}" if n is not None and n != 3 else repr(v)
        raise ValueError(f"setpoint {name} must be 3 numbers, got {got}") from None
    if not (math.isfinite(vals[0]) and math.isfinite(vals[1]) and math.isfinite(vals[2])):
        raise ValueError(f"setpoint {name} {vals} is not finite")
    return vals


def _check_scalar(name: str, v: Any) -> float | None:
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"setpoint {name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"setpoint {name} {f} is not finite")
    return f


@dataclass(frozen=True)
class NedSetpoint:
    """An offboard setpoint in the vehicle's local NED frame (m, m/s, m/s^2, rad, rad/s).

    Give any valid combination (PX4 flies position, velocity, acceleration, yaw, yaw rate, or
    position + velocity feed-forward, ...); what is None is ignored via the type_mask. NaN/Inf
    raises ValueError here, so a bad value can never reach the wire.
    """

    position: Vec3 | None = None
    velocity: Vec3 | None = None
    acceleration: Vec3 | None = None
    yaw: float | None = None
    yaw_rate: float | None = None

    def __post_init__(self) -> None:
        # every setpoint of every vehicle passes here: checked field by field, no loop over names
        put = object.__setattr__
        put(self, "position", _check_vec("position", self.position))
        put(self, "velocity", _check_vec("velocity", self.velocity))
        put(self, "acceleration", _check_vec("acceleration", self.acceleration))
        put(self, "yaw", _check_scalar("yaw", self.yaw))
        put(self, "yaw_rate", _check_scalar("yaw_rate", self.yaw_rate))
        if self.position is None and self.velocity is None and self.acceleration is None \
                and self.yaw is None and self.yaw_rate is None:
            raise ValueError("setpoint has no field: PX4 ignores a setpoint with everything masked out")

    def type_mask(self) -> int:
        """PX4's SET_POSITION_TARGET_LOCAL_NED type_mask: a field left None is ignored."""
        return _type_mask(self.position is not None, self.velocity is not None, self.acceleration is not None,
                          self.yaw is not None, self.yaw_rate is not None)


@functools.cache
def _type_mask(position: bool, velocity: bool, acceleration: bool, yaw: bool, yaw_rate: bool) -> int:
    """The type_mask of one combination of used fields (32 in all: computed once each)."""
    return TypeMask(position=(position,) * 3, velocity=(velocity,) * 3, acceleration=(acceleration,) * 3,
                    yaw=yaw, yaw_rate=yaw_rate).encode()


def setpoint_message(sp: NedSetpoint, time_boot_ms: int, target_system: int | None) -> MAVLinkMessage:
    """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) for the autopilot of `target_system`."""
    pos = sp.position or (0.0, 0.0, 0.0)
    vel = sp.velocity or (0.0, 0.0, 0.0)
    acc = sp.acceleration or (0.0, 0.0, 0.0)
    return mavlink.MAVLink_set_position_target_local_ned_message(
        time_boot_ms, target_system, AUTOPILOT_COMPID, mavlink.MAV_FRAME_LOCAL_NED, sp.type_mask(),
        *pos, *vel, *acc, sp.yaw or 0.0, sp.yaw_rate or 0.0)


class SetpointStream:
    """A link's setpoints: the last one sent, and the keep-alive thread that re-sends it.

    `send` puts one message on the wire (raising LinkError once the link is closed);
    `link_closed` stops the keep-alive with the link.
    """

    def __init__(self, address: VehicleAddress, send: Callable[[MAVLinkMessage], None],
                 link_closed: threading.Event, stats: LinkStats) -> None:
        self._address = address
        self._send = send
        self._link_closed = link_closed
        self._stats = stats
        self._lock = threading.Lock()
        self._last: NedSetpoint | None = None
        self._last_boot_ms = 0
        self._last_sent_at = -math.inf          # monotonic time of the last send (any)
        self._last_fresh_at = -math.inf         # monotonic time of the last send()
        self._sent = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._period = 0.1
        self._max_stale: float | None = None

    @property
    def last(self) -> NedSetpoint | None:
        return self._last

    @property
    def sent(self) -> int:
        """Setpoints sent, keep-alive re-sends included."""
        return self._sent

    @property
    def running(self) -> bool:
        """The keep-alive thread is running."""
        return self._thread is not None and self._thread.is_alive()

    def send(self, sp: NedSetpoint, time_boot_ms: int) -> None:
        """Send `sp` now; it is what the keep-alive re-sends from now on."""
        with self._lock:
            self._last = sp
            self._last_boot_ms = int(time_boot_ms) & 0xFFFFFFFF
            self._last_fresh_at = time.monotonic()
        self._transmit(sp, int(time_boot_ms) & 0xFFFFFFFF)

    def set_rate(self, rate_hz: float, max_stale_s: float | None) -> None:
        """Re-send after 1/rate_hz s without a send; stop re-sending after max_stale_s without a fresh one."""
        if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
            raise ValueError(f"stream rate must be in (0, 1000] Hz, got {rate_hz}")
        self._period = 1.0 / rate_hz
        self._max_stale = max_stale_s

    def start(self) -> None:
        """Start the keep-alive thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._keep_alive_loop, name=f"setpoint-keepalive {self._address.url}",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float) -> None:
        """Stop the keep-alive, waiting at most `timeout` s for its thread; the last setpoint is kept."""
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout)
        self._thread = None

    def _transmit(self, sp: NedSetpoint, time_boot_ms: int) -> None:
        self._send(setpoint_message(sp, time_boot_ms, self._address.sysid))
        with self._lock:
            self._last_sent_at = time.monotonic()
            self._sent += 1

    def _keep_alive_loop(self) -> None:
        while not self._stop.is_set() and not self._link_closed.is_set():
            period = self._period
            with self._lock:
                sp, boot_ms, last, fresh = self._last, self._last_boot_ms, self._last_sent_at, self._last_fresh_at
            now = time.monotonic()
            wait = period
            if sp is not None:
                if now - last >= period:
                    stale = self._max_stale
                    if stale is None or now - fresh <= stale:
                        try:
                            self._transmit(sp, boot_ms)
                            self._stats.setpoints_resent += 1
                        except LinkError:
                            break
                else:
                    wait = period - (now - last)
            self._stop.wait(max(0.001, wait))
