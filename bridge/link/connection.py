"""The wire under vehicle links: one pymavlink connection, its reader thread, our GCS heartbeat
and TIMESYNC requests — shared by every vehicle that connection carries.

A mesh or telemetry radio, or a mavlink-router endpoint, delivers several vehicles on one port
or device, so the connection (`_Wire`) is opened once per connection string and each vehicle
link holds a `MavlinkConnection` on it: opening a second link on the same connection joins the
first's wire, and the wire closes when its last link does. What we send goes to every peer of
the connection (pymavlink's udpin writes to every address it has heard, as QGroundControl does);
each vehicle takes only what is addressed to it.

pymavlink's sending is not thread-safe (sequence numbers, signing state), so every send goes
through the wire's lock. The reader parses each datagram as it arrives (UDP, stamped with the
kernel's arrival time; streams: in batches) and hands each frame to every link on the wire,
sends our GCS heartbeat at 1 Hz (over udpout/tcp it is what makes the vehicle start talking to
us), a TIMESYNC request per link at 4 Hz (bridge.link.round_trip: the link's round trip) and
flushes the tlogs once a second.
With a signing key every frame we send is signed and unsigned ones are dropped, except
RADIO_STATUS, which our own radio cannot sign.
"""

from __future__ import annotations

import math
import os
import platform
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from bridge.link.errors import VehicleAddress
from bridge.link.round_trip import PERIOD_S as ROUND_TRIP_PERIOD_S
from bridge.link.round_trip import RoundTrip
from bridge.link.stats import LinkStats
from bridge.mavlink import signature_check
from bridge.mavlink.dialect import MAVLinkMessage, mavlink, mavutil
from bridge.mavlink.tlog import Tlog

HEARTBEAT_PERIOD_S = 1.0           # our GCS heartbeat, wall time (MAVLink: 1 Hz)
READ_BATCH = 512                   # frames of a stream parsed before the reader checks its clock again
READER_POLL_S = 0.05               # longest the reader waits for a frame (a read, or select() on a stream)
TLOG_FLUSH_S = 1.0
RADIO_STATUS_ID = 109              # the one message MAVLink signing lets through unsigned
# Linux's SO_TIMESTAMPNS (= its SCM_TIMESTAMPNS; Python's socket module does not name it): 35 on
# the architectures with the generic socket ABI; sparc, parisc, alpha and mips number it otherwise.
SO_TIMESTAMPNS = 35
# Only 64-bit ones: there a struct timespec is two 64-bit integers (tv_sec, tv_nsec).
_GENERIC_SOCKET_ABI = {"x86_64", "aarch64", "riscv64", "ppc64le", "s390x"}
_TIMESPEC = struct.Struct("@qq")
_TIMEVAL = struct.Struct("@ll")              # SO_RCVTIMEO's struct timeval (tv_sec, tv_usec)
READ_TIMEOUT_STEP_S = 0.01                   # a UDP read's timeout, in whole steps of this
READER_POLL_STEPS = round(READER_POLL_S / READ_TIMEOUT_STEP_S)
SEND_TIMEOUT_S = 0.01                        # longest a UDP send may wait (half a 50 Hz tick)
_V2_OVERHEAD = mavlink.HEADER_LEN_V2 + 2     # header and CRC around a MAVLink 2 payload

_wires: dict[str, "_Wire"] = {}    # the open connections of this process, by connection string
_wires_lock = threading.Lock()


class MavlinkConnection:
    """One vehicle link's hold on a shared connection (conn_str from bridge.mavlink.url).

    `on_message(msg)` gets every frame the connection parses, on its reader thread, from open()
    until close(); the link picks its vehicle's frames and logs them (log_received), since it
    alone knows which are its vehicle's. `stop` is the link's: open() clears it.
    """

    def __init__(self, address: VehicleAddress, conn_str: str, *, source_system: int, source_component: int,
                 signing_key: bytes | None, tlog: Tlog | None, stats: LinkStats,
                 on_message: Callable[[MAVLinkMessage], None], stop: threading.Event,
                 round_trip: RoundTrip | None = None) -> None:
        self.address = address
        self.round_trip = round_trip
        self.conn_str = conn_str
        self.source_system = source_system
        self.source_component = source_component
        self.signing_key = signing_key
        self.tlog = tlog
        self.stats = stats
        self.on_message = on_message
        self._stop = stop
        self._wire: _Wire | None = None

    @property
    def is_open(self) -> bool:
        return self._wire is not None

    @property
    def reader(self) -> threading.Thread | None:
        """The reader thread (None while closed); shared with the other links on the connection."""
        wire = self._wire
        return None if wire is None else wire.reader

    def open(self, timeout: float) -> None:
        """Join the connection's wire, opening it (tcp: retrying for about `timeout` s) if none is open."""
        with _wires_lock:
            wire = _wires.get(self.conn_str)
            if wire is None:
                wire = _Wire(self)
                wire.open(timeout)
                _wires[self.conn_str] = wire
            elif wire.signing_key != self.signing_key or wire.source != (self.source_system, self.source_component):
                raise self.address.error(f"{self.conn_str!r} is already open with another signing key or "
                                         "source id: every vehicle on one connection shares them")
            if self.tlog is not None:
                self.tlog.open()
            self._stop.clear()
            self._wire = wire
            wire.join(self)

    def close(self, join_timeout: float) -> None:
        """Leave the wire (closing it, with a bounded join of its reader, if this was its last link)
        and close the tlog."""
        with _wires_lock:
            wire, self._wire = self._wire, None
            last = wire is not None and wire.leave(self)
            if last:
                _wires.pop(self.conn_str, None)
        if last:
            wire.close(join_timeout)
        if self.tlog is not None:
            self.tlog.close()

    def send(self, msg: MAVLinkMessage) -> None:
        """Send one message (serialized: pymavlink's seq and signing state are not thread-safe)."""
        wire = self._wire
        if wire is None:
            raise self.address.error("link is closed")
        wire.send(msg)
        self.stats.tx_messages += 1
        if self.tlog is not None:
            self.tlog.write(msg, sent=True)

    def send_quietly(self, msg: MAVLinkMessage) -> None:
        """What the reader sends on its own: a failure is counted, never raised into the loop."""
        try:
            self.send(msg)
        except Exception:  # noqa: BLE001 - e.g. udpout before the network is up
            self.stats.read_errors += 1

    def log_received(self, msg: MAVLinkMessage) -> None:
        """Put a frame from the vehicle into the tlog."""
        if self.tlog is not None:
            self.tlog.write(msg, sent=False)


class _Wire:
    """One mavutil connection, its reader and our heartbeat, for every link that holds it."""

    def __init__(self, first: MavlinkConnection) -> None:
        self.conn_str = first.conn_str
        self.address = first.address
        self.signing_key = first.signing_key
        self.source = (first.source_system, first.source_component)
        self.reader: threading.Thread | None = None
        self._conn: Any = None
        self._holders: tuple[MavlinkConnection, ...] = ()   # replaced, never mutated: the reader's snapshot
        self._stop = threading.Event()
        self._send_lock = threading.Lock()      # one writer on the wire (seq numbers, signing)

    def join(self, holder: MavlinkConnection) -> None:
        self._holders = (*self._holders, holder)

    def leave(self, holder: MavlinkConnection) -> bool:
        """Drop a holder; True when none is left."""
        self._holders = tuple(h for h in self._holders if h is not holder)
        return not self._holders

    def open(self, timeout: float) -> None:
        kwargs: dict[str, Any] = {}
        if self.conn_str.startswith("tcp:"):
            kwargs.update(autoreconnect=True, retries=max(1, int(timeout)), reconnect_delay=1.0)
        try:
            self._conn = mavutil.mavlink_connection(self.conn_str, source_system=self.source[0],
                                                    source_component=self.source[1], **kwargs)
        except Exception as e:  # noqa: BLE001 - socket, serial or import errors alike
            self._conn = None
            raise self.address.error(f"cannot open {self.conn_str!r}: {type(e).__name__}: {e}") from e
        if self.signing_key is not None:
            self._conn.setup_signing(self.signing_key, sign_outgoing=True, allow_unsigned_callback=_allow_unsigned)
            signature_check.install(self._conn.mav)   # forged frames must not move the replay window
        self.reader = threading.Thread(target=self._read_loop, name=f"mavlink-reader {self.conn_str}", daemon=True)
        self.reader.start()

    def close(self, join_timeout: float) -> None:
        self._stop.set()
        if self.reader is not None and self.reader is not threading.current_thread():
            self.reader.join(join_timeout)
        with self._send_lock:
            try:
                self._conn.close()
            except Exception:  # noqa: BLE001 - closing must not fail
                pass
            self._conn = None

    def send(self, msg: MAVLinkMessage) -> None:
        with self._send_lock:
            if self._conn is None:
                raise self.address.error("link is closed")
            self._conn.mav.send(msg)

    def _read_loop(self) -> None:
        conn = self._conn
        if not isinstance(conn, mavutil.mavudp):
            self._serve(conn, _stream_receiver(conn))
            return
        # The reader's own socket object on the connection's socket: its timeout (a poll before
        # each read) must not also put a poll before each of the senders' writes.
        with socket.socket(fileno=os.dup(conn.port.fileno())) as sock:
            self._serve(conn, _datagram_receiver(conn, sock))

    def _serve(self, conn: Any, receive: Callable[[float], Iterable[MAVLinkMessage]]) -> None:
        next_hb = next_sync = time.monotonic()
        next_flush = next_hb + TLOG_FLUSH_S
        while not self._stop.is_set():
            holders = self._holders
            now = time.monotonic()
            if now >= next_hb and holders:
                next_hb = now + HEARTBEAT_PERIOD_S
                holders[0].send_quietly(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            if now >= next_sync:
                next_sync = now + ROUND_TRIP_PERIOD_S
                for h in holders:
                    if h.round_trip is not None:
                        h.send_quietly(h.round_trip.request(h.address.sysid))
            if now >= next_flush:
                next_flush = now + TLOG_FLUSH_S
                for h in holders:
                    if h.tlog is not None:
                        h.tlog.flush()
            try:
                for m in receive(min(READER_POLL_S, max(0.0, min(next_hb, next_sync) - time.monotonic()))):
                    for h in self._holders:
                        h.on_message(m)
            except Exception:  # noqa: BLE001 - socket errors, a closed connection
                for h in holders:
                    h.stats.read_errors += 1
                if self._stop.wait(READER_POLL_S):
                    break
                continue
            if self.signing_key is not None:
                for h in holders:
                    h.stats.unsigned_dropped = conn.mav.signing.reject_count


def _datagram_receiver(conn: Any, sock: socket.socket) -> Callable[[float], Iterable[MAVLinkMessage]]:
    """receive(wait): the frames of the next datagram on a UDP connection, read from `sock` (a
    second socket object on its socket, used by the reader alone; none if nothing came
    within `wait` s), parsed by pymavlink's codec (CRC, signing, every frame of a packed
    datagram) straight from a blocking read, each stamped (`_timestamp`, time.time() scale)
    with the datagram's arrival.

    The arrival is the kernel's receive time (SO_TIMESTAMPNS) where Linux gives it: a reader
    held up (the GIL, a busy core) reads a datagram late, and stamping it "now" made a state
    look fresher than it was and hid that wait from the latency the report gives. Elsewhere
    it is the time of the read.

    mavfile's recv_msg/select path costs more than the parse per frame (a select, a second,
    empty read ending in an exception, its per-system bookkeeping, which nothing here reads),
    which adds up at nine vehicles' rates (benchmarks/fly_receive.py measures a reader's CPU per
    frame). What of mavudp.recv the sending side needs is kept: the peers heard (udpin sends to
    each, as QGroundControl does) and the vehicle's address after a broadcast.
    """
    mav = conn.mav
    ancillary = socket.CMSG_SPACE(_TIMESPEC.size) if _kernel_stamps(sock) else 0
    set_timeout = _read_timeout(sock)

    def receive(wait: float) -> Iterable[MAVLinkMessage]:
        set_timeout(wait)
        try:
            data, anc, _flags, peer = sock.recvmsg(mavutil.UDP_MAX_PACKET_LEN, ancillary)
        except (TimeoutError, BlockingIOError, InterruptedError, ConnectionRefusedError):
            return ()
        if conn.udp_server:
            conn.clients.add(peer)
            conn.clients_last_alive[peer] = time.time()
        elif conn.broadcast:
            conn.last_address = peer
        frames = _whole_frame(mav, data)
        if frames is None:
            frames = mav.parse_buffer(data) or ()  # several frames in one datagram, MAVLink 1, junk
        stamp = _arrival(anc)
        for m in frames:
            m._timestamp = stamp
        return frames
    return receive


def _whole_frame(mav: Any, data: bytes) -> list[MAVLinkMessage] | None:
    """[its frame] when a datagram is exactly one MAVLink 2 frame (what PX4 and mlcs sitl send)
    and the parser holds no part of another, decoded by pymavlink's own `decode` (CRC and
    signature checks as in parse_buffer, a bad frame as BAD_DATA, the parser's counters kept);
    None for anything else, which parse_buffer takes. Its framing, byte run by byte run with a
    second pass for more frames, was a sizeable share of a frame's parse (benchmarks.mavlink_codec
    measures it)."""
    n = len(data)
    if n < _V2_OVERHEAD or data[0] != mavlink.PROTOCOL_MARKER_V2 or data[2] & ~mavlink.MAVLINK_IFLAG_SIGNED \
            or not mav.robust_parsing or mav.buf_len() \
            or n != data[1] + _V2_OVERHEAD + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if data[2] else 0):
        return None
    frame = bytearray(data)
    mav.total_bytes_received += n
    try:
        m = mav.decode(frame)
    except mavlink.MAVError as reason:
        m = mavlink.MAVLink_bad_data(frame, reason.message)
        mav.total_receive_errors += 1
    mav.total_packets_received += 1
    return [m]


def _read_timeout(sock: socket.socket) -> Callable[[float], None]:
    """set(wait): make `sock`'s next reads give up after `wait` s, rounded up to READ_TIMEOUT_STEP_S.

    On Linux the socket blocks and the kernel times the read out (SO_RCVTIMEO): one syscall a
    datagram. Python's own timeout sets the blocking mode (an ioctl) and polls before each
    read: three, at every datagram of every vehicle. The rounding keeps the kernel's
    timeout unchanged between most reads (a timer falls due at most one step late when the
    vehicle is silent; frames that come re-check the timers at each one)."""
    if sys.platform != "linux":
        return sock.settimeout
    # Blocking; the senders' socket shares the mode, so a send that would wait (a full send
    # buffer) gives up after SEND_TIMEOUT_S and the frame is dropped, as it was non-blocking.
    sock.settimeout(None)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO, _timeval(SEND_TIMEOUT_S))
    current = -1                           # the steps the kernel's read timeout is set to

    def set_timeout(wait: float) -> None:
        nonlocal current
        steps = max(1, min(READER_POLL_STEPS, math.ceil(wait / READ_TIMEOUT_STEP_S)))
        if steps != current:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, _timeval(steps * READ_TIMEOUT_STEP_S))
            current = steps
    return set_timeout


def _timeval(seconds: float) -> bytes:
    usec = round(seconds * 1e6)
    return _TIMEVAL.pack(usec // 1_000_000, usec % 1_000_000)


def _kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival on `sock`; False where it cannot."""
    if sys.platform != "linux" or platform.machine() not in _GENERIC_SOCKET_ABI:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _arrival(ancillary: list[tuple[int, int, bytes]]) -> float:
    """The kernel's arrival stamp among a datagram's ancillary data (time.time() scale), or now."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            seconds, nanoseconds = _TIMESPEC.unpack_from(data)
            return seconds + nanoseconds * 1e-9
    return time.time()


def _stream_receiver(conn: Any) -> Callable[[float], Iterable[MAVLinkMessage]]:
    """receive(wait): up to READ_BATCH frames already buffered on a stream (serial, tcp) by
    mavfile, or, when there are none, a select() of up to `wait` s and nothing."""
    def receive(wait: float) -> Iterator[MAVLinkMessage]:
        for _ in range(READ_BATCH):
            m = conn.recv_msg()
            if m is None:
                break
            yield m
        else:
            return
        try:
            conn.select(wait)
        except Exception:  # noqa: BLE001 - a closed port: the next read raises
            time.sleep(wait)
    return receive


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    """Signing on: the only unsigned message accepted is RADIO_STATUS (from our own radio)."""
    return msg_id == RADIO_STATUS_ID
