"""pymavlink's mavutil in MAVLink 2 mode, shared by every module of the vehicle link.

MAVLink 2 is what PX4 speaks and what signing needs. mavutil picks its protocol when first
imported, so MAVLINK20 is set before the import; if mavutil was already imported in MAVLink 1
mode it is switched now, because pymavlink's own switch on the first MAVLink 2 frame would
rebuild conn.mav and drop signing.
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink
MAVLinkMessage = Any  # pymavlink's MAVLink_message (dialect-specific module, so typed loosely)
