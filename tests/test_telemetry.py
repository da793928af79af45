"""Zenoh telemetry (bridge.zenoh): schemas, keys, config precedence, sessions through a real
router on a free loopback port, `mlcs router`."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from bridge.zenoh import keys, publishing, schemas, sessions
from vehicle_sitl.testing.sitl_fleet import zenoh_endpoint
from vehicle_sitl.testing.zenoh_helpers import Collector, py, stop_proc


def sample_structs() -> list[schemas.Message]:
    v9 = [float(i) / 10 for i in range(9)]
    return [
        schemas.State(sysid=2, t=12.5, position=(1.0, 2.0, 3.0), velocity=(0.1, -0.2, 0.3),
                 attitude=(0.01, -0.02, 1.5), local_ned=(2.0, 1.0, -3.0), received=1.7e9),
        schemas.Health(sysid=2, t=12.5, mode="OFFBOARD", armed=True, landed_state="IN_AIR",
                  battery_remaining=0.8, link_age=0.2, rx_rate_hz=410.0, prearm_ok=True,
                  origin_enu=(3.0, 0.0, 0.0)),
        schemas.SetpointMsg(sysid=3, t=1.0, position=(0.0, 25.0, 2.0), velocity=(0.5, 0.0, 0.0), yaw=0.3),
        schemas.FormationState(t=4.0, q_d=v9, q=v9, xi_d=v9, xi=v9, lyapunov=0.01),
        schemas.FormationError(t=4.0, q_tilde=v9, rot=0.002, per_vehicle=[0.01, 0.02, 0.03], sysids=[1, 2, 3]),
        schemas.Event(t=5.0, wall=1.7e9, kind="phase", phase="assemble", message="assembling"),
        schemas.Truth(sysid=2, t=12.52, wall=1.7e9, origin=(47.397742, 8.545634, 488.0), local_position=(0.1, -0.2, 2.0),
                 velocity=(0.3, 0.0, -0.1), attitude=(0.01, -0.02, 1.5), body_rates=(0.0, 0.1, -0.2),
                 wind=(1.0, 0.5, 0.0), motor_speeds=(361.0, 360.5, 361.2, 360.9)),
    ]


# ----- schemas and keys -------------------------------------------------------------------------
def test_schema_round_trip_and_encodings():
    names = set()
    for obj in sample_structs():
        payload, enc = schemas.encode(obj)
        assert enc == f"application/json;{type(obj).schema}"
        assert str(zenoh.Encoding(enc)) == enc
        assert schemas.decode(payload, enc) == obj
        json.loads(payload)        # plain JSON for any subscriber
        names.add(type(obj).schema)

        class FakeSample:          # what decode reads off a zenoh Sample
            pass
        s = FakeSample()
        s.payload, s.encoding = zenoh.ZBytes(payload), zenoh.Encoding(enc)
        assert schemas.decode(s) == obj
    assert names == {"mlcs.State/1", "mlcs.Health/1", "mlcs.Setpoint/1", "mlcs.FormationState/1",
                     "mlcs.FormationError/1", "mlcs.Event/1", "mlcs.Truth/1"}
    assert str(zenoh.Encoding.APPLICATION_JSON.with_schema("mlcs.State/1")) == schemas.encoding_of(schemas.State)


@pytest.mark.parametrize("robots", [4, 9, 32])
def test_formation_payloads_carry_n_robots(robots):
    """A formation of N robots is 3N values in mlcs/formation/state and /error (a subscriber of a
    grid-9 flight must decode them); more robots than the planner flies are refused."""
    from ground_station.planner.trajectory import MAX_ROBOTS
    assert schemas.MAX_FORMATION_ROBOTS == MAX_ROBOTS
    v = [float(i) for i in range(3 * robots)]
    for obj in (schemas.FormationState(t=1.0, q_d=v, q=v, xi_d=v, xi=v, lyapunov=0.0),
                schemas.FormationError(t=1.0, q_tilde=v, rot=0.0, per_vehicle=[0.0] * robots)):
        assert schemas.decode(*schemas.encode(obj)) == obj
    too_many = schemas.encode(schemas.FormationError(t=1.0, q_tilde=[0.0] * (3 * MAX_ROBOTS + 3), rot=0.0, per_vehicle=[]))
    with pytest.raises(schemas.SchemaError, match="FormationError"):
        schemas.decode(*too_many)


def test_encode_accepts_numpy_values():
    import numpy as np
    sp = schemas.SetpointMsg(sysid=1, t=np.float64(2.0), position=list(np.array([1.0, 2.0, 3.0])),
                        velocity=np.array([0.1, 0.2, 0.3]), yaw=np.float32(0.5))
    back = schemas.decode(*schemas.encode(sp))
    assert back.position == (1.0, 2.0, 3.0) and back.velocity == pytest.approx((0.1, 0.2, 0.3))
    assert back.t == 2.0 and back.yaw == 0.5 and type(back.t) is float


def test_decode_rejects_unknown_schema_and_bad_payload():
    payload, _ = schemas.encode(sample_structs()[0])
    for enc in ("application/json;mlcs.State/2", "application/json;mlcs.Nope/1", "application/json",
                "text/plain;mlcs.State/1", "zenoh/bytes"):
        with pytest.raises(schemas.SchemaError, match="unknown telemetry schema"):
            schemas.decode(payload, enc)
    bad = json.loads(payload)
    bad["position"] = [1.0, 2.0]                     # a 2-vector is not a position
    with pytest.raises(schemas.SchemaError, match="mlcs.State/1"):
        schemas.decode(json.dumps(bad).encode(), schemas.encoding_of(schemas.State))
    with pytest.raises(schemas.SchemaError):
        schemas.decode(b"{not json", schemas.encoding_of(schemas.Event))
    fe = json.loads(schemas.encode(sample_structs()[4])[0])
    fe["q_tilde"] = fe["q_tilde"][:8]
    with pytest.raises(schemas.SchemaError):
        schemas.decode(json.dumps(fe).encode(), schemas.encoding_of(schemas.FormationError))


def test_keys():
    assert keys.uav_state(3) == "mlcs/uav/3/state"
    assert keys.uav_health(3) == "mlcs/uav/3/health"
    assert keys.uav_setpoint(3) == "mlcs/uav/3/setpoint"
    assert keys.uav_alive(3) == "mlcs/uav/3/alive"
    assert keys.sim_truth(3) == "mlcs/sim/3/truth" and zenoh.KeyExpr(keys.SIM_TRUTH_ALL).intersects(keys.sim_truth(3))
    assert (keys.FORMATION_STATE, keys.FORMATION_ERROR, keys.EVENTS) == \
        ("mlcs/formation/state", "mlcs/formation/error", "mlcs/events")
    assert keys.sysid_from_key("mlcs/uav/12/alive") == 12
    assert keys.parse_vehicle_key(zenoh.KeyExpr("mlcs/sim/4/truth")) == (4, "truth")
    assert keys.sysid_from_key(keys.FORMATION_ERROR) is None
    assert keys.sysid_from_key("mlcs/uav/x/state") is None
    for k in (keys.uav_state(1), keys.uav_health(7)):
        assert zenoh.KeyExpr("mlcs/uav/*/" + k.rsplit("/", 1)[1]).intersects(k)


# ----- config -----------------------------------------------------------------------------------
def _mode(cfg: zenoh.Config) -> str:
    return json.loads(cfg.get_json("mode"))


def _list(cfg: zenoh.Config, key: str) -> list:
    return json.loads(cfg.get_json(key))


def test_config_precedence(tmp_path, monkeypatch):
    monkeypatch.delenv(sessions.CONFIG_ENV, raising=False)
    monkeypatch.delenv(sessions.ENDPOINT_ENV, raising=False)
    # defaults
    c = sessions.load_config("client")
    assert _mode(c) == "client" and _list(c, "connect/endpoints") == [sessions.DEFAULT_ROUTER_ENDPOINT]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    r = sessions.load_config("router")
    assert _mode(r) == "router" and _list(r, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert json.loads(r.get_json("scouting/multicast/enabled")) is False
    assert json.loads(r.get_json("scouting/gossip/enabled")) is False
    # MLCS_ZENOH_ENDPOINT moves the default; an explicit endpoint beats it
    monkeypatch.setenv(sessions.ENDPOINT_ENV, "tcp/127.0.0.1:17447")
    assert _list(sessions.load_config("client"), "connect/endpoints") == ["tcp/127.0.0.1:17447"]
    assert _list(sessions.load_config("router"), "listen/endpoints") == ["tcp/127.0.0.1:17447"]
    assert _list(sessions.load_config("client", endpoint="tcp/127.0.0.1:27447"), "connect/endpoints") == \
        ["tcp/127.0.0.1:27447"]
    # ZENOH_CONFIG beats the defaults; an explicit file beats ZENOH_CONFIG
    env_file = tmp_path / "env.json5"
    env_file.write_text('{ mode: "peer", // a comment, JSON5\n connect: { endpoints: ["tcp/127.0.0.1:1111"] } }')
    arg_file = tmp_path / "arg.json5"
    arg_file.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:2222"] }, }')
    monkeypatch.setenv(sessions.CONFIG_ENV, str(env_file))
    c = sessions.load_config("client", endpoint="tcp/127.0.0.1:27447")
    assert _mode(c) == "peer" and _list(c, "connect/endpoints") == ["tcp/127.0.0.1:1111"]
    c = sessions.load_config("client", path=str(arg_file))
    assert _mode(c) == "client" and _list(c, "connect/endpoints") == ["tcp/127.0.0.1:2222"]
    with pytest.raises(ValueError):
        sessions.load_config("peer")


@pytest.mark.sitl
def test_config_bad_file_errors(tmp_path, monkeypatch):
    monkeypatch.delenv(sessions.CONFIG_ENV, raising=False)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(sessions.ConfigError, match="bad.json5.*not a valid zenoh"):
        sessions.load_config("client", path=str(bad))
    unknown = tmp_path / "unknown.json5"
    unknown.write_text('{ mode: "router", no_such_option: 3 }')
    with pytest.raises(sessions.ConfigError, match="unknown.json5"):
        sessions.load_config("router", path=str(unknown))
    with pytest.raises(sessions.ConfigError, match="missing.json5.*cannot read"):
        sessions.load_config("client", path=str(tmp_path / "missing.json5"))
    monkeypatch.setenv(sessions.CONFIG_ENV, str(bad))
    with pytest.raises(sessions.ConfigError, match="ZENOH_CONFIG"):
        sessions.load_config("client")
    # no router at the endpoint: a clear error once the connect timeout is over
    monkeypatch.delenv(sessions.CONFIG_ENV)
    monkeypatch.setattr(sessions, "CLIENT_CONNECT_TIMEOUT_S", 0.5)
    ep = zenoh_endpoint()
    t0 = time.monotonic()
    with pytest.raises(sessions.ConfigError, match=f"endpoint {ep}.*is a router running"):
        sessions.open_session("client", endpoint=ep)
    assert time.monotonic() - t0 < 5.0


# ----- zenoh sessions ---------------------------------------------------------------------------
def test_pubsub_through_router(clients):
    pub_s, sub_s = clients(), clients()
    got = Collector()
    sub = sub_s.declare_subscriber(keys.ALL, got)
    pubs = publishing.Publishers(pub_s)
    objs = sample_structs()
    topics = [keys.uav_state(2), keys.uav_health(2), keys.uav_setpoint(3), keys.FORMATION_STATE, keys.FORMATION_ERROR,
            keys.EVENTS]
    # The router must know the subscriber before a DROP sample is put (bounded wait), and each
    # sample is waited for before the next: six back to back under DROP may be dropped by
    # design when the machine is loaded, which is not what this test is about.
    deadline = time.monotonic() + 5.0
    while not all(pubs.publisher(k, type(o)).matching_status.matching for k, o in zip(topics, objs)):
        assert time.monotonic() < deadline, "the router never matched the subscriber"
        time.sleep(0.01)
    for k, o in zip(topics, objs):
        assert pubs.put(k, o)
        assert got.wait(lambda it, k=k: it[1] == k, 5.0) is not None, k
    with got.cv:
        items = list(got.items)
    assert [k for _, k, *_ in items] == topics
    for (_, k, kind, enc, payload), o in zip(items, objs):
        assert kind == zenoh.SampleKind.PUT and enc == schemas.encoding_of(o)
        assert schemas.decode(payload, enc) == o
    assert pubs.publisher(keys.EVENTS, schemas.Event).congestion_control == zenoh.CongestionControl.BLOCK
    assert pubs.publisher(keys.uav_state(2), schemas.State).congestion_control == zenoh.CongestionControl.DROP
    pubs.close()
    sub.undeclare()


@pytest.mark.sitl
def test_router_cli_relays_between_clients():
    ep = zenoh_endpoint()
    p = py(f"import sys; from bridge.zenoh.router import router_main; sys.exit(router_main(['--listen', {ep!r}]))")
    try:
        # client sessions wait (up to 5 s) for the router to come up
        a, b = zenoh.open(sessions.client_config(ep)), zenoh.open(sessions.client_config(ep))
        got = Collector()
        sub = b.declare_subscriber(keys.UAV_STATE_ALL, got)
        st = sample_structs()[0]
        pubs = publishing.Publishers(a)
        deadline = time.monotonic() + 5.0        # the router knows the subscriber (a DROP sample)
        while not pubs.publisher(keys.uav_state(st.sysid), schemas.State).matching_status.matching:
            assert time.monotonic() < deadline, "the router never matched the subscriber"
            time.sleep(0.01)
        pubs.put(keys.uav_state(st.sysid), st)
        it = got.wait(lambda it: True, 5.0)
        assert it is not None and schemas.decode(it[4], it[3]) == st
        sub.undeclare()
        a.close()
        b.close()
    finally:
        rc = stop_proc(p)
    err = p.stderr.read()
    assert rc == 0, err
    assert "listening" in err and "stopped" in err
