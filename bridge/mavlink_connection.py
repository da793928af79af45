"""The wire under a vehicle link: one pymavlink connection, its reader thread, our GCS heartbeat
and TIMESYNC requests.

pymavlink's sending is not thread-safe (sequence numbers, signing state), so every send goes
through one lock. The reader parses frames in batches and hands each to the owner, sends our
GCS heartbeat at 1 Hz (over udpout/tcp it is what makes the vehicle start talking to us), a
TIMESYNC request at 4 Hz (bridge.round_trip: the link's round trip) and flushes the tlog once a
second. With a signing key every frame we send is signed and unsigned
ones are dropped, except RADIO_STATUS, which our own radio cannot sign.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from bridge import signature_check
from bridge.link_errors import VehicleAddress
from bridge.link_stats import LinkStats
from bridge.mavlink2 import MAVLinkMessage, mavlink, mavutil
from bridge.round_trip import PERIOD_S as ROUND_TRIP_PERIOD_S
from bridge.round_trip import RoundTrip
from bridge.tlog import Tlog

HEARTBEAT_PERIOD_S = 1.0           # our GCS heartbeat, wall time (MAVLink: 1 Hz)
READ_BATCH = 512                   # messages parsed before the reader checks its clock again
READER_POLL_S = 0.05               # longest the reader sleeps in select()
TLOG_FLUSH_S = 1.0
RADIO_STATUS_ID = 109              # the one message MAVLink signing lets through unsigned


class MavlinkConnection:
    """One mavutil connection (conn_str from bridge.mavlink_url) and its reader thread.

    `on_message(msg)` gets every parsed frame on the reader thread; the reader runs until the
    owner sets `stop` (cleared again by open()). What comes from the vehicle is logged by the
    owner (log_received), which alone knows which frames are the vehicle's.
    """

    def __init__(self, address: VehicleAddress, conn_str: str, *, source_system: int, source_component: int,
                 signing_key: bytes | None, tlog: Tlog | None, stats: LinkStats,
                 on_message: Callable[[MAVLinkMessage], None], stop: threading.Event,
                 round_trip: RoundTrip | None = None) -> None:
        self._address = address
        self._round_trip = round_trip
        self._conn_str = conn_str
        self._source_system = source_system
        self._source_component = source_component
        self._signing_key = signing_key
        self._tlog = tlog
        self._stats = stats
        self._on_message = on_message
        self._stop = stop
        self._conn: Any = None
        self._send_lock = threading.Lock()      # one writer on the wire (seq numbers, signing)
        self._reader: threading.Thread | None = None

    @property
    def is_open(self) -> bool:
        return self._conn is not None

    @property
    def reader(self) -> threading.Thread | None:
        """The reader thread (None while closed)."""
        return self._reader

    def open(self, timeout: float) -> None:
        """Connect (tcp: retrying for about `timeout` s), set up signing and the tlog, start the reader."""
        kwargs: dict[str, Any] = {}
        if self._conn_str.startswith("tcp:"):
            kwargs.update(autoreconnect=True, retries=max(1, int(timeout)), reconnect_delay=1.0)
        try:
            self._conn = mavutil.mavlink_connection(self._conn_str, source_system=self._source_system,
                                                    source_component=self._source_component, **kwargs)
        except Exception as e:  # noqa: BLE001 - socket, serial or import errors alike
            self._conn = None
            raise self._address.error(f"cannot open {self._conn_str!r}: {type(e).__name__}: {e}") from e
        if self._signing_key is not None:
            self._conn.setup_signing(self._signing_key, sign_outgoing=True,
                                     allow_unsigned_callback=_allow_unsigned)
            signature_check.install(self._conn.mav)   # forged frames must not move the replay window
        if self._tlog is not None:
            self._tlog.open()
        self._stop.clear()
        self._reader = threading.Thread(target=self._read_loop, name=f"mavlink-reader {self._address.url}",
                                        daemon=True)
        self._reader.start()

    def close(self, join_timeout: float) -> None:
        """After the owner set `stop`: join the reader (bounded), close the connection and the tlog."""
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(join_timeout)
        self._reader = None
        if self._conn is not None:
            with self._send_lock:
                try:
                    self._conn.close()
                except Exception:  # noqa: BLE001 - closing must not fail
                    pass
                self._conn = None
        if self._tlog is not None:
            self._tlog.close()

    def send(self, msg: MAVLinkMessage) -> None:
        """Send one message (serialized: pymavlink's seq and signing state are not thread-safe)."""
        with self._send_lock:
            conn = self._conn
            if conn is None:
                raise self._address.error("link is closed")
            conn.mav.send(msg)
            self._stats.tx_messages += 1
            if self._tlog is not None:
                self._tlog.write(msg, sent=True)

    def log_received(self, msg: MAVLinkMessage) -> None:
        """Put a frame from the vehicle into the tlog."""
        if self._tlog is not None:
            self._tlog.write(msg, sent=False)

    def _read_loop(self) -> None:
        conn = self._conn
        next_hb = next_sync = time.monotonic()
        next_flush = next_hb + TLOG_FLUSH_S
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD_S
                self._send_heartbeat()
            if self._round_trip is not None and now >= next_sync:
                next_sync = now + ROUND_TRIP_PERIOD_S
                self._send_quietly(self._round_trip.request(self._address.sysid))
            if now >= next_flush:
                next_flush = now + TLOG_FLUSH_S
                if self._tlog is not None:
                    self._tlog.flush()
            drained = False
            try:
                for _ in range(READ_BATCH):
                    m = conn.recv_msg()
                    if m is None:
                        drained = True
                        break
                    self._on_message(m)
            except Exception:  # noqa: BLE001 - socket errors, a closed connection
                self._stats.read_errors += 1
                if self._stop.wait(READER_POLL_S):
                    break
                continue
            if self._signing_key is not None:
                self._stats.unsigned_dropped = conn.mav.signing.reject_count
            if drained:
                wait = min(READER_POLL_S, max(0.0, min(next_hb, next_sync) - time.monotonic()))
                try:
                    conn.select(wait)
                except Exception:  # noqa: BLE001
                    self._stop.wait(wait)

    def _send_heartbeat(self) -> None:
        self._send_quietly(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def _send_quietly(self, msg: MAVLinkMessage) -> None:
        """What the reader sends on its own: a failure is counted, never raised into the loop."""
        try:
            self.send(msg)
        except Exception:  # noqa: BLE001 - e.g. udpout before the network is up
            self._stats.read_errors += 1


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    """Signing on: the only unsigned message accepted is RADIO_STATUS (from our own radio)."""
    return msg_id == RADIO_STATUS_ID
