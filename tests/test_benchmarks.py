"""The benchmarks' runner and what they share (benchmarks/__main__.py, benchmarks/common.py), without
SITL processes: every benchmark is listed, an unknown one is refused, the documented command lines
still parse, a table's CSV reads back, and a cheap benchmark runs through the runner."""

from __future__ import annotations

import ast
import importlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks import __main__ as runner
from benchmarks import common

ROOT = Path(__file__).resolve().parents[1]
FOLDER = ROOT / "benchmarks"


def _bench(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "benchmarks", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


def _defines_main(path: Path) -> bool:
    return any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in ast.parse(path.read_text()).body)


def test_the_list_names_every_benchmark_module_with_what_it_measures():
    out = _bench("--list")
    assert out.returncode == 0, out.stderr
    listed = dict(line.split(None, 1) for line in out.stdout.splitlines())
    modules = {p.stem for p in FOLDER.glob("*.py")} - {"__init__", "__main__"}
    assert set(listed) == modules - set(runner.HELPERS)       # a new script is listed, or named a helper
    assert len(listed) == len(runner.BENCHMARKS) >= 20
    assert all(len(what) > 20 for what in listed.values())
    assert all(_defines_main(FOLDER / f"{name}.py") for name in listed)
    assert not any(_defines_main(FOLDER / f"{name}.py") for name in runner.HELPERS)


def test_an_unknown_benchmark_exits_2_saying_so():
    out = _bench("no_such_benchmark", "--flag")
    assert out.returncode == 2
    assert "unknown benchmark 'no_such_benchmark'" in out.stderr and "--list" in out.stderr
    assert out.stdout == ""


class _Parsed(Exception):
    """Raised where a benchmark would start measuring: its flags were accepted."""


# The command lines the README, docs/design.md and the benchmarks' docstrings give, as NAME + flags.
DOCUMENTED = [
    "lossy_links --speed-factor 1 --rows loss20 --seeds 1-3",
    "lossy_links --speed-factor 1 --seeds 1-5 --rows loss20,loss30",
    "lossy_links --rows loss30,clean --seeds 1 --speed-factor 1,2 --duration 20 --keep /tmp/x",
    "conditions --compensation none",
    "conditions --missions circle-yaw,line-pitch --conditions ideal,lab,harsh,field,gps --jobs 2 --no-observer",
    "loss_errors", "loss_errors --conditions ideal,lab --duration 55",
    "compare_runs A B", "compare_runs A B --tol 1e-9",
    "fly_receive --counts 9", "fly_receive --counts 3,9 --seconds 20 --repeats 1 --against /tmp/base",
    "soak --minutes 5", "soak --minutes 30 --speed-factor 5 --loss 0.1 --every 5 --seed 1 --keep /tmp/x",
    "fly_latency --quick", "fly_latency --speeds 1,2,5 --duration 40 --keep /tmp/x --no-truth",
    "fly_scaling --counts 3,6,9 --duration 40 --repeats 2 --keep /tmp/x",
    "fly_tick --count 9 --duration 40",
    "fly_vs_sim --conditions lab,field --missions circle-yaw,line-pitch --speed-factor 2 --duration 60 --seeds 1,2,3",
    "recording_cost --speed-factor 1 --duration 60 --repeats 2",
    "sitl_speed --quick --counts 3,9 --speeds 1,5 --idle 0 --truth router",
    "sim_speed --missions circle-yaw,line-pitch --conditions ideal", "sim_scaling --counts 3,4,6,9,12 --duration 30",
    "mavlink_codec --rounds 3 --repeats 7", "spaced_frames --frames 400 --rounds 3",
    "outside_clients --speed-factor 5", "host_speed --samples 3 --every 0.5", "fly_connect --speeds 1,5 --flights 3",
    "px4_hover --imu-noise-scales 1,0.25 --hold 20 --param EKF2_EV_DELAY=0",
    "px4_vs_sitl --imu-noise-scales 1,0.25 --missions positioning --vehicles px4,sitl --compensation none",
]


@pytest.mark.parametrize("command", DOCUMENTED)
def test_the_documented_command_lines_still_parse(command, monkeypatch):
    name, *flags = command.split()
    module = importlib.import_module(f"benchmarks.{name}")

    def refuse(args):
        raise _Parsed(args)

    monkeypatch.setattr(common, "start", refuse)
    if hasattr(module, "px4_dir"):
        monkeypatch.setattr(module, "px4_dir", lambda: Path("/no/px4"))
    with pytest.raises(_Parsed) as parsed:
        runner.main([name, *flags, "--csv", "/tmp/unused.csv"])
    assert parsed.value.args[0].csv == Path("/tmp/unused.csv")


def test_a_table_prints_as_markdown_and_its_csv_reads_back_the_same_rows(tmp_path):
    t = common.Table("errors", ["run", "x_F (mm)", "ended"])
    t.add("fly x5", "12.5", 'completed, "on truth"')
    t.add("sim", None, "aborted: a | b")
    t.add("µ/θ", -3, "")
    lines = t.markdown().splitlines()
    assert len(lines) == 5 and len({len(line) for line in lines}) == 1   # padded to one width
    assert lines[1].startswith("|-") and lines[0].split("|")[2].strip() == "x_F (mm)"
    assert lines[3].split("|")[2].strip() == "—"                        # None prints as a dash
    run = common.Run(tmp_path / "out.csv")
    run.show(t)
    second = common.Table("more", ["a"])
    second.add(1)
    run.show(second)
    assert common.read_csv(tmp_path / "out.csv") == [t.columns, *t.rows]
    assert common.read_csv(tmp_path / "out-more.csv") == [["a"], ["1"]]
    assert t.rows[2] == ["µ/θ", "-3", ""]
    with pytest.raises(ValueError):
        t.add("too few")


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory) -> tuple[Path, Path]:
    """A 3 s `mlcs sim positioning` run folder and a copy with one error made 1 mm larger."""
    a = tmp_path_factory.mktemp("runs") / "a"
    subprocess.run([sys.executable, "-m", "ground_station.cli", "sim", "positioning", "--duration", "3",
                    "--out", str(a), "--quiet", "--no-plots", "--no-mcap"], cwd=ROOT, check=True, timeout=300)
    b = a.with_name("b")
    shutil.copytree(a, b)
    rep = json.loads((b / "report.json").read_text())
    rep["errors"]["x_F"]["peak"] += 0.001
    (b / "report.json").write_text(json.dumps(rep))
    return a, b


def test_compare_runs_through_the_runner_prints_its_table_and_writes_its_csv(two_runs, tmp_path):
    a, b = two_runs
    same = _bench("compare_runs", str(a), str(a), "--csv", str(tmp_path / "same.csv"))
    assert same.returncode == 0, same.stderr
    lines = same.stdout.splitlines()
    assert lines[0].startswith("host reference at the start: ") and " ms " in lines[0]
    assert lines[-1].startswith("host reference at the end: ")
    assert "| compared" in same.stdout and "the same flight" in same.stdout
    rows = common.read_csv(tmp_path / "same.csv")
    assert rows[0] == ["compared", "max abs difference"]
    assert {r[0] for r in rows[1:]} >= {"report.json errors (rms, peak)", "timeseries xi*"}
    assert all(float(r[1]) == 0.0 for r in rows[1:])
    differ = _bench("compare_runs", str(a), str(b), "--csv", str(tmp_path / "differ.csv"))
    assert differ.returncode == 1 and "NOT the same" in differ.stdout
    worst = dict(common.read_csv(tmp_path / "differ.csv")[1:])
    assert float(worst["report.json errors (rms, peak)"]) == pytest.approx(0.001)
    assert float(worst["timeseries xi*"]) == 0.0


def test_fly_receive_takes_another_checkouts_rows_old_and_new():
    from benchmarks.fly_receive import COLUMNS, _their_rows
    new = ("host reference at the start: 8.0 ms (...)\n| code | N | run |" + " x |" * 7 + "\n|---|--:|\n"
           "| base | 3 |   1 | 6.7 | 2.24 | 5.3 | 0.3 | 73.1 | 307 | 0.45 / 4.10 |\nhost reference at the end: 8 ms\n")
    old = "| N | run |" + " x |" * 7 + "\n|---|---|\n| 9 | 2 | 17.6 | 1.96 | 12.0 | 2.1 | 73.0 | 250 | 0.5 / 3.0 |\n"
    assert _their_rows(new, "base") == [["base", "3", "1", "6.7", "2.24", "5.3", "0.3", "73.1", "307", "0.45 / 4.10"]]
    rows = _their_rows(old, "base")
    assert rows == [["base", "9", "2", "17.6", "1.96", "12.0", "2.1", "73.0", "250", "0.5 / 3.0"]]
    assert all(len(r) == len(COLUMNS) for r in rows)


def test_a_refused_flight_gives_its_reason_as_how_it_ended(tmp_path):
    from contextlib import contextmanager

    from benchmarks.sitl_flight import run_fly
    watched = []

    @contextmanager
    def watch(proc):
        watched.append(proc.pid)
        yield

    rep = run_fly(["no-such-mission", "--vehicle", "udpin://127.0.0.1:9", "--listen", "tcp/127.0.0.1:9",
                   "--runs", str(tmp_path / "runs")], tmp_path, budget_s=120.0, watch=watch)
    assert rep["_exit"] == 2 and watched
    assert "refused before anything was armed" in rep["ended"] and rep["errors"] is None


def test_soak_samples_the_flights_processes_while_they_fly(tmp_path):
    from types import SimpleNamespace

    from benchmarks.soak import _growth_rows, _watching
    (tmp_path / "latest").mkdir()
    (tmp_path / "latest" / "phase").write_text("mission\n")
    procs = [subprocess.Popen(["sleep", "30"], start_new_session=True) for _ in range(2)]
    samplers: list = []
    try:
        with _watching(samplers, 0.05, tmp_path)(procs[0], SimpleNamespace(proc=procs[1])) as sampler:
            deadline = time.monotonic() + 10.0
            while len({s[1] for s in sampler.samples}) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert samplers == [sampler] and not sampler.is_alive()
    rows = _growth_rows(sampler.samples, 0.0)
    assert sorted((name, pid) for name, pid, *_ in rows) == [("ground station", procs[0].pid),
                                                            ("vehicles", procs[1].pid)]
    assert all(mb > 0 and fds > 0 for _, _, mb, _, fds, _ in rows)
