"""A link's .tlog: every MAVLink frame sent and received, in the format MAVProxy writes.

Each record is 8 bytes of big-endian microseconds since the epoch, then the raw frame. As
MAVProxy does, the two low bits of the timestamp tell the direction: 0 for what the vehicle
sent, 3 for what we sent (pymavlink exposes them as msg._link), so a replay tool can tell the
vehicle's side from ours.
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import BinaryIO

from bridge.mavlink.dialect import MAVLinkMessage


class Tlog:
    """Appends to one .tlog file; the reader and the senders write concurrently, so it locks.

    Writes while closed are ignored: the link logs whether or not the file is open.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._file: BinaryIO | None = None
        self._lock = threading.Lock()

    def open(self) -> None:
        """Open for appending (creating the folder); a reopened link appends to the same file."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "ab")

    def write(self, msg: MAVLinkMessage, sent: bool) -> None:
        """Append one frame; `sent` is True for what we sent, False for what the vehicle sent."""
        if self._file is None:
            return
        usec = int(time.time() * 1e6)
        usec = (usec | 3) if sent else (usec & ~3)
        with self._lock:
            if self._file is not None:
                self._file.write(struct.pack(">Q", usec) + bytes(msg.get_msgbuf()))

    def flush(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.flush()

    def close(self) -> None:
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None
