"""Helpers of the zenoh tests: a sample collector, routers and `mlcs` subprocesses on free ports."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from bridge.zenoh import schemas, sessions
from vehicle_sitl.testing.sitl_fleet import die_with_tests, zenoh_endpoint

ROOT = Path(__file__).resolve().parents[2]
HOME = (47.397742, 8.545594, 488.0)
POSITIONS = [(0.0, 0.0), (3.0, 0.0), (0.0, 25.0)]   # E, N m from --home


class Collector:
    """A zenoh callback that keeps (monotonic time, key, kind, encoding, payload) of every sample."""

    def __init__(self) -> None:
        self.items: list[tuple[float, str, zenoh.SampleKind, str, bytes]] = []
        self.cv = threading.Condition()

    def __call__(self, sample) -> None:
        item = (time.monotonic(), str(sample.key_expr), sample.kind, str(sample.encoding),
                sample.payload.to_bytes())
        with self.cv:
            self.items.append(item)
            self.cv.notify_all()

    def wait(self, pred, timeout: float):
        """The first item (from the start) satisfying pred, waiting up to timeout s; None if none."""
        deadline = time.monotonic() + timeout
        with self.cv:
            while True:
                for it in self.items:
                    if pred(it):
                        return it
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cv.wait(left)

    def decoded(self, leaf: str) -> list[schemas.Message]:
        with self.cv:
            items = list(self.items)
        return [schemas.decode(p, e) for _, k, kind, e, p in items
                if kind == zenoh.SampleKind.PUT and k.endswith("/" + leaf)]


def open_router(endpoint: str | None = None) -> tuple[zenoh.Session, str]:
    last = None
    for _ in range(5):
        ep = endpoint or zenoh_endpoint()
        try:
            return zenoh.open(sessions.router_config(ep)), ep
        except zenoh.ZError as exc:   # port taken between probe and bind: try another
            last = exc
    raise RuntimeError(f"cannot start a zenoh router: {last}")


def env_without_zenoh() -> dict:
    env = dict(os.environ)
    env.pop(sessions.CONFIG_ENV, None)
    env.pop(sessions.ENDPOINT_ENV, None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def py(code: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env_without_zenoh(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=die_with_tests, **kw)


def mlcs(*args: str, **kw) -> subprocess.Popen:
    """`mlcs ARGS…` as its own process (pipes, own session, dies with the tests)."""
    return subprocess.Popen([sys.executable, "-m", "ground_station.cli", *args], cwd=ROOT, env=env_without_zenoh(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=die_with_tests, **kw)


def stop_proc(p: subprocess.Popen, timeout: float = 10.0) -> int:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    return p.returncode
