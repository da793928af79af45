"""What one frame's parse costs when frames come apart, as they reach mlcs fly, against back to back.

    .venv/bin/python -m benchmarks spaced_frames [--frames 400] [--rounds 3] [--csv PATH]

Frames reach the ground station apart: at grid-9 (nine vehicles at 50 Hz, plus their other
streams) one LOCAL_POSITION_NED comes every GAPS_S[1] or so, and each vehicle's reader gets one
every GAPS_S[2]. Between them the core runs other work or sleeps, and the next parse starts
with cold caches. This parses the same datagram (`parse_buffer`, what a link reader calls) back
to back and with a sleep of each gap before each, taking turns for `--rounds` rounds, and gives
this thread's CPU (`time.thread_time`) per parse, in µs: the median over rounds. The ratio to
back to back is what a spaced frame costs more on this host: the part of
`benchmarks.fly_receive`'s CPU per frame that `benchmarks.mavlink_codec` (hot, in a loop) does
not see.
"""

from __future__ import annotations

import statistics
import time

from benchmarks import common

GAPS_S = (0.0, 0.0013, 0.012)     # back to back; the fleet's gap at grid-9; one vehicle's


def _parse_cost(gap_s: float, frames: int) -> float:
    """Thread CPU per parse (µs) of `frames` parses, each after a sleep of gap_s."""
    from bridge.mavlink.dialect import mavlink
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    datagram = mavlink.MAVLink_local_position_ned_message(1234, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(enc)
    parser = mavlink.MAVLink(None)
    spent = 0.0
    for _ in range(frames):
        if gap_s:
            time.sleep(gap_s)
        t0 = time.thread_time()
        if not parser.parse_buffer(datagram):
            raise RuntimeError("the datagram did not parse")
        spent += time.thread_time() - t0
    return 1e6 * spent / frames


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--frames", type=int, default=400, help="parses per gap and round")
    p.add_argument("--rounds", type=int, default=3, help="turns of the gaps (median taken)")
    a = p.parse_args(argv)
    with common.start(a) as run:
        _parse_cost(0.0, a.frames)                               # warm up: imports, specialisation
        costs: dict[float, list[float]] = {g: [] for g in GAPS_S}
        for _ in range(a.rounds):
            for g in GAPS_S:
                costs[g].append(_parse_cost(g, a.frames))
        hot = statistics.median(costs[0.0])
        table = common.Table("gaps", ["gap before each frame", "µs CPU per parse", "× back to back"])
        for g in GAPS_S:
            med = statistics.median(costs[g])
            table.add('none' if not g else f'{1000 * g:g} ms', f"{med:.1f}", f"{med / hot:.1f}")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
