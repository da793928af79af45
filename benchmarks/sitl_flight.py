"""One real flight for the benchmarks: three `mlcs sitl` vehicles on a free loopback port block
and `mlcs fly` with its own zenoh router on a free TCP port (a flight on the default ports is
not disturbed), ended within a time budget; returns the run folder's report.json."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
from vehicle_sitl.testing.sitl_fleet import Fleet, free_tcp_port, offboard_received  # noqa: E402

RTF_RE = re.compile(r"vehicle (\d+): sim ([\d.]+) s at x([\d.]+) real time")


def fly_args(mission: str, fleet: Fleet, endpoint: str, runs: Path | str, k: float = 1.0,
             duration: float | None = None) -> list[str]:
    """mlcs fly's arguments for `mission` against every vehicle of `fleet` (their API links),
    with its router listening on `endpoint` and its run folder under `runs`."""
    vehicles = [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(fleet.count)]
    args = [mission, *sum((["--vehicle", url] for url in vehicles), []),
            "--speed-factor", f"{k:g}", "--listen", endpoint, "--runs", str(runs)]
    return args if duration is None else [*args, "--duration", f"{duration:g}"]


def fly(mission: str, k: float, duration: float | None, runs: Path, sitl_flags: tuple[str, ...] = (),
        fly_flags: tuple[str, ...] = (), truth: bool = True, mission_s: float = 200.0, count: int = 3) -> dict:
    """Fly `mission` (of `count` vehicles) at speed factor k; the report.json dict plus `_wall_s`,
    `_exit`, `_run_dir`, `_sitl_rtf` (each vehicle's real-time factor), `_offboard_hz` (setpoints
    each vehicle received a second of vehicle time in OFFBOARD) and `_last_line` (fly_cli's last
    output line)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    extra = [*sitl_flags, *(["--zenoh", endpoint] if truth else ["--no-truth"])]
    fleet = Fleet(count=count, speed_factor=k, extra=extra).start()
    runs.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "ground_station.cli.fly",
           *fly_args(mission, fleet, endpoint, runs, k, duration), *fly_flags]
    budget = ((duration if duration is not None else mission_s) + 120.0) / k + 60.0  # + take-off ... landing
    t0 = time.monotonic()
    with open(runs / "fly_cli.stderr", "w") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True,
                                start_new_session=True)
        try:
            out, _ = proc.communicate(timeout=budget)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)               # fly_cli lands the fleet on SIGINT
            try:
                out, _ = proc.communicate(timeout=30.0)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                out, _ = proc.communicate()
    wall = time.monotonic() - t0
    lines = fleet.stopped_lines()                        # their stop reports included
    (runs / "sitl.stderr").write_text("".join(lines))
    run_dir = (runs / "latest").resolve()
    report = json.loads((run_dir / "report.json").read_text())
    report["_wall_s"] = wall
    report["_exit"] = proc.returncode
    report["_run_dir"] = str(run_dir)
    report["_sitl_rtf"] = {m[1]: float(m[3]) for m in map(RTF_RE.search, lines) if m}
    report["_offboard_hz"] = {str(sysid): hz for sysid, hz in offboard_received(lines).items()}
    report["_last_line"] = (out or "").strip().splitlines()[-1:] or [""]
    return report
