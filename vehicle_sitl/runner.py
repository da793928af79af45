"""One SITL vehicle process: the simulation loop that ties clock, vehicle, commander and links.

Single-threaded on purpose: physics, commander and MAVLink I/O interleave in one loop, so
every message is handled at a well-defined simulation time and nothing races.
"""

from __future__ import annotations

import select
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from bridge.link_impairment import ImpairedLine, Impairment
from bridge.zenoh import schemas
from vehicle_sitl.autopilot.commander import Commander, Home
from vehicle_sitl.autopilot.params import Params
from vehicle_sitl.clock import SimClock
from vehicle_sitl.control.controller import DEFAULT_GAINS
from vehicle_sitl.control.sensors import sensor_preset
from vehicle_sitl.dynamics.model import ArDroneParams, ModelError, State, model_error_percent, vehicle_wind, with_drag
from vehicle_sitl.mavlink.link import UdpLink
from vehicle_sitl.mavlink.server import MavlinkServer
from vehicle_sitl.mavlink.streams import NORMAL_RATES_HZ, ONBOARD_RATES_HZ, StreamSchedule, Telemetry
from vehicle_sitl.truth import TRUTH_EVERY, TruthPublisher
from vehicle_sitl.vehicle import Rates, SimVehicle, warm_up

COMMANDER_EVERY = 4          # physics steps per commander update (50 Hz at 200 Hz physics)
MAX_CATCHUP_STEPS = 20       # at most this many steps before servicing the sockets again
# After a stall (the process was descheduled), at most this much simulation time is run in a
# burst to catch up; beyond it simulation time slows down instead. A longer burst would pass
# COM_OF_LOSS_T of vehicle time in a few wall milliseconds, with no chance for any client to
# send a setpoint in it (PX4's lockstep SITL has the same guarantee).
MAX_BURST_SIM_S = 0.1
GUST_TAU_S = 2.0             # time constant of the Gauss-Markov gusts, as mlcs sim's default


@dataclass
class VehicleConfig:
    """Everything one vehicle process needs; ports already include the instance offset."""

    instance: int
    home: Home
    yaw_enu: float = 1.5707963267948966   # facing north, like PX4 SITL
    speed_factor: float = 1.0
    host: str = "127.0.0.1"                # the links bind here ...
    partner: str = "127.0.0.1"             # ... and send here (the ground station's host)
    api_port: int = 14580
    api_remote_port: int = 14540
    gcs_port: int = 18570
    gcs_remote_port: int = 14550
    wind_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_sigma: float = 0.0
    seed: int = 0                          # the fleet's seed: each vehicle draws its own stream from it
    observer: bool = True                  # the controller's disturbance observer (vehicle_sitl.dynamics.disturbance)
    link: Impairment = Impairment()        # every MAVLink message, both ways, in vehicle time (--link-*)
    shared_gusts: bool = False
    turbulence: str = "none"
    drag: float = 0.0
    params_file: Path | None = None
    signing_key: bytes | None = None
    sensors: str = "ideal"          # sensor preset (vehicle_sitl.control.sensors), seeded with `seed`
    model_error_pct: float | None = None   # ± of the plant's errors (vehicle_sitl.dynamics.model.model_error_percent)
    truth: bool = False                   # publish mlcs/sim/<id>/truth (mlcs sitl: on unless --no-truth)
    zenoh_endpoint: str | None = None     # its router (None: MLCS_ZENOH_ENDPOINT or the default)

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def sensor_seed(self) -> int:
        """Vehicle i's sensor errors: the fleet's seed + i, as vehicle i + 1 in `mlcs sim`."""
        return self.seed + self.instance

    @property
    def model_error(self) -> ModelError:
        """The plant this vehicle flies, drawn as vehicle i + 1 of `mlcs sim` draws it."""
        percent = model_error_percent(self.model_error_pct, sensor_preset(self.sensors).ideal)
        return ModelError.drawn(percent, self.sensor_seed)


class VehicleProcess:
    """Builds the vehicle and its links from a config and runs the loop until told to stop."""

    def __init__(self, cfg: VehicleConfig) -> None:
        warm_up()           # compiled before the clock starts and the links open
        self.cfg = cfg
        params = Params(cfg.sysid)
        if cfg.params_file is not None:
            params.load_file(cfg.params_file)
        model = with_drag(ArDroneParams(), cfg.drag)
        rates = Rates()
        wind = vehicle_wind(cfg.seed, cfg.sysid, cfg.shared_gusts, cfg.wind_mean, cfg.gust_sigma, GUST_TAU_S,
                            cfg.turbulence, rates.physics_dt)
        gains = DEFAULT_GAINS if cfg.observer else replace(DEFAULT_GAINS, disturbance_tau_s=0.0)
        self.vehicle = SimVehicle(state=State(psi=cfg.yaw_enu), params=model, rates=rates, wind=wind, gains=gains,
                                  sensors=sensor_preset(cfg.sensors), sensor_seed=cfg.sensor_seed,
                                  model_error=cfg.model_error)
        self.commander = Commander(self.vehicle, params, cfg.home)
        self.telemetry = Telemetry(self.commander, cfg.sysid)
        self.server = MavlinkServer(self.commander, self.telemetry, cfg.sysid)
        self.impaired: dict[str, ImpairedLine] = {}     # direction -> its line, for the report
        self.api = UdpLink("api", (cfg.host, cfg.api_port), (cfg.partner, cfg.api_remote_port),
                           cfg.sysid, signing_key=cfg.signing_key, delay=self._delay_line("api-out"))
        self.gcs = UdpLink("gcs", (cfg.host, cfg.gcs_port), (cfg.partner, cfg.gcs_remote_port),
                           cfg.sysid, signing_key=cfg.signing_key, delay=self._delay_line("gcs-out"))
        self.links = [(self.api, StreamSchedule(self.telemetry, ONBOARD_RATES_HZ)),
                      (self.gcs, StreamSchedule(self.telemetry, NORMAL_RATES_HZ))]
        self._inbound = self._delay_line("in")     # what clients send waits for it before it is handled
        self.clock = SimClock(cfg.speed_factor)
        h = cfg.home
        self.truth = TruthPublisher(cfg.sysid, (h.lat_deg, h.lon_deg, h.alt_m), cfg.zenoh_endpoint,
                                    self._conditions()) if cfg.truth else None
        self._steps = 0
        self.handler_errors = 0

    def _conditions(self) -> schemas.SimConditions:
        """What this vehicle simulates, for the ground station's run folder (mlcs/sim/<id>/conditions)."""
        c = self.cfg
        return schemas.SimConditions(sysid=c.sysid, speed_factor=c.speed_factor, sensors=c.sensors,
                                wind_mean=tuple(c.wind_mean), gust_sigma=c.gust_sigma, turbulence=c.turbulence,
                                shared_gusts=c.shared_gusts, drag_kg_s=c.drag, observer=c.observer, seed=c.seed,
                                link=c.link.as_dict(), model_error=self.vehicle.model_error.as_dict())

    def _delay_line(self, name: str) -> ImpairedLine | None:
        """The `--link-*` impairment of one direction, in vehicle time, or None without one."""
        c = self.cfg
        if c.link.none:
            return None
        line: ImpairedLine = ImpairedLine(c.link, self.vehicle.rates.physics_dt, seed=f"{name}/{c.seed}/{c.sysid}")
        self.impaired[name] = line
        return line

    def banner(self) -> str:
        c, h = self.cfg, self.cfg.home
        return (f"vehicle {c.sysid}: API udp {c.host}:{c.api_port} -> {c.partner}:{c.api_remote_port}, "
                f"GCS {c.gcs_port} -> {c.gcs_remote_port}, home {h.lat_deg:.7f},{h.lon_deg:.7f},"
                f"{h.alt_m:.2f}, speed x{c.speed_factor:g}, sensors {c.sensors}")

    def _step(self) -> None:
        v, commander = self.vehicle, self.commander
        v.step()
        self._steps += 1
        for link, _ in self.links:
            link.advance(self._steps)
        if self._inbound is not None:
            for _, _, (link, streams, msg) in self._inbound.arrived(self._steps):
                self._handle(link, streams, msg)
        if self.truth is not None and self._steps % TRUTH_EVERY == 0:
            self.truth.offer(v.time, self.clock.epoch_deadline(v.time), v.state, v.wind_now)
        if self._steps % COMMANDER_EVERY == 0:
            commander.update()
            self._mission_messages(v.time)
        if commander.changed:
            commander.changed = False
            hb = self.telemetry.heartbeat()
            for link, _ in self.links:
                link.send(hb)
        while commander.statustexts:
            msg = self.telemetry.statustext(*commander.statustexts.pop(0))
            for link, _ in self.links:
                link.send(msg)
        for link, streams in self.links:
            for msg in streams.due(v.time):
                link.send(msg)

    def _mission_messages(self, now: float) -> None:
        """At the commander rate, where the mission advances: its progress to every link, and a
        mission upload's lost request again on the link of the transfer."""
        for msg in self.telemetry.mission_news():
            for link, _ in self.links:
                link.send(msg)
        for msg in self.server.mission.due(now):
            for link, streams in self.links:
                if streams is self.server.mission.route:
                    link.send(msg)

    def _catch_up(self) -> None:
        """Every physics step whose time has come (at most MAX_CATCHUP_STEPS)."""
        dt, clock = self.vehicle.rates.physics_dt, self.clock
        n = 0
        while n < MAX_CATCHUP_STEPS and clock.lag(self.vehicle.time + dt) >= 0.0:
            self._step()
            n += 1

    def _next_wake(self) -> float:
        """Simulation time of the next step anything outside can see: a stream's next message, a
        commander update (COMMANDER_EVERY steps), a change the commander has to announce. The
        steps between are run when it comes, so an idle vehicle wakes 50 times a second, not 200.
        With a delay line (--link-*) every step: the lines deliver at steps."""
        v = self.vehicle
        dt = v.rates.physics_dt
        if self.impaired or self.commander.changed or self.commander.statustexts:
            return v.time + dt
        commander = v.time + (COMMANDER_EVERY - self._steps % COMMANDER_EVERY) * dt
        return max(v.time + dt, min(commander, *(streams.next_due() for _, streams in self.links)))

    def _service(self, timeout: float) -> None:
        ready, _, _ = select.select([link for link, _ in self.links], [], [], max(0.0, timeout))
        if ready:
            self._catch_up()            # a message is handled at the simulation time it arrived at
        for link, streams in self.links:
            if link not in ready:
                continue
            for msg, _addr in link.receive():
                if self._inbound is not None:
                    self._inbound.send((link, streams, msg), self._steps)
                else:
                    self._handle(link, streams, msg)

    def _handle(self, link: UdpLink, streams: StreamSchedule, msg) -> None:
        try:
            replies = self.server.handle(msg, streams)
        except Exception as e:  # noqa: BLE001 - no input may stop a flying vehicle
            self.handler_errors += 1
            log(f"vehicle {self.cfg.sysid}: dropped {msg.get_type()}: {type(e).__name__}: {e}")
            return
        for reply in replies:
            link.send(reply)

    def run(self, should_stop: Callable[[], bool], max_sim_time: float | None = None) -> None:
        """Run until should_stop() is true (checked at least every few ms of wall time)."""
        clock = self.clock
        while not should_stop():
            self._catch_up()
            if clock.lag(self.vehicle.time) * clock.speed_factor > MAX_BURST_SIM_S:
                clock.resync(self.vehicle.time)
            if max_sim_time is not None and self.vehicle.time >= max_sim_time:
                break
            wait = clock.wall_deadline(self._next_wake()) - time.monotonic()
            self._service(min(wait, 0.05))

    def close(self) -> None:
        for link, _ in self.links:
            link.close()
        if self.truth is not None:
            self.truth.close()

    def _offboard_rate(self) -> str:
        """How many setpoints reached the vehicle while it flew OFFBOARD (a lossy link shows here)."""
        n, t = self.commander.offboard_setpoints, self.commander.offboard_s
        return f"{n} setpoints in {t:.1f} s ({n / t:.1f} Hz)" if t > 0 else f"{n} setpoints"

    def report(self) -> str:
        c = self.server.counters
        a, g = self.api.stats, self.gcs.stats
        rtf = self.vehicle.time / max(self.clock.elapsed_wall(), 1e-9)
        return (f"vehicle {self.cfg.sysid}: sim {self.vehicle.time:.1f} s at x{rtf:.2f} real time "
                f"({self.clock.resyncs} slow-downs); "
                f"rx api {a.rx_messages} ok/{a.rx_bad} bad/{a.rx_unsigned_dropped} unsigned, "
                f"gcs {g.rx_messages} ok/{g.rx_bad} bad/{g.rx_unsigned_dropped} unsigned; "
                f"setpoints rejected {c.setpoints_rejected} {c.setpoint_reasons or ''}, "
                f"wrong target {c.wrong_target}, unknown {c.unknown_messages}, "
                f"commands refused {c.commands_refused}, handler errors {self.handler_errors}; "
                f"offboard {self._offboard_rate()}"
                + (f"; {self.truth.summary()}" if self.truth is not None else "")
                + "".join(f"; link {name}: {line.summary()}" for name, line in self.impaired.items()))


def log(text: str) -> None:
    """One line on stderr in a single write, so the lines of a fleet's vehicles never interleave."""
    sys.stderr.write(text + "\n")
    sys.stderr.flush()
