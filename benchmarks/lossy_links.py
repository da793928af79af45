"""`mlcs fly circle-yaw` over bad links, beside the clean run (issue 9's table), errors on truth.

    .venv/bin/python -m benchmarks.lossy_links [--speed-factor 2] [--duration S] [--seed 1]
        [--rows clean,loss20,loss50] [--keep DIR]

Three `mlcs sitl` vehicles with `--link-*` on every link, both ways (vehicle time), flown by
`mlcs fly` over loopback MAVLink + zenoh. Per row: the x/y/z_F peaks after T0 on truth, how it
ended, the setpoint rate the vehicles received in OFFBOARD (their own count), the commands the
ground station had to re-send, and the vehicle seconds from asking to land to every vehicle
disarmed. Targets (issue 9): 20 % loss with 100 ± 20 ms completes within the paper's bounds and
within 2x of the clean run; 50 % loss completes or aborts safely, saying why.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

from benchmarks.conditions import peak_mm
from benchmarks.sitl_flight import fly

ROWS: dict[str, tuple[str, ...]] = {
    "clean": (),
    "loss20": ("--link-loss", "0.2", "--link-delay", "100", "--link-jitter", "20"),
    "loss50": ("--link-loss", "0.5", "--link-delay", "100", "--link-jitter", "20"),
}
AXES = ("x_F", "y_F", "z_F")
PAPER_BOUND_MM = 250.0      # circle-yaw's bound on x/y/z_F (docs/design.md §5.7)


def _peaks(rep: dict) -> list[float]:
    return [peak_mm(rep, k) for k in AXES]


def _time_to_land(rep: dict) -> float | None:
    t = {p.get("name"): p.get("start_s") for p in rep.get("phases") or []}
    return None if t.get("land") is None or t.get("landed") is None else t["landed"] - t["land"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.lossy_links", description=__doc__.split("\n")[0])
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--speed-factor", type=float, default=2.0)
    ap.add_argument("--duration", type=float, default=None, help="mission seconds (default: all 200)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None)
    a = ap.parse_args(argv)
    work = a.keep or Path(tempfile.mkdtemp(prefix="lossy-links-"))
    lines, worst = [], {}
    try:
        for name in a.rows.split(","):
            flags = (*ROWS[name], "--seed", str(a.seed))
            print(f"{name}: mlcs fly circle-yaw against mlcs sitl {' '.join(flags)} at x{a.speed_factor:g} ...",
                  file=sys.stderr, flush=True)
            rep = fly("circle-yaw", a.speed_factor, a.duration, work / name, sitl_flags=flags)
            peaks = _peaks(rep)
            worst[name] = max(peaks)
            hz = rep.get("_offboard_hz") or {}
            retried = (rep.get("performance") or {}).get("commands_retried") or {}
            land = _time_to_land(rep)
            lines.append(f"| {name:<6} | {' '.join(ROWS[name]) or '—':<52} | " + " | ".join(f"{p:6.1f}" for p in peaks)
                         + f" | {rep.get('errors_source', '?'):<9} | {min(hz.values()) if hz else float('nan'):6.1f}"
                         f" | {sum(retried.values()):5d} | {'—' if land is None else f'{land:5.1f}'} "
                         f"| {rep.get('ended', '?')[:70]} |")
            print(lines[-1], file=sys.stderr, flush=True)
    finally:
        if a.keep is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"mlcs fly circle-yaw at x{a.speed_factor:g}, seed {a.seed}; peaks after T0, mm")
    print(f"| run    | {'sitl flags':<52} |    x_F |    y_F |    z_F | errors on | sp Hz* | retry | land s | ended |")
    print("|" + "|".join("-" * w for w in (8, 54, 8, 8, 8, 11, 8, 7, 8, 7)) + "|")
    print("\n".join(lines))
    print("* setpoints received a second of vehicle time in OFFBOARD, the least of the three vehicles "
          "(the ground station sends 50)")
    if "clean" in worst and "loss20" in worst:
        ratio = worst["loss20"] / worst["clean"]
        ok = worst["loss20"] < PAPER_BOUND_MM and ratio <= 2.0
        print(f"Target (issue 9): loss20 within {PAPER_BOUND_MM:g} mm and 2x of clean: "
              f"{worst['loss20']:.1f} mm = {ratio:.2f}x of clean {'ok' if ok else 'MISSED'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
