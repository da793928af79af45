"""Which vehicles a connection carries: the autopilots heard on it, by sysid.

A mesh or telemetry radio or a mavlink-router endpoint delivers several vehicles on one URL.
To fly or bridge them the ground station first listens for their heartbeats; the connection
stays open meanwhile (bridge.link.connection shares it), so the links opened afterwards
with `URL#sysid=N` lose nothing that was said in between.
"""

from __future__ import annotations

import threading
import time

from bridge.link.connection import MavlinkConnection
from bridge.link.errors import VehicleAddress
from bridge.link.stats import LinkStats
from bridge.link.vehicle_link import is_autopilot_heartbeat
from bridge.mavlink.dialect import MAVLinkMessage
from bridge.mavlink.url import parse_url, url_sysid, with_sysid

HEARD_SETTLE_S = 1.1    # wall s without a new heartbeat (1 Hz each) before a link's vehicles are all known


class SystemsHeard:
    """Listen on each URL that names no sysid for its autopilots' heartbeats, until close()."""

    def __init__(self, urls: list[str], signing_key: bytes | None = None, *, source_system: int = 255,
                 source_component: int = 190) -> None:
        self._urls_given = list(urls)
        self._urls = [u for u in dict.fromkeys(urls) if url_sysid(u) is None]
        self._heard: dict[str, list[int]] = {u: [] for u in self._urls}
        self._changed = threading.Condition()
        self._listening = [
            MavlinkConnection(VehicleAddress(u), parse_url(u), source_system=source_system,
                              source_component=source_component, signing_key=signing_key, tlog=None,
                              stats=LinkStats(), on_message=lambda m, u=u: self._note(u, m),
                              stop=threading.Event())
            for u in self._urls]

    def open(self, timeout: float) -> "SystemsHeard":
        """Open every connection listened to (tcp: retried for about `timeout` s)."""
        try:
            for c in self._listening:
                c.open(timeout)
        except Exception:
            self.close()
            raise
        return self

    def close(self) -> None:
        for c in self._listening:
            c.close(1.0)

    def __enter__(self) -> "SystemsHeard":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def count(self) -> int:
        """The vehicles known: one per URL that names a sysid, and every system heard."""
        with self._changed:
            return len(self._urls_given) - len(self._urls) + sum(map(len, self._heard.values()))

    def heard(self) -> dict[str, list[int]]:
        """Every listened URL and the sysids heard on it, in the order first heard."""
        with self._changed:
            return {u: list(s) for u, s in self._heard.items()}

    def vehicle_urls(self) -> list[str]:
        """The URLs given, with each listened one that carries several systems replaced by a `URL#sysid=N`
        for each, in sysid order (one that carries one, or none heard, stays as it is)."""
        heard = self.heard()
        return [v for u in self._urls_given
                for v in ([with_sysid(u, s) for s in sorted(heard[u])] if len(heard.get(u, ())) > 1 else [u])]

    def wait(self, wall_s: float, settle_s: float, count: int | None = None) -> list[str]:
        """Until enough is heard — `count` vehicles in all (a URL that names a sysid counts one),
        or without a count one on every URL listened to — and nothing new for settle_s, or until
        wall_s passes; then the vehicle URLs (vehicle_urls)."""
        deadline = time.monotonic() + wall_s
        with self._changed:
            while (left := deadline - time.monotonic()) > 0:
                if count is None:
                    enough = all(self._heard.values())
                else:
                    enough = self.count() >= count
                if not enough:
                    self._changed.wait(left)
                elif not self._changed.wait(min(settle_s, left)):
                    break
        return self.vehicle_urls()

    def wait_briefly(self, timeout_s: float) -> list[str]:
        """wait() for about two heartbeats (at most timeout_s): what a fleet command or the audit
        may spend before acting on every vehicle heard (a silent URL keeps its own timeout)."""
        return self.wait(min(timeout_s, 2 * HEARD_SETTLE_S), HEARD_SETTLE_S)

    def describe(self) -> str:
        """What is known, for an operator: 'udpin://…:14540: sysids 1, 2; udpin://…:14541#sysid=3: named'."""
        heard = self.heard()
        return "; ".join(f"{u}: named" if u not in heard else
                         f"{u}: {'sysids ' + ', '.join(map(str, sorted(heard[u]))) if heard[u] else 'no autopilot heard'}"
                         for u in dict.fromkeys(self._urls_given))

    def _note(self, url: str, m: MAVLinkMessage) -> None:
        if not is_autopilot_heartbeat(m):
            return
        with self._changed:
            heard = self._heard[url]
            if m.get_srcSystem() not in heard:
                heard.append(m.get_srcSystem())
                self._changed.notify_all()
