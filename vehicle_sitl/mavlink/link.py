"""The vehicle's UDP MAVLink endpoints, laid out like PX4 SITL's.

Like PX4, a link sends to its configured remote port and also answers whoever talks to it, so
MAVSDK, MAVProxy and QGroundControl can share a vehicle. Every datagram is parsed on its own:
a truncated or corrupt one is counted and dropped and never swallows the next frame.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mav

from bridge.link_impairment import ImpairedLine
from bridge.mavlink import signature_check

PEER_TIMEOUT_S = 5.0
MAX_PEERS = 8
MAX_DATAGRAMS_PER_POLL = 256


@dataclass
class LinkStats:
    rx_messages: int = 0
    rx_bad: int = 0              # corrupt frames, bad CRC, unknown ids, garbage
    rx_unsigned_dropped: int = 0  # with signing on: unsigned or badly signed frames
    tx_messages: int = 0
    tx_errors: int = 0


@dataclass
class UdpLink:
    """One MAVLink-over-UDP endpoint bound to `local`, talking to `remote` and to its peers."""

    name: str
    local: tuple[str, int]
    remote: tuple[str, int]
    sysid: int
    compid: int = 1
    signing_key: bytes | None = None
    stats: LinkStats = field(default_factory=LinkStats)
    delay: ImpairedLine[bytes] | None = None  # outgoing datagrams go through it (mlcs sitl --link-*)

    def __post_init__(self) -> None:
        self._step = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(self.local)
        self.sock.setblocking(False)
        self.mav = mav.MAVLink(self, srcSystem=self.sysid, srcComponent=self.compid)
        self.mav.robust_parsing = True
        self._peers: dict[tuple[str, int], float] = {}
        if self.signing_key is not None:
            self._setup_signing(self.signing_key)

    def _setup_signing(self, key: bytes) -> None:
        if len(key) != 32:
            raise ValueError("MAVLink 2 signing key must be 32 bytes")
        s = self.mav.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.link_id = 0
        s.timestamp = int((time.time() - 1420070400) * 100000)  # 10 us units since 2015
        s.allow_unsigned_callback = None
        signature_check.install(self.mav)     # forged frames must not move the replay window

    def fileno(self) -> int:
        return self.sock.fileno()

    def write(self, buf: bytes) -> None:
        """File protocol for pymavlink's MAVLink.send: one datagram to each target, now or,
        with a delay, when it is due (`advance`)."""
        if self.delay is not None:
            self.delay.send(buf, self._step)
            return
        self._transmit(buf)

    def advance(self, step: int) -> None:
        """The vehicle's physics step `step` has begun: put the datagrams due by now on the wire."""
        self._step = step
        if self.delay is not None:
            for _, _, buf in self.delay.arrived(step):
                self._transmit(buf)

    def _transmit(self, buf: bytes) -> None:
        now = time.monotonic()
        targets = {self.remote}
        targets.update(a for a, seen in self._peers.items() if now - seen < PEER_TIMEOUT_S)
        for addr in targets:
            try:
                self.sock.sendto(buf, addr)
            except OSError:
                self.stats.tx_errors += 1

    def send(self, msg: mav.MAVLink_message) -> None:
        self.mav.send(msg)
        self.stats.tx_messages += 1

    def receive(self) -> list[tuple[mav.MAVLink_message, tuple[str, int]]]:
        """Every valid message waiting on the socket, with its sender's address."""
        out: list[tuple[mav.MAVLink_message, tuple[str, int]]] = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a later call
                continue
            good = False
            for m in self._parse(data):
                if m.get_type() == "BAD_DATA":
                    if "signature" in str(getattr(m, "reason", "")).lower():
                        self.stats.rx_unsigned_dropped += 1
                    else:
                        self.stats.rx_bad += 1
                    continue
                self.stats.rx_messages += 1
                good = True
                out.append((m, addr))
            if good:
                self._remember(addr)
        return out

    def _parse(self, data: bytes) -> list[mav.MAVLink_message]:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a hostile datagram must never stop the vehicle
            self.stats.rx_bad += 1
            msgs = []
        if self.mav.buf_len() > 0:  # a truncated frame: count it, do not carry it over
            self.stats.rx_bad += 1
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = mav.HEADER_LEN_V1 + 2
        return msgs

    def _remember(self, addr: tuple[str, int]) -> None:
        if addr == self.remote:
            return
        self._peers[addr] = time.monotonic()
        if len(self._peers) > MAX_PEERS:
            oldest = min(self._peers, key=self._peers.__getitem__)
            del self._peers[oldest]

    def close(self) -> None:
        self.sock.close()
