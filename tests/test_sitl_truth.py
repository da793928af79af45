"""Ground truth of a real `mlcs sitl` process on zenoh (mlcs/sim/<id>/truth, docs/design.md §8):
it carries what the vehicle integrates, at >= 50 Hz of vehicle time, and publishing it never
slows the vehicle, with or without a router to publish to; with non-ideal sensors it is not the
estimate, on the wire and in the report of an `mlcs fly` flight judged on it."""

from __future__ import annotations

import json
import math
import subprocess
import time

import numpy as np
import pytest
from test_fly import SPEED, fly_cmd, free_tcp_port, quick_mission, run_folder

from bridge.mavlink.frames import attitude_enu_to_ned, ned_to_enu
from bridge.zenoh import keys, schemas
from ground_station.outputs.run_log import read_timeseries
from vehicle_sitl.control.sensors import PRESETS
from vehicle_sitl.testing.sitl_fleet import MavClient, zenoh_endpoint
from vehicle_sitl.testing.sitl_wire import ACCEPTED, ARM, NAN, TAKEOFF
from vehicle_sitl.testing.zenoh_helpers import Collector, open_router

HALF_STEP_S = 0.0025        # half a physics step: time_boot_ms is the step's time floored to 1 ms


def _collect(c: MavClient, kinds: list[str], wall_s: float, sim_s: float | None = None) -> list:
    """(arrival, message) of these kinds for `wall_s` of wall time, or with `sim_s` until the
    vehicle's time advanced that much (bounded by wall_s)."""
    out: list = []
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        m = c.conn.recv_match(type=kinds, blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == c.sysid:
            out.append((time.monotonic(), m))
            if sim_s is not None and m.time_boot_ms - out[0][1].time_boot_ms >= 1000 * sim_s:
                break
    return out


def _nearest(truth: list[schemas.Truth], times: np.ndarray, t: float) -> schemas.Truth | None:
    k = int(np.argmin(np.abs(times - t)))
    return truth[k] if abs(times[k] - t) < HALF_STEP_S else None


@pytest.mark.timeout(90)
def test_truth_carries_what_the_vehicle_integrates(fleet_factory):
    """Climbing in AUTO.TAKEOFF: truth at the time of each LOCAL_POSITION_NED and ATTITUDE is
    what they report (to float32, their precision; the sensors are ideal), at 50 Hz of vehicle
    time with no gap, stamped with the vehicle's simulation time, the wall time it was due at,
    and its home as origin."""
    router, ep = open_router()
    try:
        seen = Collector()
        router.declare_subscriber(keys.SIM_TRUTH_ALL, seen)
        fleet = fleet_factory(1, speed_factor=2.0, extra=["--zenoh", ep])
        c = fleet.client(0)
        assert c.wait_healthy(15)
        home = c.wait("HOME_POSITION", timeout=5)
        assert c.command(ARM, 1) == ACCEPTED and c.command(TAKEOFF, *[NAN] * 7) == ACCEPTED
        msgs = [m for _, m in _collect(c, ["LOCAL_POSITION_NED", "ATTITUDE"], 30.0, sim_s=6.0)]
        c.close()
        truth = [s for s in seen.decoded("truth") if isinstance(s, schemas.Truth)]
    finally:
        router.close()
    assert truth and {s.sysid for s in truth} == {1}
    times = np.array([s.t for s in truth])
    gaps = np.diff(times)
    assert gaps.min() > 0.0199 and gaps.max() < 0.0201, (gaps.min(), gaps.max())   # 50 Hz, none lost
    walls = np.diff([s.wall for s in truth])                     # wall stamps: due at x2
    assert walls.min() >= 0.0 and np.median(walls) == pytest.approx(0.01, rel=1e-3)
    assert truth[-1].origin == pytest.approx((home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3),
                                             abs=1e-6)
    moving = compared = 0
    for m in msgs:
        s = _nearest(truth, times, m.time_boot_ms / 1000.0)
        if s is None:
            continue
        compared += 1
        if m.get_type() == "LOCAL_POSITION_NED":
            # the same state: float32 on MAVLink, rounded to 1 µm in the truth (bridge.zenoh.resolution)
            np.testing.assert_allclose(ned_to_enu(m.x, m.y, m.z), s.local_position, rtol=1.2e-7, atol=5e-7)
            np.testing.assert_allclose(ned_to_enu(m.vx, m.vy, m.vz), s.velocity, rtol=1.2e-7, atol=5e-7)
            moving += s.velocity[2] > 0.2
        else:
            assert (m.roll, m.pitch, m.yaw) == pytest.approx(attitude_enu_to_ned(*s.attitude), abs=1e-6)
    assert compared > 100 and moving > 20, (compared, moving)
    climbing = [s for s in truth if s.velocity[2] > 0.2]
    assert all(300.0 < w < 450.0 for s in climbing for w in s.motor_speeds)   # near hover, 361 rad/s
    assert all(s.wind == (0.0, 0.0, 0.0) for s in truth)


def _estimates(clients: list[MavClient], count: int, after_ms: int, wall_s: float = 30.0) -> list[list]:
    """`count` LOCAL_POSITION_NED of each vehicle stamped after `after_ms` (or what came within wall_s)."""
    got: list[list] = [[] for _ in clients]
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline and min(len(g) for g in got) < count:
        for c, g in zip(clients, got):
            m = c.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.01)
            if m is not None and m.get_srcSystem() == c.sysid and m.time_boot_ms > after_ms and len(g) < count:
                g.append(m)
    return got


def _truth_until(seen: Collector, sysids: list[int], t: float, wall_s: float = 10.0) -> dict[int, list[schemas.Truth]]:
    """Each vehicle's truth samples, once they reach vehicle time t (they come in bursts)."""
    deadline = time.monotonic() + wall_s
    while True:
        truth = [s for s in seen.decoded("truth") if isinstance(s, schemas.Truth)]
        by = {i: [s for s in truth if s.sysid == i] for i in sysids}
        if all(b and b[-1].t >= t for b in by.values()) or time.monotonic() > deadline:
            return by
        time.sleep(0.05)


@pytest.mark.timeout(90)
def test_truth_is_the_true_state_not_the_estimate(fleet_factory):
    """With RTK sensors a vehicle flies on its estimate, and LOCAL_POSITION_NED is that estimate;
    its truth is where it really is. At the same vehicle time the two differ by the order of the
    preset's error, on each of three vehicles (a truth topic fed from the estimator would be 0
    apart, as it is with ideal sensors above)."""
    rtk = PRESETS["rtk"]
    router, ep = open_router()
    try:
        seen = Collector()
        router.declare_subscriber(keys.SIM_TRUTH_ALL, seen)
        fleet = fleet_factory(3, speed_factor=2.0, extra=["--zenoh", ep, "--sensors", "rtk"])
        clients = [fleet.client(i) for i in range(3)]
        estimates = _estimates(clients, 150, after_ms=1500)         # the estimator warmed up
        for c in clients:
            c.close()
        assert all(len(e) == 150 for e in estimates), [len(e) for e in estimates]
        truth = _truth_until(seen, [1, 2, 3], max(e[-1].time_boot_ms for e in estimates) / 1000.0)
    finally:
        router.close()
    apart = []
    for k, msgs in enumerate(estimates):
        samples = truth[k + 1]
        times = np.array([s.t for s in samples])
        for m in msgs:
            s = _nearest(samples, times, m.time_boot_ms / 1000.0)
            if s is not None:
                apart.append(np.subtract(ned_to_enu(m.x, m.y, m.z), s.local_position))
    d = np.array(apart)
    assert len(d) > 0.9 * 450, len(d)                               # nearly every estimate has its truth
    horizontal = float(np.sqrt(np.mean(d[:, :2] ** 2)))               # RMS per axis, the three pooled
    vertical = float(np.sqrt(np.mean(d[:, 2] ** 2)))
    print(f"estimate - truth, RMS per axis: {1000 * horizontal:.1f} mm horizontal, {1000 * vertical:.1f} mm vertical")
    # measured on the ground, seeds 0-2: 4.7 mm = 0.42 σ horizontal, 12.6 mm = 0.56 σ vertical
    # (σ of one fix: hypot(noise, bias), 11.2 and 22.4 mm), every run, with and without a CPU
    # hog; the bounds are under a third and three times that
    assert rtk.horizontal.sigma_m / 8.0 < horizontal < 1.3 * rtk.horizontal.sigma_m, horizontal
    assert rtk.vertical.sigma_m / 8.0 < vertical < 1.7 * rtk.vertical.sigma_m, vertical


def _speed(c: MavClient, wall_s: float) -> float:
    """Vehicle seconds per wall second over `wall_s`, from LOCAL_POSITION_NED's time (what
    waited in the socket is drained first: it would look like a burst of speed)."""
    while c.conn.recv_match(blocking=False) is not None:
        pass
    got = _collect(c, ["LOCAL_POSITION_NED"], wall_s)
    (w0, a), (w1, b) = got[0], got[-1]
    return (b.time_boot_ms - a.time_boot_ms) / 1000.0 / (w1 - w0)


@pytest.mark.serial
@pytest.mark.timeout(90)
def test_truth_never_slows_the_vehicle(fleet_factory):
    """At x10: without a router (the publisher retrying in the background) and then with one
    (publishing 500 samples a wall second), the vehicle keeps its speed factor; the truth starts
    flowing once the router appears and keeps up with the vehicle."""
    speed = 10.0
    ep = zenoh_endpoint()                      # nobody listens there yet
    fleet = fleet_factory(1, speed_factor=speed, extra=["--zenoh", ep])
    c = fleet.client(0)
    c.wait("LOCAL_POSITION_NED", timeout=5)
    alone = _speed(c, 3.0)
    router, _ = open_router(ep)
    try:
        seen = Collector()
        router.declare_subscriber(keys.SIM_TRUTH_ALL, seen)
        assert seen.wait(lambda it: True, 10.0) is not None, "the publisher never reached the router"
        n0 = len(seen.decoded("truth"))
        time.sleep(3.0)
        truth = seen.decoded("truth")[n0:]
    finally:
        router.close()
    c.close()
    # the vehicle's own pace, from the wall time each sample was due at (its clock's schedule,
    # which restarts later whenever the vehicle falls behind; what this process receives, it
    # may read late: it hosts the router and decodes 500 samples a second)
    span = truth[-1].t - truth[0].t
    with_router = span / (truth[-1].wall - truth[0].wall)
    print(f"speed factor {speed:g}: reached x{alone:.2f} without a router, x{with_router:.2f} with one")
    assert alone > 0.95 * speed and with_router > 0.95 * speed, (alone, with_router)
    # 50 Hz of vehicle time, to the same 95 % as the pace (a fresh-clone CI run under load: 48.3 Hz)
    assert (len(truth) - 1) / span > 0.95 * 50.0, (len(truth), span)


@pytest.mark.timeout(150)
def test_a_flight_on_rtk_is_judged_on_the_truth_not_on_what_the_ground_station_saw(fleet_factory, tmp_path):
    """`mlcs fly` against vehicles flying on their RTK estimates (a shortened circle-yaw): the
    vehicles' errors from truth are their tracking errors as the ground station saw them plus
    their estimates' errors, so larger than vehicles_estimated's; and the time series' true and
    seen positions are apart by about the preset's error. A truth fed from the estimator would leave
    them as close as in an ideal flight: 0.2-3.1 mm, HOME_POSITION's rounding and latency
    (tests/test_fly.py's end-to-end flight)."""
    mission = quick_mission(tmp_path)                               # assembled in 6 s: the suite's time
    port = free_tcp_port()
    fleet = fleet_factory(3, speed_factor=SPEED, extra=["--zenoh", f"tcp/127.0.0.1:{port}", "--sensors", "rtk"])
    fleet.zenoh_port = port
    r = subprocess.run(fly_cmd(fleet, tmp_path, str(mission), "--duration", "15", "--no-mcap"),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    folder = run_folder(tmp_path)
    report = json.loads((folder / "report.json").read_text())
    assert report["errors_source"] == "truth", report["performance"]
    assert report["truth_samples"] >= 0.95 * report["samples"], report["performance"]      # as tests/test_fly.py
    truth = {k: v["position"]["rms"] for k, v in report["vehicles"].items()}
    seen = {k: v["position"]["rms"] for k, v in report["vehicles_estimated"].items()}
    print(f"vehicles' position RMS from truth {truth}, as seen {seen}")
    assert set(truth) == {"1", "2", "3"} == set(seen)
    # over the three (one vehicle's tracking and estimate errors can partly cancel): measured
    # 15.6-18.4 mm from truth against 10.8-12.6 mm as seen, with and without a CPU hog
    assert np.sqrt(np.mean(np.square(list(truth.values())))) > np.sqrt(np.mean(np.square(list(seen.values())))), \
        (truth, seen)
    series = read_timeseries(folder)
    apart = np.linalg.norm((series.xi - series.xi_meas).reshape(-1, 3, 3), axis=2)
    rms = float(np.sqrt(np.nanmean(apart ** 2)))
    rtk = PRESETS["rtk"]
    sigma = math.sqrt(2 * rtk.horizontal.sigma_m ** 2 + rtk.vertical.sigma_m ** 2)   # 27.4 mm, of one fix
    print(f"true and seen positions apart: {1000 * rms:.1f} mm RMS ({rms / sigma:.2f} of the preset's σ)")
    # measured 14.0-15.2 mm (0.51-0.55 σ), with and without a CPU hog; the bounds: above what an
    # ideal flight's rounding can give (6 mm at most), and three times the measured
    assert 0.007 < rms < 1.6 * sigma, rms
