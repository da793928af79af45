"""Formation errors before and after a vehicle is lost (on_loss), in-process (`mlcs sim`'s fleet).

    .venv/bin/python -m benchmarks loss_errors [--conditions ideal,lab] [--duration 55] [--csv PATH]

Flies each of CASES: hexagon with on_loss = "reshape" losing robot 2 (a corner of the triangle)
or robot 5, and hexagon-spare losing robot 2 (the spare takes it), each link lost at flight
time LOSS_AT_S. Prints report.json's figures on the true positions: the peak errors before and
after the first loss (position x/y/z_F, shape p/q_F, the further robots' max |s̃_k|, rot) and the
lowest coverage after it, judged on the robots that fly (formation.flown); and, for contrast,
the peak x/y_F error after the loss as the formation layer measures it (a virtual slot on its
desired position), which a report used to give. The conditions are CONDITIONS ("lab": drag,
latency and mocap sensors).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from benchmarks import common
from ground_station.fleets.sim.config import SimConfig
from ground_station.fleets.sim.fleet import simulate
from ground_station.formation.controller import measure
from ground_station.formation.layer import FormationLayer
from ground_station.outputs.report import build_report
from ground_station.planner.mission import load_mission

LOSS_AT_S = 45.0
CASES = (("hexagon", "reshape", 2), ("hexagon", "reshape", 5), ("hexagon-spare", "spare", 2))
CONDITIONS = {"ideal": {}, "lab": {"drag_kg_s": 0.17, "latency_s": 0.05, "sensors": "mocap"}}


def _peak_mm(errors: dict, keys: tuple[str, ...]) -> float:
    peaks = [errors[k]["peak"] for k in keys if k in errors and math.isfinite(errors[k]["peak"])]
    return 1000.0 * max(peaks) if peaks else math.nan


def _as_the_layer_measured(series, layer: FormationLayer, after: np.ndarray) -> float:
    """Peak |x̃_F|, |ỹ_F| (mm) after the loss with every slot not flown put on its ξ_d."""
    worst = 0.0
    for k in np.flatnonzero(after):
        j = int(round(series.t[k] / layer.dt))
        q = measure(np.where(np.isfinite(series.xi[k]), series.xi[k], layer.xi_d[j]), layer.q_d[j])
        worst = max(worst, float(np.abs(layer.q_d[j][:2] - q[:2]).max()))
    return 1000.0 * worst


def run_case(name: str, policy: str, lost: int, cond: dict, duration_s: float) -> dict[str, object]:
    m = dataclasses.replace(load_mission(name), on_loss=policy)
    r = simulate(m, SimConfig(duration_s=duration_s, link_losses=((lost, LOSS_AT_S),), **cond))
    rep = build_report(m.name, r.series, m.transient_s)
    further = tuple(k for k in rep["errors"] if k[1:2].isdigit())
    after = r.series.t >= rep["loss_mission_time_s"] - 1e-9
    cov = rep["coverage_after_loss"]
    lowest = min(f for g in ("errors", "vehicles") for f in cov[g].values() if f is not None)
    return {"ended": r.ended, "ok": rep["ok"], "t_loss": rep["loss_mission_time_s"], "lowest": lowest,
            "layer": _as_the_layer_measured(r.series, FormationLayer(m, duration_s=duration_s), after),
            **{part: {"pos": _peak_mm(rep[f"errors_{part}"], ("x_F", "y_F", "z_F")),
                      "shape": _peak_mm(rep[f"errors_{part}"], ("p_F", "q_F")),
                      "further": _peak_mm(rep[f"errors_{part}"], further),
                      "rot": math.degrees(rep[f"errors_{part}"]["rot"]["peak"])}
               for part in ("before_loss", "after_loss")}}


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--conditions", default="ideal,lab", help="subset of: " + ", ".join(CONDITIONS))
    ap.add_argument("--duration", type=float, default=55.0, help="mission seconds flown (default 55)")
    args = ap.parse_args(argv)
    unknown = set(args.conditions.split(",")) - set(CONDITIONS)
    if unknown:
        ap.error(f"unknown conditions {', '.join(sorted(unknown))}; choose from {', '.join(CONDITIONS)}")
    with common.start(args) as run:
        table = common.Table("losses", ["mission", "lost", "cond", "pos before", "pos after", "as the layer",
                                        "shape b/a", "s_k b/a", "rot b/a", "cover after", "ok"], live=True,
                             title="peak errors on the true positions, mm (rot in degrees); 'as the layer' = "
                                   "x/y_F after the loss with a virtual slot on its ξ_d")
        for name, policy, lost in CASES:
            for cname in args.conditions.split(","):
                r = run_case(name, policy, lost, CONDITIONS[cname], args.duration)
                b, a = r["before_loss"], r["after_loss"]
                table.add(name, lost, cname, f"{b['pos']:.2f}", f"{a['pos']:.2f}", f"{r['layer']:.2f}",
                          f"{b['shape']:.2f}/{a['shape']:.2f}", f"{b['further']:.2f}/{a['further']:.2f}",
                          f"{b['rot']:.3f}/{a['rot']:.3f}", f"{100 * r['lowest']:.1f}%", "y" if r["ok"] else "n")
        run.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
