"""The MAVLink mission protocol of one vehicle, as PX4 v1.17's mavlink_mission.cpp runs it.

Upload (MISSION_COUNT, then MISSION_REQUEST_INT / MISSION_ITEM_INT per item, then MISSION_ACK),
download (MISSION_REQUEST_LIST, MISSION_COUNT, requests and items, the client's ACK) and
MISSION_CLEAR_ALL, for missions, fences and rally points alike. One transfer at a time, with
one partner; PX4's answers to everything else (busy, out of sequence, partner mismatch) are
kept, because clients are written against them: a duplicate last item is acknowledged again,
an out-of-sequence item is ignored and re-requested. The vehicle re-requests a missing item
every 0.25 s and gives a transfer up after 5 s of silence, so an upload survives a lossy link.
Times are simulation time, the vehicle's only clock. A plan is replaced only when complete.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Callable

from pymavlink.dialects.v20 import common as mav

from vehicle_sitl.autopilot.mission_items import (
    ALL_TYPES,
    CAPACITY,
    FENCE,
    GLOBAL_FRAMES,
    MISSION,
    RALLY,
    MissionItem,
    check,
)

RETRY_S = 0.25        # MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
TIMEOUT_S = 5.0       # MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT
ITEM_KINDS = ("MISSION_ITEM", "MISSION_ITEM_INT")
REQUEST_KINDS = ("MISSION_REQUEST", "MISSION_REQUEST_INT")
Replies = list[mav.MAVLink_message]


@dataclass
class Plans:
    """The vehicle's stored mission, fence and rally points, each with its checksum id.

    `version` counts mission changes (the navigator restarts on one); `start_seq` is the item a
    new mission starts from (the one uploaded as current, or MISSION_SET_CURRENT's).
    """

    items: dict[int, list[MissionItem]] = field(default_factory=lambda: {MISSION: [], FENCE: [], RALLY: []})
    ids: dict[int, int] = field(default_factory=lambda: {MISSION: 0, FENCE: 0, RALLY: 0})
    version: int = 0
    start_seq: int = 0

    def replace(self, mission_type: int, items: list[MissionItem], start_seq: int = 0) -> None:
        crc = 0
        for item in items:
            crc = item.crc(crc)
        self.items[mission_type] = items
        self.ids[mission_type] = crc
        if mission_type == MISSION:
            self.version += 1
            self.start_seq = start_seq

    @property
    def mission(self) -> list[MissionItem]:
        return self.items[MISSION]


class State(Enum):
    IDLE = 0
    GETLIST = 1      # receiving an upload
    SENDLIST = 2     # sending a download


class MissionTransfer:
    """Answers the mission protocol; `due()` gives the retries and timeouts a step may need.

    `route` is whatever identifies the link a message came on (the runner passes its stream
    schedule): retries go back the same way.
    """

    def __init__(self, plans: Plans, sysid: int, announce: Callable[[int, str], None]) -> None:
        self.plans = plans
        self.sysid = sysid
        self.announce = announce
        self.state = State.IDLE
        self.partner = (0, 0)
        self.mission_type = MISSION
        self.seq = 0              # the item expected next (upload) or sent last + 1 (download)
        self.count = 0
        self.route: object = None
        self._received: list[MissionItem] = []
        self._start_seq = 0
        self._last_sent = 0.0
        self._last_recv = 0.0

    def handle(self, m: mav.MAVLink_message, now: float, route: object) -> Replies:
        kind = m.get_type()
        sender = (m.get_srcSystem(), m.get_srcComponent())
        if kind == "MISSION_COUNT":
            return self._count(m, sender, now, route)
        if kind in ITEM_KINDS:
            return self._item(MissionItem.from_message(m), sender, now)
        if kind == "MISSION_REQUEST_LIST":
            return self._request_list(m, sender, now, route)
        if kind in REQUEST_KINDS:
            return self._request(m, sender, now, as_int=kind == "MISSION_REQUEST_INT")
        if kind == "MISSION_ACK":
            return self._ack_received(m, sender)
        if kind == "MISSION_CLEAR_ALL":
            return self._clear_all(m, sender, now)
        if kind == "MISSION_SET_CURRENT":
            return self._set_current(m)
        return []

    def due(self, now: float) -> Replies:
        """A lost request again after RETRY_S; an abandoned transfer given up after TIMEOUT_S."""
        if self.state is not State.IDLE and now - self._last_recv > TIMEOUT_S:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "Operation timeout")
            self.state = State.IDLE
        elif self.state is State.GETLIST and now - self._last_sent > RETRY_S:
            return [self._request_item(now)]
        return []

    # ----- upload ---------------------------------------------------------------------------
    def _count(self, m: mav.MAVLink_mission_count_message, sender: tuple[int, int], now: float,
               route: object) -> Replies:
        kind = getattr(m, "mission_type", MISSION)
        if self.state is State.GETLIST:
            self._last_recv = now
            if sender != self.partner:
                return [self._ack(sender, mav.MAV_MISSION_ERROR, kind)]
            if self.seq == 0:
                return [self._request_item(now)]           # our first request was lost: again
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: Busy")
            return [self._ack(sender, mav.MAV_MISSION_ERROR)]
        if self.state is State.SENDLIST:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: IGN MISSION_COUNT: Busy")
            return [self._ack(sender, mav.MAV_MISSION_ERROR, kind)]
        self._last_recv = now
        self.partner, self.mission_type, self.route = sender, kind, route
        if kind not in CAPACITY:
            return [self._ack(sender, mav.MAV_MISSION_INVALID)]
        if m.count > CAPACITY[kind]:
            return [self._ack(sender, mav.MAV_MISSION_NO_SPACE)]
        if m.count == 0:
            self.plans.replace(kind, [])
            return [self._ack(sender, mav.MAV_MISSION_ACCEPTED)]
        self.state, self.seq, self.count = State.GETLIST, 0, m.count
        self._received, self._start_seq = [], 0
        return [self._request_item(now)]

    def _item(self, item: MissionItem, sender: tuple[int, int], now: float) -> Replies:
        if sender != self.partner:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "REJ. MIS ITEM: partner id mismatch")
            return []
        if item.mission_type != self.mission_type:
            return [self._ack(sender, mav.MAV_MISSION_ERROR)]
        if self.state is State.IDLE:
            if self.seq == item.seq + 1:                    # the last item again: our ACK was lost
                return [self._ack(sender, mav.MAV_MISSION_ACCEPTED)]
            self.announce(mav.MAV_SEVERITY_CRITICAL, "IGN MISSION_ITEM: No transfer")
            return [self._ack(sender, mav.MAV_MISSION_ERROR)]
        if self.state is State.SENDLIST:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "IGN MISSION_ITEM: Busy")
            return [self._ack(sender, mav.MAV_MISSION_ERROR)]
        self._last_recv = now
        if item.seq != self.seq:
            return []                                       # out of sequence: the retry asks again
        result = check(item)
        if result != mav.MAV_MISSION_ACCEPTED:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "IGN MISSION_ITEM: Invalid item")
            self.state = State.IDLE
            return [self._ack(sender, result)]
        self._received.append(item)
        if item.current:
            self._start_seq = item.seq
        self.seq += 1
        if self.seq < self.count:
            return [self._request_item(now)]
        self.state = State.IDLE
        self.plans.replace(self.mission_type, self._received, self._start_seq)
        return [self._ack(sender, mav.MAV_MISSION_ACCEPTED)]

    # ----- download -------------------------------------------------------------------------
    def _request_list(self, m: mav.MAVLink_mission_request_list_message, sender: tuple[int, int], now: float,
                      route: object) -> Replies:
        kind = getattr(m, "mission_type", MISSION)
        if self.state is State.SENDLIST and self.seq == self.count:
            self.state = State.IDLE                         # all sent; the client's ACK was lost
        resend = self.state is State.SENDLIST and kind == self.mission_type and sender == self.partner
        if self.state is not State.IDLE and not resend:
            self.announce(mav.MAV_SEVERITY_INFO, "Mission download request ignored, already active")
            return []
        if kind not in CAPACITY:
            return [self._ack(sender, mav.MAV_MISSION_INVALID, kind)]
        self._last_recv = now
        self.state, self.mission_type, self.partner, self.route = State.SENDLIST, kind, sender, route
        self.seq, self.count = 0, len(self.plans.items[kind])
        return [mav.MAVLink_mission_count_message(sender[0], sender[1], self.count, kind)]

    def _request(self, m: mav.MAVLink_message, sender: tuple[int, int], now: float, as_int: bool) -> Replies:
        if sender != self.partner:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: partner id mismatch")
            return []
        if self.state is State.IDLE:
            return []                                       # PX4 ignores these silently
        if self.state is not State.SENDLIST:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: Busy")
            return []
        if getattr(m, "mission_type", MISSION) != self.mission_type:
            return []
        self._last_recv = now
        if m.seq == self.seq and self.seq < self.count:
            self.seq += 1
        elif m.seq != self.seq - 1:
            self.state = State.IDLE
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: Req. WP was unexpected")
            return [self._ack(sender, mav.MAV_MISSION_ERROR)]
        items = self.plans.items[self.mission_type]
        if m.seq >= len(items):                              # the plan changed under the download
            self.state = State.IDLE
            return [self._ack(sender, mav.MAV_MISSION_ERROR)]
        item = items[m.seq]
        if self.mission_type == FENCE:
            item = replace(item, frame=mav.MAV_FRAME_GLOBAL_INT)   # as PX4 sends fence points back
        msg = item.message(*sender)
        return [msg if as_int else _as_float(msg)]

    def _ack_received(self, m: mav.MAVLink_mission_ack_message, sender: tuple[int, int]) -> Replies:
        if sender != self.partner:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "REJ. WP CMD: partner id mismatch")
            return []
        if self.state is State.SENDLIST and getattr(m, "mission_type", MISSION) == self.mission_type:
            self.state = State.IDLE
        elif self.state is State.GETLIST and m.type == mav.MAV_MISSION_OPERATION_CANCELLED:
            self.state = State.IDLE
        return []

    # ----- clear, set current ---------------------------------------------------------------
    def _clear_all(self, m: mav.MAVLink_mission_clear_all_message, sender: tuple[int, int], now: float) -> Replies:
        if self.state is not State.IDLE:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: IGN CLEAR CMD: Busy")
            return []
        kind = getattr(m, "mission_type", MISSION)
        kinds = (MISSION, FENCE, RALLY) if kind == ALL_TYPES else (kind,) if kind in CAPACITY else ()
        for k in kinds:
            self.plans.replace(k, [])
        result = mav.MAV_MISSION_ACCEPTED if kinds else mav.MAV_MISSION_ERROR
        return [self._ack(sender, result, kind)]

    def _set_current(self, m: mav.MAVLink_mission_set_current_message) -> Replies:
        if self.state is not State.IDLE:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: IGN WP CURR CMD: Busy")
        elif m.seq < len(self.plans.mission):
            self.plans.start_seq = m.seq
            self.plans.version += 1
        else:
            self.announce(mav.MAV_SEVERITY_CRITICAL, "WPM: WP CURR CMD: Not in list")
        return []

    # ----- messages -------------------------------------------------------------------------
    def _request_item(self, now: float) -> mav.MAVLink_mission_request_int_message:
        self._last_sent = now
        return mav.MAVLink_mission_request_int_message(*self.partner, self.seq, self.mission_type)

    def _ack(self, to: tuple[int, int], result: int, mission_type: int | None = None) -> mav.MAVLink_mission_ack_message:
        kind = self.mission_type if mission_type is None else mission_type
        return mav.MAVLink_mission_ack_message(to[0], to[1], result, kind)


def _as_float(m: mav.MAVLink_mission_item_int_message) -> mav.MAVLink_mission_item_message:
    """The legacy MISSION_ITEM for a client that asked with MISSION_REQUEST (degrees as floats)."""
    scale = 1e-7 if m.frame in GLOBAL_FRAMES else 1.0
    return mav.MAVLink_mission_item_message(
        m.target_system, m.target_component, m.seq, m.frame, m.command, m.current, m.autocontinue,
        m.param1, m.param2, m.param3, m.param4, m.x * scale, m.y * scale, m.z, m.mission_type)
