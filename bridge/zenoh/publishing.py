"""Putting the contract's payloads on zenoh: QoS per schema, one publisher per key.

QoS (`qos_for`): telemetry DROP (a stale sample is worth less than the next one), events BLOCK.
"""


from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from bridge.zenoh.schemas import Event, Message, Truth, encode, encoding_of


def inline(callback: Callable[[Any], Any]) -> zenoh.handlers.Callback:
    """A subscriber callback run on the thread delivering the sample (zenoh's, or the putter's),
    not on a Python thread of its own: that hop costs a wake and a GIL hand-over per sample,
    which adds up at grid-9's rates. Never for a callback that blocks. (zenoh-python's unstable `indirect`.)"""
    return zenoh.handlers.Callback(callback, indirect=False)


def qos_for(cls: type[Message]) -> dict:
    """declare_publisher keyword arguments: events BLOCK (none may be lost); truth DROP, batched (put
    in bursts, judged after the flight: a burst is one network message, one wake of the router's)."""
    if cls is Event:
        return {"congestion_control": zenoh.CongestionControl.BLOCK}
    if cls is Truth:
        return {"congestion_control": zenoh.CongestionControl.DROP}
    return {"congestion_control": zenoh.CongestionControl.DROP, "express": True}   # the rest of telemetry


Tap = Callable[[str, bytes, str], None]
"""(key, payload, encoding) of a sample as it is put or heard."""


class Publishers:
    """Declares one zenoh publisher per key (on first use) and puts encoded structs on it.

    Thread-safe. `put(key, obj)` never raises for a closed session (returns False instead), so a
    telemetry path cannot crash its MAVLink reader thread at shutdown. `tap(key, payload, encoding)`
    also gets every payload put (what this process says, no subscriber: ground_station.outputs.flight_mcap).
    """

    def __init__(self, session: zenoh.Session, tap: Tap | None = None) -> None:
        self.session = session
        self.tap = tap
        self._pubs: dict[tuple[str, str], zenoh.Publisher] = {}
        self._lock = threading.Lock()

    def publisher(self, key: str, cls: type[Message]) -> zenoh.Publisher:
        with self._lock:
            pub = self._pubs.get((key, cls.schema))
            if pub is None:
                pub = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding_of(cls)),
                                                     **qos_for(cls))
                self._pubs[(key, cls.schema)] = pub
            return pub

    def put(self, key: str, obj: Message) -> bool:
        payload, encoding = encode(obj)
        try:
            self.publisher(key, type(obj)).put(payload)
        except zenoh.ZError:
            if self.session.is_closed():
                return False
            raise
        if self.tap is not None:
            self.tap(key, payload, encoding)
        return True

    def close(self) -> None:
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        for pub in pubs:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
