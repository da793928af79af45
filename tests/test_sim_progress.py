"""`mlcs sim`'s progress bar (issue 12): drawn on a terminal — phase, mission time and the live
peak error after T0, ending on the report's own peak — and absent when stderr is not a terminal."""

from __future__ import annotations

import json
import os
import pty
import re
import subprocess
import sys

from vehicle_sitl.testing.zenoh_helpers import ROOT


def _sim(tmp_path, stderr) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ground_station.cli", "sim", "circle-yaw", "--duration", "20",
                             "--no-mcap", "--out", str(tmp_path)], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=stderr)


def test_progress_bar_on_a_terminal(tmp_path):
    master, slave = pty.openpty()
    p = _sim(tmp_path, slave)
    os.close(slave)
    out = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:                                   # the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.close(master)
    assert p.wait(timeout=60) == 0
    frames = out.decode().split("\r")
    bars = [f for f in frames if f.startswith("[")]
    assert bars and all("× real time" in b for b in bars), frames[:3]
    last = bars[-1]
    assert last.startswith("[" + "#" * 30 + "]"), last                       # the mission is all flown
    assert "mission   20.0 / 20 s" in last, last
    peak = float(re.search(r"peak x/y/z error\s+([\d.]+) mm", last).group(1))
    report = json.loads((tmp_path / "report.json").read_text())
    expected = 1000 * max(report["errors"][k]["peak"] for k in ("x_F", "y_F", "z_F"))
    assert abs(peak - expected) < 0.006, (peak, expected)                     # the report's, as it grew


def test_no_progress_bar_when_not_a_terminal(tmp_path):
    p = _sim(tmp_path, subprocess.PIPE)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0 and b"\r" not in err and b"real time" not in err, err
