"""Speed and accuracy of the in-process simulator (`mlcs sim`).

    .venv/bin/python -m benchmarks.sim_speed [--missions circle-yaw,line-pitch] [--repeat N]

Prints two tables:
1. the cost of one formation-layer tick (FormationLayer.step, and controller.control + measure
   for comparison) and of precomputing a mission's desired track;
2. for each mission (full length, with take-off, assembly, return and landing phases as in
   `mlcs sim`): simulated seconds per wall second and the formation errors after T0 (true
   positions) — with and without acceleration feed-forward, in the ideal case, with
   drag 0.17 kg/s + 50 ms latency (predicted) + 1 mm noise, and in 1 m/s wind with 0.75 m/s gusts
   (drag 0.17, since wind acts through drag).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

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


def run(mission_name: str, cond: dict[str, object], feedforward: bool) -> dict[str, object]:
    m = load_mission(mission_name)
    r = simulate(m, SimConfig(feedforward=feedforward, **cond))
    e = error_metrics(r.series, m.transient_s)["errors"]
    shape = max(e["p_F"]["peak"], e["q_F"]["peak"])
    return {"ended": r.ended, "sim_s": r.sim_time_s, "wall_s": r.wall_time_s, "speed": r.speed,
            "formation_s": r.outcome.performance["formation_layer_wall_s"], "e": e, "shape_peak": shape}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.sim_speed", description=__doc__.split("\n")[0])
    ap.add_argument("--missions", default="circle-yaw,line-pitch")
    ap.add_argument("--conditions", default=",".join(c for c, _ in CONDITIONS),
                    help="subset of: " + ", ".join(c for c, _ in CONDITIONS))
    args = ap.parse_args(argv)

    c = tick_cost()
    print("Formation layer, one 50 Hz tick (circle-yaw):")
    print(f"  FormationLayer.step          {c['layer_step_us']:8.1f} µs")
    print(f"  measure + controller.control {c['control_measure_us']:8.1f} µs   (reference path)")
    print(f"  precompute {c['ticks']} ticks          {c['precompute_ms']:8.1f} ms   (once per mission)")
    print()
    wanted = set(args.conditions.split(","))
    hdr = (f"{'mission':<11} {'conditions':<14} {'ff':<3} {'sim s':>6} {'wall s':>6} {'sim/wall':>8} "
           f"{'form s':>6} | {'x rms':>7} {'x peak':>7} {'y rms':>7} {'y peak':>7} {'z peak':>7} "
           f"{'pq peak':>7} {'rot pk':>7}  ended")
    print("errors after T0, true positions: mm (rot: deg)")
    print(hdr)
    print("-" * len(hdr))
    for name in args.missions.split(","):
        for cname, cond in CONDITIONS:
            if cname not in wanted:
                continue
            for ff in (True, False):
                r = run(name, cond, ff)
                e = r["e"]
                mm = lambda k, s: 1000.0 * e[k][s]  # noqa: E731
                print(f"{name:<11} {cname:<14} {'on' if ff else 'off':<3} {r['sim_s']:6.1f} {r['wall_s']:6.2f} "
                      f"{r['speed']:8.1f} {r['formation_s']:6.2f} | {mm('x_F', 'rms'):7.2f} {mm('x_F', 'peak'):7.2f} "
                      f"{mm('y_F', 'rms'):7.2f} {mm('y_F', 'peak'):7.2f} {mm('z_F', 'peak'):7.2f} "
                      f"{1000 * r['shape_peak']:7.2f} {np.degrees(e['rot']['peak']):7.3f}  {r['ended']}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
