"""What one MAVLink frame costs to parse and to pack, with fastcrc's CRC and with pymavlink's own.

    .venv/bin/python -m benchmarks mavlink_codec [--rounds 3] [--repeats 7] [--csv PATH]

pymavlink takes fastcrc's compiled CRC-16/MCRF4XX when fastcrc is installed and otherwise its
Python loop. Both are measured side by side, each in fresh interpreters (the loop's with
fastcrc hidden from its import) taking turns for `--rounds` rounds, on the frames mlcs fly
handles most: parsing a LOCAL_POSITION_NED datagram (`parse_buffer`, what the link reader calls
for a datagram of several frames; for one of one frame, as PX4 sends them, it calls pymavlink's
`decode` at once: bridge.link.connection._whole_frame) and packing a
SET_POSITION_TARGET_LOCAL_NED (what every setpoint costs). Medians over the rounds of the
medians of `--repeats` timings of CALLS calls, in µs per frame, hot in the cache: a busy ground
station pays more per frame, and the host's speed moves (the host reference beside it).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import timeit

from benchmarks import common

CALLS = 5000


def _measure(repeats: int) -> dict[str, float]:
    from bridge.link.connection import _whole_frame
    from bridge.mavlink.dialect import mavlink
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    datagram = mavlink.MAVLink_local_position_ned_message(1234, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(enc)
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    setpoint = mavlink.MAVLink_set_position_target_local_ned_message(
        1000, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111000000, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3, 0, 0, 0, 0.5, 0)
    ops = {"parse LOCAL_POSITION_NED (parse_buffer)": lambda: parser.parse_buffer(datagram),
           "parse LOCAL_POSITION_NED (one frame: decode)": lambda: _whole_frame(parser, datagram),
           "pack SET_POSITION_TARGET_LOCAL_NED": lambda: setpoint.pack(enc)}
    return {name: statistics.median(timeit.timeit(op, number=CALLS) / CALLS * 1e6 for _ in range(repeats))
            for name, op in ops.items()} | {"_compiled": mavlink.x25crc is mavlink._x25crc_fast}


def _in_fresh_interpreter(hide_fastcrc: bool, repeats: int) -> dict[str, float]:
    code = ("import sys, json\n"
            + ("sys.modules['fastcrc'] = None\n" if hide_fastcrc else "")
            + f"from benchmarks.mavlink_codec import _measure\nprint(json.dumps(_measure({repeats})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--rounds", type=int, default=3, help="turns of each interpreter (median taken)")
    p.add_argument("--repeats", type=int, default=7, help=f"timings of {CALLS} calls per operation and turn")
    a = p.parse_args(argv)
    with common.start(a) as run:
        turns: dict[bool, list[dict]] = {True: [], False: []}
        for _ in range(a.rounds):
            for hide in (True, False):
                turns[hide].append(_in_fresh_interpreter(hide, a.repeats))
        if any(t["_compiled"] for t in turns[True]) or not all(t["_compiled"] for t in turns[False]):
            print("fastcrc is not installed (or could not be hidden): nothing to compare", file=sys.stderr)
            return 1
        loop, compiled = ({name: statistics.median(t[name] for t in turns[hide]) for name in turns[hide][0]
                           if name != "_compiled"} for hide in (True, False))
        table = common.Table("frames", ["frame", "pymavlink's Python CRC (µs)", "fastcrc (µs)", "ratio"])
        for name in loop:
            table.add(name, f"{loop[name]:.1f}", f"{compiled[name]:.1f}", f"{loop[name] / compiled[name]:.1f}")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
