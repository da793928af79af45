"""Real autopilots started as development peers (`mlcs px4-sih`, `mlcs ardupilot-sitl`): what
their launchers share — one running instance, its process group and sockets, stopping exactly
what was started, and the command that serves them until Ctrl-C.

Each instance runs in its own session and process group (so a terminal's Ctrl-C reaches only the
launcher, which then stops them) and gets SIGTERM if the launcher dies however it dies.
"""

from __future__ import annotations

import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

API_REMOTE_BASE = 14540             # where instance i's MAVLink goes (the ground station listens there)
STOP_TIMEOUT_S = 5.0
PR_SET_PDEATHSIG = 1
_LIBC = ctypes.CDLL(None, use_errno=True)


@dataclass
class PeerInstance:
    """One running autopilot: its instance number (sysid = instance + 1), home and process."""

    instance: int
    home: tuple[float, float, float]
    workdir: Path
    process: subprocess.Popen
    log_path: Path
    ready: bool = False

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def api_port(self) -> int:
        """The port this instance's MAVLink link sends to: the ground station listens here."""
        return API_REMOTE_BASE + self.instance

    @property
    def vehicle_url(self) -> str:
        return f"udpin://127.0.0.1:{self.api_port}"

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""


def die_with_parent() -> None:
    """preexec_fn: the child gets SIGTERM when the process that started it dies, however it dies
    (its own session keeps it out of reach of a terminal's Ctrl-C, so nothing else would stop
    it). libc is loaded at import: nothing is loaded between fork and exec."""
    _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def stop_instances(instances: Sequence[PeerInstance]) -> None:
    """SIGTERM each instance's process group, SIGKILL what is left after STOP_TIMEOUT_S."""
    for inst in instances:
        if inst.process.poll() is None:
            os.killpg(inst.process.pid, signal.SIGTERM)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for inst in instances:
        try:
            inst.process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            os.killpg(inst.process.pid, signal.SIGKILL)
            inst.process.wait()


def serve(prog: str, what: str, instances: Sequence[PeerInstance]) -> int:
    """Print the instances' `--vehicle` arguments and wait for SIGINT/SIGTERM (0) or an instance
    that exits (1, its log's tail on stderr); the caller stops the fleet."""
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    print(" ".join(f"--vehicle {inst.vehicle_url}" for inst in instances), flush=True)
    while not stop.wait(0.5):
        dead = [inst for inst in instances if inst.process.poll() is not None]
        if dead:
            print(f"{prog}: {what} instance {dead[0].instance} exited:\n{log_tail(dead[0].log_text())}",
                  file=sys.stderr)
            return 1
    return 0


def _socket_inodes(pid: int) -> set[str]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    return inodes


def udp_binds(pid: int) -> list[tuple[str, int]]:
    """The (address, port) of every IPv4/IPv6 UDP socket process `pid` holds, from /proc."""
    inodes = _socket_inodes(pid)
    binds = []
    for table in ("udp", "udp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[9] in inodes:
                addr_hex, port_hex = cols[1].split(":")
                if table == "udp":
                    addr = socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr_hex)[::-1])
                else:
                    addr = "ipv6:" + addr_hex
                binds.append((addr, int(port_hex, 16)))
    return binds


def log_tail(text: str, lines: int = 15) -> str:
    return "\n".join(text.splitlines()[-lines:])


def name_value(text: str) -> tuple[str, str]:
    """`--param NAME=VALUE` as (NAME upper-cased, VALUE); ValueError otherwise."""
    name, sep, value = text.partition("=")
    if not sep or not name.isidentifier() or not value:
        raise ValueError(f"--param {text!r}: expected NAME=VALUE")
    return name.upper(), value
