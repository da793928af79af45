"""The key expressions of the zenoh contract (docs/design.md §8); vehicle id = MAVLink sysid.

  mlcs/uav/<id>/state                        application/json;mlcs.State/1
  mlcs/uav/<id>/health                       application/json;mlcs.Health/1
  mlcs/uav/<id>/setpoint                     application/json;mlcs.Setpoint/1
  mlcs/uav/<id>/alive                        liveliness token (no payload; PUT/DELETE)
  mlcs/formation/state                       application/json;mlcs.FormationState/1
  mlcs/formation/error                       application/json;mlcs.FormationError/1
  mlcs/events                                application/json;mlcs.Event/1
  mlcs/sim/<id>/truth                        application/json;mlcs.Truth/1 (SITL only)
"""


from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

PREFIX = "mlcs"
ALL = "mlcs/**"
UAV_STATE_ALL = "mlcs/uav/*/state"
UAV_HEALTH_ALL = "mlcs/uav/*/health"
UAV_SETPOINT_ALL = "mlcs/uav/*/setpoint"
UAV_ALIVE_ALL = "mlcs/uav/*/alive"
FORMATION_STATE = "mlcs/formation/state"
FORMATION_ERROR = "mlcs/formation/error"
EVENTS = "mlcs/events"
SIM_ALL = "mlcs/sim/**"
SIM_TRUTH_ALL = "mlcs/sim/*/truth"
SIM_CONDITIONS_ALL = "mlcs/sim/*/conditions"


def _vehicle_key(kind: str, leaf: str) -> Callable[[int], str]:
    """The key function of one per-vehicle topic: sysid -> "mlcs/<kind>/<sysid>/<leaf>"."""
    return lambda sysid: f"{PREFIX}/{kind}/{int(sysid)}/{leaf}"


uav_state, uav_health, uav_setpoint, uav_alive = (_vehicle_key("uav", leaf)
                                                  for leaf in ("state", "health", "setpoint", "alive"))
sim_truth, sim_conditions = _vehicle_key("sim", "truth"), _vehicle_key("sim", "conditions")


_VEHICLE_KEY = re.compile(r"^mlcs/(uav|sim)/(\d+)/([^/]+)$")


def parse_vehicle_key(key: Any) -> tuple[int, str] | None:
    """(sysid, leaf) of a per-vehicle key ("mlcs/uav/3/state" -> (3, "state")), else None."""
    m = _VEHICLE_KEY.match(str(key))
    return (int(m.group(2)), m.group(3)) if m else None


def sysid_from_key(key: Any) -> int | None:
    """The vehicle id in a per-vehicle key ("mlcs/uav/3/alive" -> 3), None for other keys."""
    parsed = parse_vehicle_key(key)
    return parsed[0] if parsed else None
