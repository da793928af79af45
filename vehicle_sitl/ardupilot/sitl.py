"""Real ArduCopter SITL as a development peer (`mlcs ardupilot-sitl`), beside `mlcs px4-sih`.

The ground station must hold against the second large MAVLink autopilot family too, so this
starts N ArduCopter SITL instances from a build the user points at (AP_DIR, built as
../shared/ardupilot-sitl.md or ArduPilot's docs say: `./waf configure --board sitl && ./waf copter`)
the way ArduPilot's own `sim_vehicle.py` lays them out: instance i is `-I i` with sysid i+1, in a
fresh working directory of its own (`-w`: no eeprom.bin, logs or terrain from a previous run),
with the built-in quad (`--model +`, ArduPilot's copter defaults) and a home SPACING metres east
of the last, like `mlcs sitl`. Its one MAVLink port is a UDP client that sends from loopback to
127.0.0.1:14540+i (`udpin://127.0.0.1:14540+i` for `mlcs fly`); SERIAL1/2, TCP listeners on
0.0.0.0 by default, are off. The only other socket it opens is ArduPilot's RC-input UDP port
(5501+10·i on 0.0.0.0, hard-coded, not MAVLink). An instance is ready once its SYS_STATUS
reports the pre-arm checks passing; each has its own process group, so stopping kills exactly
what was started.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from bridge.mavlink.dialect import mavlink, mavutil
from bridge.mavlink.frames import ned_to_geodetic
from bridge.mavlink.px4 import SITL_HOME
from vehicle_sitl.cli import parse_positions
from vehicle_sitl.peer import (
    API_REMOTE_BASE,
    PeerInstance,
    die_with_parent,
    log_tail,
    name_value,
    serve,
    stop_instances,
    udp_binds,
)

AP_DIR_ENV = "AP_DIR"
BINARY = Path("build/sitl/bin/arducopter")
COPTER_DEFAULTS = Path("Tools/autotest/default_params/copter.parm")
RC_IN_BASE = 5501                   # ArduPilot's RC-input UDP port, +10 per instance (not MAVLink)
MAX_INSTANCES = 10
DEFAULT_SPACING_M = 3.0             # as `mlcs sitl`
START_TIMEOUT_S = 120.0             # wall s for every instance's pre-arm checks to pass (EKF3 on GPS)
PREARM = mavlink.MAV_SYS_STATUS_PREARM_CHECK
ASK_EVERY_S = 2.0                   # wall s between asks for SYS_STATUS while it does not come
SYS_STATUS_INTERVAL_US = 500_000    # 2 Hz, as mlcs fly asks for it


class ArduPilotSitlError(RuntimeError):
    """ArduCopter could not be started as asked: the message says why and what to do."""


def ap_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The ArduPilot build to run: `explicit`, else $AP_DIR; refused without a built arducopter."""
    where = explicit if explicit is not None else os.environ.get(AP_DIR_ENV)
    if not where:
        raise ArduPilotSitlError(f"set {AP_DIR_ENV} to an ArduPilot tree built with `./waf configure --board sitl "
                                 "&& ./waf copter` (docs/guide/real-drones.md)")
    root = Path(where).expanduser().resolve()
    if not (root / BINARY).is_file():
        raise ArduPilotSitlError(f"{root / BINARY} not found: build ArduCopter SITL there with "
                                 "`./waf configure --board sitl && ./waf copter`")
    return root


@dataclass
class ArduCopterSitlFleet:
    """N ArduCopter SITL instances: `start()` launches them and waits until each one's pre-arm
    checks pass, `stop()` ends every process it started and removes their working directories."""

    count: int
    root: Path
    home: tuple[float, float, float] = SITL_HOME
    spacing_m: float = DEFAULT_SPACING_M
    positions: list[tuple[float, float]] | None = None     # (east, north) m of each home; else spacing
    speed_factor: float = 1.0
    params: dict[str, str] = field(default_factory=dict)
    instances: list[PeerInstance] = field(default_factory=list)
    _base: Path | None = None

    def check(self) -> None:
        """Refuse before starting anything: a bad count, speed or positions."""
        if not 1 <= self.count <= MAX_INSTANCES:
            raise ArduPilotSitlError(f"--count must be 1..{MAX_INSTANCES}")
        if self.positions is not None and len(self.positions) < self.count:
            raise ArduPilotSitlError(f"--positions has {len(self.positions)} entries for {self.count} instances")
        if not (self.speed_factor > 0 and math.isfinite(self.speed_factor)):
            raise ArduPilotSitlError("--speed-factor must be a positive number")

    def start(self, timeout_s: float = START_TIMEOUT_S) -> ArduCopterSitlFleet:
        self.check()
        self._base = Path(tempfile.mkdtemp(prefix="mlcs-ardupilot-sitl-"))
        try:
            watchers = [self._watch_ready(i) for i in range(self.count)]      # bound before anything sends
            for i in range(self.count):
                self.instances.append(self._launch(i))
            self._wait_ready(watchers, timeout_s)
            for inst in self.instances:
                self._check_loopback(inst)
        except BaseException:
            self.stop()
            raise
        return self

    def _launch(self, i: int) -> PeerInstance:
        assert self._base is not None
        workdir = self._base / str(i)
        workdir.mkdir()
        east, north = self.positions[i] if self.positions is not None else (i * self.spacing_m, 0.0)
        home = ned_to_geodetic(north, east, 0.0, *self.home)    # given in full: --home is text
        defaults = [str(self.root / COPTER_DEFAULTS)]
        if self.params:
            extra = workdir / "mlcs.parm"
            extra.write_text("".join(f"{k} {v}\n" for k, v in self.params.items()), encoding="utf-8")
            defaults.append(str(extra))
        cmd = [str(self.root / BINARY), "-w", "--model", "+", "--speedup", f"{self.speed_factor:g}",
               "--defaults", ",".join(defaults), "-I", str(i), "--sysid", str(i + 1),
               "--home", f"{home[0]!r},{home[1]!r},{home[2]!r},0",
               "--serial0", f"udpclient:127.0.0.1:{API_REMOTE_BASE + i}", "--serial1", "none", "--serial2", "none"]
        log_path = workdir / "arducopter.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(cmd, cwd=workdir, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True, preexec_fn=die_with_parent)
        return PeerInstance(instance=i, home=home, workdir=workdir, process=proc, log_path=log_path)

    @staticmethod
    def _watch_ready(i: int):
        """A listener on instance i's MAVLink port until it is ready (closed then: the port is
        the ground station's)."""
        try:
            return mavutil.mavlink_connection(f"udpin:127.0.0.1:{API_REMOTE_BASE + i}", source_system=254)
        except OSError as e:
            raise ArduPilotSitlError(f"UDP port {API_REMOTE_BASE + i} (instance {i}) is in use: another "
                                     f"autopilot or ground station is on it; stop it first ({e})") from None

    def _wait_ready(self, watchers: list, timeout_s: float) -> None:
        """Until every instance's SYS_STATUS says its pre-arm checks pass. ArduCopter streams
        nothing but HEARTBEAT to a port no GCS has asked, so SYS_STATUS is asked for (MAVLink's
        SET_MESSAGE_INTERVAL, as any GCS does) once it is heard, again every ASK_EVERY_S."""
        deadline = time.monotonic() + timeout_s
        asked = [-math.inf] * len(watchers)
        try:
            while time.monotonic() < deadline and not all(inst.ready for inst in self.instances):
                for k, (inst, conn) in enumerate(zip(self.instances, watchers)):
                    if inst.process.poll() is not None:
                        raise ArduPilotSitlError(f"ArduCopter instance {inst.instance} exited "
                                                 f"({inst.process.returncode}):\n" + log_tail(inst.log_text()))
                    m = conn.recv_match(type=["HEARTBEAT", "SYS_STATUS"], blocking=True, timeout=0.05)
                    if m is None or inst.ready or m.get_srcSystem() != inst.sysid:
                        continue
                    if m.get_type() == "SYS_STATUS":
                        inst.ready = bool(m.onboard_control_sensors_health & PREARM)
                    elif time.monotonic() - asked[k] >= ASK_EVERY_S:
                        asked[k] = time.monotonic()
                        conn.mav.command_long_send(inst.sysid, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                   mavlink.MAVLINK_MSG_ID_SYS_STATUS, SYS_STATUS_INTERVAL_US,
                                                   0, 0, 0, 0, 0)
        finally:
            for conn in watchers:
                conn.close()
        late = [inst for inst in self.instances if not inst.ready]
        if late:
            raise ArduPilotSitlError(f"ArduCopter instance {late[0].instance} did not pass its pre-arm checks in "
                                     f"{timeout_s:g} s:\n" + log_tail(late[0].log_text()))

    @staticmethod
    def _check_loopback(inst: PeerInstance) -> None:
        rc_in = RC_IN_BASE + 10 * inst.instance
        outside = [(a, p) for a, p in udp_binds(inst.process.pid) if not a.startswith("127.") and p != rc_in]
        if outside:
            raise ArduPilotSitlError(f"ArduCopter instance {inst.instance} binds {outside[0][0]}:{outside[0][1]}, "
                                     "not loopback")

    def stop(self) -> None:
        """SIGTERM each process group started, SIGKILL what is left after STOP_TIMEOUT_S, remove the
        working directories. Safe to call twice."""
        stop_instances(self.instances)
        if self._base is not None:
            shutil.rmtree(self._base, ignore_errors=True)
            self._base = None

    def __enter__(self) -> ArduCopterSitlFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs ardupilot-sitl", description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=3, help="ArduCopter instances (sysid 1..N), default 3")
    p.add_argument("--ap-dir", default=None, help=f"the ArduPilot build (default: ${AP_DIR_ENV})")
    p.add_argument("--spacing", type=float, default=DEFAULT_SPACING_M,
                   help="homes: instance i at i*SPACING m east of the default home, as mlcs sitl")
    p.add_argument("--positions", type=parse_positions, default=None, metavar="E,N;E,N;...",
                   help="each instance's home (m east, north of the default home), overrides --spacing")
    p.add_argument("--speed-factor", type=float, default=1.0, help="ArduPilot's --speedup")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="an ArduPilot parameter default at start (a defaults file after copter.parm), repeatable")
    a = p.parse_args(argv)
    try:
        params = dict(name_value(t) for t in a.param)
        fleet = ArduCopterSitlFleet(count=a.count, root=ap_dir(a.ap_dir), spacing_m=a.spacing, positions=a.positions,
                                    speed_factor=a.speed_factor, params=params)
        fleet.start()
    except (ArduPilotSitlError, ValueError) as e:
        print(f"mlcs ardupilot-sitl: {e}", file=sys.stderr)
        return 2
    try:
        return serve("mlcs ardupilot-sitl", "ArduCopter", fleet.instances)
    finally:
        fleet.stop()
