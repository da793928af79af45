"""flight.mcap (issue 12): every `mlcs sim` run folder has one, read back with the `mcap` reader —
our schemas as JSON channels, Foxglove's for viewing, counts that match the time series, times
in order, and messages that say what the run folder's time series says."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from bridge import telemetry as tm
from ground_station.flight_mcap import SCENE_RATE_HZ
from ground_station.sim_cli import main as sim_main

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


def test_every_channel_is_there_with_its_schema(run):
    _, summary, _ = run
    topics = {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding, c.message_encoding)
              for c in summary.channels.values()}
    ours = {"mlcs/events": "mlcs.Event/1", "mlcs/formation/state": "mlcs.FormationState/1",
            "mlcs/formation/error": "mlcs.FormationError/1",
            **{f"mlcs/uav/{i}/setpoint": "mlcs.Setpoint/1" for i in (1, 2, 3)}}
    for topic, schema in ours.items():
        assert topics[topic] == (schema, "jsonschema", "json"), topics
    for topic, schema in {"/scene": "foxglove.SceneUpdate", "/tf": "foxglove.FrameTransforms",
                          "/log": "foxglove.Log"}.items():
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
    assert count["/scene"] == count["/tf"] == math.floor(DURATION_S * SCENE_RATE_HZ + 1e-9) + 1
    assert count["mlcs/uav/1/setpoint"] > n                      # assembly and return too
    times = [t for topic, _, t, _ in messages if topic == "mlcs/formation/state"]
    assert np.allclose(np.diff(times) / 1e9, 1.0 / 50.0, atol=1e-6)   # vehicle time, tick by tick


def test_the_recorded_formation_is_the_time_series(run):
    folder, _, messages = run
    series = np.load(folder / "timeseries.npz")
    states = [tm.decode(data, "application/json;mlcs.FormationState/1")
              for topic, _, _, data in messages if topic == "mlcs/formation/state"]
    t = np.array([s.t for s in states])
    np.testing.assert_allclose(t, series["t"], atol=1e-12)
    xi = np.array([s.xi for s in states])
    cols = [f"xi{i}_{a}" for i in (1, 2, 3) for a in "xyz"]
    np.testing.assert_allclose(xi, np.column_stack([series[c] for c in cols]), atol=1e-12)
    kinds = [tm.decode(d, "application/json;mlcs.Event/1").kind for topic, _, _, d in messages if topic == "mlcs/events"]
    assert kinds == [e["kind"] for e in json.loads((folder / "events.json").read_text())]


def test_no_mcap_leaves_it_out_and_changes_nothing_else(run, tmp_path):
    folder, _, _ = run
    assert sim_main(["circle-yaw", "--duration", f"{DURATION_S:g}", "--quiet", "--no-mcap", "--out", str(tmp_path)]) == 0
    assert not (tmp_path / "flight.mcap").exists()
    with_, without = (json.loads((f / "report.json").read_text()) for f in (folder, tmp_path))
    assert with_["errors"] == without["errors"]                   # recording never touches the flight


def test_mlcs_plot_draws_the_figures_from_an_mcap_file(run, tmp_path):
    folder, _, _ = run
    from ground_station.plot_cli import main as plot_main, series_from_mcap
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
