"""One MAVLink connection to one vehicle: heartbeats, PX4 modes, commands with ACK/retry, params,
offboard setpoint streaming, MAVLink 2 signing and a .tlog of everything sent and received.

Uses only what PX4 documents (MAVLink command protocol, PX4 custom modes, bytewise parameter
encoding, SET_POSITION_TARGET_LOCAL_NED type_mask), so it flies a real PX4 exactly as it flies
our SITL. Threads: one reader per link (parses every frame, feeds listeners and waiters, sends
our GCS heartbeat at 1 Hz and TIMESYNC at 4 Hz) and, while streaming, one keep-alive that
re-sends the last setpoint.
Every wait is bounded in wall time; sending is serialized by one lock.

The link itself knows the vehicle (sysid, heartbeat, latest messages) and routes each of its
frames; the rest are parts it composes: `bridge.link.connection` (the connection, its reader
thread, our heartbeat, signing, the .tlog), `bridge.link.commands` (COMMAND_LONG and its
ACK), `bridge.link.params`, `bridge.link.offboard` (setpoints and their keep-alive) and `bridge.link.inbox`
(listeners and waiters).

Frames and units: setpoints are in the VEHICLE's own local NED frame (m, m/s, m/s^2, rad,
rad/s); converting from the ground station's ENU world frame is `bridge.mavlink.frames`' job.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from bridge.link.commands import CommandProtocol, command_params
from bridge.link.connection import MavlinkConnection
from bridge.link.errors import CommandError, LinkError, VehicleAddress, command_name
from bridge.link.inbox import Inbox, Listener, Predicate
from bridge.link.offboard import NedSetpoint, SetpointStream
from bridge.link.params import ParamProtocol
from bridge.link.round_trip import RoundTrip
from bridge.link.stats import LinkStats
from bridge.mavlink.dialect import MAVLinkMessage, mavlink
from bridge.mavlink.px4 import AUTOPILOT_COMPID, FORCE_ARM_MAGIC, Mode, message_interval_us
from bridge.mavlink.tlog import Tlog
from bridge.mavlink.url import parse_url, url_sysid

JOIN_TIMEOUT_S = 2.0               # longest close() and stop_streaming() wait for a thread
# A command is re-sent every COMMAND_TIMEOUT_S for up to COMMAND_RETRIES more times (5 s in all):
# over a radio that loses 30 % each way one attempt gets through both ways half the time, so
# the four attempts of 1 s each we used to make failed 7 % of the commands; ten fail 0.1 %.
COMMAND_TIMEOUT_S = 0.5
COMMAND_RETRIES = 9


class VehicleLink:
    """One vehicle over a MAVLink connection (which other vehicles may share: `URL#sysid=N`),
    as a PX4 ground station talks to it."""

    def __init__(self, url: str, sysid: int | None = None, *, source_system: int = 255,
                 source_component: int = 190, signing_key: bytes | None = None,
                 tlog_path: Path | None = None, command_timeout_s: float = COMMAND_TIMEOUT_S,
                 command_retries: int = COMMAND_RETRIES) -> None:
        """command_timeout_s: wall seconds between re-sends of a command (a SITL at speed factor K
        needs COMMAND_TIMEOUT_S / K: PX4's timers, e.g. the pre-flight auto-disarm, run K times
        faster); command_retries: how many re-sends before giving up."""
        conn_str = parse_url(url)
        named = url_sysid(url)
        if sysid is not None and not 1 <= sysid <= 255:
            raise ValueError(f"sysid must be 1..255, got {sysid}")
        if named is not None and sysid not in (None, named):
            raise ValueError(f"{url} names sysid {named}, not {sysid}")
        sysid = named if named is not None else sysid
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("MAVLink 2 signing key must be 32 bytes")
        self._address = VehicleAddress(url, sysid)
        self.stats = LinkStats()
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self._stop = threading.Event()          # set by close(): ends the reader, keep-alive and waits
        self.round_trip = RoundTrip()           # TIMESYNC: what the radio delays, both ways
        self._wire = MavlinkConnection(
            self._address, conn_str, source_system=source_system, source_component=source_component,
            signing_key=bytes(signing_key) if signing_key is not None else None,
            tlog=Tlog(tlog_path) if tlog_path is not None else None, stats=self.stats,
            on_message=self._dispatch, stop=self._stop, round_trip=self.round_trip)

        self._state = threading.Condition()     # the vehicle's heartbeat
        self._heartbeat: MAVLinkMessage | None = None
        self._heartbeat_at: float | None = None  # monotonic
        self._heard_at: float | None = None      # monotonic, any message from the vehicle
        self._mode: Mode | None = None          # of that heartbeat: asked for at every tick
        self._latest: dict[str, MAVLinkMessage] = {}
        self._inbox = Inbox(self.stats, self._not_on_reader)
        self._params = ParamProtocol(self._address, self._wire.send, self._inbox)
        self._commands = CommandProtocol(self._address, self._wire.send, self._stop, self.stats,
                                         source_system=source_system, source_component=source_component)
        self._setpoints = SetpointStream(self._address, self._wire.send, self._stop, self.stats)

    # ----- identity and state ------------------------------------------------------------
    @property
    def url(self) -> str:
        return self._address.url

    @property
    def sysid(self) -> int | None:
        """The vehicle's MAVLink system id (adopted from its first heartbeat if not given)."""
        return self._address.sysid

    @property
    def name(self) -> str:
        """'vehicle N (URL)': how every message of this link names it."""
        return self._address.name

    @property
    def heartbeat(self) -> MAVLinkMessage | None:
        return self._heartbeat

    @property
    def mode(self) -> Mode | None:
        """PX4 mode of the last vehicle heartbeat (None before one, or for a mode we do not fly)."""
        return self._mode

    @property
    def armed(self) -> bool:
        hb = self._heartbeat
        return hb is not None and bool(hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def heartbeat_age(self) -> float:
        """Wall seconds since the last vehicle heartbeat (inf if none yet)."""
        at = self._heartbeat_at
        return math.inf if at is None else time.monotonic() - at

    def alive(self, timeout: float = 1.5) -> bool:
        """A vehicle heartbeat arrived within `timeout` wall seconds."""
        return self.heartbeat_age() < timeout

    def heard_age(self) -> float:
        """Wall seconds since the last message of any kind from the vehicle (inf if none yet): a
        lossy radio eats a few 1 Hz heartbeats in a row far more often than a whole 50 Hz stream."""
        at = self._heard_at
        return math.inf if at is None else time.monotonic() - at

    def latest(self, kind: str) -> MAVLinkMessage | None:
        """The newest message of this type from the vehicle (e.g. 'LOCAL_POSITION_NED')."""
        return self._latest.get(kind)

    @property
    def last_setpoint(self) -> NedSetpoint | None:
        return self._setpoints.last

    @property
    def setpoints_sent(self) -> int:
        """SET_POSITION_TARGET_LOCAL_NED messages sent, keep-alive re-sends included."""
        return self._setpoints.sent

    # ----- open / close ------------------------------------------------------------------
    def open(self, timeout: float = 10.0) -> None:
        """Connect, start the reader, and wait for the vehicle's first heartbeat.

        Our GCS heartbeat goes out at once and then at 1 Hz: over udpout/tcp it is what makes
        the vehicle start talking to us. Raises LinkError if no heartbeat comes within timeout.
        """
        if self._wire.is_open:
            raise self._address.error("already open")
        deadline = time.monotonic() + timeout
        self._wire.open(timeout)
        with self._state:
            while self._heartbeat is None and not self._stop.is_set():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._state.wait(remaining)
            got = self._heartbeat is not None
        if not got:
            self.close()
            who = f"sysid {self._address.sysid}" if self._address.sysid is not None else "any autopilot"
            refused = self.stats.unsigned_dropped
            why = (f": {refused} frames failed our signature check (the vehicle signs with another key, "
                   "or not at all)" if refused else "")
            raise self._address.error(f"no heartbeat from {who} within {timeout:g}s{why}")

    def close(self) -> None:
        """Stop the threads (bounded joins), close the connection and the tlog. Idempotent."""
        self._stop.set()
        with self._state:
            self._state.notify_all()
        self._commands.interrupt()
        self._setpoints.stop(JOIN_TIMEOUT_S)
        self._wire.close(JOIN_TIMEOUT_S)

    def __enter__(self) -> "VehicleLink":
        if not self._wire.is_open:
            self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----- listeners and waiting -----------------------------------------------------------
    def add_listener(self, cb: Listener) -> None:
        """Call cb(msg) on the reader thread for every message from the vehicle.

        Keep it short and never block in it (the reader parses 50 Hz streams; commands and
        waits from a listener raise LinkError); exceptions are counted in
        stats.listener_errors and never stop the reader.
        """
        self._inbox.add_listener(cb)

    def remove_listener(self, cb: Listener) -> None:
        self._inbox.remove_listener(cb)

    def wait_for(self, predicate: Predicate, timeout: float) -> MAVLinkMessage | None:
        """The next message from the vehicle (arriving after this call) satisfying predicate."""
        return self._inbox.wait(self._inbox.register(predicate), timeout)

    def wait_mode(self, mode: Mode, timeout: float) -> bool:
        """True once a heartbeat received after this call reports `mode`.

        Not the current state: PX4's heartbeat after a command may still show the old mode
        (e.g. AUTO.LOITER right after a take-off is accepted).
        """
        return self.wait_for(lambda m: is_autopilot_heartbeat(m) and Mode.from_custom_mode(m.custom_mode) is mode,
                             timeout) is not None

    def wait_armed(self, armed: bool, timeout: float) -> bool:
        """True once a heartbeat received after this call reports armed == `armed`."""
        flag = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return self.wait_for(lambda m: is_autopilot_heartbeat(m) and bool(m.base_mode & flag) == armed,
                             timeout) is not None

    # ----- what the reader hands over -----------------------------------------------------
    def _dispatch(self, m: MAVLinkMessage) -> None:
        """One parsed frame (reader thread): adopt or check the vehicle, then route what is its."""
        kind = m.get_type()
        if kind == "BAD_DATA":
            if "signature" not in str(getattr(m, "reason", "")).lower():
                self.stats.rx_bad += 1
            return
        src = m.get_srcSystem()
        if self._address.sysid is None:
            if not (is_autopilot_heartbeat(m)):
                self.stats.rx_other += 1
                return
            self._address.sysid = src
        if src != self._address.sysid:
            self.stats.rx_other += 1
            return
        self.stats.rx_messages += 1
        self._heard_at = time.monotonic()
        self._wire.log_received(m)
        self._latest[kind] = m
        if kind == "PARAM_VALUE":
            self._params.note(m)
        elif kind == "COMMAND_ACK":
            self._commands.deliver(m)
        elif kind == "TIMESYNC":
            self.round_trip.note(m)
        if is_autopilot_heartbeat(m):
            with self._state:
                self._mode = Mode.from_custom_mode(m.custom_mode)
                self._heartbeat = m
                self._heartbeat_at = time.monotonic()
                self._state.notify_all()
        self._inbox.deliver(m)

    # ----- guards ------------------------------------------------------------------------
    def _require_open(self) -> None:
        if not self._wire.is_open:
            raise self._address.error("link is not open")
        if self._address.sysid is None:
            raise self._address.error("vehicle not identified yet")

    def _not_on_reader(self, what: str) -> None:
        """Waiting on the reader thread (inside a listener) would wait for itself: refuse."""
        if threading.current_thread() is self._wire.reader:
            raise self._address.error(f"{what} called from a listener would deadlock the reader")

    # ----- commands ----------------------------------------------------------------------
    def command(self, cmd: int, *params: float, timeout: float | None = None,
                retries: int | None = None) -> int:
        """Send COMMAND_LONG to (sysid, 1) and wait for its COMMAND_ACK (MAVLink command protocol).

        Re-sent up to `retries` times, `timeout` wall seconds apart, with the confirmation
        field counting the attempts; IN_PROGRESS keeps waiting (at least 3 s after each, at most
        30 s in all) without re-sending. Returns
        MAV_RESULT_ACCEPTED; raises CommandError with the result (None: no ACK at all).
        Thread-safe: concurrent commands with the same id are serialized (an ACK names only
        the command id), different ids run in parallel.
        """
        timeout = self.command_timeout_s if timeout is None else timeout
        retries = self.command_retries if retries is None else retries
        p = command_params(params, timeout, retries)
        self._require_open()
        self._not_on_reader(f"{command_name(cmd)} (a blocking command)")
        return self._commands.run(cmd, p, timeout, retries)

    def arm(self) -> int:
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self, force: bool = False) -> int:
        """Disarm; force=True (PX4's magic 21196) also disarms in the air: the vehicle falls."""
        return self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_ARM_MAGIC if force else 0)

    def home_position(self, timeout: float = 2.0) -> MAVLinkMessage:
        """HOME_POSITION (last streamed one, or requested with REQUEST_MESSAGE)."""
        home = self._latest.get("HOME_POSITION")
        if home is None:
            home = self.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION, timeout=timeout)
        if home is None:
            raise self._address.error(f"no HOME_POSITION within {timeout:g}s")
        return home

    def takeoff(self, altitude_m: float | None = None) -> int:
        """NAV_TAKEOFF. None climbs to MIS_TAKEOFF_ALT; an altitude is metres above where the
        vehicle stands.

        PX4 reads param7 as AMSL and compares it with its own altitude estimate, so it gets the
        latest GLOBAL_POSITION_INT altitude + altitude_m (home AMSL before one arrived): PX4
        re-homes on arming, and on GPS its estimate moves by a metre or more meanwhile, so a
        home read before arming climbed one PX4 SIH vehicle well above the altitude asked for.
        NaN lat/lon/yaw keep the current position and heading.
        """
        nan = math.nan
        alt = nan
        if altitude_m is not None:
            if not math.isfinite(altitude_m):
                raise ValueError(f"take-off altitude {altitude_m} is not finite")
            here = self._latest.get("GLOBAL_POSITION_INT")
            ground = here.alt / 1000.0 if here is not None else self.home_position().altitude / 1000.0
            alt = ground + altitude_m
        return self.command(mavlink.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, alt)

    def land(self) -> int:
        """NAV_LAND where the vehicle is (NaN yaw/lat/lon/alt: PX4 keeps the current ones)."""
        nan = math.nan
        return self.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan)

    def return_to_launch(self) -> int:
        return self.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)

    def set_mode(self, mode: Mode) -> int:
        """DO_SET_MODE with CUSTOM_MODE_ENABLED and PX4's main/sub mode (as floats).

        When no ACK came back at all but a heartbeat received since the first send reports
        `mode`, the change is taken as accepted (counted in stats.modes_seen_not_acked): the
        heartbeat is the vehicle's own word on its mode, as QGroundControl reads it, and a
        radio losing a fifth of each direction loses the round trips of all ten attempts about
        once in 27 000 commands, while the vehicle sits in the mode it was asked for.
        """
        main, sub = mode.value
        seen = self._inbox.register(lambda m: is_autopilot_heartbeat(m)
                                    and Mode.from_custom_mode(m.custom_mode) is mode)
        try:
            return self.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)
        except CommandError as e:
            if e.result is not None or self._inbox.wait(seen, 0.0) is None:
                raise
            self.stats.modes_seen_not_acked += 1
            return mavlink.MAV_RESULT_ACCEPTED
        finally:
            self._inbox.wait(seen, 0.0)

    def hold(self) -> int:
        """AUTO.LOITER: hold position where the vehicle is."""
        return self.set_mode(Mode.LOITER)

    def start_offboard(self) -> int:
        """OFFBOARD. PX4 refuses it unless setpoints already stream at > 2 Hz: stream first."""
        return self.set_mode(Mode.OFFBOARD)

    def request_message(self, msg_id: int, timeout: float = 1.0) -> MAVLinkMessage | None:
        """REQUEST_MESSAGE (512); returns the message once it arrives (None if it did not)."""
        w = self._inbox.register(lambda m: m.get_msgId() == msg_id)
        try:
            self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, msg_id, timeout=timeout)
        except BaseException:
            self._inbox.wait(w, 0.0)
            raise
        return self._inbox.wait(w, timeout)

    def set_message_interval(self, msg_id: int, hz: float) -> int:
        """SET_MESSAGE_INTERVAL (511) on this link: hz > 0 sets the rate, 0 stops the stream."""
        return self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, message_interval_us(hz))

    def set_message_intervals(self, rates_hz: Mapping[int, float]) -> list[int]:
        """set_message_interval for each stream; the ones the vehicle refused or never
        acknowledged (it keeps streaming those at its own rate)."""
        refused = []
        for msg_id, hz in rates_hz.items():
            try:
                self.set_message_interval(msg_id, hz)
            except (CommandError, LinkError):
                refused.append(msg_id)
        return refused

    # ----- parameters --------------------------------------------------------------------
    def get_param(self, name: str, timeout: float = 3.0) -> float:
        """PARAM_REQUEST_READ; integer params decoded from PX4's bytewise encoding."""
        self._require_open()
        return self._params.get(name, timeout)

    def get_params(self, names: Sequence[str], timeout: float = 3.0) -> dict[str, float | None]:
        """Several PARAM_REQUEST_READs at once (bridge.link.params); None for one never answered."""
        self._require_open()
        return self._params.get_many(names, timeout)

    def set_param(self, name: str, value: float, timeout: float = 3.0) -> float:
        """PARAM_SET with the param's own type (read first if unknown); returns the echoed value.

        PX4 echoes the value it now holds; if that is not `value` (out of range, read-only),
        raises LinkError naming both.
        """
        self._require_open()
        return self._params.set(name, value, timeout)

    # ----- setpoints ---------------------------------------------------------------------
    def send_setpoint(self, sp: NedSetpoint, time_boot_ms: int = 0) -> None:
        """Send one SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) now."""
        if not isinstance(sp, NedSetpoint):
            raise TypeError(f"expected a NedSetpoint, got {type(sp).__name__}")
        self._require_open()
        self._setpoints.send(sp, time_boot_ms)

    def keep_streaming(self, rate_hz: float, max_stale_s: float | None = None) -> None:
        """Re-send the last setpoint whenever none was sent for 1/rate_hz wall seconds.

        A stalled control loop then never makes PX4 leave offboard (it needs > 2 Hz of
        simulation time: with a speed factor K, use rate_hz > 2K). `max_stale_s` stops the
        re-sending once the caller has sent nothing new for that long, so PX4's offboard-loss
        failsafe (COM_OBL_RC_ACT) takes over from a dead control loop; None re-sends until
        stop_streaming(). Calling it again changes the rate.
        """
        self._setpoints.set_rate(rate_hz, max_stale_s)
        if self._setpoints.running:
            return
        self._require_open()
        self._setpoints.start()

    def stop_streaming(self) -> None:
        """Stop the keep-alive (bounded join); the last setpoint is kept."""
        self._setpoints.stop(JOIN_TIMEOUT_S)


def is_autopilot_heartbeat(m: MAVLinkMessage) -> bool:
    """A HEARTBEAT from an autopilot component (not a GCS, gimbal, camera or companion)."""
    return (m.get_type() == "HEARTBEAT" and m.get_srcComponent() == AUTOPILOT_COMPID
            and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID
            and m.type not in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB,
                               mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_CAMERA))


def in_parallel(links: Sequence[VehicleLink], command: Callable[[VehicleLink], object],
                 what: str) -> dict[int, Exception]:
    """Run command(link) for every link at once; the failures by index (bounded: every command
    gives up after its re-sends)."""
    errors: dict[int, Exception] = {}

    def one(k: int, link: VehicleLink) -> None:
        try:
            command(link)
        except (CommandError, LinkError) as e:
            errors[k] = e
    threads = [threading.Thread(target=one, args=(k, lk), name=f"{what} {lk.name}", daemon=True)
               for k, lk in enumerate(links)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return errors
