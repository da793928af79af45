"""What the Foxglove app does with our channels, for the tests: decode protobuf messages from the
schema a channel carries (an MCAP schema record or a WebSocket advertisement), and a client of
the Foxglove WebSocket protocol (`foxglove.sdk.v1`: JSON control messages, binary data frames
op 0x01 | u32 subscription | u64 log time ns | payload)."""

from __future__ import annotations

import base64
import json
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOL = "foxglove.sdk.v1"
_MESSAGE_DATA = 0x01


def message_class(schema_name: str, file_descriptor_set: bytes) -> Any:
    """The protobuf message class a channel's schema (a FileDescriptorSet) describes."""
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(file_descriptor_set).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


class FoxgloveClient:
    """Connects, collects advertisements, subscribes, and decodes what arrives, all bounded in time."""

    def __init__(self, url: str, open_timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + open_timeout_s
        while True:                                        # the server may still be starting
            try:
                self._connection = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=2.0, max_size=None)
                self.ws = self._connection.__enter__()     # websockets: a connection is a context manager
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.channels: dict[int, dict] = {}                # id -> advertisement
        self.server_info: dict | None = None
        self._subscriptions: dict[int, int] = {}           # subscription id -> channel id
        self._decoders: dict[int, Any] = {}
        self.received: dict[str, list[tuple[int, Any]]] = {}   # topic -> [(log time ns, decoded)]
        self.closed = False

    def by_topic(self) -> dict[str, dict]:
        return {c["topic"]: c for c in list(self.channels.values())}

    def _handle(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg["op"] == "serverInfo":
                self.server_info = msg
            elif msg["op"] == "advertise":
                for c in msg["channels"]:
                    self.channels[c["id"]] = c
            elif msg["op"] == "unadvertise":
                for cid in msg["channelIds"]:
                    self.channels.pop(cid, None)
            return
        if frame[0] != _MESSAGE_DATA:
            return
        sub, log_time = struct.unpack_from("<IQ", frame, 1)
        cid = self._subscriptions.get(sub)
        if cid is None or cid not in self.channels:
            return
        self.received.setdefault(self.channels[cid]["topic"], []).append((log_time, self._decode(cid, frame[13:])))

    def _decode(self, cid: int, payload: bytes) -> Any:
        c = self.channels[cid]
        if c["encoding"] == "json":
            return json.loads(payload)
        if cid not in self._decoders:
            self._decoders[cid] = message_class(c["schemaName"], base64.b64decode(c["schema"]))
        return self._decoders[cid].FromString(payload)

    def pump(self, seconds: float, until=None) -> None:
        """Handle frames for up to `seconds`, or until `until()` holds or the server has gone."""
        deadline = time.monotonic() + seconds
        while not self.closed and time.monotonic() < deadline and not (until is not None and until()):
            try:
                self._handle(self.ws.recv(timeout=max(0.01, min(0.2, deadline - time.monotonic()))))
            except TimeoutError:
                continue
            except ConnectionClosed:
                self.closed = True          # the server stopped (its flight ended): what came is kept

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            cid = self.by_topic()[topic]["id"]
            sid = len(self._subscriptions) + 1
            self._subscriptions[sid] = cid
            subs.append({"id": sid, "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self) -> None:
        if not self.closed:
            self._connection.__exit__(None, None, None)


class Watcher(threading.Thread):
    """A client in the background, for a flight: connects, subscribes to `topics` (those whose
    name ends with `*` by prefix) as they are advertised, and decodes until stop() (bounded by
    `seconds`)."""

    def __init__(self, url: str, topics: list[str], seconds: float) -> None:
        super().__init__(daemon=True)
        self.url, self.topics, self.seconds = url, topics, seconds
        self.client: FoxgloveClient | None = None
        self.error: BaseException | None = None
        self._done = threading.Event()

    def _wanted(self, topic: str) -> bool:
        return any(topic.startswith(t[:-1]) if t.endswith("*") else topic == t for t in self.topics)

    def run(self) -> None:
        try:
            self.client = c = FoxgloveClient(self.url, open_timeout_s=30.0)
            deadline = time.monotonic() + self.seconds
            subscribed: set[str] = set()
            while not self._done.is_set() and not c.closed and time.monotonic() < deadline:
                c.pump(0.3)
                new = [t for t in c.by_topic() if self._wanted(t) and t not in subscribed]
                if new:
                    c.subscribe(new)
                    subscribed.update(new)
            c.close()
        except BaseException as e:  # noqa: BLE001 - reported to the test
            self.error = e

    def wait_for(self, topics: list[str], seconds: float) -> None:
        """Until these topics are advertised (AssertionError naming what was, after `seconds`)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.client is not None and set(topics) <= set(self.client.by_topic()):
                return
            time.sleep(0.1)
        seen = sorted(self.client.by_topic()) if self.client is not None else None
        raise AssertionError(f"not advertised within {seconds} s: {topics}; advertised: {seen}; {self.error!r}")

    def wait_until(self, cond: Callable[[FoxgloveClient], bool], seconds: float) -> bool:
        """Until cond(client) holds (e.g. the last message of a replay arrived), or `seconds`."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            if self.client is not None and cond(self.client):
                return True
            time.sleep(0.05)
        return False

    def halt(self) -> None:
        """Stop receiving and wait for the thread (also when the test fails before stop())."""
        self._done.set()
        self.join(timeout=10)

    def stop(self) -> FoxgloveClient:
        """Stop and return the client with what it got."""
        self.halt()
        assert self.error is None, repr(self.error)
        assert self.client is not None
        return self.client
