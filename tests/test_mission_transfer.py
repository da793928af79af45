"""The mission protocol's state machine without sockets: what keeps an upload alive on a lossy
link (a lost request asked again, a duplicate last item acknowledged again, an out-of-sequence
item ignored), and what PX4 answers a second client or a silent one."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mav

from vehicle_sitl.autopilot.mission_transfer import RETRY_S, TIMEOUT_S, MissionTransfer, Plans

REL = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
GCS, OTHER = (245, 190), (246, 190)


def _from(msg, sender=GCS):
    msg.pack(mav.MAVLink(None, srcSystem=sender[0], srcComponent=sender[1]))   # sets the source ids
    return msg


def _item(seq: int):
    return _from(mav.MAVLink_mission_item_int_message(1, 1, seq, REL, mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                                      473977420 + seq, 85455940, 2.0, 0))


def _rig():
    texts: list[str] = []
    return MissionTransfer(Plans(), 1, lambda _sev, text: texts.append(text)), texts


def test_an_upload_survives_lost_requests_duplicates_and_reordering():
    t, _ = _rig()
    (req,) = t.handle(_from(mav.MAVLink_mission_count_message(1, 1, 3, 0)), 0.0, "api")
    assert req.get_type() == "MISSION_REQUEST_INT" and req.seq == 0
    assert t.due(RETRY_S / 2) == []
    (again,) = t.due(RETRY_S + 0.01)                    # the request was lost: asked again
    assert again.seq == 0 and t.route == "api"
    (req,) = t.handle(_item(0), 0.3, "api")
    assert req.seq == 1
    assert t.handle(_item(0), 0.31, "api") == []        # a duplicate of the last one: ignored
    assert t.handle(_item(2), 0.32, "api") == []        # out of sequence: ignored, 1 asked again later
    (req,) = t.handle(_item(1), 0.4, "api")
    (ack,) = t.handle(_item(2), 0.5, "api")
    assert ack.get_type() == "MISSION_ACK" and ack.type == mav.MAV_MISSION_ACCEPTED
    assert [i.seq for i in t.plans.mission] == [0, 1, 2] and t.plans.ids[0] != 0
    (ack,) = t.handle(_item(2), 0.6, "api")             # our ACK was lost: the client sends the last again
    assert ack.type == mav.MAV_MISSION_ACCEPTED


def test_a_second_client_is_refused_and_a_silent_transfer_given_up_keeping_the_old_plan():
    t, texts = _rig()
    t.handle(_from(mav.MAVLink_mission_count_message(1, 1, 1, 0)), 0.0, "api")
    t.handle(_item(0), 0.1, "api")
    assert len(t.plans.mission) == 1
    t.handle(_from(mav.MAVLink_mission_count_message(1, 1, 2, 0)), 1.0, "api")
    assert t.handle(_item(0), 1.1, "api")[0].seq == 1
    assert t.handle(_from(mav.MAVLink_mission_item_int_message(1, 1, 1, REL, 16, 0, 1, 0, 0, 0, 0, 1, 1, 2.0, 0),
                          OTHER), 1.2, "gcs") == []
    assert "REJ. MIS ITEM: partner id mismatch" in texts
    (busy,) = t.handle(_from(mav.MAVLink_mission_count_message(1, 1, 5, 0), OTHER), 1.3, "gcs")
    assert busy.type == mav.MAV_MISSION_ERROR
    t.due(1.3 + TIMEOUT_S + 0.1)                         # 5 s after the last message of the transfer
    assert "Operation timeout" in texts and len(t.plans.mission) == 1   # the half upload replaced nothing
    (req,) = t.handle(_from(mav.MAVLink_mission_count_message(1, 1, 1, 0), OTHER), 7.0, "gcs")
    assert req.target_system == OTHER[0]                # idle again: the other client may upload now
