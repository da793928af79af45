"""What fk's own cross product saves: FormationLayer.step with np.cross against
formation.kinematics._cross, interleaved A/B in one process (the machine's speed drifts).

    .venv/bin/python -m benchmarks.cross_product [--rounds 6] [--ticks 1500] [--mission circle-yaw]

Prints the median µs per formation tick of each; the two give the same bits (tests/test_formation_n.py).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from ground_station.formation import kinematics
from ground_station.formation.layer import FormationLayer
from ground_station.planner.mission import load_mission


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--ticks", type=int, default=1500)
    p.add_argument("--mission", default="circle-yaw")
    a = p.parse_args(argv)
    layer = FormationLayer(load_mission(a.mission))
    xi = layer.xi_d + 0.001
    ticks = min(a.ticks, layer.n_ticks)
    own = kinematics._cross
    times: dict[str, list[float]] = {"np.cross": [], "kinematics._cross": []}
    try:
        for _ in range(a.rounds):
            for name, f in (("np.cross", np.cross), ("kinematics._cross", own)):
                kinematics._cross = f
                t0 = time.perf_counter()
                for j in range(ticks):
                    layer.step(j, xi[j])
                times[name].append(1e6 * (time.perf_counter() - t0) / ticks)
    finally:
        kinematics._cross = own
    print("| cross product | median µs per formation tick | rounds |")
    print("|---|---|---|")
    for name, v in times.items():
        print(f"| {name} | {float(np.median(v)):.0f} | {', '.join(f'{x:.0f}' for x in v)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
