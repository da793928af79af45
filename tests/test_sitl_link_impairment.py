"""Bad links for real: `mlcs sitl --link-*` (every link of a vehicle, both ways, vehicle time)
and `mlcs relay` (a datagram relay between any two MAVLink peers, wall time), each with a real
pymavlink ground station on loopback UDP."""

from __future__ import annotations

import re
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from vehicle_sitl.testing.sitl_fleet import MavClient, die_with_tests, free_udp_port

SPEED = 4.0


def _positions(c: MavClient, wall_s: float) -> np.ndarray:
    """Vehicle times (s) of every LOCAL_POSITION_NED received within wall_s (what waited is dropped)."""
    while c.conn.recv_match(blocking=False) is not None:
        pass
    out = []
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        m = c.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
        if m is not None:
            out.append(m.time_boot_ms / 1000.0)
    return np.array(out)


def test_sitl_loses_its_share_of_messages_and_says_so(fleet_factory):
    lossy = fleet_factory(1, speed_factor=SPEED, extra=["--link-loss", "0.3", "--seed", "5"])
    clean = fleet_factory(1, speed_factor=SPEED)
    cl, cc = MavClient(lossy.api_remote_port(0)), MavClient(clean.api_remote_port(0))
    try:
        assert cl.wait("HEARTBEAT", timeout=5) and cc.wait("HEARTBEAT", timeout=5)
        got_lossy, got_clean = _positions(cl, 2.0), _positions(cc, 2.0)
    finally:
        cl.close()
        cc.close()
    # 50 Hz of vehicle time: how many were sent is known from the stamps' span
    sent_lossy = (got_lossy[-1] - got_lossy[0]) * 50.0 + 1
    assert len(got_clean) == pytest.approx((got_clean[-1] - got_clean[0]) * 50.0 + 1, rel=0.03)
    assert 0.62 < len(got_lossy) / sent_lossy < 0.78, (len(got_lossy), sent_lossy)
    lossy.stop()
    report = "".join(lossy.lines)
    m = re.search(r"link api-out: sent (\d+), lost (\d+) \(([\d.]+)%\)", report)
    assert m is not None, report
    assert 25.0 < float(m[3]) < 35.0 and int(m[2]) > 0
    assert "link in: sent" in report and "link gcs-out: sent" in report


def test_an_outage_silences_the_link_for_its_vehicle_time(fleet_factory):
    fleet = fleet_factory(1, speed_factor=SPEED, extra=["--link-outage", "6:2"])
    c = MavClient(fleet.api_remote_port(0))
    try:
        assert c.wait("HEARTBEAT", timeout=5)
        stamps = _positions(c, 12.0 / SPEED)                       # vehicle time 0..12 s or so
    finally:
        c.close()
    gaps = np.diff(stamps)
    k = int(np.argmax(gaps))
    assert gaps[k] == pytest.approx(2.0, abs=0.05) and stamps[k] == pytest.approx(6.0, abs=0.05)
    assert np.sort(gaps)[-2] < 0.05                                 # and no other gap


@pytest.mark.timeout(60)
def test_relay_carries_both_ways_and_loses_what_it_is_told(fleet_factory):
    """PX4's layout: the vehicle sends to 14540+i; the relay listens there and forwards to where
    the ground station listens; the ground station's commands go back through it."""
    fleet = fleet_factory(1, speed_factor=SPEED)
    gs_port = free_udp_port()
    relay = subprocess.Popen(
        [sys.executable, "-m", "bridge.relay", f"udpin://127.0.0.1:{fleet.api_remote_port(0)}",
         f"udpout://127.0.0.1:{gs_port}", "--link-loss", "0.5", "--link-delay", "20", "--seed", "3"],
        stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=die_with_tests)
    assert "mlcs relay:" in relay.stderr.readline()
    c = MavClient(gs_port)
    try:
        assert c.wait("HEARTBEAT", timeout=5), "nothing came through the relay"
        # 30 tries at ~25 % each (a command needs both ways): fewer than 2 answered has p = 0.2 %
        # (12 tries at 0.5 s left it at 16 %, and it failed a CI run)
        results = [c.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION, timeout=0.25)
                   for _ in range(30)]
        got = _positions(c, 2.0)
    finally:
        c.close()
        relay.terminate()
        _, err = relay.communicate(timeout=10)
    assert relay.returncode == 0
    assert 2 <= results.count(0) <= 20 and set(results) <= {0, None}, results   # ~25 % get through
    sent = (got[-1] - got[0]) * 50.0 + 1
    assert 0.4 < len(got) / sent < 0.6, (len(got), sent)
    m = re.search(r"-> udpout://[\d.:]+: sent (\d+), lost (\d+) \(([\d.]+)%\)", err)
    assert m is not None and 40.0 < float(m[3]) < 60.0, err


def test_relay_refuses_what_it_cannot_relay():
    for args, message in ((["tcp://127.0.0.1:5760", "udpout://127.0.0.1:9"], "only udpin:// and udpout://"),
                          (["udpin://127.0.0.1:0", "udpout://127.0.0.1:9", "--link-loss", "1"], "loss must be"),
                          (["nonsense", "udpout://127.0.0.1:9"], "accepted forms")):
        r = subprocess.run([sys.executable, "-m", "bridge.relay", *args], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 2 and message in r.stderr, r.stderr
