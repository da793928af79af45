"""One real flight for the benchmarks: `mlcs fly` against `mlcs sitl` vehicles, ended within a
time budget; returns the run folder's report.json with what the flight's processes said.

`fly()` starts the vehicles (benchmarks.common.sitl_fleet: a free loopback port block, truth to
mlcs fly's own zenoh router on a free TCP port, so a flight on the default ports is not
disturbed) and runs `mlcs fly` as a child process (`run_fly`, which px4_vs_sitl also uses for
its PX4 SIH fleets). Every benchmark that flies `mlcs fly` as a process flies through it:
fly_latency, fly_scaling, fly_vs_sim, lossy_links, recording_cost, soak (which watches the
processes while they fly) and px4_vs_sitl; fly_tick runs mlcs fly in its own process, against
the same fleet with the same `fly_args`.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Callable, ContextManager

from benchmarks.common import ROOT, sitl_fleet

RTF_RE = re.compile(r"vehicle (\d+): sim ([\d.]+) s at x([\d.]+) real time")
TAKE_OFF_TO_LANDED_S = 120.0     # vehicle seconds a flight adds to its mission, at most (the budget)


def fly_args(mission: str | Path, fleet, endpoint: str, runs: Path | str, k: float = 1.0,
             duration: float | None = None) -> list[str]:
    """mlcs fly's arguments for `mission` against every vehicle of `fleet` (their API links),
    with its router listening on `endpoint` and its run folder under `runs`."""
    vehicles = [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(fleet.count)]
    args = [str(mission), *sum((["--vehicle", url] for url in vehicles), []),
            "--speed-factor", f"{k:g}", "--listen", endpoint, "--runs", str(runs)]
    return args if duration is None else [*args, "--duration", f"{duration:g}"]


def run_fly(args: list[str], runs: Path, budget_s: float, grace_s: float = 30.0,
            watch: Callable[[subprocess.Popen], ContextManager] | None = None) -> dict:
    """`mlcs fly ARGS` as a child process (its stderr in runs/fly_cli.stderr), sent SIGINT after
    budget_s (it lands the fleet) and killed grace_s later; `watch(proc)` is entered while it
    runs. The report.json of runs/latest (or, when mlcs fly wrote none, its last stderr line as
    `ended`) with `_wall_s`, `_exit`, `_run_dir` and `_last_line` (its last output line)."""
    runs.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "ground_station.cli.fly", *args]
    t0 = time.monotonic()
    with open(runs / "fly_cli.stderr", "w") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True,
                                start_new_session=True)
        with watch(proc) if watch is not None else nullcontext():
            try:
                out, _ = proc.communicate(timeout=budget_s)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGINT)               # fly_cli lands the fleet on SIGINT
                try:
                    out, _ = proc.communicate(timeout=grace_s)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    out, _ = proc.communicate()
    run_dir = (runs / "latest").resolve()
    if (run_dir / "report.json").exists():
        report = json.loads((run_dir / "report.json").read_text())
    else:                                                 # refused before anything armed
        last = (runs / "fly_cli.stderr").read_text().strip().splitlines()[-1:] or ["no report"]
        report = {"ended": last[0], "errors": None, "errors_estimated": None}
    report.update(_wall_s=time.monotonic() - t0, _exit=proc.returncode, _run_dir=str(run_dir),
                  _last_line=(out or "").strip().splitlines()[-1:] or [""])
    return report


def fly(mission: str | Path, k: float, duration: float | None, runs: Path, sitl_flags: tuple[str, ...] = (),
        fly_flags: tuple[str, ...] = (), truth: bool = True, mission_s: float = 200.0, count: int = 3,
        budget_s: float | None = None, grace_s: float = 30.0,
        watch: Callable[[subprocess.Popen, object], ContextManager] | None = None) -> dict:
    """Fly `mission` (of `count` vehicles) at speed factor k against `mlcs sitl` with sitl_flags,
    for `duration` mission seconds (None: all of it, mission_s); `watch(proc, fleet)` is entered
    while mlcs fly runs. run_fly's report plus `_sitl_rtf` (each vehicle's real-time factor) and
    `_offboard_hz` (setpoints each vehicle received a second of vehicle time in OFFBOARD)."""
    from vehicle_sitl.testing.sitl_fleet import offboard_received
    if budget_s is None:
        budget_s = ((duration if duration is not None else mission_s) + TAKE_OFF_TO_LANDED_S) / k + 60.0
    with sitl_fleet(count, k, sitl_flags, truth=truth) as (fleet, endpoint):
        args = fly_args(mission, fleet, endpoint or f"tcp/127.0.0.1:{_free_port()}", runs, k, duration)
        report = run_fly([*args, *fly_flags], runs, budget_s, grace_s,
                         None if watch is None else (lambda proc: watch(proc, fleet)))
        lines = fleet.stopped_lines()                     # their stop reports included
    (runs / "sitl.stderr").write_text("".join(lines))
    report["_sitl_rtf"] = {m[1]: float(m[3]) for m in map(RTF_RE.search, lines) if m}
    report["_offboard_hz"] = {str(sysid): hz for sysid, hz in offboard_received(lines).items()}
    return report


def _free_port() -> int:
    from vehicle_sitl.testing.sitl_fleet import free_tcp_port
    return free_tcp_port()
