"""Fixtures that start real SITL vehicles, zenoh routers and `mlcs bridge` on free loopback ports."""

from __future__ import annotations

import pytest
import zenoh

from bridge.zenoh import keys, sessions
from vehicle_sitl.testing import sitl_fleet
from vehicle_sitl.testing.sitl_fleet import Fleet
from vehicle_sitl.testing.sitl_wire import drain_split
from vehicle_sitl.testing.zenoh_helpers import HOME, POSITIONS, Collector, open_router, py, stop_proc

REAL_PROCESS_FIXTURES = {"fleet_factory", "fleet3", "flight", "router", "clients", "one_link_fleet"}
"""Fixtures that start SITL vehicle processes, zenoh routers or `mlcs bridge`."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """A test using a real-process fixture is a `sitl` test (`pytest -m "not sitl"` skips it)."""
    for item in items:
        if REAL_PROCESS_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.sitl)


@pytest.fixture
def fleet_factory():
    """fleet_factory(count, speed_factor=..., extra=[...]) -> a started Fleet, stopped after the test."""
    started: list[Fleet] = []

    def make(count: int = 1, speed_factor: float = 1.0, extra: list[str] | None = None) -> Fleet:
        f = Fleet(count=count, speed_factor=speed_factor, extra=list(extra or [])).start()
        started.append(f)
        return f

    yield make
    for f in started:
        f.stop()


@pytest.fixture(scope="module")
def router():
    session, ep = open_router()
    yield ep
    session.close()


@pytest.fixture
def clients(router):
    """clients() -> a new client session on the module's router (closed after the test)."""
    opened: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = zenoh.open(sessions.client_config(router))
        opened.append(s)
        return s

    yield make
    for s in opened:
        s.close()


@pytest.fixture(scope="module")
def flight():
    """Three SITL vehicles at POSITIONS and a standalone `mlcs bridge` process publishing them,
    on a router of their own (liveliness is per key: another test's uav/1 token would mask ours)."""
    router_session, router = open_router()
    fleet = Fleet(count=3, extra=["--positions", ";".join(f"{e:g},{n:g}" for e, n in POSITIONS),
                                  "--home", ",".join(str(x) for x in HOME)]).start()
    urls = [f"udpin://127.0.0.1:{fleet.api_remote_port(i)}" for i in range(3)]
    bridge = py("import sys; from bridge.bridge_cli import main; "
                f"sys.exit(main({urls + ['--connect', router, '--duration', '60']!r}))")
    # ready once every vehicle's state is on zenoh
    s = zenoh.open(sessions.client_config(router))
    seen = Collector()
    sub = s.declare_subscriber(keys.UAV_STATE_ALL, seen)
    for sysid in (1, 2, 3):
        assert seen.wait(lambda it, k=keys.uav_state(sysid): it[1] == k, 20.0) is not None, \
            f"no state from vehicle {sysid}: " + (bridge.stderr.read() if bridge.poll() is not None else "")
    sub.undeclare()
    s.close()
    yield fleet, router
    stop_proc(bridge)
    fleet.stop()
    router_session.close()


@pytest.fixture
def split_fleet_lines(monkeypatch):
    """Fleets read their stderr with sitl_wire.drain_split (lines of two vehicles kept apart)."""
    monkeypatch.setattr(sitl_fleet.Fleet, "_drain", drain_split)
