"""Where `mlcs fly`'s own thread spends its CPU in a tick of a grid-9 mission against SITL.

    .venv/bin/python -m benchmarks fly_tick [--count 9] [--duration 40] [--csv PATH]

`mlcs sitl --count N` at x1 with truth on (benchmarks.common.sitl_fleet), and `mlcs fly` run
in this process with benchmarks.sitl_flight's arguments (its mission for N: 3 circle-yaw ... 9
grid-9) for `--duration` s of mission, with the parts of its tick wrapped
by a meter of the flight thread's own CPU (`time.thread_time`; calls from other threads are
not metered). The table: each part's CPU per mission tick (µs), its share of a core during the
mission, and its calls per tick; parts nest as indented. The link readers and zenoh's threads
are not in it (`benchmarks.fly_receive`); the whole process is (`benchmarks.fly_scaling`).
"""

from __future__ import annotations

import collections
import tempfile
import threading
import time

from benchmarks import common
from benchmarks.sim_scaling import MISSIONS
from benchmarks.sitl_flight import fly_args
from ground_station.cli import fly as fly_cli
from ground_station.fleets.mavlink import fleet as mavlink_fleet
from ground_station.flight import sequence as flight
from ground_station.outputs import flight_mcap, publisher

PARTS = [   # (label, class, method), in the order printed; indented labels are inside the one above
    ("mission (all of the tick)", flight.Flight, "_fly_mission"),
    ("  waiting for the tick's state", flight.Flight, "_reach"),
    ("  observing", flight.Flight, "_observe"),
    ("    the fleet's positions", mavlink_fleet.MavlinkFleet, "observe"),
    ("    flight.mcap (its queue, each tick)", flight_mcap.FlightMcap, "on_tick"),
    ("  setpoints over MAVLink", mavlink_fleet.MavlinkFleet, "send"),
    ("  setpoints on zenoh", publisher.FlightPublisher, "on_setpoints"),
    ("  the mission tick's observers", flight.Flight, "_notify_mission_tick"),
]


class _Meter:
    """The flight thread's CPU in each part, counted only while the mission runs."""

    def __init__(self) -> None:
        self.spent: collections.Counter = collections.Counter()
        self.calls: collections.Counter = collections.Counter()
        self.thread_id = threading.get_ident()
        self.in_mission = False

    def wrap(self, method, label: str, outermost: bool):
        def metered(*args, **kwargs):
            if threading.get_ident() != self.thread_id or not (outermost or self.in_mission):
                return method(*args, **kwargs)
            if outermost:
                self.in_mission = True
            t0 = time.thread_time()
            try:
                return method(*args, **kwargs)
            finally:
                self.spent[label] += time.thread_time() - t0
                self.calls[label] += 1
                if outermost:
                    self.in_mission = False
        return metered


def _fly_metered(count: int, duration: float) -> tuple[int, _Meter]:
    """mlcs fly in this process against `count` SITL vehicles at x1, its tick's parts metered."""
    meter = _Meter()
    originals = [(cls, name, getattr(cls, name)) for _, cls, name in PARTS]
    for k, ((label, cls, name), (_, _, method)) in enumerate(zip(PARTS, originals)):
        setattr(cls, name, meter.wrap(method, label, outermost=k == 0))
    try:
        with common.sitl_fleet(count, 1.0, truth=True) as (fleet, endpoint), \
                tempfile.TemporaryDirectory(prefix="fly-tick-") as runs:
            code = fly_cli.main(fly_args(MISSIONS[count], fleet, endpoint, runs, duration=duration))
    finally:
        for cls, name, method in originals:
            setattr(cls, name, method)
    return code, meter


def main(argv: list[str] | None = None) -> int:
    p = common.parser(__file__, __doc__)
    p.add_argument("--count", type=int, default=9, choices=sorted(MISSIONS), help="vehicles (default 9)")
    p.add_argument("--duration", type=float, default=40.0, help="seconds of mission flown (default 40)")
    a = p.parse_args(argv)
    with common.start(a) as run:
        code, meter = _fly_metered(a.count, a.duration)
        spent, calls = meter.spent, meter.calls
        ticks = max(1, calls[PARTS[-1][0]])            # the mission tick's observers: once a tick
        table = common.Table("parts", ["part", "µs per tick", "% of a core in the mission", "calls per tick"],
                             title=f"mlcs fly {MISSIONS[a.count]} ({a.count} vehicles, x1, {a.duration:g} s of "
                                   f"mission, exit {code}): the flight thread's CPU, {ticks} ticks")
        for k, (label, _, _) in enumerate(PARTS):
            per_tick = "" if k == 0 else f"{calls[label] / ticks:.2f}"    # the mission: one call
            table.add(label.replace("  ", "· "), f"{1e6 * spent[label] / ticks:.0f}",
                      f"{100 * spent[label] / a.duration:.1f}", per_tick)
        run.show(table)
    return code


if __name__ == "__main__":
    raise SystemExit(main())
