"""What receiving N vehicles costs `mlcs fly`, without flying: the steadiest part of its CPU.

    .venv/bin/python -m benchmarks fly_receive [--counts 3,9] [--seconds 20] [--repeats 1] [--against DIR]
        [--csv PATH]

`mlcs sitl --count N` (disarmed, truth on: benchmarks.common.sitl_fleet) and, in this process,
what `mlcs fly` connects with (`MavlinkFleet.connect`: one link and reader per vehicle, the
bridge onto zenoh, the fleet and truth views, mlcs fly's stream rates). Then for `--seconds` it
only receives: this process's CPU (% of one core) and per vehicle, its link readers' share and
zenoh's threads' (per-thread CPU: the truth arrives on zenoh's), the frames a second each
vehicle's link parsed, the CPU per frame and, sampled for WAIT_SAMPLE_S after, how long a frame
waited from its datagram's arrival (the kernel's stamp) until it was handed over. A flight adds
the main thread's tick and the setpoints to this (`benchmarks.fly_scaling`), whose total moves
with the host's load run to run; this part moves less, so side by side it shows what a change
to the receive path is worth. `--against DIR` (e.g. `git worktree add /tmp/base <commit>`) runs
the same measurement from that checkout at the same time, each with its own fleet: both see
the same moments of a host whose speed moves from minute to minute (two fleets load it more
than one, so compare the rows with each other, not with a run alone).
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks import common
from benchmarks.common import ROOT
from benchmarks.sitl_speed import cpu_seconds
from bridge.zenoh import sessions
from ground_station.fleets.mavlink.fleet import MavlinkFleet

WAIT_SAMPLE_S = 5.0   # after the CPU: the frames' waits are sampled for this long
RUN_BUDGET_S = 180.0   # wall time one measurement of the other checkout may take (start, settle, measure, stop)
SETTLE_S = 3.0     # after connecting: the stream-rate changes and the first health have settled
ZENOH_THREADS = ("rx-", "tx-", "acc-", "net-", "app-")   # the names zenoh's runtime gives its threads


def _zenoh_threads() -> list[int]:
    """This process's zenoh runtime threads (native ids), by their names in /proc."""
    out = []
    for tid in os.listdir("/proc/self/task"):
        try:
            name = Path(f"/proc/self/task/{tid}/comm").read_text().strip()
        except OSError:
            continue
        if name.startswith(ZENOH_THREADS):
            out.append(int(tid))
    return out


def measure(n: int, seconds: float) -> tuple[float, float, float, float, float, float, float]:
    """(CPU %, readers' CPU %, zenoh threads' CPU %, frames/s per vehicle, µs per frame, and the
    median and 99th percentile of a frame's wait from its datagram's arrival to the link handing
    it over, ms) receiving n idle vehicles."""
    with common.sitl_fleet(n, 1.0, truth=True) as (fleet, endpoint), \
            tempfile.TemporaryDirectory(prefix="fly-receive-") as tlogs:
        session = sessions.open_session("router", None, endpoint)
        mf = MavlinkFleet(session, [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(n)],
                          Path(tlogs), 50.0, count=n)
        try:
            mf.connect()
            time.sleep(SETTLE_S)
            readers = [t.native_id for t in threading.enumerate() if t.name.startswith("mavlink-reader")]
            zenoh = _zenoh_threads()
            r0, z0 = cpu_seconds(readers, "self"), cpu_seconds(zenoh, "self")
            c0, t0 = time.process_time(), time.monotonic()
            rx0 = sum(lk.stats.rx_messages for lk in mf.links)
            time.sleep(seconds)
            reader_cpu, zenoh_cpu = cpu_seconds(readers, "self") - r0, cpu_seconds(zenoh, "self") - z0
            cpu, wall = time.process_time() - c0, time.monotonic() - t0
            frames = sum(lk.stats.rx_messages for lk in mf.links) - rx0
            waits = _waits(mf.links, WAIT_SAMPLE_S)
        finally:
            mf.close()
            session.close()
    return (100 * cpu / wall, 100 * reader_cpu / wall, 100 * zenoh_cpu / wall, frames / wall / n,
            1e6 * cpu / max(frames, 1), *(1000 * float(np.percentile(waits, q)) for q in (50, 99)))


def _waits(links: list, seconds: float) -> list[float]:
    """How long each frame waited (s) from its datagram's arrival (the kernel's stamp) until a
    listener added after the bridge's got it (its parse and the bridge's work included), for
    `seconds` after the CPU was measured (the listener's own cost stays out of the CPU
    figures): the wait that stamping frames at the read used to hide."""
    waits: list[float] = []
    listener = lambda m: waits.append(time.time() - m._timestamp)   # noqa: E731
    for lk in links:
        lk.add_listener(listener)
    time.sleep(seconds)
    for lk in links:
        lk.remove_listener(listener)
    return list(waits) or [math.nan]


COLUMNS = ["code", "N", "run", "CPU (% of a core)", "per vehicle", "readers", "zenoh's threads",
           "frames/s per vehicle", "µs CPU per frame", "wait before handed over, median / p99 (ms)"]


def _their_rows(out: str, name: str) -> list[list[str]]:
    """The table rows another checkout's fly_receive printed, with its name as their code (an
    older checkout's rows have no code column)."""
    rows = []
    for line in out.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if not line.startswith("|") or set(line) <= set("|-: ") or cells[0] in ("code", "N"):
            continue                                     # not a row, a rule or a header
        rows.append(cells if len(cells) == len(COLUMNS) else [name, *cells])
    return [r for r in rows if len(r) == len(COLUMNS)]


def _against(other: subprocess.Popen, checkout: Path, runs: int) -> list[list[str]] | None:
    try:
        out, _ = other.communicate(timeout=RUN_BUDGET_S * runs)
    except subprocess.TimeoutExpired:
        other.send_signal(signal.SIGINT)           # its measure() stops its fleet on the way out
        out, _ = other.communicate(timeout=30.0)
    theirs = _their_rows(out, checkout.resolve().name)
    if other.returncode != 0 or not theirs:
        print(f"fly_receive in {checkout} failed (exit {other.returncode})", file=sys.stderr)
        return None
    return theirs


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--counts", default="3,9", help="fleet sizes, comma-separated")
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of receiving measured (default 20)")
    p.add_argument("--repeats", type=int, default=1, help="measurements per size")
    p.add_argument("--against", type=Path, default=None, metavar="CHECKOUT",
                   help="also run this benchmark from another checkout (e.g. a git worktree of an older "
                        "commit) at the same time, and print its rows after this one's")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error(f"--repeats must be at least 1, got {a.repeats}")
    with common.start(a) as run:
        other = None
        if a.against is not None:                  # the same host moments for both: this host's speed moves
            other = subprocess.Popen([sys.executable, "-m", "benchmarks.fly_receive", "--counts", a.counts,
                                      "--seconds", str(a.seconds), "--repeats", str(a.repeats)],
                                     cwd=a.against, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        table = common.Table("receiving", COLUMNS, live=True)
        for n in (int(c) for c in a.counts.split(",")):
            for k in range(a.repeats):
                cpu, readers, zenoh, rate, per_frame, wait, wait99 = measure(n, a.seconds)
                table.add(ROOT.name, n, k + 1, f"{cpu:.1f}", f"{cpu / n:.2f}", f"{readers:.1f}", f"{zenoh:.1f}",
                          f"{rate:.1f}", f"{per_frame:.0f}", f"{wait:.2f} / {wait99:.2f}")
        theirs = [] if other is None else _against(other, a.against, len(table.rows))
        for row in theirs or []:
            table.add(*row)
        run.show(table)
    return 1 if theirs is None else 0


if __name__ == "__main__":
    raise SystemExit(main())
