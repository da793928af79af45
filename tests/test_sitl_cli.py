"""`mlcs sitl` as an operator uses it: fleets stop cleanly on signals, bad input is refused."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mav

from vehicle_sitl.testing.sitl_fleet import Fleet, zenoh_endpoint

pytestmark = pytest.mark.sitl   # every test here starts `mlcs sitl` processes


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_fleet_stops_cleanly_on_signal(sig):
    fleet = Fleet(count=3, speed_factor=2.0).start()
    children = _children(fleet.proc.pid)
    assert len(children) == 3, children
    fleet.proc.send_signal(sig)
    assert fleet.proc.wait(timeout=10) == 0
    # the fleet waits for its vehicles before it exits: none may be left by then
    assert all(not _alive(pid) for pid in children), "a vehicle process outlived its fleet"
    reports = [ln for ln in fleet.lines if "slow-downs); rx" in ln]
    assert len(reports) == 3, fleet.lines   # every vehicle printed its counters on the way out


@pytest.mark.timeout(30)
def test_vehicle_without_a_router_stops_at_once_and_says_so():
    """The truth publisher still retrying its router must not hold the process up on SIGTERM."""
    fleet = Fleet(count=1, speed_factor=2.0, extra=["--zenoh", zenoh_endpoint()]).start()
    time.sleep(1.5)                                   # inside a connection attempt or between two
    t0 = time.monotonic()
    fleet.proc.send_signal(signal.SIGTERM)
    assert fleet.proc.wait(timeout=10) == 0
    assert time.monotonic() - t0 < 3.0
    assert any("never reached a router, 0 published" in ln for ln in fleet.lines), fleet.lines


@pytest.mark.timeout(30)
def test_parameter_file_is_loaded(tmp_path):
    pfile = tmp_path / "vehicle.params"
    pfile.write_text("# QGC format and plain lines both work\n"
                     "1\t1\tMIS_TAKEOFF_ALT\t3.25\t9\nCOM_OBL_RC_ACT 4\n")
    fleet = Fleet(count=1, speed_factor=2.0, extra=["--params", str(pfile)]).start()
    try:
        c = fleet.client(0)
        assert c.wait("HEARTBEAT", timeout=5)
        for name, expected in (("MIS_TAKEOFF_ALT", 3.25), ("COM_OBL_RC_ACT", 4)):
            c.mav.param_request_read_send(1, 1, name.encode(), -1)
            pv = c.wait("PARAM_VALUE", lambda m, n=name: m.param_id == n, timeout=3)
            assert pv is not None
            if pv.param_type == mav.MAV_PARAM_TYPE_INT32:
                import struct
                value = struct.unpack("<i", struct.pack("<f", pv.param_value))[0]
            else:
                value = pv.param_value
            assert value == pytest.approx(expected)
        c.close()
    finally:
        fleet.stop()


@pytest.mark.parametrize("args, message", [
    (["--count", "0"], "--count must be between"),
    (["--speed-factor", "-2"], "--speed-factor must be a positive number"),
    (["--home", "47.0,8.0"], "--home"),
    (["--positions", "0,0;1"], "--positions"),
    (["--signing-key", "abcd"], "--signing-key"),
])
def test_bad_arguments_are_refused(args, message):
    r = subprocess.run([sys.executable, "-m", "vehicle_sitl", *args], capture_output=True, text=True, timeout=20)
    assert r.returncode == 2
    assert message in r.stderr


def test_bad_parameter_file_names_the_line(tmp_path):
    pfile = tmp_path / "bad.params"
    pfile.write_text("MIS_TAKEOFF_ALT 2.0\nNO_SUCH_PARAM 1\n")
    r = subprocess.run([sys.executable, "-m", "vehicle_sitl", "--instance", "0", "--params", str(pfile),
                        "--api-port", "0", "--gcs-port", "0"], capture_output=True, text=True, timeout=20)
    assert r.returncode == 2
    assert f"{pfile}:2" in r.stderr and "NO_SUCH_PARAM" in r.stderr


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False
