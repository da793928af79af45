"""PX4 parameters over the MAVLink parameter protocol: read some, or set one and check the echo.

PX4 packs integer parameters bytewise into PARAM_VALUE's float (`bridge.mavlink.px4`'s codec), so a
PARAM_SET must carry the parameter's own type: the type of every PARAM_VALUE seen is kept, and
an unknown one is read first. A reply is recognised only by its name, and either message may be
lost, so a request is sent up to PARAM_ATTEMPTS times within its timeout. Several reads go out
at once (as QGroundControl reads a parameter list): over a lossy radio their round trips and
re-sends overlap instead of adding up.
"""

from __future__ import annotations

import struct
import time
from typing import Callable, Sequence

from bridge.link.errors import VehicleAddress
from bridge.link.inbox import Inbox
from bridge.mavlink.dialect import MAVLinkMessage, mavlink
from bridge.mavlink.px4 import AUTOPILOT_COMPID, decode_param, encode_param, param_value_bytes

PARAM_ATTEMPTS = 3


def param_id(name: str) -> bytes:
    """The 16-byte-max param_id of PARAM_REQUEST_READ/PARAM_SET; ValueError if it cannot be one."""
    raw = name.encode("ascii")
    if not 1 <= len(raw) <= 16:
        raise ValueError(f"parameter name {name!r} must be 1..16 ASCII characters")
    return raw


class ParamProtocol:
    """Parameters of the autopilot at `address`; `send` puts one message on the wire."""

    def __init__(self, address: VehicleAddress, send: Callable[[MAVLinkMessage], None], inbox: Inbox) -> None:
        self._address = address
        self._send = send
        self._inbox = inbox
        self._types: dict[str, int] = {}

    def note(self, m: MAVLinkMessage) -> None:
        """A PARAM_VALUE from the vehicle (reader thread): remember its parameter's type."""
        self._types[m.param_id] = m.param_type

    def get(self, name: str, timeout: float) -> float:
        """PARAM_REQUEST_READ; integer params decoded from PX4's bytewise encoding."""
        value = self.get_many([name], timeout)[name]
        if value is None:
            raise self._address.error(f"no PARAM_VALUE for {name} within {timeout:g}s")
        return value

    def get_many(self, names: Sequence[str], timeout: float) -> dict[str, float | None]:
        """PARAM_REQUEST_READ of every name at once, the unanswered ones sent again up to
        PARAM_ATTEMPTS times within `timeout`; each value decoded (None: never answered)."""
        got = self._param_values(names, lambda n: mavlink.MAVLink_param_request_read_message(
            self._address.sysid, AUTOPILOT_COMPID, param_id(n), -1), timeout)
        return {n: decode_param(param_value_bytes(got[n]), got[n].param_type) if n in got else None for n in names}

    def set(self, name: str, value: float, timeout: float) -> float:
        """PARAM_SET with the param's own type; the value the vehicle echoes, or LinkError if it kept another."""
        pid = param_id(name)
        if name not in self._types:
            self.get(name, timeout)
        kind = self._types[name]
        wire = encode_param(value, kind)
        m = self._param_values([name], lambda _: mavlink.MAVLink_param_set_message(
            self._address.sysid, AUTOPILOT_COMPID, pid, wire, kind), timeout).get(name)
        if m is None:
            raise self._address.error(f"no PARAM_VALUE echo for {name} within {timeout:g}s")
        held = decode_param(param_value_bytes(m), m.param_type)
        want = decode_param(struct.pack("<f", wire), kind)
        if held != want:
            raise self._address.error(f"{name} set to {value:g} but the vehicle kept {held:g}")
        return held

    def _param_values(self, names: Sequence[str], request: Callable[[str], MAVLinkMessage],
                      timeout: float) -> dict[str, MAVLinkMessage]:
        """Send request(name) for every name at once and wait for the PARAM_VALUEs naming them,
        the unanswered ones sent again, up to PARAM_ATTEMPTS rounds within `timeout`."""
        for name in names:
            param_id(name)
        deadline = time.monotonic() + timeout
        got: dict[str, MAVLinkMessage] = {}
        for _ in range(PARAM_ATTEMPTS):
            waiting = {n: self._inbox.register(_naming(n)) for n in names if n not in got}
            if not waiting:
                break
            for n in waiting:
                self._send(request(n))
            slot_end = min(deadline, time.monotonic() + timeout / PARAM_ATTEMPTS)
            for n, w in waiting.items():
                m = self._inbox.wait(w, max(0.0, slot_end - time.monotonic()))
                if m is not None:
                    got[n] = m
        return got


def _naming(name: str) -> Callable[[MAVLinkMessage], bool]:
    """Matches the PARAM_VALUE of parameter `name`."""
    return lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name
