"""The fleet over MAVLink: real PX4 drones or `mlcs sitl` vehicles, flown as PX4 documents it.

Commands and setpoints go over MAVLink (bridge.link.vehicle_link, one VehicleLink per vehicle); vehicle state
comes only from zenoh (FleetView), put there by the telemetry bridge embedded here — so a real
drone and a SITL vehicle take one code path (docs/design.md §2). The clock is the vehicles'
reported time: a SITL fleet at speed factor K is flown K times faster, a real fleet in real time.
Take-off, hold and landing are PX4's AUTO.TAKEOFF, AUTO.LOITER and AUTO.LAND; the flight's
setpoints are OFFBOARD. Positions convert between the fleet ENU frame and each vehicle's own
local NED frame in bridge.mavlink.frames only. Simulated vehicles also publish their ground truth
(truth_view), which only the report uses.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mav

from bridge.link.errors import CommandError, LinkError
from bridge.link.offboard import NedSetpoint
from bridge.link.systems_heard import SystemsHeard
from bridge.link.vehicle_link import COMMAND_RETRIES, COMMAND_TIMEOUT_S, VehicleLink, in_parallel
from bridge.mav2zenoh import TelemetryBridge
from bridge.mavlink.frames import FleetFrame, yaw_enu_to_ned
from bridge.mavlink.px4 import Mode
from bridge.zenoh import publishing
from ground_station.fleets.mavlink.clock import Announcements, FleetClock
from ground_station.fleets.mavlink.performance import link_performance
from ground_station.fleets.mavlink.preflight import PreflightRefusal, audit_links
from ground_station.fleets.mavlink.truth_view import TruthView
from ground_station.fleets.mavlink.view import FleetView
from ground_station.flight.fleet import FleetError, Target
from ground_station.planner.mission import Mission, Origin

HEALTH_TIMEOUT_S = 20.0       # vehicle time allowed to pass pre-arm checks
STATE_TIMEOUT_WALL_S = 10.0   # wall time for every vehicle's state to reach zenoh after connecting
OFFBOARD_CONFIRM_S = 6.0      # vehicle time for every vehicle's heartbeat to say OFFBOARD once asked (3 s missed
OFFBOARD_CONFIRM_WALL_S = 3.0  # all three at x1 through 20 % loss 0.8 % of the time), and at least this wall time
STREAM_BEFORE_OFFBOARD_S = 0.5  # vehicle time of setpoints before asking for OFFBOARD (PX4 needs a stream)
KEEPALIVE_RATE_HZ = 10.0      # vehicle-time rate of keep-alive re-sends (PX4 needs > 2 Hz)
KEEPALIVE_STALE_S = 1.0       # vehicle seconds a setpoint may be re-sent without a new one
ALT_TOLERANCE_M = 0.15
POLL_WALL_S = 0.02            # wall time between checks in the fleet's own waits
WAIT_SLICE_WALL_S = 0.05      # wait_until returns after this much wall time without reaching t
# Commands are re-sent every COMMAND_TIMEOUT_S of vehicle time (PX4's timers run K times faster
# in a SITL at speed factor K), no faster than MIN_COMMAND_TIMEOUT_WALL_S, for at least
# COMMAND_BUDGET_WALL_S of wall time (a loaded machine can hold a reader up for a long while).
MIN_COMMAND_TIMEOUT_WALL_S = 0.1
REACHABLE_WALL_S = 3.0        # a vehicle that sent anything within this is commanded and waited for
COMMAND_BUDGET_WALL_S = 5.0
ROUND_TRIP_WAIT_WALL_S = 2.0  # wall time for TIMESYNC answers before the clock is set (else no delay known)
ROUND_TRIPS_NEEDED = 3
ESTIMATOR_STATUS_WAIT_S = 2.5  # vehicle time for every ESTIMATOR_STATUS (PX4 and mlcs sitl send it at >= 0.5 Hz)
AUDIT_PARAM_TIMEOUT_WALL_S = 3.0   # per parameter read (re-sent 3 times inside) in the pre-flight audit
AUDIT_PARAM_TRIES = 4              # reads per parameter: at 30 % loss each way one read fails 13 % of the time
AUDIT_STATE_WAIT_S = 1.2           # vehicle time the audit waits for GPS_RAW_INT (1 Hz)
SYSTEMS_SETTLE_S = 1.5         # vehicle time without a new heartbeat before the systems on a link are all known
DELAYS_EVERY_WALL_S = 0.5      # the link delays are taken again this often, not at every tick (they move slowly)
# The formation needs LOCAL_POSITION_NED at full rate, not the rest: slowing what we never use (or
# only for a heading) cuts the parsing and logging load by two thirds (as MAVSDK asks for its rates).
SLOW_STREAMS_HZ = {mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0,       # the take-off altitude, on the ground
                   mav.MAVLINK_MSG_ID_ATTITUDE: 10.0,                 # the heading views and take-off use
                   mav.MAVLINK_MSG_ID_SYS_STATUS: 2.0,                # the health: battery, pre-arm
                   mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,        # landed: a touchdown seen within 0.5 s
                   **{getattr(mav, f"MAVLINK_MSG_ID_{name}"): 0.0 for name in (    # read by nothing here: stopped
                       "ATTITUDE_QUATERNION", "POSITION_TARGET_LOCAL_NED", "ALTITUDE", "ATTITUDE_TARGET",
                       "SYSTEM_TIME", "MISSION_CURRENT")}}


class MavlinkFleet:
    """Vehicles at MAVLink URLs (one each, `URL#sysid=N` for one of several on a link), in
    formation order (the Fleet interface)."""

    def __init__(self, session, urls: list[str], run_dir: Path, tick_hz: float, speed_factor: float | None = 1.0,
                 connect_timeout_s: float = 10.0, signing_key: bytes | None = None,
                 predict: bool = True, origin: Origin | None = None, tap: publishing.Tap | None = None,
                 audit: Mission | None = None, force: bool = False, count: int = 3) -> None:
        """session: an open zenoh session (not closed here); tick_hz: the flight's control rate;
        run_dir: where each vehicle's .tlog goes; tap(key, payload, encoding): every state and
        health sample the bridge puts and every truth sample heard (flight.mcap); audit: the
        mission to audit every vehicle against once healthy (preflight.audit_links; its table
        goes to the run folder's preflight.txt), refused unless force; count: the vehicles the
        formation needs (fewer URLs: the systems heard on them, by sysid); speed_factor: the
        vehicles' (None: what they announce, clock.FleetClock; refused on connect when it differs)."""
        self.session = session
        self._tap = tap
        self._tick_hz = tick_hz
        self._half_tick = 0.5 / tick_hz
        self.urls = list(urls)
        self.run_dir = run_dir
        self.clock = FleetClock(speed_factor)
        self._announcements = Announcements(session)     # heard from now on: connecting takes a while
        self.connect_timeout_s = connect_timeout_s
        self.signing_key = signing_key
        self.predict = predict
        self.origin = origin
        self.audit = audit
        self.force = force
        self.count = count
        self.links: list[VehicleLink] = []
        self._sysids: list[int] = []            # the links' sysids (each known once its link is open)
        self.view: FleetView | None = None
        self.bridge: TelemetryBridge | None = None
        self.truth_view: TruthView | None = None
        self._t0: dict[int, float] = {}          # each vehicle's clock at the flight's time origin
        self._ground_z: dict[int, float] = {}
        self._received: float | None = None
        self._velocities = np.zeros((0, 3))
        self._delays_due = -math.inf             # monotonic time the link delays are next taken (observe)
        self._uplink_s = 0.0
        self._accuracy: tuple[list, np.ndarray | None] = ([], None)   # position_accuracy's reports and answer
        self._altitude = 0.0
        self._gone: set[int] = set()            # every vehicle lost() has reported
        self._retired: set[int] = set()         # out of the flight (retire): no setpoints, no offboard

    @property
    def sysids(self) -> list[int]:
        if len(self._sysids) != len(self.links):       # asked at every zenoh sample: kept, not rebuilt
            self._sysids = [lk.sysid for lk in self.links]
        return list(self._sysids)

    # ----- before take-off ----------------------------------------------------------------------
    def connect(self) -> list[tuple[int, str]]:
        """Open every link, attach the bridge, wait for every vehicle's state on zenoh."""
        self.urls, heard = self._vehicle_urls()
        try:
            return self._connect()
        finally:
            if heard is not None:
                heard.close()     # the links hold the connections now

    def _vehicle_urls(self) -> tuple[list[str], SystemsHeard | None]:
        """One URL per vehicle: as given when there are as many as the formation needs, else each
        one that names no sysid stands for every system heard on it (FleetError unless that makes
        the count: the message lists what was heard), its connection kept open until the links hold it."""
        if len(self.urls) >= self.count:
            return self.urls, None
        try:
            heard = SystemsHeard(self.urls, self.signing_key).open(self.connect_timeout_s)
        except (LinkError, OSError, ValueError) as e:
            raise FleetError(f"cannot listen for vehicles: {e}") from None
        urls = heard.wait(self.connect_timeout_s, self.clock.wall_s(SYSTEMS_SETTLE_S) + 0.2, self.count)
        if heard.count() != self.count:
            heard.close()
            raise FleetError(f"the formation needs {self.count} vehicles, {heard.count()} heard "
                             f"(within {self.connect_timeout_s:g} s): {heard.describe()}")
        return urls, heard

    def _connect(self) -> list[tuple[int, str]]:
        o = self.origin
        frame = FleetFrame(o.lat_deg, o.lon_deg, o.alt_m) if o is not None else None
        # Fleet origin: the mission's, else the FIRST vehicle's home (not whichever arrives first).
        self.bridge = TelemetryBridge(self.session, fleet=frame, request_home=self._request_home,
                                      publishers=publishing.Publishers(self.session, self._tap),
                                      defer_origin=frame is None, speed_factor=self.clock.factor)
        reached = []
        for k, url in enumerate(self.urls):
            resend, retries = self._command_timing()
            link = VehicleLink(url, signing_key=self.signing_key, tlog_path=self.run_dir / f"vehicle{k + 1}.tlog",
                               command_timeout_s=resend, command_retries=retries)
            try:
                link.open(timeout=self.connect_timeout_s)
            except (LinkError, OSError, ValueError) as e:
                link.close()
                raise FleetError(f"vehicle {k + 1} ({url}) never connected: {e}") from None
            if link.sysid in self.sysids:
                link.close()
                raise FleetError(f"vehicle {k + 1} ({url}) has the same MAVLink sysid {link.sysid} as another")
            self.links.append(link)
            reached.append((link.sysid, f"vehicle {link.sysid} ({url}) connected"))
        self._follow_the_vehicles_clock()
        self.view = FleetView(self.session, self.sysids, self.clock)
        bridge = self.bridge
        self.truth_view = TruthView(self.session, self.sysids, lambda: bridge.fleet, bridge.origin_offset,
                                    tap=self._tap)
        self.bridge.set_origin_sysid(self.links[0].sysid)
        for link in self.links:
            self.bridge.attach(link.sysid, link.add_listener, link.round_trip)
        in_parallel(self.links, lambda lk: lk.set_message_intervals(SLOW_STREAMS_HZ), "stream rates")   # at once
        self._wait_wall(lambda: all(self.view.has_state(s) for s in self.sysids), STATE_TIMEOUT_WALL_S,
                        "every vehicle's position on zenoh (HOME_POSITION needed)")
        # A vehicle that never answers TIMESYNC is flown without a delay.
        self._wait_wall_quietly(lambda: all(lk.round_trip.samples() >= ROUND_TRIPS_NEEDED for lk in self.links),
                                ROUND_TRIP_WAIT_WALL_S)
        self.clock.check_rates({lk.sysid: None if (c := lk.round_trip.clock()) is None else c.rate for lk in self.links})
        self._measure_delays()
        self._t0 = {s: self.view.sample_time(self.view.state(s)) for s in self.sysids}
        return reached

    def _command_timing(self) -> tuple[float, int]:
        """(wall seconds between a command's re-sends, re-sends) at the fleet clock's speed factor."""
        resend = max(MIN_COMMAND_TIMEOUT_WALL_S, self.clock.wall_s(COMMAND_TIMEOUT_S))
        return resend, max(COMMAND_RETRIES, math.ceil(COMMAND_BUDGET_WALL_S / resend) - 1)

    def _follow_the_vehicles_clock(self) -> None:
        """Settle the speed factor on what the vehicles announce (clock.SpeedFactorRefusal, before
        anything arms, when the one given differs) and time the links and the bridge by it."""
        try:
            self.clock.resolve(self._announcements.wait(self.sysids))
        finally:
            self._announcements.close()
        self.bridge.speed_factor = self.clock.factor
        for link in self.links:
            link.command_timeout_s, link.command_retries = self._command_timing()

    def _measure_delays(self) -> None:
        """Each vehicle's one-way delay into the fleet view (vehicle seconds): how old its
        least-delayed recent states were on arrival, measured on the vehicle's TIMESYNC clock
        (bridge.link.round_trip), else half the link's shortest round trip (no clock yet); and the
        uplink's (uplink_delay_s)."""
        for link in self.links:
            age = self.bridge.state_latency_s(link.sysid)
            if age is None and (rtt := link.round_trip.min_s()) is not None:
                age = rtt / 2.0
            if age is not None:
                self.view.set_delay(link.sysid, self.clock.vehicle_s(age))
        rtts = [rtt for rtt in (lk.round_trip.median_s() for lk in self.links) if rtt is not None]
        self._uplink_s = self.clock.vehicle_s(float(np.mean(rtts)) / 2.0) if rtts else 0.0

    def _request_home(self, sysid: int) -> None:
        """The bridge asks for a vehicle's HOME_POSITION until it has one (bridge thread)."""
        link = next((lk for lk in self.links if lk.sysid == sysid), None)
        if link is not None:
            try:
                link.request_message(mav.MAVLINK_MSG_ID_HOME_POSITION, timeout=0.5)
            except (CommandError, LinkError):
                pass   # asked again at the bridge's next round

    def _wait_wall(self, cond: Callable[[], bool], wall_s: float, what: str) -> None:
        """Until cond(); FleetError when a vehicle is lost meanwhile or wall_s passes."""
        if not self._wait_wall_quietly(cond, wall_s, stop_if_lost=True):
            raise FleetError(f"timed out waiting for {what}")

    def wait_healthy(self) -> None:
        for link in self.links:
            ok = link.wait_for(lambda m: m.get_type() == "SYS_STATUS" and
                               m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK,
                               self.clock.wall_s(HEALTH_TIMEOUT_S) + 2.0)
            if ok is None:
                raise FleetError(f"{link.name} never became healthy (pre-arm checks failing)")
        # The separation check before take-off needs each estimate's accuracy: wait (bounded) for
        # ESTIMATOR_STATUS; a vehicle that never sends it is flown on distances alone.
        self._wait_wall_quietly(lambda: all(lk.latest("ESTIMATOR_STATUS") is not None for lk in self.links),
                                self.clock.wall_s(ESTIMATOR_STATUS_WAIT_S) + 1.0)
        if self.audit is not None:
            self._preflight_audit(self.audit)

    def _preflight_audit(self, mission: Mission) -> None:
        """`mlcs check` on the open links (home and state are there by now; GPS_RAW_INT streams at
        1 Hz, so up to a second of vehicle time is waited for it): PreflightRefusal unless force."""
        text, refusals = audit_links(self.links, self.urls, mission, AUDIT_PARAM_TIMEOUT_WALL_S,
                                     self.clock.wall_s(AUDIT_STATE_WAIT_S) + 0.1, AUDIT_PARAM_TRIES)
        lines = [f"REFUSED: {r}" for r in refusals]
        if refusals and self.force:
            lines.append("--force: refusals reported, not enforced")
        (self.run_dir / "preflight.txt").write_text("\n".join([text, *lines, ""]), encoding="utf-8")
        if refusals and not self.force:
            raise PreflightRefusal("pre-flight audit refused:\n" + text + "\n" + "\n".join(lines))

    def _wait_wall_quietly(self, cond: Callable[[], bool], wall_s: float, stop_if_lost: bool = False) -> bool:
        """Until cond() (True) or wall_s passes (False); with stop_if_lost, FleetError on a lost vehicle."""
        deadline = time.monotonic() + wall_s
        while not cond():
            gone = self.lost() if stop_if_lost else []
            if gone:
                raise FleetError(f"vehicle {', '.join(map(str, gone))} lost")
            if time.monotonic() > deadline:
                return False
            time.sleep(POLL_WALL_S)
        return True

    def arm(self) -> None:
        for s in self.sysids:
            self._ground_z[s] = self.view.state(s).state.position[2]
        self._all(VehicleLink.arm, "arming")

    def headings(self) -> list[float]:
        return [self.view.state(s).state.attitude[2] for s in self.sysids]

    def take_off(self, altitude_m: float) -> None:
        self._all(lambda lk: lk.takeoff(altitude_m), "take-off")
        self._altitude = altitude_m

    def taken_off(self) -> bool:
        return all(abs(self.view.state(s).state.position[2] - self._ground_z[s] - self._altitude) < ALT_TOLERANCE_M
                   and lk.mode is Mode.LOITER for s, lk in zip(self.sysids, self.links))

    def hold_positions(self) -> np.ndarray:
        return np.array([self.view.predicted_position(s, False) for s in self.sysids])

    def start_offboard(self, first: Sequence[Target]) -> None:
        """Stream the first setpoints, keep them alive, switch every vehicle to OFFBOARD."""
        t_end = time.monotonic() + self.clock.wall_s(STREAM_BEFORE_OFFBOARD_S)
        while True:
            gone = [s for s in self.lost() if s not in self._retired]
            if gone:
                raise FleetError(f"vehicle {', '.join(map(str, gone))} lost")
            self.send(first)
            if time.monotonic() >= t_end:
                break
            time.sleep(POLL_WALL_S)
        # While the switch is asked for and confirmed (commands re-sent over a lossy link take seconds)
        # nothing fresh is sent: the keep-alive re-sends the first setpoints throughout, at the flight's
        # tick rate, or a vehicle that already switched would lose its stream, fail safe to hold and refuse
        # the retried command (and a vehicle's OFFBOARD stream has one rate from its switch to its end).
        # Then it covers a stalled tick; a control loop hung for longer than KEEPALIVE_STALE_S of vehicle
        # time stops it, so the vehicles' own offboard-loss failsafe takes over.
        for link in self._flying:
            link.keep_streaming(self.clock.wall_rate_hz(self._tick_hz), max_stale_s=None)
        self._all(VehicleLink.start_offboard, "entering offboard", self._flying)
        self._wait_wall(lambda: all(lk.mode is Mode.OFFBOARD for lk in self._flying), max(
            self.clock.wall_s(OFFBOARD_CONFIRM_S), OFFBOARD_CONFIRM_WALL_S), "every vehicle to report OFFBOARD")
        for link in self._flying:
            link.keep_streaming(self.clock.wall_rate_hz(KEEPALIVE_RATE_HZ),
                                max_stale_s=self.clock.wall_s(KEEPALIVE_STALE_S))

    @property
    def _flying(self) -> list[VehicleLink]:
        return [lk for lk in self.links if lk.sysid not in self._retired]

    def retire(self, sysids: Sequence[int]) -> None:
        self._retired.update(sysids)
        for lk in self.links:
            if lk.sysid in self._retired:
                lk.stop_streaming()

    def _all(self, command: Callable[[VehicleLink], object], what: str,
             links: Sequence[VehicleLink] | None = None) -> None:
        """The command to every vehicle at once (over a lossy link each may need several re-sends:
        one after the other, the first armed could auto-disarm before the last was), then the
        first refusal, in formation order."""
        errors = in_parallel(self.links if links is None else links, command, what)
        if errors:
            raise FleetError(f"{what}: {errors[min(errors)]}") from None

    # ----- the clock ----------------------------------------------------------------------------
    def _ref(self) -> int | None:
        """The reference vehicle for the clock: the first one never reported lost."""
        return next((s for s in self.sysids if s not in self._gone), None)

    def now(self) -> float:
        """The reference vehicle's time since the origin (0 before connecting)."""
        ref = self._ref() if self._t0 else None
        if ref is None:
            return 0.0
        return self.view.vehicle_time(ref) - self._t0[ref]

    def wait_until(self, t: float) -> bool:
        """Normally until the reference vehicle reports the state stamped nearest to t (a tick
        then runs the moment fresh state arrives: phase-locked to the telemetry, lowest
        latency); at the latest half a tick after the extrapolated clock passed it, so a
        stalled stream cannot stop the ticks. Returns False after WAIT_SLICE_WALL_S without."""
        half = self._half_tick
        late = t + half
        wall_end = time.monotonic() + WAIT_SLICE_WALL_S
        seen = 0
        while True:
            ref = self._ref()
            if ref is None:
                return False
            sample = self.view.state(ref)
            if self.view.sample_time(sample) - self._t0[ref] >= t - half:
                return True
            now = self.now()
            if now >= late:
                return True
            remaining = wall_end - time.monotonic()
            if remaining <= 0 or self.lost():
                return False
            seen = self.view.wait_update(seen, min(remaining, self.clock.wall_s(late - now)), ref)

    def wait(self, seconds: float) -> None:
        self.clock.sleep(seconds)

    # ----- control ------------------------------------------------------------------------------
    def observe(self) -> np.ndarray:
        if (now := time.monotonic()) >= self._delays_due:
            self._delays_due = now + DELAYS_EVERY_WALL_S
            self._measure_delays()
        view = self.view
        samples = [view.state(s) for s in self.sysids]
        self._received = max(sample.state.received for sample in samples)   # true receipt
        self._velocities = np.array([sample.state.velocity for sample in samples])
        return np.array([view.position_of(sample, self.predict) for sample in samples])

    def velocities(self) -> np.ndarray:
        return self._velocities

    def position_accuracy(self) -> np.ndarray | None:
        """(n,) σ of each vehicle's position estimate, m, as its EKF reports it in ESTIMATOR_STATUS:
        hypot(pos_horiz_accuracy, pos_vert_accuracy); None until every vehicle has reported one
        (asked at every tick, reported at 1 Hz: the answer is kept while the reports are the same)."""
        reports = [lk.latest("ESTIMATOR_STATUS") for lk in self.links]
        kept, acc = self._accuracy
        if len(kept) == len(reports) and all(r is k for r, k in zip(reports, kept)):
            return acc
        acc = None
        if reports and not any(r is None for r in reports):
            acc = np.array([math.hypot(r.pos_horiz_accuracy, r.pos_vert_accuracy) for r in reports])
            acc = acc if np.isfinite(acc).all() else None
        self._accuracy = (reports, acc)
        return acc

    def truth(self) -> None:
        """None while flying: at a tick the truth of its own time has rarely reached the ground
        station yet; simulated vehicles' truth is looked up after the flight (truth_at)."""
        return None

    def truth_at(self, flight_times: np.ndarray) -> tuple[np.ndarray | None, dict[str, object]]:
        """After the flight: the vehicles' true fleet-ENU positions (N, n, 3) at these flight
        times, None when no vehicle published truth (a real drone has none), and figures for
        the report's performance (TruthView.at_flight_times: a flight time t is the reference
        vehicle's clock at t + _t0[ref])."""
        view = self.truth_view
        if view is None or not self._t0 or not any(view.samples(s) for s in self.sysids):
            return None, {}
        return view.at_flight_times(flight_times, self._t0, self._ref() or self.sysids[0])   # heard throughout, if one

    def state_received_at(self) -> float | None:
        return self._received

    def uplink_delay_s(self) -> float:
        """Half the links' median round trip (vehicle s; 0 before any TIMESYNC answer): what a
        setpoint sent now takes, on average, to reach its vehicle (as of the last _measure_delays)."""
        return self._uplink_s

    def send(self, targets: Sequence[Target]) -> None:
        for link, tg in zip(self.links, targets):
            if link.sysid in self._retired:
                continue
            offset = self.bridge.origin_offset(link.sysid)
            try:
                sp = NedSetpoint(position=FleetFrame.to_vehicle_ned(tg.position, offset),
                                 velocity=FleetFrame.velocity_to_vehicle_ned(tg.velocity),
                                 acceleration=(FleetFrame.velocity_to_vehicle_ned(tg.acceleration)
                                               if tg.acceleration is not None else None),
                                 yaw=yaw_enu_to_ned(tg.yaw))
                link.send_setpoint(sp)
            except (ValueError, TypeError) as e:   # NaN, or no frame offset: never sent
                raise FleetError(f"refusing to send a bad setpoint to vehicle {link.sysid}: {e}") from None
            except LinkError as e:
                raise FleetError(str(e)) from None

    def setpoints_sent(self) -> dict[int, int]:
        return {lk.sysid: lk.setpoints_sent for lk in self.links}

    # ----- faults -------------------------------------------------------------------------------
    def airborne(self) -> bool:
        return any(lk.armed for lk in self.links)

    def lost(self) -> list[int]:
        gone = self.view.lost() if self.view is not None else []
        self._gone.update(gone)
        return gone

    def why_lost(self, sysid: int) -> str:
        return self.view.why_lost(sysid) if self.view is not None else "never connected"

    def sim_conditions(self) -> dict[int, dict]:
        """What each SITL vehicle says it simulates (mlcs/sim/<id>/conditions: sensors, wind,
        its links' impairment); empty for real drones."""
        return self.truth_view.conditions() if self.truth_view is not None else {}

    def out_of_offboard(self) -> list[tuple[int, str]]:
        return [(lk.sysid, lk.mode.label if lk.mode else "unknown mode") for lk in self._flying
                if lk.mode is not Mode.OFFBOARD]

    # ----- ending -------------------------------------------------------------------------------
    def _reachable(self, sysids: Sequence[int]) -> list[VehicleLink]:
        """Links whose vehicle sent anything within REACHABLE_WALL_S. Not its 1 Hz heartbeat: through 20 %
        loss it misses 3 s 0.8 % of the time, and a vehicle skipped then was never landed, or counted as landed."""
        return [lk for lk in self.links if lk.sysid in sysids and lk.heard_age() < REACHABLE_WALL_S]

    def _each_armed(self, sysids: Sequence[int], command: Callable[[VehicleLink], object]) -> list[tuple[int, str]]:
        """In parallel: a vehicle that died a moment ago must not hold up the others' landing."""
        links = [lk for lk in self._reachable(sysids) if lk.armed]
        errors = in_parallel(links, command, "command")
        return [(links[k].sysid, str(e)) for k, e in sorted(errors.items())]

    def hold(self, sysids: Sequence[int]) -> list[tuple[int, str]]:
        return self._each_armed(sysids, VehicleLink.hold)

    def land(self, sysids: Sequence[int]) -> list[tuple[int, str]]:
        return self._each_armed(sysids, VehicleLink.land)

    def landed(self, sysids: Sequence[int]) -> bool:
        return bool(self.links) and not any(lk.armed for lk in self._reachable(sysids))

    def performance(self) -> dict[str, object]:
        return link_performance(self.links, self.sysids, self.view, self.bridge)

    def close(self) -> None:
        self._announcements.close()
        for part in (*self.links, self.view, self.truth_view, self.bridge):
            if part is not None:
                part.close()
