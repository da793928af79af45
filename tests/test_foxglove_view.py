"""`mlcs view` (issue 12) as its own process against a real zenoh router, with a real client of
the Foxglove WebSocket protocol: a replayed `mlcs sim` recording is seen live (advertised
channels, decoded scene and errors that are the recording's); bad addresses, missions and a
taken port are refused with the reason."""

from __future__ import annotations

import json

import numpy as np
import pytest
from foxglove_client import Watcher
from mcap.reader import make_reader

from ground_station.cli.sim import main as sim_main
from ground_station.outputs import foxglove_layout
from ground_station.outputs.foxglove_view import parse_address
from vehicle_sitl.testing.sitl_fleet import free_tcp_port
from vehicle_sitl.testing.zenoh_helpers import ROOT, mlcs, open_router


@pytest.fixture
def zenoh_router():
    session, endpoint = open_router()
    yield session, endpoint
    session.close()


def test_the_shipped_layout_is_the_generated_one():
    """docs/foxglove-layout.json is what foxglove_layout builds (regenerate: python -m
    ground_station.outputs.foxglove_layout docs/foxglove-layout.json); its panels name our topics."""
    shipped = (ROOT / "docs" / "foxglove-layout.json").read_text(encoding="utf-8")
    assert shipped == foxglove_layout.layout_json()
    doc = json.loads(shipped)
    assert {k.split("!")[0] for k in doc["configById"]} == {"3D", "Map", "Plot", "RosOut"}
    assert foxglove_layout.topics(doc) == {"/scene", "/errors", "/location/uav1"}


@pytest.mark.parametrize("text, address", [("8765", ("127.0.0.1", 8765)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
                                           ("[::1]:8765", ("::1", 8765)), ("localhost:0", ("localhost", 0))])
def test_address_forms(text, address):
    assert parse_address(text) == address


@pytest.mark.parametrize("text", ["", "host:", "8765x", "70000", "-1", "[::1:8765"])
def test_bad_addresses_are_refused(text):
    with pytest.raises(ValueError, match=r"\[HOST:\]PORT"):
        parse_address(text)


@pytest.mark.parametrize("args, message", [(["--foxglove", "nowhere:port"], "[HOST:]PORT"),
                                           (["--mission", "no-such-mission"], "no-such-mission")])
def test_view_refuses_bad_options(args, message):
    p = mlcs("view", *args)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and message in err, err


def test_fly_refuses_a_bad_foxglove_address_before_connecting(tmp_path):
    p = mlcs("fly", "circle-yaw", "--runs", str(tmp_path), "--foxglove", "99999")
    _, err = p.communicate(timeout=30)
    assert p.returncode == 2 and "[HOST:]PORT" in err, err
    assert not list(tmp_path.iterdir())                  # no run folder: nothing was started


def test_a_taken_port_is_named(zenoh_router):
    _, endpoint = zenoh_router
    port = free_tcp_port()
    first = mlcs("view", "--connect", endpoint, "--foxglove", f"127.0.0.1:{port}", "--duration", "20")
    assert "serving ws://127.0.0.1:" in first.stderr.readline()
    second = mlcs("view", "--connect", endpoint, "--foxglove", f"127.0.0.1:{port}", "--duration", "5")
    _, err = second.communicate(timeout=30)
    first.terminate()
    first.communicate(timeout=30)
    assert second.returncode == 1 and f"cannot serve Foxglove on 127.0.0.1:{port}" in err, err
    assert first.returncode == 0                          # SIGTERM: a clean stop


def test_a_replayed_sim_flight_is_seen_live(zenoh_router, tmp_path):
    """mlcs sim → flight.mcap → mlcs replay → zenoh → mlcs view → a Foxglove client: the viewing
    channels are advertised, and the errors and structure it decodes are the recording's."""
    _, endpoint = zenoh_router
    assert sim_main(["line-pitch", "--duration", "6", "--quiet", "--out", str(tmp_path / "run")]) == 0
    recorded = {}
    with open(tmp_path / "run" / "flight.mcap", "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            if ch.topic in ("mlcs/formation/error", "mlcs/formation/state"):
                m = json.loads(msg.data)
                recorded.setdefault(ch.topic, {})[round(m["t"], 6)] = m
    port = free_tcp_port()
    view = mlcs("view", "--connect", endpoint, "--foxglove", f"127.0.0.1:{port}", "--mission", "line-pitch",
                 "--duration", "60")
    assert "serving" in view.stderr.readline()
    watcher = Watcher(f"ws://127.0.0.1:{port}", ["/scene", "/tf", "/errors", "/log", "mlcs/*"], 60)
    watcher.start()
    watcher.wait_for(["/scene", "/tf", "/errors", "/log"], 20)
    replay = mlcs("replay", str(tmp_path / "run" / "flight.mcap"), "--speed", "8", "--connect", endpoint)
    _, err = replay.communicate(timeout=60)
    assert replay.returncode == 0, err
    last = max(recorded["mlcs/formation/error"])         # the replay's last error reached the client
    watcher.wait_until(lambda c: any(round(m["t"], 6) == last for _, m in c.received.get("/errors", [])), 20.0)
    client = watcher.stop()
    view.terminate()
    view.communicate(timeout=30)
    ads = {t: c["schemaName"] for t, c in client.by_topic().items()}
    assert ads["/scene"] == "foxglove.SceneUpdate" and ads["/errors"] == "mlcs.FormationErrors/1", ads
    assert ads["mlcs/formation/state"] == "mlcs.FormationState/1", ads          # every key relayed, with its schema
    errors = [m for _, m in client.received["/errors"]]
    assert len(errors) >= 0.95 * len(recorded["mlcs/formation/error"])           # 50 Hz at x8 on loopback
    for m in errors:
        raw = recorded["mlcs/formation/error"][round(m["t"], 6)]
        assert m["x_F_mm"] == pytest.approx(1000 * raw["q_tilde"][0], abs=1e-9)
    states = recorded["mlcs/formation/state"]
    drawn = 0
    for _, scene in client.received["/scene"]:
        entity = {e.id: e for e in scene.entities}.get("formation")
        if entity is None or not entity.lines:
            continue
        xi = np.array([[p.x, p.y, p.z] for p in entity.lines[1].points]).ravel()
        assert any(np.allclose(xi, s["xi"], atol=1e-9) for s in states.values())   # one of the recorded ξ
        spheres = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres])
        np.testing.assert_allclose(spheres.ravel(), xi, atol=1e-12)           # no states on zenoh: ξ is where they are
        drawn += 1
    assert drawn >= 10, drawn
    assert any(e.id == "desired_path" for _, s in client.received["/scene"] for e in s.entities)   # --mission


def test_live_only_without_a_file(tmp_path):
    """`mlcs fly --no-mcap --foxglove`: FlightMcap with no path serves the channels and writes nothing."""
    from foxglove_client import FoxgloveClient

    from ground_station.outputs.flight_mcap import FlightMcap
    from ground_station.planner.mission import load_mission
    rec = FlightMcap(None, load_mission("line-pitch"), own_messages=False, live=("127.0.0.1", 0))
    try:
        client = FoxgloveClient(f"ws://127.0.0.1:{rec.server.port}")
        client.pump(5.0, until=lambda: {"/scene", "/tf", "/errors", "/log"} <= set(client.by_topic()))
        assert {"/scene", "/tf", "/errors", "/log"} <= set(client.by_topic()), client.by_topic()
        client.close()
    finally:
        rec.close()
    assert rec.path is None and not list(tmp_path.iterdir())
