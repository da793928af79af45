"""What one frame's parse costs when frames come apart, as they reach mlcs fly, against back to back.

    .venv/bin/python -m benchmarks.spaced_frames [--frames 400] [--rounds 3]

At grid-9 a LOCAL_POSITION_NED reaches the ground station every ≈ 1.3 ms (nine vehicles at
50 Hz, plus their other streams) and each vehicle's reader gets one every ≈ 12 ms. Between
them the core runs other work or sleeps, and the next parse starts with cold caches. This
parses the same datagram (`parse_buffer`, what a link reader calls) back to back and with a
sleep of 1.3 ms or 12 ms before each, taking turns for `--rounds` rounds, and gives this
thread's CPU (`time.thread_time`) per parse, in µs: the median over rounds. The ratio to
back to back is what a spaced frame costs more on this host. It is why `benchmarks.fly_receive`'s
CPU per frame is several times what `benchmarks.mavlink_codec` (hot, in a loop) gives.
"""

from __future__ import annotations

import argparse
import statistics
import time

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
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=400, help="parses per gap and round")
    p.add_argument("--rounds", type=int, default=3, help="turns of the gaps (median taken)")
    a = p.parse_args(argv)
    _parse_cost(0.0, a.frames)                               # warm up: imports, specialisation
    costs: dict[float, list[float]] = {g: [] for g in GAPS_S}
    for _ in range(a.rounds):
        for g in GAPS_S:
            costs[g].append(_parse_cost(g, a.frames))
    hot = statistics.median(costs[0.0])
    print("| gap before each frame | µs CPU per parse | × back to back |")
    print("|---|---|---|")
    for g in GAPS_S:
        med = statistics.median(costs[g])
        print(f"| {'none' if not g else f'{1000 * g:g} ms'} | {med:.1f} | {med / hot:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
