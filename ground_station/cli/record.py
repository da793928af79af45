"""`mlcs record` and `mlcs replay`: any zenoh traffic of ours to MCAP and back (issue 12).

    mlcs record [--out FILE.mcap] [--connect ENDPOINT] [--duration S] [KEYEXPR …]
    mlcs replay FILE.mcap [--speed K] [--connect ENDPOINT]

`record` subscribes (default `mlcs/**`) and writes one JSON channel per key, with our schema
where the encoding names one (flight_mcap.JsonChannels), log time = when it arrived.
`replay` republishes every `mlcs/…` JSON channel of a recording (or of a run folder's
flight.mcap) with its original encoding and timing (÷ K), so `mlcs monitor`, `mlcs view` and any
subscriber see it again; Foxglove's own channels (/scene, /tf, /log) are not zenoh topics and
stay in the file.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import foxglove
import zenoh
from mcap.reader import make_reader

from bridge.stop_signal import stop_on_signals, wait_until_stopped
from bridge.zenoh import keys, schemas, sessions
from ground_station.outputs.flight_mcap import JsonChannels


def _session(a: argparse.Namespace, prog: str) -> zenoh.Session | None:
    try:
        return sessions.open_session("client", a.zenoh_config, a.connect)
    except sessions.ConfigError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return None


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help=f"zenoh router (default ${sessions.ENDPOINT_ENV} or {sessions.DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config file")


def record_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs record", description="Record zenoh traffic to an MCAP file.")
    p.add_argument("keyexprs", nargs="*", default=[keys.ALL], metavar="KEYEXPR", help="default mlcs/**")
    p.add_argument("--out", type=Path, default=None, help="MCAP file (default mlcs-<UTC time>.mcap)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    _common(p)
    a = p.parse_args(argv)
    out = a.out or Path(time.strftime("mlcs-%Y%m%dT%H%M%SZ.mcap", time.gmtime()))
    session = _session(a, "mlcs record")
    if session is None:
        return 1
    stop = stop_on_signals()
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(out, allow_overwrite=True, context=ctx)
    channels, lock = JsonChannels(ctx), threading.Lock()
    counts = {"recorded": 0, "skipped": 0}

    def on_sample(sample) -> None:
        encoding = str(sample.encoding)
        with lock:
            if not encoding.startswith(schemas.MIME) or stop.is_set():
                counts["skipped"] += 1                     # not JSON: not ours to put in a JSON channel
                return
            channels.log(str(sample.key_expr), schemas.SCHEMAS.get(schemas.schema_of(encoding)),
                         sample.payload.to_bytes(), time.time_ns())
            counts["recorded"] += 1

    subs = [session.declare_subscriber(k, on_sample) for k in a.keyexprs]
    print(f"mlcs record: {', '.join(a.keyexprs)} -> {out}; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        wait_until_stopped(stop, a.duration)
    finally:
        stop.set()
        for s in subs:
            s.undeclare()
        with lock:
            writer.close()
        session.close()
    print(f"mlcs record: {counts['recorded']} samples in {out} ({counts['skipped']} not JSON, skipped)",
          file=sys.stderr)
    return 0


def replay_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="mlcs replay", description="Republish an MCAP recording on zenoh.")
    p.add_argument("file", type=Path, help="an MCAP file from mlcs record, or a run folder's flight.mcap")
    p.add_argument("--speed", type=float, default=1.0, metavar="K", help="K times the original pace")
    _common(p)
    a = p.parse_args(argv)
    if not a.speed > 0:
        print("mlcs replay: --speed must be > 0", file=sys.stderr)
        return 2
    try:
        f = open(a.file, "rb")
    except OSError as e:
        print(f"mlcs replay: cannot read {a.file}: {e.strerror}", file=sys.stderr)
        return 2
    session = _session(a, "mlcs replay")
    if session is None:
        return 1
    stop = stop_on_signals()
    pubs: dict[tuple[str, str], zenoh.Publisher] = {}
    sent = 0
    try:
        with f:
            t0 = wall0 = None
            for schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
                if stop.is_set():
                    break
                if channel.message_encoding != "json" or not channel.topic.startswith("mlcs/"):
                    continue
                name = schema.name if schema is not None else ""
                encoding = f"{schemas.MIME};{name}" if name in schemas.SCHEMAS else schemas.MIME
                if t0 is None:
                    t0, wall0 = msg.log_time, time.monotonic()
                delay = wall0 + (msg.log_time - t0) / 1e9 / a.speed - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
                pub = pubs.get((channel.topic, encoding))
                if pub is None:
                    # BLOCK, not telemetry's DROP: a replay is for seeing every sample again, and a
                    # burst at x20 otherwise loses some on a busy machine
                    pub = pubs[(channel.topic, encoding)] = session.declare_publisher(
                        channel.topic, encoding=zenoh.Encoding(encoding),
                        congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(msg.data)
                sent += 1
    except Exception as e:  # noqa: BLE001 - the mcap reader raises its own errors on a broken file
        print(f"mlcs replay: {a.file} is not a readable MCAP file ({e})", file=sys.stderr)
        return 2
    finally:
        for pub in pubs.values():
            pub.undeclare()
        session.close()
    print(f"mlcs replay: {sent} samples from {a.file} at x{a.speed:g}", file=sys.stderr)
    return 0
