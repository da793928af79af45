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


def axes_enu_to_ned(x: bool, y: bool, z: bool) -> tuple[bool, bool, bool]:
    """Per-axis flags from ENU axis order to NED order (north, east, down) = (y, x, z), no sign;
    its own inverse (e.g. which components of a setpoint are set, for a type_mask)."""
    return y, x, z


axes_ned_to_enu = axes_enu_to_ned


def wrap_pi(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu: float) -> float:
    """Heading from ENU (counter-clockwise from east) to NED (clockwise from north)."""
    return wrap_pi(math.pi / 2.0 - yaw_enu)


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """Heading from NED to ENU; the map is its own inverse."""
    return wrap_pi(math.pi / 2.0 - yaw_ned)


def yaw_rate_enu_to_ned(rate_enu: float) -> float:
    """Yaw rate from ENU (about up, counter-clockwise) to NED (about down, clockwise); its own inverse."""
    return -rate_enu


yaw_rate_ned_to_enu = yaw_rate_enu_to_ned


def body_rates_flu_to_frd(p: float, q: float, r: float) -> tuple[float, float, float]:
    """Body angular rates from FLU (REP-103) to FRD (MAVLink): roll keeps its sign, pitch and yaw
    flip; its own inverse."""
    return p, -q, -r


def body_to_local_ned(v: tuple[float, float, float], yaw_ned: float) -> tuple[float, float, float]:
    """A vector in MAV_FRAME_BODY_NED (x forward, y right, z down, rotated by the vehicle's yaw
    only) as LOCAL_NED."""
    c, s = math.cos(yaw_ned), math.sin(yaw_ned)
    return c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]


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


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler angles (rad) as the quaternion (w, x, y, z) MAVLink's ATTITUDE_QUATERNION and
    SET_ATTITUDE_TARGET carry: one conversion for the vehicle's streams and the tests' clients."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


# ----- fleet frame (appended with the zenoh bridge) -------------------------------------------
def attitude_ned_to_enu(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """ZYX Euler angles of the body from NED/FRD (MAVLink ATTITUDE) to ENU/FLU (REP-103).

    Roll keeps its sign, pitch flips, yaw maps as psi_ENU = pi/2 - psi_NED (its own inverse,
    so the same call converts ENU/FLU back to NED/FRD).
    """
    return roll, -pitch, yaw_ned_to_enu(yaw)


attitude_enu_to_ned = attitude_ned_to_enu


class FleetFrame:
    """One ENU frame for the whole fleet, with its origin at a geodetic point (default: the
    first vehicle's home).

    Every vehicle reports LOCAL_POSITION_NED from its own local origin. PX4's HOME_POSITION
    carries both the home's geodetic position and its position in that local frame
    (x, y, z = N, E, D m), so the local origin's place in the fleet frame is
    ENU(home relative to the fleet origin) - ENU(home's local position). Positions then
    convert with that offset; velocities and accelerations convert without it.
    """

    def __init__(self, origin_lat: float, origin_lon: float, origin_alt: float) -> None:
        self.origin_lat = float(origin_lat)
        self.origin_lon = float(origin_lon)
        self.origin_alt = float(origin_alt)

    def __repr__(self) -> str:
        return f"FleetFrame({self.origin_lat:.7f}, {self.origin_lon:.7f}, {self.origin_alt:.3f})"

    def geodetic_to_enu(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        """ENU position (m) of a geodetic point (deg, deg, m AMSL) in the fleet frame."""
        return ned_to_enu(*geodetic_to_ned(lat, lon, alt, self.origin_lat, self.origin_lon, self.origin_alt))

    def vehicle_origin_offset_enu(self, home_lat: float, home_lon: float, home_alt: float,
                                  home_local_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
                                  ) -> tuple[float, float, float]:
        """ENU position (m) of a vehicle's LOCAL origin in the fleet frame, from its home."""
        he, hn, hu = self.geodetic_to_enu(home_lat, home_lon, home_alt)
        le, ln, lu = ned_to_enu(*home_local_ned)
        return he - le, hn - ln, hu - lu

    @staticmethod
    def to_fleet_enu(local_ned: tuple[float, float, float], offset_enu: tuple[float, float, float]
                     ) -> tuple[float, float, float]:
        """A vehicle's local NED position (m) as a fleet ENU position."""
        e, n, u = ned_to_enu(*local_ned)
        return e + offset_enu[0], n + offset_enu[1], u + offset_enu[2]

    @staticmethod
    def to_vehicle_ned(fleet_enu: tuple[float, float, float], offset_enu: tuple[float, float, float]
                       ) -> tuple[float, float, float]:
        """A fleet ENU position (m) in a vehicle's own local NED frame (for its setpoints)."""
        return enu_to_ned(fleet_enu[0] - offset_enu[0], fleet_enu[1] - offset_enu[1],
                          fleet_enu[2] - offset_enu[2])

    @staticmethod
    def velocity_to_fleet_enu(local_ned: tuple[float, float, float]) -> tuple[float, float, float]:
        """Velocity or acceleration from a vehicle's NED to fleet ENU (no offset: frames are parallel)."""
        return ned_to_enu(*local_ned)

    @staticmethod
    def velocity_to_vehicle_ned(fleet_enu: tuple[float, float, float]) -> tuple[float, float, float]:
        """Velocity or acceleration from fleet ENU to a vehicle's NED."""
        return enu_to_ned(*fleet_enu)

    def local_enu_to_fleet(self, origin: tuple[float, float, float], local_enu: tuple[float, float, float]
                           ) -> tuple[float, float, float]:
        """A position (m) in a vehicle's local ENU frame whose origin is the geodetic point
        `origin` (deg, deg, m AMSL), as mlcs.Truth carries it, in the fleet ENU frame: the same
        offset as vehicle_origin_offset_enu, from the exact origin rather than HOME_POSITION's."""
        oe, on, ou = self.geodetic_to_enu(*origin)
        return oe + local_enu[0], on + local_enu[1], ou + local_enu[2]
