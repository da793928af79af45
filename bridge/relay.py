"""`mlcs relay LISTEN_URL FORWARD_URL [--link-* ...]`: a transparent UDP relay with a bad link.

Put it between any two MAVLink peers — PX4 SITL, a real drone's telemetry, `mlcs sitl` — and
any ground station, to fly them over the loss, delay, jitter, duplication and outages of
bridge.link_impairment (seeded, wall time since the relay started, each direction on its own).
It forwards datagrams untouched (it never parses MAVLink, so signing and any dialect pass),
so it stands for a radio. Each side is a vehicle-URL: `udpin://HOST:PORT` binds and answers
whoever sent to it last (where PX4 sends, e.g. udpin://127.0.0.1:14540), `udpout://HOST:PORT`
sends there from a port of its own (where the ground station listens). It prints what it did
to each direction when it stops (SIGINT, SIGTERM or --duration).
"""

from __future__ import annotations

import argparse
import math
import select
import socket
import sys
import time
from collections.abc import Callable

from bridge import link_impairment
from bridge.link_impairment import ImpairedLine, Impairment
from bridge.mavlink.url import parse_url
from bridge.stop_signal import stop_on_signals

STEP_S = 0.001             # the lines' clock: 1 ms of wall time
POLL_S = 0.05              # longest wait in select() (how soon a stop is noticed)
MAX_DATAGRAMS = 256        # read from one socket before serving the other
DATAGRAM_BYTES = 65535


class Side:
    """One UDP endpoint of the relay."""

    def __init__(self, url: str) -> None:
        conn = parse_url(url)                   # ValueError lists the accepted forms
        scheme, host, port = conn.split(":")
        if scheme not in ("udpin", "udpout"):
            raise ValueError(f"mlcs relay: {url!r}: only udpin:// and udpout:// can be relayed")
        self.url = url
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.peer: tuple[str, int] | None = None
        if scheme == "udpin":
            self.sock.bind((host, int(port)))
        else:
            self.peer = (host, int(port))
            self.sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
        self.fixed = scheme == "udpout"
        self.received = self.sent = self.unsendable = 0

    def receive(self) -> list[bytes]:
        out = []
        for _ in range(MAX_DATAGRAMS):
            try:
                buf, addr = self.sock.recvfrom(DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:                     # e.g. ICMP port unreachable from a peer gone
                continue
            if not self.fixed:
                self.peer = addr                # answer whoever talks to us, as PX4 does
            out.append(buf)
        self.received += len(out)
        return out

    def send(self, buf: bytes) -> None:
        if self.peer is None:                   # nobody has talked to this side yet
            self.unsendable += 1
            return
        try:
            self.sock.sendto(buf, self.peer)
            self.sent += 1
        except OSError:
            self.unsendable += 1

    def close(self) -> None:
        self.sock.close()


class Relay:
    """LISTEN <-> FORWARD, each direction through its own ImpairedLine (seeded from `seed`)."""

    def __init__(self, listen: Side, forward: Side, impairment: Impairment, seed: int = 0) -> None:
        self.listen, self.forward = listen, forward
        self.lines: dict[str, ImpairedLine[bytes]] = {
            "forward": ImpairedLine(impairment, STEP_S, seed=f"relay-forward/{seed}"),
            "back": ImpairedLine(impairment, STEP_S, seed=f"relay-back/{seed}")}

    def run(self, should_stop: Callable[[], bool], duration_s: float | None = None) -> None:
        """Relay until should_stop() (checked every POLL_S at least) or for duration_s wall seconds."""
        t0 = time.monotonic()
        routes = ((self.listen, self.lines["forward"], self.forward), (self.forward, self.lines["back"], self.listen))
        while not should_stop():
            now = time.monotonic() - t0
            if duration_s is not None and now >= duration_s:
                return
            step = int(now / STEP_S)
            for _, line, dst in routes:
                for _, _, buf in line.arrived(step):
                    dst.send(buf)
            due = [a for a in (line.next_arrival() for _, line, _ in routes) if a is not None]
            wait = POLL_S if not due else min(POLL_S, max(0.0, (min(due) + 1) * STEP_S - now))
            ready, _, _ = select.select([self.listen.sock, self.forward.sock], [], [], wait)
            step = int((time.monotonic() - t0) / STEP_S)
            for src, line, dst in routes:
                if src.sock in ready:
                    for buf in src.receive():
                        if line.immediate:
                            dst.send(buf)
                        else:
                            line.send(buf, step)

    def summary(self) -> str:
        return (f"mlcs relay: {self.listen.url} -> {self.forward.url}: {self.lines['forward'].summary()}; "
                f"{self.forward.url} -> {self.listen.url}: {self.lines['back'].summary()}; "
                f"received {self.listen.received}/{self.forward.received}, "
                f"sent {self.forward.sent}/{self.listen.sent}, "
                f"unsendable {self.forward.unsendable}/{self.listen.unsendable}")

    def close(self) -> None:
        self.listen.close()
        self.forward.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs relay", description=__doc__.split("\n")[0])
    p.add_argument("listen", metavar="LISTEN_URL", help="udpin://HOST:PORT (where the vehicle sends)")
    p.add_argument("forward", metavar="FORWARD_URL", help="udpout://HOST:PORT (where the ground station listens)")
    link_impairment.add_arguments(p, "wall time since the relay started")
    p.add_argument("--seed", type=int, default=0, help="seed of the loss, jitter and duplication draws")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S wall seconds")
    a = p.parse_args(argv)
    try:
        impairment = link_impairment.from_arguments(a)
        if a.duration is not None and not (math.isfinite(a.duration) and a.duration > 0):
            raise ValueError("--duration must be a positive number of seconds")
        listen = Side(a.listen)
        forward = Side(a.forward)
    except (ValueError, OSError) as e:
        print(f"mlcs relay: {e}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    relay = Relay(listen, forward, impairment, a.seed)
    print(f"mlcs relay: {a.listen} <-> {a.forward}, {impairment.as_dict()}", file=sys.stderr, flush=True)
    try:
        relay.run(stop.is_set, a.duration)
    finally:
        print(relay.summary(), file=sys.stderr, flush=True)
        relay.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
