"""flight.mcap (issue 12): every `mlcs sim` run folder has one, read back with the `mcap` reader —
our schemas as JSON channels, Foxglove's for viewing, counts that match the time series, times
in order, and messages that say what the run folder's time series says."""

from __future__ import annotations

import json
import math
from collections import defaultdict

import numpy as np
import pytest
from foxglove_client import message_class
from mcap.reader import make_reader
from scipy.spatial.transform import Rotation

from bridge.mavlink.frames import enu_to_ned, ned_to_geodetic
from bridge.mavlink.px4 import SITL_HOME
from bridge.zenoh import schemas
from ground_station.cli.sim import main as sim_main
from ground_station.outputs.flight_mcap import SCENE_RATE_HZ

DURATION_S = 20.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mcap") / "run"
    assert sim_main(["circle-yaw", "--duration", f"{DURATION_S:g}", "--quiet", "--out", str(folder)]) == 0
    with open(folder / "flight.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, schema.name, msg.log_time, msg.data) for schema, ch, msg in reader.iter_messages()]
    return folder, summary, messages


@pytest.fixture(scope="module")
def viewed(run):
    """topic -> [(log time, message)] of the Foxglove channels, decoded as the Foxglove app does
    (protobuf, from the schema in the file) and the JSON ones parsed."""
    _, summary, messages = run
    classes = {s.name: message_class(s.name, s.data) for s in summary.schemas.values() if s.encoding == "protobuf"}
    out = defaultdict(list)
    for topic, schema, log_time, data in messages:
        if schema in classes:
            out[topic].append((log_time, classes[schema].FromString(data)))
        elif topic == "/errors" or topic.startswith("mlcs/"):
            out[topic].append((log_time, json.loads(data)))
    return out


def test_every_channel_is_there_with_its_schema(run):
    _, summary, _ = run
    topics = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding, c.message_encoding)
              for c in summary.channels.values()}
    ours = {"mlcs/events": "mlcs.Event/1", "mlcs/formation/state": "mlcs.FormationState/1",
            "mlcs/formation/error": "mlcs.FormationError/1",
            **{f"mlcs/uav/{i}/setpoint": "mlcs.Setpoint/1" for i in (1, 2, 3)}}
    for topic, schema in ours.items():
        assert topics[topic] == (schema, "jsonschema", "json"), topics
    assert topics["/errors"] == ("mlcs.FormationErrors/1", "jsonschema", "json"), topics
    for topic, schema in {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms",
                          "/log": "foxglove.Log", **{f"/location/uav{i}": "foxglove.LocationFix" for i in (1, 2, 3)}
                          }.items():
        assert topics[topic] == (schema, "protobuf", "protobuf"), topics
    for c in summary.channels.values():                        # the JSON schemas are real ones
        if c.message_encoding == "json":
            assert json.loads(summary.schemas[c.schema_id].data)["$ref"].startswith("#/$defs/")


def test_counts_match_the_time_series_and_times_are_in_order(run):
    folder, _, messages = run
    series = np.load(folder / "timeseries.npz")
    events = json.loads((folder / "events.json").read_text())
    count = {}
    last: dict[str, int] = {}
    for topic, _, log_time, _ in messages:
        count[topic] = count.get(topic, 0) + 1
        assert log_time >= last.get(topic, 0), topic             # monotonic on every channel
        last[topic] = log_time
    n = len(series["t"])
    assert count["mlcs/formation/state"] == count["mlcs/formation/error"] == n
    assert count["mlcs/events"] == count["/log"] == len(events)
    assert count["mlcs/formation/error"] == count["/errors"]
    scenes = [t for topic, _, t, _ in messages if topic == "/scene"]
    assert count["/tf"] == count["/location/uav1"] == len(scenes)
    np.testing.assert_allclose(np.diff(scenes) / 1e9, 1.0 / SCENE_RATE_HZ, atol=0.011)   # the whole flight
    formation = [t for topic, _, t, _ in messages if topic == "mlcs/formation/state"]
    assert scenes[0] < formation[0] - 5e9 and scenes[-1] > formation[-1] + 5e9      # take-off to landing
    assert count["mlcs/uav/1/setpoint"] > n                      # assembly and return too
    times = [t for topic, _, t, _ in messages if topic == "mlcs/formation/state"]
    assert np.allclose(np.diff(times) / 1e9, 1.0 / 50.0, atol=1e-6)   # vehicle time, tick by tick


def test_the_recorded_formation_is_the_time_series(run):
    folder, _, messages = run
    series = np.load(folder / "timeseries.npz")
    states = [schemas.decode(data, "application/json;mlcs.FormationState/1")
              for topic, _, _, data in messages if topic == "mlcs/formation/state"]
    t = np.array([s.t for s in states])
    np.testing.assert_allclose(t, series["t"], atol=1e-12)
    xi = np.array([s.xi for s in states])
    cols = [f"xi{i}_{a}" for i in (1, 2, 3) for a in "xyz"]
    np.testing.assert_allclose(xi, np.column_stack([series[c] for c in cols]), atol=1e-12)
    kinds = [schemas.decode(d, "application/json;mlcs.Event/1").kind for topic, _, _, d in messages if topic == "mlcs/events"]
    assert kinds == [e["kind"] for e in json.loads((folder / "events.json").read_text())]


def test_no_mcap_leaves_it_out_and_changes_nothing_else(run, tmp_path):
    folder, _, _ = run
    assert sim_main(["circle-yaw", "--duration", f"{DURATION_S:g}", "--quiet", "--no-mcap", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / "flight.mcap").exists()
    with_, without = (json.loads((f / "report.json").read_text()) for f in (folder, tmp_path))
    assert with_["errors"] == without["errors"]                   # recording never touches the flight


def test_mlcs_plot_draws_the_figures_from_an_mcap_file(run, tmp_path):
    folder, _, _ = run
    from ground_station.cli.plot import main as plot_main
    from ground_station.cli.plot import series_from_mcap
    mcap_series = series_from_mcap(folder / "flight.mcap")
    series = np.load(folder / "timeseries.npz")
    np.testing.assert_allclose(mcap_series.t, series["t"])
    np.testing.assert_allclose(mcap_series.q_tilde[:, 0], series["err_x_F"], atol=1e-12)   # the same errors
    assert plot_main([str(folder / "flight.mcap"), "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["angle_errors.png", "path3d.png",
                                                              "position_errors.png", "shape_errors.png"]
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n but nothing after")
    assert plot_main([str(broken)]) == 2


def test_errors_are_named_in_mm_and_degrees(viewed):
    """/errors is mlcs/formation/error's q̃ by name, scaled for a Plot panel."""
    pairs = list(zip(viewed["mlcs/formation/error"], viewed["/errors"]))
    assert len(pairs) > 900
    for (t1, raw), (t2, named) in pairs:
        assert t1 == t2 and raw["t"] == named["t"]
        assert named["x_F_mm"] == pytest.approx(1000 * raw["q_tilde"][0], abs=1e-9)
        assert named["psi_F_deg"] == pytest.approx(math.degrees(raw["q_tilde"][5]), abs=1e-9)
        assert named["beta_F_deg"] == pytest.approx(math.degrees(raw["q_tilde"][8]), abs=1e-9)
        assert named["rot_deg"] == pytest.approx(math.degrees(raw["rot"]), abs=1e-9)


def test_scene_transforms_and_map_say_where_the_formation_is(viewed):
    """In the mission, the scene's actual structure is the formation state's ξ; the transforms
    world → formation → uav<i> compose back to each vehicle; the map positions are the same
    places on the PX4 SITL home's map."""
    states = viewed["mlcs/formation/state"]
    checked = 0
    for (t, scene), (t_tf, tfs), (_, fix1) in zip(viewed["/scene"], viewed["/tf"], viewed["/location/uav1"]):
        assert t == t_tf
        entity = {e.id: e for e in scene.entities}["formation"]
        spheres = np.array([[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres])
        assert [x.text for x in entity.texts] == ["uav1", "uav2", "uav3"]
        frames = {f.child_frame_id: f for f in tfs.transforms}
        assert {f.parent_frame_id for f in tfs.transforms} == {"world", "formation"}
        f = frames["formation"]
        r_f = Rotation.from_quat([f.rotation.x, f.rotation.y, f.rotation.z, f.rotation.w])
        centre = np.array([f.translation.x, f.translation.y, f.translation.z])
        for i in (1, 2, 3):                                            # the tree puts each vehicle where the sphere is
            u = frames[f"uav{i}"].translation
            np.testing.assert_allclose(centre + r_f.apply([u.x, u.y, u.z]), spheres[i - 1], atol=1e-9)
        lat, lon, alt = ned_to_geodetic(*enu_to_ned(*spheres[0]), *SITL_HOME)
        assert (fix1.latitude, fix1.longitude, fix1.altitude) == pytest.approx((lat, lon, alt), abs=1e-9)
        assert fix1.frame_id == "uav1"
        prior = [(ts, s) for ts, s in states if ts < t]                # drawn before this tick's formation
        if entity.lines and prior and t - prior[-1][0] < 0.1e9:
            state = prior[-1][1]
            xi = np.array([[p.x, p.y, p.z] for p in entity.lines[1].points])
            np.testing.assert_allclose(xi, np.reshape(state["xi"], (3, 3)), atol=1e-12)
            xi_d = np.array([[p.x, p.y, p.z] for p in entity.lines[0].points])
            np.testing.assert_allclose(xi_d, np.reshape(state["xi_d"], (3, 3)), atol=1e-12)
            np.testing.assert_allclose(spheres, xi, atol=0.05)          # the truth, a few mm from ξ in ideal sim
            checked += 1
    assert checked > 150                                              # ~20 s of mission at 10 Hz
    paths = [e for _, s in viewed["/scene"] for e in s.entities if e.id == "desired_path"]
    assert len(paths) >= 10 and len(paths[0].lines[0].points) == 400   # every 5 s, the whole mission


def test_mlcs_plot_draws_the_scene_at_a_mission_time(run, tmp_path):
    """`mlcs plot FILE --scene T`: the recording's /scene at mission time T (nearest of 10 Hz)
    with the /errors up to it, as a PNG; a recording without a formation scene is refused."""
    folder, _, _ = run
    from ground_station.cli.plot import main as plot_main
    from ground_station.outputs.scene_figure import _at
    entity, path, errors, t = _at(folder / "flight.mcap", 12.0)
    assert abs(t - 12.0) <= 0.05 and len(entity.spheres) == 3 and len(path.lines[0].points) == 400
    assert errors[-1]["t"] <= t + 1e-6 and len(errors) == pytest.approx(50 * t, abs=3)
    assert plot_main([str(folder), "--scene", "12", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "scene.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    empty = tmp_path / "empty"
    assert sim_main(["circle-yaw", "--duration", "2", "--no-land", "--quiet", "--no-mcap", "--out", str(empty)]) == 0
    assert plot_main([str(empty), "--scene"]) == 1                     # no flight.mcap there


def test_the_whole_circle_yaw_stays_under_20_mb(tmp_path):
    """Issue 12's size bound, on the longest shipped paper mission (200 s) from mlcs sim; mlcs fly's
    (states, health and truth too) is measured by benchmarks.recording_cost and make demo."""
    assert sim_main(["circle-yaw", "--quiet", "--out", str(tmp_path)]) == 0
    size = (tmp_path / "flight.mcap").stat().st_size
    assert 2e6 < size < 20e6, size


def test_heard_samples_are_logged_at_the_flight_time_they_were_heard_at(tmp_path, monkeypatch):
    """`mlcs fly`'s tap (FlightMcap.tap): a sample is stamped with the wall clock when
    heard and written at the next drain at the flight time of that instant (the fleet's clock
    read once, the wall time since scaled by the speed factor), never before the one before it;
    a sample of a schema not ours is left out."""
    from ground_station.outputs import flight_mcap
    from ground_station.outputs.flight_mcap import FlightMcap
    from ground_station.planner.mission import load_mission
    wall = [100.0]
    monkeypatch.setattr(flight_mcap.time, "monotonic", lambda: wall[0])
    flight_t = [0.0]
    rec = FlightMcap(tmp_path / "f.mcap", load_mission("circle-yaw"), start_wall=1000.0, own_messages=False)
    tap = rec.tap(lambda: flight_t[0], lambda: 5.0)
    st = schemas.State(sysid=1, t=0.0, position=[1.0, 2.0, 3.0], velocity=[0.0, 0.0, 0.0], attitude=[0.0, 0.0, 0.0],
                  local_ned=[2.0, 1.0, -3.0], received=0.0)
    payload, encoding = schemas.encode(st)
    for heard in (100.0, 100.1, 100.2):                       # heard 0.2, 0.1 and 0 wall s before the drain
        wall[0] = heard
        tap("mlcs/uav/1/state", payload, encoding)
    tap("mlcs/uav/1/other", b"{}", "application/json;not.Ours/1")
    flight_t[0] = 30.0                                          # the fleet's clock at the drain
    rec.on_tick("mission", 30.0)
    wall[0] = 100.3
    tap("mlcs/uav/1/state", payload, encoding)
    flight_t[0] = 29.0                                          # the clock went back by a state's jitter
    wall[0] = 100.35
    rec.on_tick("mission", 30.1)
    rec.close()
    with open(tmp_path / "f.mcap", "rb") as f:
        logged = [(ch.topic, (msg.log_time - 1000 * 10**9) / 1e9) for _, ch, msg in make_reader(f).iter_messages()
                  if ch.topic.startswith("mlcs/")]
    assert [k for k, _ in logged] == ["mlcs/uav/1/state"] * 4
    assert [t for _, t in logged] == pytest.approx([29.0, 29.5, 30.0, 30.0])


def test_truth_is_logged_at_the_flight_time_it_was_due_at(tmp_path, monkeypatch):
    """A vehicle puts its truth in bursts (vehicle_sitl.truth): each sample of a burst heard at
    once is written at the flight time its `wall` says it was due at (the speed factor scaling the
    wall time before the drain), never after the drain (a clock ahead) nor before the key's last
    sample; a payload without `wall` falls back to the time it was heard at."""
    from ground_station.outputs import flight_mcap
    from ground_station.outputs.flight_mcap import FlightMcap
    from ground_station.planner.mission import load_mission
    clock = [5000.0]
    monkeypatch.setattr(flight_mcap.time, "monotonic", lambda: 100.0)      # every sample heard now
    monkeypatch.setattr(flight_mcap.time, "time", lambda: clock[0])
    flight_t = [30.0]
    rec = FlightMcap(tmp_path / "f.mcap", load_mission("circle-yaw"), start_wall=1000.0, own_messages=False)
    tap = rec.tap(lambda: flight_t[0], lambda: 2.0)

    def truth(wall: float) -> tuple[bytes, str]:
        return schemas.encode(schemas.Truth(sysid=1, t=0.0, wall=wall, origin=(47.0, 8.0, 400.0), local_position=(0.0, 0.0, 1.0),
                                  velocity=(0.0, 0.0, 0.0), attitude=(0.0, 0.0, 0.0), body_rates=(0.0, 0.0, 0.0),
                                  wind=(0.0, 0.0, 0.0), motor_speeds=None))
    for wall in (4999.90, 4999.92, 4999.94, 4999.96, 4999.98, 5000.5):   # a burst, the last one's clock ahead
        tap("mlcs/sim/1/truth", *truth(wall))
    rec.on_tick("mission", 30.0)
    clock[0], flight_t[0] = 5000.2, 30.4
    tap("mlcs/sim/1/truth", *truth(4999.0))                              # due before the last one written
    tap("mlcs/sim/2/truth", b"{}", truth(0.0)[1])                         # no wall: when it was heard
    rec.on_tick("mission", 30.4)
    rec.close()
    with open(tmp_path / "f.mcap", "rb") as f:
        logged = [(ch.topic, (msg.log_time - 1000 * 10**9) / 1e9) for _, ch, msg in make_reader(f).iter_messages()
                  if ch.topic.startswith("mlcs/")]
    assert [t for k, t in logged if k == "mlcs/sim/1/truth"] == pytest.approx(
        [29.8, 29.84, 29.88, 29.92, 29.96, 30.0, 30.0], abs=1e-6)
    assert [t for k, t in logged if k == "mlcs/sim/2/truth"] == pytest.approx([30.4], abs=1e-6)
