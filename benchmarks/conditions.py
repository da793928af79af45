"""Accuracy in the real world's conditions (issue 8's table), measured on truth, in `mlcs sim`.

    .venv/bin/python -m benchmarks conditions [--missions circle-yaw,line-pitch]
        [--conditions ideal,lab,harsh,field,gps] [--compensation none,adaptive] [--jobs 2] [--csv PATH]

Each row flies the full mission with take-off, assembly and the paper's T0, and prints the
peak |x̃_F|, |ỹ_F|, |z̃_F| after T0 against the target, plus the shape errors, for each
ground-station compensation. The flags are `mlcs sim`'s, so any row can be rerun by hand (the
command is printed with it).
"""

from __future__ import annotations

import math
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from benchmarks import common
from benchmarks.common import peak_mm

CONDITIONS: dict[str, tuple[str, ...]] = {
    "ideal": (),
    "lab": ("--sensors", "mocap", "--drag", "0.17", "--latency", "50", "--jitter", "10"),
    "harsh": ("--drag", "0.17", "--wind", "1,0.75", "--seed", "3"),
    "field": ("--sensors", "rtk", "--drag", "0.17", "--wind", "3", "--turbulence", "light", "--latency", "50"),
    "gps": ("--sensors", "gps", "--drag", "0.17", "--wind", "3", "--turbulence", "light"),
}
TARGET_MM = {("ideal", None): 2.0, ("lab", None): 10.0, ("harsh", "circle-yaw"): 150.0,
             ("harsh", "line-pitch"): 100.0, ("field", None): 100.0}


def _target(cond: str, mission: str) -> float | None:
    return TARGET_MM.get((cond, mission), TARGET_MM.get((cond, None)))


def run(mission: str, cond: str, compensation: str, work: Path, extra: tuple[str, ...] = ()) -> dict:
    flags = (*CONDITIONS[cond], "--compensation", compensation, *extra)
    rep = common.sim_report(mission, flags, work / f"{mission}-{cond}-{compensation}")
    return {"mission": mission, "cond": cond, "compensation": compensation,
            "cmd": " ".join(["mlcs", "sim", mission, *flags]), "report": rep}


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--missions", default="circle-yaw,line-pitch")
    ap.add_argument("--conditions", default=",".join(CONDITIONS))
    ap.add_argument("--compensation", default="none,adaptive")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-observer", action="store_true", help="vehicles without their disturbance observer")
    a = ap.parse_args(argv)
    jobs = [(m, c, k) for c in a.conditions.split(",") for m in a.missions.split(",")
            for k in a.compensation.split(",")]
    with common.start(a) as out:
        print(f"running {len(jobs)} simulations ({a.jobs} at a time): peaks after T0 on truth, mm", flush=True)
        with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(a.jobs) as pool:
            extra = ("--no-observer",) if a.no_observer else ()
            rows = list(pool.map(lambda j: run(*j, Path(tmp), extra), jobs))
        table = common.Table("conditions", ["condition", "mission", "compensation", "x_F", "y_F", "z_F", "target",
                                            "p_F", "q_F", "rot °", "ended / command"])
        for r in rows:
            rep = r["report"]
            peaks = [peak_mm(rep, k) for k in ("x_F", "y_F", "z_F")]
            target = _target(r["cond"], r["mission"])
            verdict = "—" if target is None else ("ok" if max(peaks) < target else "MISSED")
            rot = rep["errors"]["rot"]["peak"]
            table.add(r["cond"], r["mission"], r["compensation"], *(f"{p:.1f}" for p in peaks),
                      f"< {target:g}" if target else "", f"{peak_mm(rep, 'p_F'):.1f}", f"{peak_mm(rep, 'q_F'):.1f}",
                      f"{math.degrees(rot) if rot is not None else float('nan'):.2f}",
                      f"{verdict} {rep['ended'][:40]} / `{r['cmd']}`")
        out.show(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
