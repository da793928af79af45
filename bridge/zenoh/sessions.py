"""Zenoh sessions as every mlcs process opens them (docs/design.md §8).

One process runs a router-mode session listening on ``tcp/127.0.0.1:7447`` (the ground station or
`mlcs router`); every other process connects there as a client. Multicast scouting and gossip are
off, so nothing leaves loopback. Config precedence: `load_config`.
"""


from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import zenoh

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
ENDPOINT_ENV = "MLCS_ZENOH_ENDPOINT"      # overrides DEFAULT_ROUTER_ENDPOINT (tests, parallel runs)
CONFIG_ENV = "ZENOH_CONFIG"               # path to a JSON5 file, as zenoh's tools use
CLIENT_CONNECT_TIMEOUT_S = 5.0            # a client waits this long for the router at open
Role = Literal["router", "client"]


class ConfigError(RuntimeError):
    """A zenoh config that cannot be read, or a session that cannot be opened."""


def default_endpoint() -> str:
    """MLCS_ZENOH_ENDPOINT if set, else tcp/127.0.0.1:7447."""
    return os.environ.get(ENDPOINT_ENV, "").strip() or DEFAULT_ROUTER_ENDPOINT


def _quiet(cfg: zenoh.Config) -> zenoh.Config:
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg


def router_config(listen: str | Sequence[str] | None = None, connect: Sequence[str] = ()) -> zenoh.Config:
    """Router mode listening on `listen` only (one endpoint or several; default:
    default_endpoint(), loopback), joined to the routers at `connect` (router to router: a
    router retries them until they answer and again after they restart), no scouting."""
    endpoints = [listen] if isinstance(listen, str) else list(listen or [default_endpoint()])
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("router"))
    cfg.insert_json5("listen/endpoints", json.dumps(endpoints))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return _quiet(cfg)


def client_config(connect: str | None = None, timeout_s: float | None = None) -> zenoh.Config:
    """Client mode connecting to the router at `connect` (default: default_endpoint()), no
    scouting; opening waits up to timeout_s (default CLIENT_CONNECT_TIMEOUT_S) for the router,
    then fails."""
    if timeout_s is None:
        timeout_s = CLIENT_CONNECT_TIMEOUT_S
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("client"))
    cfg.insert_json5("connect/endpoints", json.dumps([connect or default_endpoint()]))
    cfg.insert_json5("connect/timeout_ms", str(int(timeout_s * 1000)))
    return _quiet(cfg)


def _config_file(path: str | os.PathLike, source: str) -> zenoh.Config:
    p = Path(path).expanduser()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            return zenoh.Config.from_file(str(p))
        return zenoh.Config.from_json5(p.read_text())
    except OSError as exc:
        raise ConfigError(f"zenoh config {p} ({source}): cannot read it: {exc.strerror or exc}") from None
    except zenoh.ZError as exc:
        detail = " ".join(str(exc).split())
        raise ConfigError(f"zenoh config {p} ({source}) is not a valid zenoh JSON5 config: {detail}") from None


def config_source(path: str | None = None) -> str:
    """Where load_config would take the config from: "file <p>", "ZENOH_CONFIG <p>" or "defaults"."""
    if path:
        return f"file {path}"
    env = os.environ.get(CONFIG_ENV, "").strip()
    return f"{CONFIG_ENV} {env}" if env else "defaults"


def load_config(role: Role, path: str | None = None, endpoint: str | None = None) -> zenoh.Config:
    """The zenoh config for a router or client session.

    Precedence: `path` (a JSON5 file) > the ZENOH_CONFIG environment variable (a JSON5 file
    path) > our defaults (`router_config` / `client_config`) with `endpoint` (else
    MLCS_ZENOH_ENDPOINT, else tcp/127.0.0.1:7447). Files are used as written; a file that
    cannot be read or parsed raises ConfigError naming it.
    """
    if role not in ("router", "client"):
        raise ValueError(f"zenoh role must be 'router' or 'client', not {role!r}")
    if path:
        return _config_file(path, "--zenoh-config")
    env = os.environ.get(CONFIG_ENV, "").strip()
    if env:
        return _config_file(env, f"from ${CONFIG_ENV}")
    return router_config(endpoint) if role == "router" else client_config(endpoint)


def open_session(role: Role, path: str | None = None, endpoint: str | None = None) -> zenoh.Session:
    """A zenoh session from load_config(role, path, endpoint); ConfigError if it cannot open."""
    return open_session_with(load_config(role, path, endpoint), role, path, endpoint)


def open_session_with(cfg: zenoh.Config, role: Role, path: str | None = None,
                      endpoint: str | None = None) -> zenoh.Session:
    """A zenoh session from a config built by hand (router_config with peers); ConfigError if it
    cannot open."""
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        where = config_source(path)
        if where == "defaults":
            where = f"defaults, endpoint {endpoint or default_endpoint()}"
        hint = ("is the port already in use?" if role == "router" else
                "is a router running there? (`mlcs fly` or `mlcs router` start one; "
                f"set --connect, ${ENDPOINT_ENV} or ${CONFIG_ENV} to point elsewhere)")
        detail = " ".join(str(exc).split())
        raise ConfigError(f"cannot open zenoh {role} session ({where}): {detail} -- {hint}") from None
