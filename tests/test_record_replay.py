"""`mlcs record` and `mlcs replay` (issue 12) against a real zenoh router, as separate processes:
what was published is recorded with our schemas, and a replay — of that recording or of a run
folder's flight.mcap — is seen again by `mlcs monitor --json`, in order and at its pace."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from bridge import telemetry as tm
from ground_station.sim_cli import main as sim_main
from zenoh_helpers import ROOT, env_without_zenoh, mlcs, open_router, stop_proc

N = 40
PERIOD_S = 0.02


def _started(p: subprocess.Popen, word: str) -> None:
    line = p.stderr.readline()
    assert word in line, line


def _monitor_lines(endpoint: str, seconds: float) -> subprocess.Popen:
    return mlcs("monitor", "mlcs/**", "--json", "--connect", endpoint, "--duration", f"{seconds:g}")


def _replayed(monitor: subprocess.Popen, key: str) -> list[dict]:
    out, err = monitor.communicate(timeout=30)
    assert monitor.returncode == 0, err
    return [r for r in map(json.loads, out.splitlines()) if r["key"] == key]


@pytest.fixture
def router():
    session, endpoint = open_router()
    yield session, endpoint
    session.close()


def test_record_then_replay_to_a_monitor(router, tmp_path):
    session, endpoint = router
    out = tmp_path / "rec.mcap"
    rec = mlcs("record", "--out", str(out), "--connect", endpoint, "--duration", "4", "mlcs/**")
    _started(rec, "mlcs record:")
    time.sleep(0.5)                                   # its subscription reaches the router
    pubs = tm.Publishers(session)
    for k in range(N):
        pubs.put(tm.FORMATION_STATE, tm.FormationState(t=k * PERIOD_S, q_d=[0.0] * 9, q=[float(k)] * 9,
                                                       xi_d=[0.0] * 9, xi=[0.0] * 9, lyapunov=0.0))
        time.sleep(PERIOD_S)
    pubs.put(tm.EVENTS, tm.Event(t=1.0, wall=time.time(), kind="phase", message="phase mission", phase="mission"))
    time.sleep(0.5)                                   # delivered before its publisher goes
    pubs.close()
    assert stop_proc(rec, 20) == 0, rec.stderr.read()
    with open(out, "rb") as f:
        reader = make_reader(f)
        got = [(ch.topic, sc.name, m.log_time, m.data) for sc, ch, m in reader.iter_messages()]
    states = [g for g in got if g[0] == tm.FORMATION_STATE]
    assert len(states) == N and {g[1] for g in states} == {"mlcs.FormationState/1"}
    assert [tm.decode(g[3], tm.encoding_of(tm.FormationState)).q[0] for g in states] == list(range(N))
    assert [g[1] for g in got if g[0] == tm.EVENTS] == ["mlcs.Event/1"]

    monitor = _monitor_lines(endpoint, 4.0)
    time.sleep(1.5)                                   # the monitor is listening
    replay = mlcs("replay", str(out), "--connect", endpoint, "--speed", "2")
    r_out, r_err = replay.communicate(timeout=30)
    assert replay.returncode == 0, r_err
    assert f"{N + 1} samples" in r_err
    seen = _replayed(monitor, tm.FORMATION_STATE)
    assert [s["data"]["q"][0] for s in seen] == list(range(N))       # all of it, in order
    assert seen[0]["schema"] == "mlcs.FormationState/1"


def test_a_run_folders_flight_mcap_replays_its_zenoh_topics(router, tmp_path):
    _, endpoint = router
    folder = tmp_path / "run"
    assert sim_main(["positioning", "--duration", "16", "--quiet", "--out", str(folder)]) == 0
    series_t = np.load(folder / "timeseries.npz")["t"]
    monitor = _monitor_lines(endpoint, 30.0)
    time.sleep(1.5)
    t0 = time.monotonic()
    replay = mlcs("replay", str(folder / "flight.mcap"), "--connect", endpoint, "--speed", "20")
    _, r_err = replay.communicate(timeout=60)
    took = time.monotonic() - t0
    assert replay.returncode == 0, r_err
    time.sleep(1.0)                                   # the last samples reach the monitor
    monitor.send_signal(signal.SIGTERM)               # which stops cleanly, with everything printed
    seen = _replayed(monitor, tm.FORMATION_STATE)
    np.testing.assert_allclose([s["data"]["t"] for s in seen], series_t)   # every mission tick, in order
    flight_s = (json.loads((folder / "report.json").read_text())["phases"][-1]["start_s"])
    assert took >= flight_s / 20 * 0.9                                     # at its pace, not at once


def test_replay_refuses_what_it_cannot_read(router, tmp_path):
    _, endpoint = router
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "replay", str(bad), "--connect", endpoint],
                       cwd=ROOT, env=env_without_zenoh(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "not a readable MCAP file" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "replay", str(tmp_path / "none.mcap")],
                       cwd=ROOT, env=env_without_zenoh(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "cannot read" in r.stderr, r.stderr
