"""MAVLink 2 signature checking with the replay window updated only by frames that pass it.

pymavlink's `MAVLink.check_signature` (2.4.x) records a frame's timestamp for its stream
(link id, system, component) *before* it compares the signature. One forged frame — no key
needed — that names a ground station's stream with a timestamp in the far future then makes
every genuine frame of that stream "older" and rejected: a denial of service of the vehicle's
own operator. This is the check the MAVLink 2 signing spec describes, in its order: the
signature first, then the timestamp (newer than the stream's last one; a new stream at most
one minute behind our clock), and only then the stream's timestamp moves. Installed on every
connection that verifies signatures (the vehicles' links, the ground station's).
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from typing import Any

SIGNATURE_LEN = 6
NEW_STREAM_WINDOW = 6000 * 1000     # 60 s in the 10 us units of MAVLink 2 timestamps
_TIMESTAMP = struct.Struct("<IH")


def check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """Whether a signed frame is genuine and fresh (the signing state of `mav` is updated only
    then). Same contract as pymavlink's MAVLink.check_signature."""
    signing = mav.signing
    key = signing.secret_key
    if key is None:
        return False
    digest = hashlib.sha256(bytes(key) + bytes(msgbuf[:-SIGNATURE_LEN])).digest()[:SIGNATURE_LEN]
    if not hmac.compare_digest(digest, bytes(msgbuf[-SIGNATURE_LEN:])):
        return False
    tlow, thigh = _TIMESTAMP.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False                                    # a replay, or out of order
    if last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        return False                                    # a new stream that starts in the past
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def install(mav: Any) -> None:
    """Make this pymavlink MAVLink object verify signatures with check_signature."""
    mav.check_signature = lambda msgbuf, src_system, src_component: check_signature(
        mav, msgbuf, src_system, src_component)
