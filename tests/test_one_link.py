"""Many vehicles on one link (issue 10 item 4): three `mlcs sitl` vehicles send their API link
to one port, as a telemetry radio or a mavlink-router endpoint delivers a fleet; `URL#sysid=N`
picks one, a URL without it stands for every system heard on it (mlcs fly, mlcs bridge).
The flight over one link is slow (`make test-slow`): at x5 on two cores the ground station's
one reader and its setpoints to every peer of the port saturated a core in a fresh-clone CI run."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest
import zenoh
from pymavlink import mavutil
from test_fly import quick_mission

from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink.dialect import mavlink
from bridge.mavlink.url import parse_url, url_sysid, with_sysid
from bridge.zenoh import keys, sessions
from vehicle_sitl.testing.sitl_fleet import Fleet
from vehicle_sitl.testing.zenoh_helpers import Collector, py, stop_proc

SPEED = 5.0


def test_a_url_names_one_vehicle_of_a_link():
    assert url_sysid("udpin://127.0.0.1:14540") is None
    assert url_sysid("udpin://127.0.0.1:14540#sysid=2") == 2
    assert parse_url("udpin://127.0.0.1:14540#sysid=2") == parse_url("udpin://127.0.0.1:14540") == "udpin:127.0.0.1:14540"
    assert parse_url("serial:///dev/ttyUSB0:57600#sysid=7") == "/dev/ttyUSB0,57600"
    assert with_sysid("tcp://10.0.0.2:5760#sysid=1", 4) == "tcp://10.0.0.2:5760#sysid=4"
    for bad in ("udpin://:14540#sysid=0", "udpin://:14540#sysid=256", "udpin://:14540#id=3", "udpin://:14540#"):
        with pytest.raises(ValueError, match="sysid=N"):
            parse_url(bad)
    with pytest.raises(ValueError, match="names sysid 2, not 3"):
        VehicleLink("udpin://127.0.0.1:14540#sysid=2", sysid=3)


@pytest.fixture(scope="module")
def one_link_fleet():
    """Three vehicles whose API links all send to one port, truth to the router `mlcs fly` opens."""
    port = free_tcp_port()
    fleet = Fleet(3, speed_factor=SPEED, extra=["--one-api-remote-port", "--zenoh", f"tcp/127.0.0.1:{port}"]).start()
    fleet.zenoh_port = port
    fleet.url = f"udpin://127.0.0.1:{fleet.api_remote_port(0)}"
    yield fleet
    fleet.stop()


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_links_to_two_vehicles_share_one_connection(one_link_fleet):
    """Two links on one port: each hears only its vehicle, gets its own command ACKs, and keeps
    working when the other closes (the connection closes with its last link)."""
    one, three = (VehicleLink(with_sysid(one_link_fleet.url, s)) for s in (1, 3))
    try:
        one.open(timeout=10)
        three.open(timeout=10)
        assert (one.sysid, three.sysid) == (1, 3)
        for link in (one, three):
            home = link.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION, timeout=3.0)
            assert home is None or home.get_srcSystem() == link.sysid
            assert link.wait_for(lambda m: m.get_type() == "HOME_POSITION", 3.0).get_srcSystem() == link.sysid
        assert one.stats.rx_messages > 0 and three.stats.rx_messages > 0
        assert one.stats.rx_other > 0          # the other two vehicles' frames, passed over
        one.close()
        time.sleep(0.5)
        assert three.alive(1.0) and three.wait_for(lambda m: m.get_type() == "HEARTBEAT", 3.0) is not None
    finally:
        one.close()
        three.close()
    free = mavutil.mavlink_connection(parse_url(one_link_fleet.url))   # the port is free again
    free.close()


def _bridged(url: str, router: str, seconds: float) -> tuple[set[int], str]:
    got = Collector()
    s = zenoh.open(sessions.client_config(router))
    sub = s.declare_subscriber(keys.UAV_STATE_ALL, got)
    bridge = py("import sys; from bridge.bridge_cli import main; "
                f"sys.exit(main([{url!r}, '--connect', {router!r}, '--duration', {str(seconds)!r}]))")
    try:
        bridge.wait(timeout=seconds + 20)
    finally:
        stop_proc(bridge)
        sub.undeclare()
        s.close()
    return {int(k.split("/")[2]) for _, k, *_ in got.items}, bridge.stderr.read()


def test_the_bridge_publishes_every_vehicle_heard_on_a_link(one_link_fleet, router):
    sysids, err = _bridged(one_link_fleet.url, router, 4.0)
    assert sysids == {1, 2, 3}, err
    sysids, err = _bridged(with_sysid(one_link_fleet.url, 2), router, 3.0)
    assert sysids == {2}, err


def _fly(fleet, tmp_path, *urls: str, extra: tuple[str, ...] = (), mission: str = "positioning"
         ) -> subprocess.CompletedProcess:
    """`mlcs fly MISSION` at these URLs (positioning: no vehicle is armed in those tests)."""
    cmd = [sys.executable, "-m", "ground_station.cli.fly", mission, "--speed-factor", str(SPEED),
           "--runs", str(tmp_path / "runs"), "--listen", f"tcp/127.0.0.1:{fleet.zenoh_port}", *extra]
    for u in urls:
        cmd += ["--vehicle", u]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=150)


def test_fly_refuses_when_the_links_carry_too_few_vehicles(one_link_fleet, tmp_path):
    silent = f"udpin://127.0.0.1:{free_udp_port()}"
    r = _fly(one_link_fleet, tmp_path, with_sysid(one_link_fleet.url, 1), silent, extra=("--connect-timeout", "2"))
    assert r.returncode != 0
    assert (f"the formation needs 3 vehicles, 1 heard (within 2 s): {with_sysid(one_link_fleet.url, 1)}: named; "
            f"{silent}: no autopilot heard") in r.stdout + r.stderr, r.stdout + r.stderr


def test_fleet_commands_and_the_audit_reach_every_vehicle_on_a_link(one_link_fleet):
    """`mlcs disarm` and `mlcs check` with one URL: every vehicle heard on it, each on its own line."""
    url = one_link_fleet.url
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "disarm", "--vehicle", url, "--timeout", "5"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(r.stdout.splitlines()) == [f"vehicle {s} ({with_sysid(url, s)}): disarmed" for s in (1, 2, 3)], \
        r.stdout
    r = subprocess.run([sys.executable, "-m", "ground_station.cli", "check", "--vehicle", url, "--timeout", "5"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "every vehicle passes" in r.stdout, r.stdout + r.stderr
    header = r.stdout.splitlines()[0]
    assert [c.strip() for c in header.split("|")[1:]] == ["vehicle 1", "vehicle 2", "vehicle 3"], header


def test_a_bad_sysid_suffix_is_a_usage_error_before_any_run_folder(tmp_path, capsys):
    from ground_station.cli import fly as fly_cli
    assert fly_cli.main(["positioning", "--vehicle", "udpin://127.0.0.1:14540#id=2", "--runs", str(tmp_path)]) == 2
    assert "only sysid=N (1..255) is accepted" in capsys.readouterr().err and not any(tmp_path.iterdir())


@pytest.mark.slow
@pytest.mark.timeout(200)
def test_fly_three_vehicles_on_one_link(one_link_fleet, tmp_path):
    """`mlcs fly --vehicle URL` flies the three systems it hears on it, in sysid order, one tlog
    each: the first 22 s of circle-yaw (assembled in 6 s instead of 15), within its usual errors."""
    mission = quick_mission(tmp_path)
    r = _fly(one_link_fleet, tmp_path, one_link_fleet.url, extra=("--duration", "22"), mission=str(mission))
    assert r.returncode == 0, r.stdout + r.stderr
    folder = (tmp_path / "runs" / "latest").resolve()
    report = json.loads((folder / "report.json").read_text())
    assert report["ended"] == "completed" and set(report["vehicles"]) == {"1", "2", "3"}
    assert report["errors_source"] == "truth" and report["passed"] == {"x_F.peak": True, "y_F.peak": True}
    for key in ("x_F", "y_F"):
        # measured peaks: 0.9 / 2.0 mm (x / y), 2.2 / 5.8 mm with a CPU hog (setpoints at 36 Hz);
        # the bound is over three times the loaded figure (positioning, flown here before, was
        # still converging: 28-74 mm, against a bound of 250 that proved nothing)
        assert report["errors"][key]["peak"] < 0.02, report["errors"][key]
    for i in (1, 2, 3):                 # vehicle i's tlog: only its frames, and ours (sysid 255)
        log = mavutil.mavlink_connection(str(folder / f"vehicle{i}.tlog"))
        sources = set()
        while (m := log.recv_match()) is not None:
            sources.add(m.get_srcSystem())
        assert sources == {i, 255}, (i, sources)
