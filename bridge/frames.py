"""ENU <-> NED and local <-> geodetic conversions: the one place where frames convert.

The ground station, planner and formation layer work in ENU (x east, y north, z up, paper's
figures, ROS REP-103); MAVLink is NED. Yaw: psi_NED = pi/2 - psi_ENU.

Geodetic conversion uses the azimuthal equidistant projection PX4 uses for its local frame
(`map_projection` in PX4's geo library), so a position derived from our GLOBAL_POSITION_INT
and one from a real PX4 agree.
"""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6371000.0  # PX4 CONSTANTS_RADIUS_OF_EARTH


def enu_to_ned(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Position, velocity or acceleration vector from ENU to NED."""
    return y, x, -z


def ned_to_enu(n: float, e: float, d: float) -> tuple[float, float, float]:
    """Position, velocity or acceleration vector from NED to ENU."""
    return e, n, -d


def wrap_pi(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu: float) -> float:
    """Heading from ENU (counter-clockwise from east) to NED (clockwise from north)."""
    return wrap_pi(math.pi / 2.0 - yaw_enu)


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """Heading from NED to ENU; the map is its own inverse."""
    return wrap_pi(math.pi / 2.0 - yaw_ned)


def geodetic_to_ned(lat_deg: float, lon_deg: float, alt_m: float,
                    ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float
                    ) -> tuple[float, float, float]:
    """NED offset of a geodetic point from a reference (PX4 map_projection_project)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    cos_d_lon = math.cos(lon - lon0)
    arg = min(1.0, max(-1.0, math.sin(lat0) * sin_lat + math.cos(lat0) * cos_lat * cos_d_lon))
    c = math.acos(arg)
    k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
    north = k * (math.cos(lat0) * sin_lat - math.sin(lat0) * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS_M
    return north, east, -(alt_m - ref_alt_m)


def ned_to_geodetic(north: float, east: float, down: float,
                    ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float
                    ) -> tuple[float, float, float]:
    """Geodetic point at a NED offset from a reference (PX4 map_projection_reproject)."""
    x, y = north / EARTH_RADIUS_M, east / EARTH_RADIUS_M
    lat0, lon0 = math.radians(ref_lat_deg), math.radians(ref_lon_deg)
    c = math.hypot(x, y)
    if c < 1e-15:
        return ref_lat_deg, ref_lon_deg, ref_alt_m - down
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), math.degrees(lon), ref_alt_m - down
