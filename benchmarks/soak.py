"""Soak: one long `mlcs fly figure-eight` over lossy links, watching memory and open files.

    .venv/bin/python -m benchmarks soak [--minutes 30] [--speed-factor 5] [--loss 0.1]
        [--every 5] [--seed 1] [--keep DIR] [--csv PATH]

Three `mlcs sitl` vehicles with `--link-loss` on every link (both ways) flown by `mlcs fly` for
`--minutes` of vehicle time of the figure-eight (its 60 s lap repeated: the shipped mission with
a longer duration_s). Every `--every` wall seconds it reads each process's resident memory and
open file descriptors from /proc: the ground station (`mlcs fly` and its children) and every
vehicle process, with the flight's phase (the run folder's `phase` file). The table gives them
after the first minute of the mission and at its last sample (writing the run folder at the
end, plots included, is not the flight); issue 9's target is < TARGET_GROWTH_PERCENT growth,
and the flight must complete. The flight is benchmarks.sitl_flight's, watched while it flies.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from benchmarks import common
from benchmarks.common import ROOT, peak_mm
from benchmarks.sitl_flight import fly

MISSION = ROOT / "ground_station" / "missions" / "figure-eight.toml"
FIRST_MINUTE_S = 60.0
TARGET_GROWTH_PERCENT = 10.0


def _long_mission(minutes: float, folder: Path) -> Path:
    text = re.sub(r"(?m)^duration_s = .*$", f"duration_s = {60.0 * minutes:g}", MISSION.read_text())
    path = folder / "figure-eight-soak.toml"
    path.write_text(text.replace('name = "figure-eight"', 'name = "figure-eight-soak"'))
    return path


def _group(pgid: int) -> list[int]:
    """The live processes of a process group (a session leader started with start_new_session)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if os.getpgid(int(d.name)) == pgid:
                    out.append(int(d.name))
            except ProcessLookupError:
                continue
    return sorted(out)


def _usage(pid: int) -> tuple[float, int] | None:
    """(resident MB, open file descriptors) of one process, None once it is gone."""
    try:
        rss_kb = next(int(ln.split()[1]) for ln in Path(f"/proc/{pid}/status").read_text().splitlines()
                      if ln.startswith("VmRSS:"))
        return rss_kb / 1024.0, len(os.listdir(f"/proc/{pid}/fd"))
    except (FileNotFoundError, ProcessLookupError, StopIteration):
        return None


class _Sampler(threading.Thread):
    """Samples every process of the given groups every `every` s until stopped."""

    def __init__(self, groups: dict[str, int], every: float, phase_file: Path) -> None:
        super().__init__(daemon=True)
        self.groups, self.every, self.phase_file = groups, every, phase_file
        self.samples: list[tuple[float, str, int, float, int]] = []   # (wall since mission, group, pid, MB, fds)
        self.stop = threading.Event()

    def run(self) -> None:
        mission_at = None
        while not self.stop.wait(self.every):
            try:
                phase = self.phase_file.read_text().strip()
            except OSError:
                phase = ""
            if phase == "mission" and mission_at is None:
                mission_at = time.monotonic()
            if phase != "mission" or mission_at is None:
                continue
            t = time.monotonic() - mission_at
            for name, pgid in self.groups.items():
                for pid in _group(pgid):
                    u = _usage(pid)
                    if u is not None:
                        self.samples.append((t, name, pid, *u))


def _p99_mm(run_dir: Path, rep: dict) -> list[float]:
    """The 99th percentile of |x_F|, |y_F|, |z_F| errors after T0 (mm): a long flight's peak is one
    moment, this says how it flew the rest of the time."""
    z = np.load(run_dir / "timeseries.npz")
    after = z["t"] >= rep["transient_s"]
    return [1000.0 * float(np.nanpercentile(np.abs(z[f"err_{ax}"][after]), 99)) for ax in ("x_F", "y_F", "z_F")]


def _growth_rows(samples: list, first_wall_s: float) -> list[tuple[str, int, float, float, int, int]]:
    """Per process: (group, pid, MB after the first minute, MB at the end, fds then, fds at the end)."""
    rows = []
    for name, pid in sorted({(s[1], s[2]) for s in samples}):
        mine = [s for s in samples if s[2] == pid]
        base = next((s for s in mine if s[0] >= first_wall_s), mine[0])
        rows.append((name, pid, base[3], mine[-1][3], base[4], mine[-1][4]))
    return rows


def _watching(samplers: list, every: float, runs: Path):
    """sitl_flight.fly's watch: a _Sampler of mlcs fly's and the vehicles' processes while they fly."""
    @contextmanager
    def watch(proc, fleet):
        sampler = _Sampler({"ground station": proc.pid, "vehicles": fleet.proc.pid}, every,
                           runs / "latest" / "phase")
        samplers.append(sampler)
        sampler.start()
        try:
            yield sampler
        finally:
            sampler.stop.set()
            sampler.join()
    return watch


def _summary(a, rep: dict, run_dir: Path) -> str:
    return (f"Soak: {a.minutes:g} min of figure-eight (vehicle time) at x{a.speed_factor:g}, {100 * a.loss:g} % "
            f"loss on every link both ways; ended: {rep['ended']} (exit {rep['_exit']}); x/y/z_F peaks on "
            f"{rep.get('errors_source')}: " + " / ".join(f"{peak_mm(rep, ax):.1f}" for ax in ("x_F", "y_F", "z_F"))
            + " mm (99th percentile " + " / ".join(f"{v:.1f}" for v in _p99_mm(run_dir, rep)) + " mm); link loss "
            "measured " + json.dumps(rep.get("performance", {}).get("link_loss")))


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--minutes", type=float, default=30.0, help="vehicle minutes of mission (default 30)")
    ap.add_argument("--speed-factor", type=float, default=5.0)
    ap.add_argument("--loss", type=float, default=0.1)
    ap.add_argument("--every", type=float, default=5.0, help="wall seconds between samples")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None)
    a = ap.parse_args(argv)
    k = a.speed_factor
    with common.start(a) as run:
        work = a.keep or Path(tempfile.mkdtemp(prefix="soak-"))
        work.mkdir(parents=True, exist_ok=True)
        mission = _long_mission(a.minutes, work)
        print(f"soak: {a.minutes:g} min of figure-eight at x{k:g}, --link-loss {a.loss:g} on every link ...",
              file=sys.stderr, flush=True)
        samplers: list[_Sampler] = []
        rep = fly(mission, k, None, work / "runs", sitl_flags=("--link-loss", f"{a.loss:g}", "--seed", str(a.seed)),
                  budget_s=(60.0 * a.minutes + 120.0) / k + 120.0, grace_s=60.0,
                  watch=_watching(samplers, a.every, work / "runs"))
        samples = samplers[0].samples
        run_dir = Path(rep["_run_dir"])
        print(f"\n{_summary(a, rep, run_dir)}\n")
        table = common.Table("processes", ["process", "pid", "RSS after 1 min of mission (MB)", "at its end (MB)",
                                           "growth", "open files after 1 min", "at the end"])
        worst = 0.0
        for name, pid, mb0, mb1, fd0, fd1 in _growth_rows(samples, FIRST_MINUTE_S / k):
            growth = 100.0 * (mb1 - mb0) / mb0 if mb0 else 0.0
            worst = max(worst, growth, 100.0 * (fd1 - fd0) / fd0 if fd0 else 0.0)
            table.add(name, pid, f"{mb0:.1f}", f"{mb1:.1f}", f"{growth:+.1f} %", fd0, fd1)
        run.show(table)
        print(f"\nworst growth {worst:+.1f} % (target < {TARGET_GROWTH_PERCENT:g} %); samples: {len(samples)}, "
              f"every {a.every:g} s; folder {work}")
    if a.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if rep["ended"] == "completed" and worst < TARGET_GROWTH_PERCENT else 1


if __name__ == "__main__":
    sys.exit(main())
