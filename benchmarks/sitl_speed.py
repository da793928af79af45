"""Simulation cost of the SITL vehicle: steps per second in-process, real-time factor in `mlcs sitl`.

The real-time factor is what `mlcs sitl --count N` reaches at each speed factor while a client
flies it in offboard. The client behaves like our ground station: it asks for the stream rates
mlcs fly asks for, follows the vehicles' clock (a state's stamp advanced by the scaled wall time
since it came, as mlcs fly's fleet view does) and sends position, velocity and acceleration
setpoints at CLIENT_HZ of *simulation* time along a circle. Tracking in simulation time is what
"unchanged" means: when the machine cannot keep up, the client's replies arrive later in
simulation time and the vehicles' loops fall behind. A vehicle that left offboard or disarmed
(its setpoints came more than 1 s of its time apart) shows as tracking "inf".

    .venv/bin/python -m benchmarks sitl_speed [--quick] [--counts 1,3] [--speeds ...] [--idle S]
                                              [--truth off|retry|router] [--csv PATH]

--idle S: afterwards, each fleet size disarmed at x1 with no client for S seconds: CPU (% of
one core) and resident memory per vehicle, with the truth publisher off and on.
--truth: `off` runs the vehicles with --no-truth; `retry` with their truth publisher on and no
router to reach (it keeps retrying); `router` with a zenoh router in this process receiving
every truth sample (the rate it received is printed in vehicle-time Hz per vehicle).
With --csv PATH: PATH the real-time factors, PATH-idle the idle table (benchmarks.common).
"""

from __future__ import annotations

import math
import os
import select
import socket
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from pymavlink.dialects.v20 import common as mav

from benchmarks import common
from bridge.mavlink.px4 import message_interval_us
from bridge.zenoh import keys
from ground_station.fleets.mavlink.fleet import SLOW_STREAMS_HZ
from ground_station.fleets.mavlink.view import MAX_EXTRAPOLATION_S
from vehicle_sitl.control.controller import Setpoint
from vehicle_sitl.dynamics.model import hover_state
from vehicle_sitl.testing.sitl_fleet import zenoh_endpoint
from vehicle_sitl.testing.zenoh_helpers import Collector, open_router
from vehicle_sitl.vehicle import SimVehicle

RADIUS, PERIOD, ALT = 1.0, 30.0, 2.0
IN_PROCESS_TARGET = 50.0   # x real time, one vehicle in-process
IDLE_TARGET_PERCENT = 3.0  # of a core per idle vehicle
CLIENT_HZ = 50.0           # setpoints per second of simulation time
POS_VEL_ACC = 0b110000000000   # position, velocity and acceleration; ignore yaw and yaw rate


def in_process_rate(seconds: float = 20.0) -> tuple[float, float]:
    """Physics steps per wall second and real-time factor of one vehicle (model + controller)."""
    v = SimVehicle(state=hover_state(z=ALT))
    v.arm(True)
    v.setpoint = Setpoint(position=(1.0, 1.0, 2.5), yaw=0.0)
    v.step()                                  # loads the compiled physics (physics.py) before timing
    n = int(seconds * v.rates.physics_hz)
    t0 = time.perf_counter()
    for _ in range(n):
        v.step()
    wall = time.perf_counter() - t0
    return n / wall, seconds / wall


class Client:
    """A minimal MAVLink client for one vehicle: raw socket, pymavlink framing."""

    def __init__(self, port: int, sysid: int, speed: float) -> None:
        self.speed = speed
        self.rx_at = 0.0                 # monotonic time the newest LOCAL_POSITION_NED arrived
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.mav = mav.MAVLink(self, srcSystem=245, srcComponent=190)
        self.sysid = sysid
        self.peer: tuple[str, int] | None = None
        self.t_sim = 0.0
        self.pos = (0.0, 0.0, 0.0)       # NED
        self.custom_mode = 0
        self.armed = False
        self.acks: dict[int, int] = {}
        self.next_sp = 0.0

    def write(self, buf: bytes) -> None:
        if self.peer is not None:
            self.sock.sendto(buf, self.peer)

    def poll(self) -> None:
        for _ in range(500):
            try:
                data, addr = self.sock.recvfrom(4096)
            except BlockingIOError:
                return
            self.peer = addr
            for m in self.mav.parse_buffer(data) or []:
                kind = m.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self.t_sim, self.rx_at = m.time_boot_ms / 1000.0, time.monotonic()
                    self.pos = (m.x, m.y, m.z)
                elif kind == "HEARTBEAT":
                    self.custom_mode = m.custom_mode
                    self.armed = bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                elif kind == "COMMAND_ACK":
                    self.acks[m.command] = m.result

    def command(self, cmd: int, *p: float) -> None:
        params = list(p) + [0.0] * (7 - len(p))
        self.mav.command_long_send(self.sysid, 1, cmd, 0, *params)

    def reference(self, t: float):
        """Circle in NED: position, velocity, acceleration at simulation time t."""
        w = 2 * math.pi / PERIOD
        c, s = math.cos(w * t), math.sin(w * t)
        return ((RADIUS * c, RADIUS * s, -ALT), (-RADIUS * w * s, RADIUS * w * c, 0.0),
                (-RADIUS * w * w * c, -RADIUS * w * w * s, 0.0))

    def clock(self) -> float:
        """The vehicle's time now: its newest state's stamp advanced by the (scaled) wall time since
        it arrived, at most MAX_EXTRAPOLATION_S, as mlcs fly's fleet view keeps it
        (FleetView.vehicle_time): at a high speed factor the wall time a reply takes is K times
        longer in the vehicle's time."""
        return self.t_sim + min(self.speed * (time.monotonic() - self.rx_at), MAX_EXTRAPOLATION_S)

    def send_setpoint(self) -> None:
        """One setpoint per 1/CLIENT_HZ of the vehicle's time (no-op in between), for the
        vehicle's time now."""
        if self.t_sim < self.next_sp:
            return
        self.next_sp = self.t_sim + 1.0 / CLIENT_HZ
        (n, e, d), (vn, ve, vd), (an, ae, ad) = self.reference(self.clock())
        self.mav.set_position_target_local_ned_send(0, self.sysid, 1, mav.MAV_FRAME_LOCAL_NED, POS_VEL_ACC,
                                                    n, e, d, vn, ve, vd, an, ae, ad, 0, 0)


def _truth_rate(seen: Collector, count: int) -> float:
    """Truth samples received per second of vehicle time, the slowest vehicle's."""
    per: dict[int, list[float]] = {}
    for s in seen.decoded("truth"):
        per.setdefault(s.sysid, []).append(s.t)
    if len(per) < count:
        return 0.0
    return min((len(ts) - 1) / max(ts[-1] - ts[0], 1e-9) for ts in per.values())


def _tree(pid: int) -> list[int]:
    """pid and all its descendants (a `--count N` parent starts one process per vehicle)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            todo += [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            pass
    return out


def cpu_seconds(pids: list[int], process: int | str | None = None) -> float:
    """CPU seconds (user + system) these processes have used; with `process` (a pid or "self"),
    these threads of it (native ids)."""
    base = "/proc" if process is None else f"/proc/{process}/task"
    ticks = 0
    for p in pids:
        try:
            fields = Path(f"{base}/{p}/stat").read_text().rsplit(")", 1)[1].split()
            ticks += int(fields[11]) + int(fields[12])          # utime + stime
        except OSError:
            pass
    return ticks / os.sysconf("SC_CLK_TCK")


def _rss_mb(pid: int) -> float:
    text = Path(f"/proc/{pid}/status").read_text()
    return int(next(ln.split()[1] for ln in text.splitlines() if ln.startswith("VmRSS"))) / 1024


def idle(count: int, seconds: float, truth: bool) -> tuple[float, float]:
    """(CPU % of one core, resident MB) per vehicle of `count` disarmed vehicles at x1 with no
    client, measured over `seconds` after a 5 s settling (start-up and the compiled physics'
    loading excluded)."""
    with common.sitl_fleet(count, 1.0, truth=truth) as (fleet, _):
        time.sleep(5.0)
        vehicles = [p for p in _tree(fleet.proc.pid) if count == 1 or p != fleet.proc.pid]
        c0, w0 = cpu_seconds(vehicles), time.monotonic()
        time.sleep(seconds)
        cpu = (cpu_seconds(vehicles) - c0) / (time.monotonic() - w0)
        return 100.0 * cpu / count, sum(_rss_mb(p) for p in vehicles) / count


def fly(count: int, speed: float, track_s: float, truth: str = "off") -> tuple[float, float, float | None]:
    """(achieved real-time factor, worst vehicle's RMS tracking error in m, truth Hz received
    or None) for one run."""
    with ExitStack() as stack:
        seen = None
        ep = zenoh_endpoint() if truth != "off" else None
        if truth == "router":                         # listening before the vehicles start
            router, _ = open_router(ep)
            stack.callback(router.close)
            seen = Collector()
            router.declare_subscriber(keys.SIM_TRUTH_ALL, seen)
        fleet, _ = stack.enter_context(common.sitl_fleet(count, speed, truth=truth != "off", endpoint=ep))
        clients = [Client(fleet.api_remote_port(i), i + 1, speed) for i in range(count)]
        for c in clients:
            stack.callback(c.sock.close)
        rtf, rms = _track(clients, speed, track_s)
        return rtf, rms, (_truth_rate(seen, count) if seen is not None else None)


def _track(clients: list[Client], speed: float, track_s: float) -> tuple[float, float]:
    """Fly the clients' vehicles into offboard and along the circle: (real-time factor reached,
    worst RMS tracking error, m; inf when a vehicle fell out of offboard or disarmed)."""
    def pump(wall_s: float, each=None) -> None:
        end = time.monotonic() + wall_s
        while time.monotonic() < end:
            select.select([c.sock for c in clients], [], [], 0.002)
            for c in clients:
                c.poll()
                if each is not None:
                    each(c)
    pump(1.5 / speed + 1.0)                       # health warm-up and first heartbeats
    for c in clients:                             # the stream rates mlcs fly asks for
        for msg_id, hz in SLOW_STREAMS_HZ.items():
            c.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, message_interval_us(hz))
    for c in clients:
        c.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    # Waits scale with the speed factor: an armed vehicle that idles on the ground for
    # COM_DISARM_PRFLT (10 s of vehicle time) disarms itself, as PX4 does.
    pump(0.2 / speed + 0.05)
    pump(0.5 / speed + 0.05, lambda c: c.send_setpoint())   # stream before entering offboard
    for c in clients:
        c.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    pump(15.0 / speed + 0.5, lambda c: c.send_setpoint())  # climb and converge onto the circle
    errs: list[list[float]] = [[] for _ in clients]
    t_start = [c.t_sim for c in clients]
    wall0 = time.monotonic()

    def track(c: Client) -> None:
        if c.t_sim >= c.next_sp:
            (n, e, d), _, _ = c.reference(c.t_sim)
            errs[c.sysid - 1].append(math.dist((n, e, d), c.pos))
        c.send_setpoint()
    pump(track_s / speed, track)
    wall = time.monotonic() - wall0
    rtf = min(c.t_sim - t0 for c, t0 in zip(clients, t_start)) / wall
    rms = max(math.sqrt(sum(x * x for x in e) / max(1, len(e))) for e in errs)
    if any(c.custom_mode != (6 << 16) or not c.armed for c in clients):
        rms = math.inf                            # a vehicle fell out of offboard or disarmed
    return rtf, rms


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(__file__, __doc__)
    ap.add_argument("--quick", action="store_true", help="fewer speed factors, shorter runs")
    ap.add_argument("--speeds", default=None, help="comma-separated speed factors to run")
    ap.add_argument("--counts", default="1,3", help="comma-separated fleet sizes to run")
    ap.add_argument("--idle", type=float, default=20.0,
                    help="seconds to measure idle vehicles' CPU and memory over (0: not measured)")
    ap.add_argument("--truth", choices=("off", "retry", "router"), default="off",
                    help="the vehicles' ground-truth publisher: off, on without a router, on with one")
    a = ap.parse_args(argv)
    speeds = [int(k) for k in a.speeds.split(",")] if a.speeds else ([1, 5, 10] if a.quick else [1, 2, 5, 10, 20, 40])
    track_s = 20.0 if a.quick else 40.0
    with common.start(a) as run:
        print("running one vehicle in-process ...", file=sys.stderr, flush=True)
        steps, rtf = in_process_rate(10.0 if a.quick else 30.0)
        print(f"in-process, one vehicle (model + firmware + controller, 200 Hz physics): "
              f"{steps:,.0f} steps/s = {rtf:.0f}x real time (target >= {IN_PROCESS_TARGET:g}x)\n")
        table = common.Table("rtf", ["vehicles", "speed factor", "real-time factor reached",
                                     "RMS tracking error (sim time)", "vs x1", "truth received"],
                             title=f"truth publisher: {a.truth}", live=True)
        for count in (int(n) for n in a.counts.split(",")):
            base = None
            for k in speeds:
                print(f"running {count} mlcs sitl at x{k} for {track_s:g} s of vehicle time ...", file=sys.stderr,
                      flush=True)
                reached, rms, hz = fly(count, float(k), track_s, a.truth)
                base = rms if base is None else base
                table.add(count, k, f"{reached:.2f}", f"{rms * 1000:.1f} mm", f"{rms / base:.2f}",
                          "—" if hz is None else f"{hz:.1f} Hz")
        run.show(table)
        if a.idle > 0:
            idle_table = common.Table("idle", ["vehicles", "truth publisher", "CPU (% of a core)", "resident memory"],
                                      live=True, title=f"\nidle at x1 (disarmed, no client), per vehicle over "
                                                       f"{a.idle:g} s; target <= {IDLE_TARGET_PERCENT:g} % of a core")
            for count in (int(n) for n in a.counts.split(",")):
                for truth in (False, True):
                    print(f"measuring {count} idle mlcs sitl ...", file=sys.stderr, flush=True)
                    cpu, rss = idle(count, a.idle, truth)
                    idle_table.add(count, "on, no router" if truth else "off", f"{cpu:.2f} %", f"{rss:.0f} MB")
            run.show(idle_table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
