"""Real PX4 SITL with its built-in SIH simulator as a development peer (`mlcs px4-sih`).

The ground station must hold against the real autopilot, not only against our own vehicles, so
this starts N PX4 SITL instances from a PX4-Autopilot build the user points at (PX4_DIR) the way
PX4's own multi-vehicle scripts lay them out: instance i is sysid i+1, its API link sends from
127.0.0.1:14580+i to 14540+i (`udpin://127.0.0.1:14540+i` for `mlcs fly`), its GCS link from
18570+i to 14550. Each instance gets a fresh working directory (no parameters or dataman from a
previous run), a home SPACING metres east of the last like `mlcs sitl`, and its own process
group, so stopping kills exactly what was started. A PX4 that binds a MAVLink socket anywhere
but loopback (unpatched: INADDR_ANY, and it adopts any sender as its partner) is refused.

SIH sends its true state as HIL_STATE_QUATERNION to 127.0.0.1:19410+i; `SihRelay` republishes
it as mlcs/sim/<id>/truth so a flight is judged on ground truth, as with `mlcs sitl`. Navigation
is SIH's GPS (PX4's default EKF2 set-up) or, with `navigation="mocap"`, a motion-capture system
the relay makes of the same truth (EKF2 on external vision only: NAVIGATION_PARAMS).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bridge.mavlink.frames import ned_to_geodetic
from bridge.mavlink.px4 import SITL_HOME
from vehicle_sitl.cli import parse_positions
from vehicle_sitl.control.sensors import PRESETS
from vehicle_sitl.peer import PeerInstance, die_with_parent, log_tail, name_value, serve, stop_instances, udp_binds
from vehicle_sitl.px4.sih_relay import SIH_LINK_BASE, SihRelay

PX4_DIR_ENV = "PX4_DIR"
BINARY = Path("build/px4_sitl_default/bin/px4")
ETC = Path("build/px4_sitl_default/etc")
AIRFRAME = "10040"                  # sihsim_quadx
API_LOCAL_BASE = 14580
GCS_LOCAL_BASE = 18570
LOCAL_PORT_BASES = (API_LOCAL_BASE, GCS_LOCAL_BASE, 14280, 13030, SIH_LINK_BASE)   # px4-rc.mavlink's binds
MAX_INSTANCES = 10                  # PX4 shares API ports beyond ten instances
READY_LINE = "Ready for takeoff!"   # commander, once the pre-arm checks first pass
DEFAULT_SPACING_M = 3.0             # as `mlcs sitl`
DEFAULT_PARAMS = {
    "SDLOG_BACKEND": "0",     # no ULog files (SDLOG_MODE=-1 does not stop them in v1.17)
    "COM_OBL_RC_ACT": "5",    # offboard loss: hold, as `mlcs sitl` (PX4's 0, position mode, is refused by mlcs check)
}
# EKF2 on external vision alone, as a mocap lab flies PX4 (PX4 docs: "Using Vision or Motion
# Capture Systems"): EV position, velocity and yaw fused (EV_CTRL 15) and EV the height reference;
# GPS, magnetometer, barometer and range finder off, so nothing outside the lab's frame pulls.
# The EV noise floors (defaults 0.1 m, 0.1 m/s, 0.05 rad) down to a mocap's: on PX4 SIH hovering
# that brought EKF2's error against the truth down on every axis (benchmarks/px4_hover.py measures it).
NAVIGATION_PARAMS = {
    "gps": {},
    "mocap": {"EKF2_EV_CTRL": "15", "EKF2_HGT_REF": "3", "EKF2_GPS_CTRL": "0", "EKF2_MAG_TYPE": "5",
              "EKF2_BARO_CTRL": "0", "EKF2_RNG_CTRL": "0", "EKF2_EVP_NOISE": "0.005", "EKF2_EVV_NOISE": "0.02",
              "EKF2_EVA_NOISE": "0.01"},
}
# SIH adds white noise to its IMU (armed: accel 0.5/1.7/1.4 m/s², gyro 0.14/0.07/0.03 rad/s per
# body axis, from a fixed-wing aerobatics study), enough to make PX4 wander visibly while it holds a
# point. Upstream SIH has no setting for it; a build carrying the diagnosis patch in docs/guide/real-drones.md scales
# it from this variable, so a run can show how much of a result is SIH's IMU (benchmarks.px4_hover).
IMU_NOISE_ENV = "MLCS_SIH_IMU_NOISE_SCALE"
START_TIMEOUT_S = 60.0


class Px4SihError(RuntimeError):
    """PX4 could not be started as asked: the message says why and what to do."""


def px4_dir(explicit: str | os.PathLike | None = None) -> Path:
    """The PX4-Autopilot build to run: `explicit`, else $PX4_DIR; refused without a built binary."""
    where = explicit if explicit is not None else os.environ.get(PX4_DIR_ENV)
    if not where:
        raise Px4SihError(f"set {PX4_DIR_ENV} to a PX4-Autopilot tree built with `make px4_sitl_default` "
                          "(docs/guide/real-drones.md)")
    root = Path(where).expanduser().resolve()
    if not (root / BINARY).is_file():
        raise Px4SihError(f"{root / BINARY} not found: build PX4 there with `make px4_sitl_default`")
    return root


def scales_imu_noise(root: Path) -> bool:
    """Whether the PX4 build under `root` reads IMU_NOISE_ENV (carries the SIH noise patch)."""
    try:
        return IMU_NOISE_ENV.encode() in (root / BINARY).read_bytes()
    except OSError:
        return False


def _udp_port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def home_of(home: tuple[float, float, float], east: float, north: float) -> tuple[float, float, float]:
    """The geodetic point `east`, `north` m from `home`, rounded to float32 as SIH's SIH_LOC_LAT0/
    LON0/H0 parameters hold it, so that truth's origin is SIH's exactly."""
    return tuple(float(np.float32(v)) for v in ned_to_geodetic(north, east, 0.0, *home))


@dataclass
class Px4SihFleet:
    """N PX4 SIH instances: `start()` launches them and waits until each is ready to arm,
    `stop()` ends every process it started and removes their working directories."""

    count: int
    root: Path
    home: tuple[float, float, float] = SITL_HOME
    spacing_m: float = DEFAULT_SPACING_M
    positions: list[tuple[float, float]] | None = None     # (east, north) m of each home; else spacing
    speed_factor: float = 1.0
    params: dict[str, str] = field(default_factory=dict)
    truth_endpoint: str | None = None       # zenoh router for mlcs/sim/<id>/truth; None: no truth
    truth: bool = False
    navigation: str = "gps"                 # NAVIGATION_PARAMS: SIH's GPS, or mocap from SIH's truth
    imu_noise_scale: float = 1.0            # SIH's IMU noise × this (IMU_NOISE_ENV; needs the patched build)
    instances: list[PeerInstance] = field(default_factory=list)
    _base: Path | None = None
    _relay: SihRelay | None = None

    def check(self) -> None:
        """Refuse before starting anything: a bad count or speed, or a PX4 port already taken."""
        if not 1 <= self.count <= MAX_INSTANCES:
            raise Px4SihError(f"--count must be 1..{MAX_INSTANCES} (PX4 shares its API ports beyond that)")
        if self.positions is not None and len(self.positions) < self.count:
            raise Px4SihError(f"--positions has {len(self.positions)} entries for {self.count} instances")
        if self.navigation not in NAVIGATION_PARAMS:
            raise Px4SihError(f"navigation must be one of {', '.join(NAVIGATION_PARAMS)}, not {self.navigation!r}")
        if not (self.speed_factor > 0 and math.isfinite(self.speed_factor)):
            raise Px4SihError("--speed-factor must be a positive number")
        if not (self.imu_noise_scale > 0 and math.isfinite(self.imu_noise_scale)):
            raise Px4SihError("--imu-noise-scale must be a positive number (at 0 PX4 takes its IMU, whose "
                              "readings never change, for a stale sensor and will not arm)")
        if self.imu_noise_scale != 1.0 and not scales_imu_noise(self.root):
            raise Px4SihError(f"--imu-noise-scale needs a PX4 build with the SIH noise patch (docs/guide/real-drones.md, "
                              f"'SIH's IMU noise'); {self.root / BINARY} does not read {IMU_NOISE_ENV}")
        for i in range(self.count):
            for base in LOCAL_PORT_BASES:
                if _udp_port_taken(base + i):
                    raise Px4SihError(f"UDP port {base + i} (PX4 instance {i}) is in use: another PX4 or "
                                      "mlcs px4-sih is running; stop it first")

    def start(self, timeout_s: float = START_TIMEOUT_S) -> Px4SihFleet:
        self.check()
        self._base = Path(tempfile.mkdtemp(prefix="mlcs-px4-sih-"))
        try:
            for i in range(self.count):
                self.instances.append(self._launch(i))
            if self.truth or self.navigation == "mocap":     # mocap: PX4 is not ready before it navigates
                self._relay = SihRelay([(inst.sysid, inst.home) for inst in self.instances], self.truth_endpoint,
                                       self.speed_factor, truth=self.truth,
                                       mocap_noise_m=PRESETS["mocap"].horizontal.noise_m
                                       if self.navigation == "mocap" else None)
            self._wait_ready(timeout_s)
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
        home = home_of(self.home, east, north)
        env = {**os.environ, "PX4_SYS_AUTOSTART": AIRFRAME, "PX4_SIM_MODEL": "sihsim_quadx",
               "PX4_SIMULATOR": "sihsim", "PX4_HOME_LAT": repr(home[0]), "PX4_HOME_LON": repr(home[1]),
               "PX4_HOME_ALT": repr(home[2]), "PX4_SIM_SPEED_FACTOR": f"{self.speed_factor:g}"}
        env.pop(IMU_NOISE_ENV, None)              # only what this fleet was asked for reaches SIH
        if self.imu_noise_scale != 1.0:
            env[IMU_NOISE_ENV] = repr(self.imu_noise_scale)
        params = {**DEFAULT_PARAMS, **NAVIGATION_PARAMS[self.navigation], **self.params}
        env.update({f"PX4_PARAM_{k}": str(v) for k, v in params.items()})
        log_path = workdir / "px4.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen([str(self.root / BINARY), "-i", str(i), "-d", str(self.root / ETC)],
                                    cwd=workdir, env=env, stdin=subprocess.DEVNULL, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=die_with_parent)
        return PeerInstance(instance=i, home=home, workdir=workdir, process=proc, log_path=log_path)

    def _wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for inst in self.instances:
                if inst.process.poll() is not None:
                    raise Px4SihError(f"PX4 instance {inst.instance} exited ({inst.process.returncode}):\n"
                                      + log_tail(inst.log_text()))
                inst.ready = inst.ready or READY_LINE in inst.log_text()
            if all(inst.ready for inst in self.instances):
                return
            time.sleep(0.2)
        late = [inst for inst in self.instances if not inst.ready]
        raise Px4SihError(f"PX4 instance {late[0].instance} not ready for take-off in {timeout_s:g} s:\n"
                          + log_tail(late[0].log_text()))

    @staticmethod
    def _check_loopback(inst: PeerInstance) -> None:
        outside = [(a, p) for a, p in udp_binds(inst.process.pid) if not a.startswith("127.")]
        if outside:
            raise Px4SihError(f"PX4 instance {inst.instance} binds {outside[0][0]}:{outside[0][1]}, not loopback: "
                              "apply the loopback patch to mavlink_main.cpp (docs/guide/real-drones.md) and rebuild")

    def stop(self) -> None:
        """SIGTERM each process group started, SIGKILL what is left after STOP_TIMEOUT_S, remove the
        working directories. Safe to call twice."""
        if self._relay is not None:
            self._relay.close()
            self._relay = None
        stop_instances(self.instances)
        if self._base is not None:
            shutil.rmtree(self._base, ignore_errors=True)
            self._base = None

    def __enter__(self) -> Px4SihFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs px4-sih", description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=3, help="PX4 instances (sysid 1..N), default 3")
    p.add_argument("--px4-dir", default=None, help=f"the PX4-Autopilot build (default: ${PX4_DIR_ENV})")
    p.add_argument("--spacing", type=float, default=DEFAULT_SPACING_M,
                   help="homes: instance i at i*SPACING m east of PX4's default home, as mlcs sitl")
    p.add_argument("--positions", type=parse_positions, default=None, metavar="E,N;E,N;...",
                   help="each instance's home (m east, north of PX4's default home), overrides --spacing")
    p.add_argument("--speed-factor", type=float, default=1.0, help="PX4_SIM_SPEED_FACTOR")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="a PX4 parameter at start (PX4_PARAM_<NAME>), repeatable")
    p.add_argument("--truth", action="store_true", help="publish SIH's true state on mlcs/sim/<id>/truth")
    p.add_argument("--navigation", choices=tuple(NAVIGATION_PARAMS), default="gps",
                   help="EKF2 on SIH's GPS (PX4's default), or on a motion-capture system made of SIH's truth "
                        "(1 mm noise, as mlcs sitl --sensors mocap)")
    p.add_argument("--imu-noise-scale", type=float, default=1.0,
                   help=f"SIH's IMU noise times this (default 1, upstream SIH); needs a build with docs/guide/real-drones.md's "
                        f"SIH noise patch ({IMU_NOISE_ENV})")
    p.add_argument("--connect", default=None, help="zenoh router for --truth (default tcp/127.0.0.1:7447)")
    a = p.parse_args(argv)
    try:
        params = dict(name_value(t) for t in a.param)
        fleet = Px4SihFleet(count=a.count, root=px4_dir(a.px4_dir), spacing_m=a.spacing, positions=a.positions,
                            speed_factor=a.speed_factor, params=params, truth=a.truth,
                            truth_endpoint=a.connect, navigation=a.navigation, imu_noise_scale=a.imu_noise_scale)
        fleet.start()
    except (Px4SihError, ValueError) as e:
        print(f"mlcs px4-sih: {e}", file=sys.stderr)
        return 2
    try:
        return serve("mlcs px4-sih", "PX4", fleet.instances)
    finally:
        fleet.stop()

