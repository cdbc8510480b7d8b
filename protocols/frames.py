"""The one place where MAVLink's local NED frame meets the project's map frame.

Map frame (used everywhere inside): x east, y north, metres; heading theta counter-clockwise
from east, radians. MAVLink LOCAL_NED: x north, y east, z down; yaw clockwise from north.

    x_map = y_ned,  y_map = x_ned,  theta = pi/2 - yaw_ned,  theta_dot = -yawspeed_ned
"""

from __future__ import annotations

import math


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def ned_to_map_xy(x_ned: float, y_ned: float) -> tuple[float, float]:
    return y_ned, x_ned


def map_to_ned_xy(x_map: float, y_map: float) -> tuple[float, float]:
    return y_map, x_map


def yaw_ned_to_heading(yaw_ned: float) -> float:
    """NED yaw (clockwise from north) -> map heading (counter-clockwise from east), wrapped."""
    return wrap_pi(math.pi / 2.0 - yaw_ned)


def heading_to_yaw_ned(theta: float) -> float:
    """Map heading -> NED yaw, wrapped to [-pi, pi) as ATTITUDE reports it."""
    return wrap_pi(math.pi / 2.0 - theta)


def yawspeed_ned_to_map(yawspeed_ned: float) -> float:
    return -yawspeed_ned


def yaw_rate_map_to_ned(yaw_rate_map: float) -> float:
    return -yaw_rate_map


def compass_deg_to_heading(compass_deg: float) -> float:
    """Compass heading in degrees (0 north, 90 east) -> map heading in radians."""
    return wrap_pi(math.radians(90.0 - compass_deg))


def heading_to_compass_deg(theta: float) -> float:
    return (90.0 - math.degrees(theta)) % 360.0


# --- latitude and longitude (the fence's and the mission's items) ------------------------------
# As ArduPilot converts them (AP_Common/Location: LATLON_TO_M, longitude_scale at the mean
# latitude): metres per 1e-7 degree of latitude, on a sphere of 6378100 m.
LATLON_TO_M = 0.011131884502145034


def _longitude_scale(lat_e7: float) -> float:
    return max(math.cos(math.radians(lat_e7 * 1e-7)), 0.01)


def latlon_to_map(lat_e7: float, lon_e7: float, origin_lat_e7: float, origin_lon_e7: float) -> tuple[float, float]:
    """A position in degrees * 1e7 (MISSION_ITEM_INT x, y; GPS_GLOBAL_ORIGIN) -> map (x east,
    y north, m) relative to the local NED origin at ``origin_*`` (the autopilot's EKF origin)."""
    dlon = (float(lon_e7) - float(origin_lon_e7) + 1.8e9) % 3.6e9 - 1.8e9  # across the date line
    north = (float(lat_e7) - float(origin_lat_e7)) * LATLON_TO_M
    east = dlon * LATLON_TO_M * _longitude_scale(0.5 * (float(lat_e7) + float(origin_lat_e7)))
    return east, north


def map_to_latlon(x: float, y: float, origin_lat_e7: float, origin_lon_e7: float) -> tuple[int, int]:
    """Map (x east, y north, m) relative to the local origin -> (lat, lon) in degrees * 1e7,
    rounded to the integers MISSION_ITEM_INT carries (about 1 cm); the inverse of
    :func:`latlon_to_map` to that rounding."""
    dlat = float(y) / LATLON_TO_M
    lat = float(origin_lat_e7) + dlat
    dlon = float(x) / (LATLON_TO_M * _longitude_scale(float(origin_lat_e7) + 0.5 * dlat))
    lon = (float(origin_lon_e7) + dlon + 1.8e9) % 3.6e9 - 1.8e9
    return int(round(lat)), int(round(lon))
