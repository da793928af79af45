"""MAVLink + zenoh path of `mlcs fly` against the in-process ideal (issue 4, "Benchmark").

For each speed factor K it flies `circle-yaw` with `mlcs fly` against three `mlcs sitl` vehicles
(benchmarks.sitl_flight), reads the run folder's report.json and then flies the same
(shortened) mission in `mlcs sim` with the SITL's default drag (SITL_DRAG) and `--latency` =
the measured median (converted to vehicle time: K x the wall median, since the simulator's clock
is vehicle time), so the two rows differ only by what the real link adds (jitter, stalls, clock
estimation, SITL pacing).

    .venv/bin/python -m benchmarks fly_latency [--quick] [--speeds 1,2,5] [--duration S] [--keep DIR]
        [--no-truth] [--csv PATH]

Targets (issue 4, TARGETS): latency median <= 5 ms on loopback, 50 Hz setpoints held per
vehicle, ground station < 25 % of one core. Errors are after the mission's transient T0
(report.json "errors"), measured on the true positions in both rows: the SITL vehicles publish
their ground truth to the flight's router (`--no-truth`: they do not, and the flight's errors
are what the formation layer saw, its predicted telemetry).
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

from benchmarks import common
from benchmarks.sitl_flight import fly as fly_sitl

MISSION = "circle-yaw"
SITL_DRAG = 0.17            # vehicle_sitl's default --drag
K1_DURATION_S = 40.0        # K = 1 flies only the first K1_DURATION_S of the mission
TARGETS = {"latency_ms_median": 5.0, "setpoint_rate_hz": 50.0, "cpu_percent_of_one_core": 25.0}


def fly(k: float, duration: float | None, work: Path, truth: bool = True) -> dict:
    """One SITL fleet + fly_cli run; the report.json dict plus SITL real-time factors."""
    return fly_sitl(MISSION, k, duration, work / f"fly-x{k:g}", truth=truth)


def sim(duration: float | None, latency_ms: float, work: Path, k: float) -> dict:
    return common.sim_report(MISSION, ("--drag", f"{SITL_DRAG:g}", "--latency", f"{latency_ms:.3f}"),
                             work / f"sim-x{k:g}", duration, timeout=600)


def _mm(e: dict, key: str, kind: str) -> str:
    v = e.get(key, {}).get(kind)
    return "—" if v is None else f"{1000 * v:.1f}"


def row(label: str, k: float, duration: float | None, rep: dict, flown: bool) -> list[str]:
    e = rep.get("errors") or {}
    p = rep.get("performance", {}) if flown else {}
    if flown:
        rates = list(p.get("setpoint_rate_hz", {}).values())
        rate = f"{min(rates):.1f}–{max(rates):.1f}" if rates else "—"
        rtf = rep.get("_sitl_rtf", {})
        sitl = f"{min(rtf.values()):.2f}" if rtf else "—"
        lat = f"{p.get('latency_ms_median', float('nan')):.2f} / {p.get('latency_ms_p99', float('nan')):.2f}"
        cpu = f"{p.get('cpu_percent_of_one_core', float('nan')):.1f}"
        vt = f"{p.get('vehicle_time_per_wall_s', float('nan')):.2f}"
        wall = f"{rep['_wall_s']:.0f}"
        ok = "ok" if rep.get("_exit") == 0 else f"exit {rep.get('_exit')}"
    else:
        lat = f"{rep.get('conditions', {}).get('latency_ms', 0.0):.2f} (set, vehicle ms)"
        rate = cpu = sitl = "—"
        vt = f"{rep.get('performance', {}).get('sim_s_per_wall_s', float('nan')):.0f}"
        wall = f"{rep.get('performance', {}).get('wall_time_s', float('nan')):.0f}"
        ok = "ok" if rep.get("ended") == "completed" else rep.get("ended", "?")
    ok += f", errors from {rep.get('errors_source', 'telemetry')}"
    dur = f"{duration:g}" if duration is not None else f"{rep.get('duration_s', 200):g}"
    pair = lambda key: f"{_mm(e, key, 'peak')} / {_mm(e, key, 'rms')}"  # noqa: E731
    return [label, f"{k:g}", dur, wall, lat, rate, cpu, vt, sitl, pair("x_F"), pair("y_F"), pair("p_F"),
            pair("q_F"), ok]


COLUMNS = ["run", "K", "mission s", "wall s", "latency ms med / p99", "setpoint Hz (min–max of 3)",
           "GS CPU % of a core", "vehicle s / wall s", "SITL RTF (min)", "x_F peak / rms mm", "y_F peak / rms mm",
           "p_F peak / rms mm", "q_F peak / rms mm", "ended"]


def _verdict(k: float, p: dict) -> str:
    med, cpu = p.get("latency_ms_median", 0.0), p["cpu_percent_of_one_core"]
    rates = list(p["setpoint_rate_hz"].values())
    return (f"x{k:g}: median {med:.2f} ms {'≤' if med <= TARGETS['latency_ms_median'] else '>'} "
            f"{TARGETS['latency_ms_median']:g} ms, setpoints {min(rates):.1f} Hz "
            f"{'≥' if min(rates) >= TARGETS['setpoint_rate_hz'] - 0.5 else '<'} {TARGETS['setpoint_rate_hz']:g} Hz, "
            f"CPU {cpu:.1f} % {'<' if cpu < TARGETS['cpu_percent_of_one_core'] else '≥'} "
            f"{TARGETS['cpu_percent_of_one_core']:g} %")


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--quick", action="store_true", help="K = 1 and 5 only")
    ap.add_argument("--speeds", default=None, help="comma-separated speed factors (default 1,2,5)")
    ap.add_argument("--duration", type=float, default=None,
                    help=f"mission seconds for every K (default: {K1_DURATION_S:g} at K = 1, full 200 s otherwise)")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run folders here (default: a temp dir, deleted)")
    ap.add_argument("--no-truth", action="store_true", help="the SITL vehicles publish no ground truth")
    a = ap.parse_args(argv)
    speeds = [float(s) for s in a.speeds.split(",")] if a.speeds else ([1.0, 5.0] if a.quick else [1.0, 2.0, 5.0])
    table = common.Table("flights", COLUMNS, live=True)
    passes = []
    with common.start(a) as run:
        work = a.keep or Path(tempfile.mkdtemp(prefix="fly-latency-"))
        work.mkdir(parents=True, exist_ok=True)
        try:
            for k in speeds:
                duration = a.duration if a.duration is not None else (K1_DURATION_S if k == 1 else None)
                print(f"flying {MISSION} at x{k:g} ({duration or 200:g} s mission) ...", file=sys.stderr, flush=True)
                rep = fly(k, duration, work, truth=not a.no_truth)
                p = rep.get("performance", {})
                srep = sim(duration, p.get("latency_ms_median", 0.0) * k, work, k)     # wall ms -> vehicle-time ms
                table.add(*row(f"fly x{k:g}", k, duration, rep, True))
                table.add(*row(f"sim (drag {SITL_DRAG:g}, latency = K·median)", k, duration, srep, False))
                if p:
                    passes.append(_verdict(k, p))
        finally:
            if a.keep is None:
                shutil.rmtree(work, ignore_errors=True)
        run.show(table)
        print()
        print("Targets (issue 4): " + "; ".join(passes))
        if a.keep is not None:
            print(f"\nrun folders in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
