"""`mlcs monitor` (ground_station.cli.monitor) in its own process, watching three SITL vehicles that
`mlcs bridge` publishes on a real zenoh router: JSON lines, a stdout nobody reads, the table."""

from __future__ import annotations

import json
import time

import msgspec

from bridge.zenoh import keys, schemas
from vehicle_sitl.testing.zenoh_helpers import py


def test_monitor_json_from_another_process(flight):
    _, ep = flight
    p = py("import sys; from ground_station.cli.monitor import main; "
           f"sys.exit(main(['mlcs/uav/**', '--json', '--count', '5', '--connect', {ep!r}, '--duration', '20']))")
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 5
    for line in lines:
        rec = json.loads(line)
        assert keys.sysid_from_key(rec["key"]) in (1, 2, 3)
        if rec["schema"] is None:
            assert rec["kind"] in ("alive", "lost")
            continue
        obj = msgspec.convert(rec["data"], schemas.SCHEMAS[rec["schema"]])
        assert obj.sysid == keys.sysid_from_key(rec["key"])


def test_monitor_json_with_a_stdout_nobody_reads(flight):
    """A full stdout pipe must not stall the monitor: it ends on time and the newest lines survive."""
    _, ep = flight
    t0 = time.time()
    p = py("import sys; from ground_station.cli.monitor import main; "
           f"sys.exit(main(['mlcs/uav/**', '--json', '--connect', {ep!r}, '--duration', '3']))")
    time.sleep(5.0)                      # > 64 KiB of lines by now, none read
    assert p.poll() is None or p.returncode == 0   # blocked writing, or done
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    lines = out.strip().splitlines()
    assert len(lines) > 300
    last = [json.loads(ln) for ln in lines[-20:]]
    newest = max(r["data"]["received"] for r in last if r["schema"] == "mlcs.State/1")
    assert newest > t0 + 2.0             # samples from the end of the 3 s, not only the first 64 KiB


def test_monitor_table(flight):
    _, ep = flight
    p = py(f"import sys; from ground_station.cli.monitor import main; sys.exit(main(['--connect', {ep!r}, '--duration', '1.5']))")
    out, err = p.communicate(timeout=30)
    assert p.returncode == 0, err
    last = out.strip().split("\n\n")[-1]
    rows = [ln.split() for ln in last.splitlines()]
    ids = {r[0]: r for r in rows if r and r[0] in ("1", "2", "3")}
    assert set(ids) == {"1", "2", "3"}, out
    assert all(r[1] == "yes" for r in ids.values())
    assert ids["3"][7] == "25.00" or abs(float(ids["3"][7]) - 25.0) < 0.05
