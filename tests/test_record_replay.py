"""`mlcs record` and `mlcs replay` (issue 12) against a real zenoh router, as separate processes:
what was published is recorded with our schemas, and a replay — of that recording or of a run
folder's flight.mcap — is seen again by `mlcs monitor --json`, in order and at its pace."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader

from bridge.zenoh import keys, publishing, schemas, sessions
from ground_station.cli.sim import main as sim_main
from vehicle_sitl.testing.zenoh_helpers import ROOT, Collector, env_without_zenoh, mlcs, open_router, stop_proc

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


def _until_subscribed(session, key: str, timeout: float = 20.0) -> None:
    """Until a subscriber of `key` in another process is known to the router (its declaration
    arrived): the event a publisher needs before its samples can reach it, not a fixed delay."""
    pub = session.declare_publisher(key)
    try:
        deadline = time.monotonic() + timeout
        while not pub.matching_status.matching:
            assert time.monotonic() < deadline, f"no subscriber of {key} reached the router"
            time.sleep(0.01)
    finally:
        pub.undeclare()


class _Lines:
    """A process's stdout, line by line as it comes (a thread reads it; a full pipe would stall it)."""

    def __init__(self, p: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self.cv = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(p.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            with self.cv:
                self.lines.append(line)
                self.cv.notify_all()

    def wait(self, pred, timeout: float) -> bool:
        """Until a line satisfies pred (each line tested once)."""
        checked = 0

        def found() -> bool:
            nonlocal checked
            new, checked = self.lines[checked:], len(self.lines)
            return any(pred(ln) for ln in new)
        with self.cv:
            return self.cv.wait_for(found, timeout)

    def records(self, key: str) -> list[dict]:
        self._thread.join(30)
        return [r for r in map(json.loads, self.lines) if r["key"] == key]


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
    _until_subscribed(session, keys.FORMATION_STATE)
    # a second subscriber of the router's, in this process: when it has the last sample, the
    # router has sent it to every subscriber (the recorder's delivery is not observable from here)
    twin = zenoh.open(sessions.client_config(endpoint))
    heard = Collector()
    twin.declare_subscriber(keys.EVENTS, heard)
    _until_subscribed(session, keys.EVENTS)
    pubs = publishing.Publishers(session)
    for k in range(N):
        pubs.put(keys.FORMATION_STATE, schemas.FormationState(t=k * PERIOD_S, q_d=[0.0] * 9, q=[float(k)] * 9,
                                                       xi_d=[0.0] * 9, xi=[0.0] * 9, lyapunov=0.0))
        time.sleep(PERIOD_S)                          # the pace the replay keeps (a pace, not a wait)
    pubs.put(keys.EVENTS, schemas.Event(t=1.0, wall=time.time(), kind="phase", message="phase mission", phase="mission"))
    assert heard.wait(lambda it: True, 10.0) is not None, "the last sample never left the router"
    twin.close()
    pubs.close()
    assert stop_proc(rec, 20) == 0, rec.stderr.read()
    with open(out, "rb") as f:
        reader = make_reader(f)
        got = [(ch.topic, sc.name, m.log_time, m.data) for sc, ch, m in reader.iter_messages()]
    states = [g for g in got if g[0] == keys.FORMATION_STATE]
    assert len(states) == N and {g[1] for g in states} == {"mlcs.FormationState/1"}
    assert [schemas.decode(g[3], schemas.encoding_of(schemas.FormationState)).q[0] for g in states] == list(range(N))
    assert [g[1] for g in got if g[0] == keys.EVENTS] == ["mlcs.Event/1"]

    monitor = _monitor_lines(endpoint, 4.0)
    _until_subscribed(session, keys.FORMATION_STATE)    # the monitor is listening
    replay = mlcs("replay", str(out), "--connect", endpoint, "--speed", "2")
    r_out, r_err = replay.communicate(timeout=30)
    assert replay.returncode == 0, r_err
    assert f"{N + 1} samples" in r_err
    seen = _replayed(monitor, keys.FORMATION_STATE)
    assert [s["data"]["q"][0] for s in seen] == list(range(N))       # all of it, in order
    assert seen[0]["schema"] == "mlcs.FormationState/1"


def test_a_run_folders_flight_mcap_replays_its_zenoh_topics(router, tmp_path):
    session, endpoint = router
    folder = tmp_path / "run"
    assert sim_main(["positioning", "--duration", "16", "--quiet", "--out", str(folder)]) == 0
    series_t = np.load(folder / "timeseries.npz")["t"]
    monitor = _monitor_lines(endpoint, 60.0)
    lines = _Lines(monitor)
    _until_subscribed(session, keys.FORMATION_STATE)    # the monitor is listening
    t0 = time.monotonic()
    replay = mlcs("replay", str(folder / "flight.mcap"), "--connect", endpoint, "--speed", "20")
    _, r_err = replay.communicate(timeout=60)
    took = time.monotonic() - t0
    assert replay.returncode == 0, r_err
    def last_tick(line: str) -> bool:                 # the last mission tick reached the monitor
        r = json.loads(line)
        return r["key"] == keys.FORMATION_STATE and r["data"]["t"] == float(series_t[-1])
    assert lines.wait(last_tick, 20.0), lines.lines[-3:]
    monitor.send_signal(signal.SIGTERM)               # which stops cleanly, with everything printed
    assert monitor.wait(timeout=30) == 0, monitor.stderr.read()
    seen = lines.records(keys.FORMATION_STATE)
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
