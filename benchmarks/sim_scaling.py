"""How `mlcs sim` scales with the number of vehicles: its speed and accuracy for formations of N.

    .venv/bin/python -m benchmarks sim_scaling [--counts 3,4,6,9,12] [--duration S] [--csv PATH]

One row per formation size, each flown whole (take-off, assembly, mission, return, landing) in
ideal conditions, side by side in one run: the shipped mission of that size (MISSIONS: 3
circle-yaw, 4 tetrahedron, 6 hexagon, 9 grid-9) and, for other multiples of three, a regular
N-gon (radius 3 m) on circle-yaw's path, written here. Columns: simulated seconds per wall
second (the report's performance.sim_s_per_wall_s), the formation layer's wall time per tick,
its share of the run, the vehicles' physics steps per wall second, and the largest peak
formation error after T0 on truth (lengths, mm): the accuracy the speed was bought with.
Targets from the issue (TARGETS): circle-yaw ≥ 100×, grid-9 ≥ 20× (plots excluded: there are
none here).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

from benchmarks import common
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import simulate
from ground_station.outputs.report import ANGLE_KEYS, error_metrics
from ground_station.planner.mission import load_mission

MISSIONS = {3: "circle-yaw", 4: "tetrahedron", 6: "hexagon", 9: "grid-9"}
TARGETS = {3: 100.0, 9: 20.0}


def ring_mission(count: int, folder: Path) -> Path:
    """A regular `count`-gon of radius 3 m on circle-yaw's path: robots 1-3 every count/3-th
    corner (their centroid is the centre), the others in between."""
    if count % 3:
        raise ValueError("the ring needs a multiple of three corners")
    third = count // 3
    corners = [k * third for k in range(3)] + [k for k in range(count) if k % third]
    rows = ",\n".join(f"    [{3.0 * math.cos(2 * math.pi * c / count)!r}, "
                      f"{3.0 * math.sin(2 * math.pi * c / count)!r}, 0.0]" for c in corners)
    base = (Path(load_mission("circle-yaw").source)).read_text()
    head = base[:base.index("[formation.p_F]")].replace('name = "circle-yaw"', f'name = "ring-{count}"')
    text = head.replace("min_separation_m = 0.5", f"min_separation_m = 0.5\nvehicles = {count}") \
        .replace("assembly_s = 15.0", "assembly_s = 30.0") + f"[shape]\nvertices = [\n{rows},\n]\n"
    path = folder / f"ring-{count}.toml"
    path.write_text(text)
    return path


def row(count: int, folder: Path, duration: float | None) -> dict[str, float]:
    m = load_mission(MISSIONS[count] if count in MISSIONS else ring_mission(count, folder))
    r = simulate(m, SimConfig(duration_s=duration))
    perf = r.outcome.performance
    ticks = len(r.series)
    errors = error_metrics(r.series, m.transient_s)["errors"]
    peak = max(v["peak"] for k, v in errors.items() if k not in ANGLE_KEYS)
    steps = r.sim_time_s * r.config.physics_hz * count          # physics steps of every vehicle
    return {"n": count, "mission": m.name, "ended": r.ended, "speed": r.speed,
            "tick_us": 1e6 * perf["formation_layer_wall_s"] / max(ticks, 1),
            "layer_share": perf["formation_layer_wall_s"] / r.wall_time_s,
            "steps_per_s": steps / r.wall_time_s, "peak_mm": 1000.0 * peak}


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--counts", default="3,4,6,9,12", help="formation sizes, comma-separated")
    p.add_argument("--duration", type=float, default=None, help="fly only the first S s of each mission")
    a = p.parse_args(argv)
    counts = [int(c) for c in a.counts.split(",")]
    with common.start(a) as run:
        table = common.Table("sizes", ["N", "mission", "ended", "sim s / wall s", "target", "layer µs/tick",
                                       "layer share", "vehicle steps/s", "peak error (mm, truth)"], live=True)
        with tempfile.TemporaryDirectory() as tmp:
            for c in counts:
                r = row(c, Path(tmp), a.duration)
                target = TARGETS.get(r["n"])
                table.add(r["n"], r["mission"], r["ended"], f"{r['speed']:.1f}×", f"≥ {target:g}×" if target else "",
                          f"{r['tick_us']:.0f}", f"{100 * r['layer_share']:.0f} %", f"{r['steps_per_s']:.0f}",
                          f"{r['peak_mm']:.1f}")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
