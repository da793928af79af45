"""Outages mid-mission (issue 9): vehicle 2 flies behind an `mlcs relay` that the test freezes
(SIGSTOP: nothing gets through either way, as when a radio drops out). A gap shorter than the
vehicle's COM_OF_LOSS_T is ridden through; a longer one makes the vehicle fail safe to hold and the
ground station mark it lost within a second. Then, per on_link_loss: "land" lands the others — and
vehicle 2 too once its link is back; "wait:10" holds everyone, re-assembles on q_d(now) when the
link is back and completes the mission. Real `mlcs sitl`, `mlcs relay` and `mlcs fly` processes
on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from test_fly import SPEED, _wait_phase, fleet3, fly_cmd, gcs_states, run_folder  # noqa: F401

from vehicle_sitl.testing.sitl_fleet import die_with_tests, free_udp_port


@pytest.fixture
def relayed(fleet3):  # noqa: F811 - the fixture imported from test_fly
    """Vehicle 2's API link through a relay: (fleet, relay process, vehicle URLs for mlcs fly)."""
    port = free_udp_port()
    relay = subprocess.Popen([sys.executable, "-m", "bridge.relay", f"udpin://127.0.0.1:{fleet3.api_remote_port(1)}",
                              f"udpout://127.0.0.1:{port}"], stderr=subprocess.PIPE, text=True,
                             start_new_session=True, preexec_fn=die_with_tests)
    assert "mlcs relay:" in relay.stderr.readline()
    urls = [f"udpin://127.0.0.1:{fleet3.api_remote_port(0)}", f"udpin://127.0.0.1:{port}",
            f"udpin://127.0.0.1:{fleet3.api_remote_port(2)}"]
    yield fleet3, relay, urls
    if relay.poll() is None:
        os.killpg(relay.pid, signal.SIGCONT)
        relay.terminate()
        relay.wait(10)


def _fly_with_outage(relayed, tmp_path, outage_wall_s: float, *extra: str
                     ) -> tuple[subprocess.CompletedProcess, float]:
    fleet, relay, urls = relayed
    fly = subprocess.Popen(fly_cmd(fleet, tmp_path, "circle-yaw", "--duration", "40", *extra, urls=urls),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                           preexec_fn=die_with_tests)
    try:
        assert _wait_phase(tmp_path, "mission", 60.0), "never reached the mission"
        time.sleep(1.0)
        stopped_at = time.time()
        os.killpg(relay.pid, signal.SIGSTOP)
        time.sleep(outage_wall_s)
        os.killpg(relay.pid, signal.SIGCONT)
        out, err = fly.communicate(timeout=120)
    finally:
        if fly.poll() is None:
            os.killpg(fly.pid, signal.SIGKILL)
            fly.wait()
    return subprocess.CompletedProcess(fly.args, fly.returncode, out, err), stopped_at


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_gap_shorter_than_the_offboard_timeout_is_ridden_through(relayed, tmp_path):
    r, _ = _fly_with_outage(relayed, tmp_path, 0.5 / SPEED)            # 0.5 s of vehicle time
    assert r.returncode == 0, r.stdout[-2000:]
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert rep["ended"] == "completed" and rep["vehicles_lost"] == []


@pytest.mark.timeout(180)
def test_a_2s_outage_lands_everyone_and_the_lost_vehicle_once_it_is_back(relayed, tmp_path):
    r, stopped_at = _fly_with_outage(relayed, tmp_path, 2.0 / SPEED)   # 2 s of vehicle time
    assert r.returncode != 0
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert rep["ended"].startswith("vehicle 2 lost during mission"), rep["ended"]
    lost = [e for e in rep["events"] if e["kind"] == "vehicle_lost"]
    assert [e["sysid"] for e in lost] == [2]
    assert lost[0]["wall"] - stopped_at < 1.0                          # marked lost within a second
    back = [e for e in rep["events"] if e["kind"] == "link_restored"]
    assert [e["sysid"] for e in back] == [2] and back[0]["wall"] > stopped_at + 2.0 / SPEED
    assert rep["on_link_loss"] == "land" and rep["landed"] is True
    states = gcs_states(relayed[0])
    assert len(states) == 3 and all(not s["armed"] and s["alt"] < 0.1 for s in states.values()), states


@pytest.mark.slow     # 30 s, and its resumed y_F peaked at 73 mm under load on a slower machine: make test-slow
@pytest.mark.timeout(180)
def test_with_wait_a_2s_outage_holds_everyone_then_the_mission_resumes_and_completes(relayed, tmp_path):
    r, stopped_at = _fly_with_outage(relayed, tmp_path, 2.0 / SPEED, "--on-link-loss", "wait:10")
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    assert rep["ended"] == "completed" and rep["landed"] is True and rep["on_link_loss"] == "wait:10"
    kinds = [(e["kind"], e.get("sysid")) for e in rep["events"] if e["kind"] != "phase"]
    assert ("vehicle_lost", 2) in kinds and ("link_restored", 2) in kinds and "abort" not in dict(kinds)
    lost = next(e for e in rep["events"] if e["kind"] == "vehicle_lost")
    assert lost["wall"] - stopped_at < 1.0                             # marked lost within a second
    phases = [p["name"] for p in rep["phases"]]
    assert phases[phases.index("mission"):] == ["mission", "hold", "reassemble", "mission", "return", "land",
                                                "landed"], phases
    [entry] = rep["vehicles_lost"]
    assert entry["sysid"] == 2 and entry["restored_t_s"] > entry["t_s"]
    assert entry["mission_time_s"] < entry["resumed_mission_time_s"] < 40.0
    assert rep["errors_source"] == "truth"
    for key in ("x_F", "y_F", "z_F"):                                  # the resumed formation held
        assert rep["errors"][key]["peak"] < 0.05, rep["errors"]
    states = gcs_states(relayed[0])
    assert len(states) == 3 and all(not s["armed"] and s["alt"] < 0.1 for s in states.values()), states
