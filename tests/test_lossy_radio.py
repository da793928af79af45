"""A lossy radio at real time (issue 31): three `mlcs sitl` vehicles losing 20 % of every link's
messages both ways, each delayed 100 ± 20 ms, flown by `mlcs fly circle-yaw` at x1, the timing a
real radio has. There a liveliness rule of 3 wall seconds without a 1 Hz heartbeat lost a
vehicle in most two-minute flights (three heartbeats in a row lost: 0.8 % a second); the suite's
loss tests flew at x2 and never saw it. Real processes on loopback, errors on the vehicles' truth,
the setpoint rate as the vehicles counted what reached them."""

from __future__ import annotations

import json
import subprocess

import pytest
from test_fly import fly_cmd, gcs_states_when, quick_mission, run_folder

from vehicle_sitl.testing.sitl_fleet import free_tcp_port, offboard_received

LOSS = 0.2
LOSSY = ["--link-loss", str(LOSS), "--link-delay", "100", "--link-jitter", "20"]
SENT_HZ = 50.0            # the mission's setpoint rate
PEAK_M = 0.02             # x/y/z_F peak on truth: the whole lap for seeds 1-5 flew within 4.1-5.1 mm


def assert_received_rate(received: dict[int, float], loss: float, count: int = 3) -> None:
    """Every vehicle got the setpoints a link losing `loss` lets through (SENT_HZ × (1 − loss),
    binomial noise ±1 %), no fewer — the ground station kept its rate — and no more: the loss was real."""
    expected = SENT_HZ * (1.0 - loss)
    assert sorted(received) == list(range(1, count + 1)), received
    assert all(0.9 * expected < hz < expected + 0.5 * SENT_HZ * loss for hz in received.values()), (expected, received)


def _fly_x1(fleet_factory, tmp_path, seed: int, mission: str, *fly_args: str,
            timeout_s: float) -> tuple[dict, dict, dict]:
    """The flight: its report, the vehicles' modes afterwards, the setpoint rates they received."""
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=1.0, extra=["--zenoh", f"tcp/127.0.0.1:{port}", *LOSSY, "--seed", str(seed)])
    fleet.zenoh_port = port
    r = subprocess.run(fly_cmd(fleet, tmp_path, mission, *fly_args), capture_output=True, text=True,
                       timeout=timeout_s)
    if r.returncode != 0:        # stderr: the events and why; the vehicles' lines: what they saw
        pytest.fail(r.stdout[-1000:] + r.stderr[-3000:] + "\n".join(fleet.stopped_lines()[-40:]))
    rep = json.loads((run_folder(tmp_path) / "report.json").read_text())
    states = gcs_states_when(fleet, lambda s: s.get("armed") is False and s.get("alt", 1.0) < 0.1)
    return rep, states, offboard_received(fleet.stopped_lines())


def _check(rep: dict, states: dict, received: dict) -> None:
    assert rep["ended"] == "completed" and rep["errors_source"] == "truth" and rep["vehicles_lost"] == [], \
        (rep["ended"], rep["vehicles_lost"])
    assert rep["passed"] and all(rep["passed"].values()), (rep["passed"], rep["errors"])      # the paper's bound
    for key in ("x_F", "y_F", "z_F"):
        assert rep["errors"][key]["peak"] < PEAK_M, rep["errors"]
    assert_received_rate(received, LOSS)
    loss = rep["performance"]["link_loss"]        # the vehicles' messages lost on their way, by sequence numbers
    assert all(abs(x - LOSS) < 0.05 for x in loss.values()), loss
    assert rep["conditions"]["vehicles"]["1"]["link"]["loss"] == LOSS
    assert len(states) == 3 and all(s.get("armed") is False and s.get("alt", 1.0) < 0.1
                                    for s in states.values()), states


@pytest.mark.timeout(300)
def test_circle_yaw_at_x1_behind_20_percent_loss_and_100_ms_completes_on_truth(fleet_factory, tmp_path):
    """The first 14 s of circle-yaw, 4 s of it judged after the start transient, assembled (and
    returned) in 6 s instead of 15 to save the suite's time: the audit, take-off, assembly,
    return and landing at x1 too; seed 4, the issue's flight."""
    _check(*_fly_x1(fleet_factory, tmp_path, 4, str(quick_mission(tmp_path)), "--duration", "14", "--no-mcap",
                    timeout_s=240))


@pytest.mark.slow          # five 200 s laps at x1: ≈ 4.5 min each; benchmarks.lossy_links --speed-factor 1 --seeds 1-5
@pytest.mark.timeout(600)
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_the_whole_lap_at_x1_behind_20_percent_loss_completes_for_seeds_1_to_5(fleet_factory, tmp_path, seed):
    _check(*_fly_x1(fleet_factory, tmp_path, seed, "circle-yaw", timeout_s=540))
