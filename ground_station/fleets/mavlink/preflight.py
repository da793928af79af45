"""The pre-flight audit (issue 10; `mlcs check`, ground_station/cli/check.py).

Reads each vehicle's safety parameters (PX4's names) and state over its own MAVLink link, and
refuses (the vehicle and the reason named) settings that would hurt a formation: an
offboard-loss action other than hold or land (a vehicle that loses the ground station must not
fly off on its own through the others), a geofence that would act inside the mission's airspace,
a take-off altitude below the mission's floor, no position estimate. Everything else is a note.
Without a mission the mission-dependent checks are skipped.

`mlcs fly` runs the same audit on its own open links once every vehicle is healthy
(`audit_links`) and refuses in the same way (PreflightRefusal, exit 2) unless `--force`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from bridge.link.errors import LinkError
from bridge.link.vehicle_link import VehicleLink
from bridge.mavlink.frames import FleetFrame
from bridge.mavlink.px4 import OBL_HOLD, OBL_LAND
from ground_station.environment import commanded_positions
from ground_station.planner.mission import Mission

EXIT_REFUSED, EXIT_UNREADABLE = 2, 1
# PX4's parameter reference: what each value of an action parameter does.
OFFBOARD_LOSS = {0: "Position", 1: "Altitude", 2: "Manual", 3: "Return", 4: "Land", 5: "Hold", 6: "Terminate",
                 7: "Disarm"}
GEOFENCE = {0: "None", 1: "Warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}
DATALINK_LOSS = {0: "Disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Lockdown"}
LOW_BATTERY = {0: "Warning", 2: "Land", 3: "Return, then land"}
PARAMS = ("COM_OBL_RC_ACT", "COM_OF_LOSS_T", "NAV_DLL_ACT", "GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST",
          "MIS_TAKEOFF_ALT", "COM_LOW_BAT_ACT")
FIX_3D = 3
POSITION_FRESH_S = 2.0


@dataclass
class Reading:
    """What one vehicle said: its parameters (None: not answered), home, estimate, GPS, battery."""

    url: str
    sysid: int | None = None
    params: dict[str, float | None] = field(default_factory=dict)
    home: tuple[float, float, float] | None = None      # lat deg, lon deg, alt m AMSL
    position: bool = False                             # a fresh LOCAL_POSITION_NED
    gps_fix: int | None = None
    satellites: int | None = None
    battery: float | None = None                       # 0..1
    error: str | None = None


@dataclass(frozen=True)
class Finding:
    item: str
    value: str
    refusal: str | None = None
    note: str | None = None


class PreflightRefusal(RuntimeError):
    """The audit refused the fleet before anything armed; the message has the table and why."""


def read(url: str, key: bytes | None, timeout_s: float) -> Reading:
    """Open a link, read the parameters and the newest state, close it (bounded by timeout_s)."""
    r = Reading(url)
    link = VehicleLink(url, signing_key=key)
    try:
        link.open(timeout=timeout_s)
        read_link(link, r, timeout_s)
    except (LinkError, OSError, ValueError) as e:
        r.error = str(e)
    finally:
        link.close()
    return r


def read_link(link: VehicleLink, r: Reading, timeout_s: float, state_wait_s: float | None = None,
              tries: int = 1) -> Reading:
    """Fill `r` from an open link: the parameters, read all at once (those unanswered again, up to
    `tries` times, each read re-sent within it: a lossy link needs several; None when never
    answered), then home, GPS and battery as last streamed, waiting up to state_wait_s (default
    timeout_s) for home and GPS."""
    r.sysid = link.sysid
    r.params = dict.fromkeys(PARAMS)
    for _ in range(tries):
        missing = [name for name, value in r.params.items() if value is None]
        if not missing:
            break
        r.params.update(link.get_params(missing, timeout=min(3.0, timeout_s)))
    deadline = time.monotonic() + (timeout_s if state_wait_s is None else state_wait_s)
    while time.monotonic() < deadline and (link.latest("HOME_POSITION") is None or link.latest("GPS_RAW_INT") is None):
        time.sleep(0.05)
    home, gps, status = link.latest("HOME_POSITION"), link.latest("GPS_RAW_INT"), link.latest("SYS_STATUS")
    r.position = link.wait_for(lambda m: m.get_type() == "LOCAL_POSITION_NED", POSITION_FRESH_S) is not None
    r.home = None if home is None else (home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3)
    r.gps_fix, r.satellites = (None, None) if gps is None else (gps.fix_type, gps.satellites_visible)
    r.battery = None if status is None or status.battery_remaining < 0 else status.battery_remaining / 100.0
    return r


def audit_links(links: list[VehicleLink], urls: list[str], mission: Mission, timeout_s: float,
                state_wait_s: float, tries: int = 1) -> tuple[str, list[str]]:
    """The table and refusals of `mlcs check` for links a flight already holds, read in parallel."""
    readings = [Reading(u) for u in urls]

    def one(k: int) -> None:
        try:
            read_link(links[k], readings[k], timeout_s, state_wait_s, tries)
        except (LinkError, OSError, ValueError) as e:
            readings[k].error = str(e)
    _in_parallel(one, len(links), timeout_s * (len(PARAMS) * tries + 2))
    findings = _audited(readings, mission)
    text, refusals = report([r for r in readings if not r.error], [f for r, f in zip(readings, findings) if not r.error])
    return text, refusals + [f"{r.url}: could not be read: {r.error}" for r in readings if r.error]


def _in_parallel(work: Callable[[int], None], n: int, join_s: float) -> None:
    """work(0) … work(n-1), one thread each (a vehicle's link waits on the vehicle, not on the others)."""
    threads = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=join_s)


def _audited(readings: list[Reading], mission: Mission | None) -> list[list[Finding]]:
    """Each reading's findings (none for one that could not be read), homes in the mission's frame."""
    homes = homes_enu(readings, mission)
    pts = None if mission is None else commanded_positions(mission)[1]     # once for every vehicle
    return [[] if r.error else audit(r, mission, h, pts) for r, h in zip(readings, homes)]


def _named(table: dict[int, str], value: float | None) -> str:
    if value is None:
        return "not answered"
    return f"{value:g} ({table.get(int(value), 'unknown')})"


def audit(r: Reading, mission: Mission | None, home_enu: np.ndarray | None,
          commanded: np.ndarray | None = None) -> list[Finding]:
    """The findings of one vehicle; home_enu: its home in the mission's frame (None: unknown);
    commanded: the mission's commanded positions (N, n, 3), computed here when not given."""
    p = r.params
    obl = p.get("COM_OBL_RC_ACT")
    out = [Finding("offboard loss action (COM_OBL_RC_ACT)", _named(OFFBOARD_LOSS, obl),
                   refusal=None if obl in (OBL_HOLD, OBL_LAND) else
                   f"COM_OBL_RC_ACT is {_named(OFFBOARD_LOSS, obl)}: a vehicle that loses the ground station must "
                   f"hold ({OBL_HOLD}) or land ({OBL_LAND}), not fly on its own through the formation"),
           Finding("offboard loss timeout (COM_OF_LOSS_T)", "not answered" if p.get("COM_OF_LOSS_T") is None
                   else f"{p['COM_OF_LOSS_T']:g} s"),
           Finding("data link loss action (NAV_DLL_ACT)", _named(DATALINK_LOSS, p.get("NAV_DLL_ACT")),
                   note="no data-link failsafe" if p.get("NAV_DLL_ACT") == 0 else None),
           Finding("low battery action (COM_LOW_BAT_ACT)", _named(LOW_BATTERY, p.get("COM_LOW_BAT_ACT")),
                   note="a low battery only warns" if p.get("COM_LOW_BAT_ACT") == 0 else None),
           Finding("position estimate", "yes" if r.position else "none",
                   refusal=None if r.position else "no position estimate (LOCAL_POSITION_NED): it cannot hold a place"),
           Finding("GPS", "none" if r.gps_fix is None else f"fix type {r.gps_fix}, {r.satellites} satellites",
                   note=None if r.gps_fix is not None and r.gps_fix >= FIX_3D else "no 3-D GPS fix"),
           Finding("battery", "unknown" if r.battery is None else f"{100 * r.battery:.0f} %",
                   note="below 30 %" if r.battery is not None and r.battery < 0.3 else None)]
    if mission is None:
        return out
    pts = commanded if commanded is not None else commanded_positions(mission)[1]
    return out + _mission_findings(p, mission, home_enu, pts)


def _mission_findings(p: dict[str, float | None], mission: Mission, home_enu: np.ndarray | None,
                      pts: np.ndarray) -> list[Finding]:
    """Take-off altitude against the floor; the geofence against the airspace the mission commands."""
    out = []
    alt = p.get("MIS_TAKEOFF_ALT")
    out.append(Finding("take-off altitude (MIS_TAKEOFF_ALT)", "not answered" if alt is None else f"{alt:g} m",
                       refusal=None if alt is None or alt >= mission.min_altitude_m else
                       f"MIS_TAKEOFF_ALT {alt:g} m is below the mission's floor {mission.min_altitude_m:g} m"))
    home = np.zeros(3) if home_enu is None else home_enu
    reach = float(np.max(np.hypot(pts[:, :, 0] - home[0], pts[:, :, 1] - home[1])))
    top = float(np.max(pts[:, :, 2] - home[2]))
    action, hor, ver = p.get("GF_ACTION"), p.get("GF_MAX_HOR_DIST"), p.get("GF_MAX_VER_DIST")
    acts = action is not None and action >= 2            # None and Warning never take the vehicle away
    small = [f"{name} {limit:g} m < the mission's {need:.1f} m" for name, limit, need in
             (("GF_MAX_HOR_DIST", hor, reach), ("GF_MAX_VER_DIST", ver, top)) if limit is not None and 0 < limit < need]
    out.append(Finding("geofence (GF_ACTION, GF_MAX_HOR/VER_DIST)",
                       f"{_named(GEOFENCE, action)}, {hor if hor is not None else '?'} m, "
                       f"{ver if ver is not None else '?'} m",
                       refusal=f"the geofence ({GEOFENCE.get(int(action), action)}) is smaller than the mission: "
                               + "; ".join(small) if acts and small else None,
                       note="home unknown: reach measured from the origin" if home_enu is None else None))
    return out


def homes_enu(readings: list[Reading], mission: Mission | None) -> list[np.ndarray | None]:
    """Each vehicle's home in the fleet frame: the mission's origin, else the first vehicle's home."""
    o = mission.origin if mission is not None else None
    ref = (o.lat_deg, o.lon_deg, o.alt_m) if o is not None else next((r.home for r in readings if r.home), None)
    if ref is None:
        return [None] * len(readings)
    frame = FleetFrame(*ref)
    return [None if r.home is None else np.array(frame.geodetic_to_enu(*r.home)) for r in readings]


def report(readings: list[Reading], findings: list[list[Finding]]) -> tuple[str, list[str]]:
    """The table (one row per item, one column per vehicle) and the refusals, one line each."""
    names = [f"vehicle {r.sysid}" if r.sysid is not None else r.url for r in readings]
    items = [f.item for f in findings[0]] if findings and findings[0] else []
    width = max([len(i) for i in items] + [4])
    cols = [max(len(n), *(len(f.value) + 2 for f in fs)) if fs else len(n) for n, fs in zip(names, findings)]
    lines = [(" " * width + " | " + " | ".join(n.ljust(c) for n, c in zip(names, cols))).rstrip()]
    for k, item in enumerate(items):
        cells = []
        for fs, c in zip(findings, cols):
            f = fs[k] if k < len(fs) else None
            mark = "" if f is None else ("✗ " if f.refusal else ("! " if f.note else "  "))
            cells.append((mark + (f.value if f else "")).ljust(c))
        lines.append((item.ljust(width) + " | " + " | ".join(cells)).rstrip())
    refusals = [f"{n}: {f.refusal}" for n, fs in zip(names, findings) for f in fs if f.refusal]
    notes = [f"{n}: {f.item}: {f.note}" for n, fs in zip(names, findings) for f in fs if f.note]
    return "\n".join(lines + [""] + [f"note: {t}" for t in notes]), refusals


def check(urls: list[str], mission: Mission | None, key: bytes | None, timeout_s: float
          ) -> tuple[list[Reading], list[list[Finding]]]:
    """Read every vehicle in parallel (one thread and link each) and audit it."""
    readings: list[Reading | None] = [None] * len(urls)

    def one(k: int) -> None:
        readings[k] = read(urls[k], key, timeout_s)
    _in_parallel(one, len(urls), timeout_s * 3 + 30)
    done = [r if r is not None else Reading(u, error="no answer in time") for r, u in zip(readings, urls)]
    return done, _audited(done, mission)
