"""Speed and accuracy of the in-process simulator (`mlcs sim`).

    .venv/bin/python -m benchmarks sim_speed [--missions circle-yaw,line-pitch] [--conditions ...] [--csv PATH]

Prints two tables:
1. `tick`: the cost of one formation-layer tick (FormationLayer.step, and controller.control +
   measure for comparison) and of precomputing a mission's desired track;
2. `missions`: for each mission (full length, with take-off, assembly, return and landing
   phases as in `mlcs sim`): simulated seconds per wall second and the formation errors after
   T0 (true positions), with and without acceleration feed-forward, in each of CONDITIONS:
   ideal; drag, latency (predicted) and position noise; wind with gusts (with drag, since wind
   acts through drag).
"""

from __future__ import annotations

import time

import numpy as np

from benchmarks import common
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import simulate
from ground_station.formation.controller import control, measure
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.report import error_metrics
from ground_station.planner.mission import load_mission

CONDITIONS: tuple[tuple[str, dict[str, object]], ...] = (
    ("ideal", {}),
    ("drag+50ms+1mm", {"drag_kg_s": 0.17, "latency_s": 0.05, "noise_m": 0.001}),
    ("wind 1±0.75", {"drag_kg_s": 0.17, "wind_mean_m_s": 1.0, "wind_gust_m_s": 0.75}),
)


def tick_cost(mission_name: str = "circle-yaw", n: int = 2000) -> dict[str, float]:
    """µs per formation tick (layer and reference path) and ms to precompute the whole mission."""
    m = load_mission(mission_name)
    t0 = time.perf_counter()
    layer = FormationLayer(m)
    pre_ms = 1000.0 * (time.perf_counter() - t0)
    rng = np.random.default_rng(0)
    js = rng.integers(0, layer.n_ticks, n)
    xis = layer.xi_d[js] + rng.normal(0.0, 0.01, (n, 9))
    t0 = time.perf_counter()
    for j, xi in zip(js, xis):
        layer.step(int(j), xi)
    step_us = 1e6 * (time.perf_counter() - t0) / n
    qd, qd1, qd2 = layer.q_d[js], layer.qd_dot[js], layer.qd_ddot[js]
    t0 = time.perf_counter()
    for k in range(n):
        control(qd[k], qd1[k], qd2[k], measure(xis[k], qd[k]), m.gains)
    ref_us = 1e6 * (time.perf_counter() - t0) / n
    return {"layer_step_us": step_us, "control_measure_us": ref_us, "precompute_ms": pre_ms,
            "ticks": layer.n_ticks}


def run_mission(mission_name: str, cond: dict[str, object], feedforward: bool) -> dict[str, object]:
    m = load_mission(mission_name)
    r = simulate(m, SimConfig(feedforward=feedforward, **cond))
    e = error_metrics(r.series, m.transient_s)["errors"]
    shape = max(e["p_F"]["peak"], e["q_F"]["peak"])
    return {"ended": r.ended, "sim_s": r.sim_time_s, "wall_s": r.wall_time_s, "speed": r.speed,
            "formation_s": r.outcome.performance["formation_layer_wall_s"], "e": e, "shape_peak": shape}


MISSION_COLUMNS = ["mission", "conditions", "ff", "sim s", "wall s", "sim/wall", "form s", "x rms", "x peak",
                   "y rms", "y peak", "z peak", "pq peak", "rot pk", "ended"]


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--missions", default="circle-yaw,line-pitch")
    ap.add_argument("--conditions", default=",".join(c for c, _ in CONDITIONS),
                    help="subset of: " + ", ".join(c for c, _ in CONDITIONS))
    args = ap.parse_args(argv)
    with common.start(args) as run:
        c = tick_cost()
        tick = common.Table("tick", ["formation layer (circle-yaw)", "cost", "note"])
        tick.add("FormationLayer.step", f"{c['layer_step_us']:.1f} µs", "one 50 Hz tick")
        tick.add("measure + controller.control", f"{c['control_measure_us']:.1f} µs", "one tick, the reference path")
        tick.add(f"precompute {c['ticks']} ticks", f"{c['precompute_ms']:.1f} ms", "once per mission")
        run.show(tick)
        print()
        wanted = set(args.conditions.split(","))
        table = common.Table("missions", MISSION_COLUMNS, live=True,
                             title="errors after T0, true positions: mm (rot: deg); ff: acceleration feed-forward")
        for name in args.missions.split(","):
            for cname, cond in CONDITIONS:
                if cname not in wanted:
                    continue
                for ff in (True, False):
                    r = run_mission(name, cond, ff)
                    e = r["e"]
                    mm = lambda k, s: f"{1000.0 * e[k][s]:.2f}"  # noqa: E731
                    table.add(name, cname, "on" if ff else "off", f"{r['sim_s']:.1f}", f"{r['wall_s']:.2f}",
                              f"{r['speed']:.1f}", f"{r['formation_s']:.2f}", mm("x_F", "rms"), mm("x_F", "peak"),
                              mm("y_F", "rms"), mm("y_F", "peak"), mm("z_F", "peak"), f"{1000 * r['shape_peak']:.2f}",
                              f"{np.degrees(e['rot']['peak']):.3f}", r["ended"])
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
