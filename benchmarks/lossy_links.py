"""`mlcs fly circle-yaw` over bad links, beside the clean run (issue 9's table), errors on truth.

    .venv/bin/python -m benchmarks lossy_links [--speed-factor 2[,1...]] [--duration S] [--seeds 1[-5]]
        [--rows clean,loss20,loss30,loss50] [--keep DIR] [--csv PATH]

Three `mlcs sitl` vehicles with `--link-*` on every link, both ways (vehicle time), flown by
`mlcs fly` over loopback MAVLink + zenoh, one flight per row, speed factor and seed. Per flight:
the x/y/z_F peaks after T0 on truth, how it ended, the setpoint rate the vehicles received in
OFFBOARD (their own count), the vehicles' messages the ground station counted lost, the commands
it had to re-send, and the vehicle seconds from asking to land to every vehicle disarmed.
Targets (issue 9): 20 % loss with 100 ± 20 ms (ROWS) completes within the paper's bounds
(PAPER_BOUND_MM) and within 2x of the clean run; 50 % loss completes or aborts safely, saying
why. Issue 31: the same at x1 (`--speed-factor 1 --seeds 1-5 --rows loss20,loss30`: a real
radio's timing, each flight the whole mission in wall time).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.common import peaks_mm
from benchmarks.sitl_flight import fly

IMPAIRED = ("--link-delay", "100", "--link-jitter", "20")
ROWS: dict[str, tuple[str, ...]] = {
    "clean": (),
    "loss20": ("--link-loss", "0.2", *IMPAIRED),
    "loss30": ("--link-loss", "0.3", *IMPAIRED),
    "loss50": ("--link-loss", "0.5", *IMPAIRED),
}
PAPER_BOUND_MM = 250.0      # circle-yaw's bound on x/y/z_F (docs/design.md §5.7)


def _time_to_land(rep: dict) -> float | None:
    t = {p.get("name"): p.get("start_s") for p in rep.get("phases") or []}
    return None if t.get("land") is None or t.get("landed") is None else t["landed"] - t["land"]


def _seeds(text: str) -> list[int]:
    """'3' or '1-5' or '1,4'."""
    try:
        out: list[int] = []
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out += range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seeds like 1, 1-5 or 1,4; got {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError(f"no seeds in {text!r}")
    return out


def _factors(text: str) -> list[float]:
    try:
        out = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected speed factors like 2 or 1,2; got {text!r}") from None
    if not all(k > 0 for k in out):
        raise argparse.ArgumentTypeError("speed factors must be > 0")
    return out


def _rows(text: str) -> list[str]:
    names = text.split(",")
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown rows {', '.join(unknown)} (known: {', '.join(ROWS)})")
    return names


COLUMNS = ["run", "x", "seed", "x_F", "y_F", "z_F", "errors on", "sp Hz*", "loss %", "retry", "land s", "ended"]


def _line(name: str, k: float, seed: int, rep: dict) -> list[str]:
    hz = rep.get("_offboard_hz") or {}
    perf = rep.get("performance") or {}
    retried = perf.get("commands_retried") or {}
    loss = [x for x in (perf.get("link_loss") or {}).values() if x is not None]
    land = _time_to_land(rep)
    return [name, f"x{k:g}", seed, *(f"{p:.1f}" for p in peaks_mm(rep)), rep.get("errors_source", "?"),
            f"{min(hz.values()) if hz else float('nan'):.1f}", f"{100 * max(loss) if loss else float('nan'):.1f}",
            sum(retried.values()), "—" if land is None else f"{land:.1f}", rep.get("ended", "?")[:70]]


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--rows", type=_rows, default=list(ROWS))
    ap.add_argument("--speed-factor", type=_factors, default=[2.0], metavar="K[,K...]")
    ap.add_argument("--duration", type=float, default=None, help="mission seconds (default: all 200)")
    ap.add_argument("--seeds", "--seed", type=_seeds, default=[1], metavar="N[-M]")
    ap.add_argument("--keep", type=Path, default=None)
    a = ap.parse_args(argv)
    table = common.Table("flights", COLUMNS, live=True, title=(
        f"mlcs fly circle-yaw{'' if a.duration is None else f' ({a.duration:g} s)'}; peaks after T0, mm; "
        + "; ".join(f"{n}: {' '.join(ROWS[n]) or 'no impairment'}" for n in a.rows)))
    worst = {}
    with common.start(a) as run:
        work = a.keep or Path(tempfile.mkdtemp(prefix="lossy-links-"))
        try:
            for k in a.speed_factor:
                for seed in a.seeds:
                    for name in a.rows:
                        flags = (*ROWS[name], "--seed", str(seed))
                        print(f"{name}: mlcs fly circle-yaw against mlcs sitl {' '.join(flags)} at x{k:g} ...",
                              file=sys.stderr, flush=True)
                        rep = fly("circle-yaw", k, a.duration, work / f"x{k:g}-seed{seed}-{name}", sitl_flags=flags)
                        worst[(k, seed, name)] = max(peaks_mm(rep))
                        table.add(*_line(name, k, seed, rep))
        finally:
            if a.keep is None:
                shutil.rmtree(work, ignore_errors=True)
        run.show(table)
        print("* setpoints received a second of vehicle time in OFFBOARD, the least of the three vehicles "
              "(the ground station sends 50); loss %: the most of the vehicles' messages the ground station "
              "counted lost (sequence numbers)")
        for (k, seed, name), peak in worst.items():
            if name == "loss20" and (k, seed, "clean") in worst:
                ratio = peak / worst[(k, seed, "clean")]
                ok = peak < PAPER_BOUND_MM and ratio <= 2.0
                print(f"Target (issue 9), x{k:g} seed {seed}: loss20 within {PAPER_BOUND_MM:g} mm and 2x of clean: "
                      f"{peak:.1f} mm = {ratio:.2f}x of clean {'ok' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
