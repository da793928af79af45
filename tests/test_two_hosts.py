"""Two hosts (issue 9): the vehicles and their zenoh router on host A, the ground station, its
router and the monitor on host B, the routers joined router to router — for real, in two
network namespaces of the test's own joined by a veth pair on a private /30. MAVLink crosses
the veth (the vehicles send to B's address, as PX4's `mavlink start -t` does), the vehicles'
ground truth crosses it on zenoh (router A → router B), and so do the ground station's topics
the other way. Skipped, saying why, where namespaces cannot be created (no CAP_NET_ADMIN)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

from vehicle_sitl.testing.sitl_fleet import die_with_tests

SPEED = 5.0
ZENOH_PORT = 7447          # each namespace has its own ports: the defaults are free there


@dataclass(frozen=True)
class Hosts:
    a: str          # namespace of the vehicles' host
    b: str          # namespace of the ground station's host
    ip_a: str
    ip_b: str

    def run(self, ns: str, *args: str, **kw) -> subprocess.Popen:
        """A process on host `ns`, in its own session (killed with its group), dying with the tests."""
        return subprocess.Popen(["ip", "netns", "exec", ns, *args], start_new_session=True,
                                preexec_fn=die_with_tests, **kw)


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@contextmanager
def two_hosts() -> Iterator[Hosts]:
    """Two fresh namespaces joined by a veth pair on 10.213.X.Y/30; both deleted afterwards."""
    tag = f"{os.getpid() % 10000}{random.randrange(1000):03d}"
    a, b = f"mlcs-a-{tag}", f"mlcs-b-{tag}"
    made = _ip("netns", "add", a)
    if made.returncode != 0:
        pytest.skip(f"network namespaces cannot be created here (`ip netns add`: {made.stderr.strip()})")
    try:
        net = f"10.213.{random.randrange(256)}.{4 * random.randrange(64)}"
        base, last = net.rsplit(".", 1)
        hosts = Hosts(a, b, f"{base}.{int(last) + 1}", f"{base}.{int(last) + 2}")
        for cmd in (("netns", "add", b),
                    ("link", "add", f"va{tag}", "type", "veth", "peer", "name", f"vb{tag}"),
                    ("link", "set", f"va{tag}", "netns", a), ("link", "set", f"vb{tag}", "netns", b),
                    ("-n", a, "addr", "add", f"{hosts.ip_a}/30", "dev", f"va{tag}"),
                    ("-n", b, "addr", "add", f"{hosts.ip_b}/30", "dev", f"vb{tag}"),
                    ("-n", a, "link", "set", "lo", "up"), ("-n", b, "link", "set", "lo", "up"),
                    ("-n", a, "link", "set", f"va{tag}", "up"), ("-n", b, "link", "set", f"vb{tag}", "up")):
            r = _ip(*cmd)
            if r.returncode != 0:
                pytest.skip(f"the veth pair cannot be set up here (`ip {' '.join(cmd)}`: {r.stderr.strip()})")
        yield hosts
    finally:
        for ns in (a, b):
            _ip("netns", "del", ns)                  # takes its end of the veth with it


def _stop(*procs: subprocess.Popen | None) -> None:
    for p in procs:
        if p is not None and p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def _router(hosts: Hosts, ns: str, *endpoints: str) -> subprocess.Popen:
    p = hosts.run(ns, sys.executable, "-m", "ground_station.cli", "router", *endpoints,
                  stderr=subprocess.PIPE, text=True)
    assert "listening" in p.stderr.readline()
    return p


def _wait_phase(runs: Path, phase: str, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        f = runs / "latest" / "phase"
        if f.exists() and f.read_text().strip() == phase:
            return True
        time.sleep(0.1)
    return False


def _monitor(hosts: Hosts, ns: str, keyexpr: str, seconds: float) -> subprocess.Popen:
    """`mlcs monitor --json` on host `ns`, connected to that host's router."""
    router = f"tcp/{hosts.ip_a if ns == hosts.a else '127.0.0.1'}:{ZENOH_PORT}"
    return hosts.run(ns, sys.executable, "-m", "ground_station.cli", "monitor", keyexpr, "--json",
                     "--duration", f"{seconds:g}", "--connect", router,
                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _keys_seen(p: subprocess.Popen) -> set[str]:
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    return {json.loads(line)["key"] for line in out.splitlines() if line.strip()}


def _vehicles_on_b(hosts: Hosts, seconds: float = 2.0) -> dict[int, dict]:
    """Armed, mode and altitude of every vehicle, from their GCS links (to B's port 14550)."""
    code = ("import json, time\nfrom pymavlink import mavutil\nfrom bridge.mavlink.px4 import Mode\n"
            "c = mavutil.mavlink_connection('udpin:0.0.0.0:14550', source_system=245)\nout = {}\n"
            f"end = time.monotonic() + {seconds}\n"
            "while time.monotonic() < end:\n"
            "    m = c.recv_match(blocking=True, timeout=0.1)\n"
            "    if m is None: continue\n"
            "    d = out.setdefault(m.get_srcSystem(), {})\n"
            "    if m.get_type() == 'HEARTBEAT':\n"
            "        d['armed'] = bool(m.base_mode & 128); d['mode'] = getattr(Mode.from_custom_mode(m.custom_mode), 'label', '?')\n"
            "    elif m.get_type() == 'LOCAL_POSITION_NED': d['alt'] = -m.z\n"
            "print(json.dumps(out))\n")
    p = hosts.run(hosts.b, sys.executable, "-c", code, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    return {int(k): v for k, v in json.loads(out).items()}


@contextmanager
def _lab(tmp_path: Path) -> Iterator[tuple[Hosts, list[subprocess.Popen]]]:
    """Host A: router + three `mlcs sitl` vehicles sending MAVLink to B; host B: a router joined
    to A's. Yields the hosts and [router A, vehicles, router B]."""
    with two_hosts() as hosts:
        procs: list[subprocess.Popen] = []
        try:
            procs.append(_router(hosts, hosts.a, "--listen", f"tcp/{hosts.ip_a}:{ZENOH_PORT}"))
            procs.append(hosts.run(hosts.a, sys.executable, "-m", "vehicle_sitl", "--count", "3",
                                   "--speed-factor", f"{SPEED:g}", "--host", hosts.ip_a, "--partner", hosts.ip_b,
                                   "--zenoh", f"tcp/{hosts.ip_a}:{ZENOH_PORT}",
                                   stderr=open(tmp_path / "sitl.stderr", "w")))
            procs.append(_router(hosts, hosts.b, "--listen", f"tcp/127.0.0.1:{ZENOH_PORT}",
                                 "--connect", f"tcp/{hosts.ip_a}:{ZENOH_PORT}"))
            yield hosts, procs
        finally:
            _stop(*reversed(procs))


def _fly(hosts: Hosts, runs: Path, *extra: str) -> subprocess.Popen:
    """`mlcs fly` on host B with its default vehicle URLs (udpin://0.0.0.0:14540..14542)."""
    return hosts.run(hosts.b, sys.executable, "-m", "ground_station.cli.fly", "circle-yaw",
                     "--speed-factor", f"{SPEED:g}", "--connect", f"tcp/127.0.0.1:{ZENOH_PORT}",
                     "--runs", str(runs), *extra, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.sitl
@pytest.mark.slow     # flaky on 2 saturated cores: y_F peaked at 52-55 mm (seen and truth) in 2 of 4 CI runs, 3 mm otherwise
@pytest.mark.timeout(180)
def test_the_formation_flies_across_two_hosts_and_both_monitors_see_it(tmp_path):
    runs = tmp_path / "runs"
    with _lab(tmp_path) as (hosts, _):
        fly = _fly(hosts, runs, "--duration", "30")
        try:
            assert _wait_phase(runs, "mission", 90.0), "never reached the mission"
            on_b = _monitor(hosts, hosts.b, "mlcs/uav/*/state", 3.0)
            on_a = _monitor(hosts, hosts.a, "mlcs/formation/**", 3.0)     # B's topics reach host A too
            seen_b, seen_a = _keys_seen(on_b), _keys_seen(on_a)
            out, err = fly.communicate(timeout=120)
        finally:
            _stop(fly)
        assert fly.returncode == 0, err[-3000:]
        landed = _vehicles_on_b(hosts)
    assert seen_b == {f"mlcs/uav/{i}/state" for i in (1, 2, 3)}, seen_b
    assert {"mlcs/formation/state", "mlcs/formation/error"} <= seen_a, seen_a
    rep = json.loads(((runs / "latest").resolve() / "report.json").read_text())
    assert rep["ended"] == "completed" and rep["landed"] is True
    assert rep["errors_source"] == "truth"                      # the truth came across, router to router
    assert rep["truth_samples"] >= 0.9 * rep["samples"], rep["performance"]
    # What the ground station saw is held to the paper's 50 mm; the truth that crossed from host A
    # to 0.1 m: truth is aligned across vehicles by each one's wall clock, and a SITL process that
    # stalls on two saturated cores kinks that mapping (a fresh-clone CI run: 52 mm on truth, its
    # time series 2.1 mm as seen); a frame or origin that did not cross would be metres off.
    for key in ("x_F", "y_F", "z_F"):
        assert rep["errors_estimated"][key]["peak"] < 0.05, rep["errors_estimated"]
        assert rep["errors"][key]["peak"] < 0.1, rep["errors"]
    assert len(landed) == 3 and all(not v["armed"] and v["alt"] < 0.1 for v in landed.values()), landed


@pytest.mark.sitl
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_router_restart_mid_flight_makes_the_ground_station_hold_everyone_safely(tmp_path):
    """Router B (the ground station's) killed mid-mission and started again a second later: the
    states stop, so the ground station stops flying them within a second and brings them down
    over MAVLink; the restarted router does not make it fly again."""
    runs = tmp_path / "runs"
    with _lab(tmp_path) as (hosts, procs):
        fly = _fly(hosts, runs, "--duration", "40")
        try:
            assert _wait_phase(runs, "mission", 90.0), "never reached the mission"
            time.sleep(1.0)
            killed_at = time.time()
            os.killpg(procs[2].pid, signal.SIGKILL)
            procs[2].wait()
            time.sleep(1.0)
            procs[2] = _router(hosts, hosts.b, "--listen", f"tcp/127.0.0.1:{ZENOH_PORT}",
                               "--connect", f"tcp/{hosts.ip_a}:{ZENOH_PORT}")
            out, err = fly.communicate(timeout=120)
        finally:
            _stop(fly)
        after = _vehicles_on_b(hosts)
    assert fly.returncode != 0
    rep = json.loads(((runs / "latest").resolve() / "report.json").read_text())
    assert "lost" in rep["ended"], rep["ended"]
    lost = [e for e in rep["events"] if e["kind"] == "vehicle_lost"]
    assert lost and lost[0]["wall"] - killed_at < 1.5, (lost, killed_at)
    phases = [p["name"] for p in rep["phases"]]
    assert phases[-1] == "safe-state" and "mission" not in phases[phases.index("safe-state"):]
    assert len(after) == 3 and all((v["armed"] and v["mode"] == "AUTO.LOITER") or not v["armed"]
                                   for v in after.values()), after
