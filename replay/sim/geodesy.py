"""Local NED <-> geodetic about an origin, as PX4 does it.

PX4 (`lib/geo`, `MapProjection`) projects latitude and longitude onto the local
north/east plane with an azimuthal equidistant projection on a sphere of radius
6 371 000 m; altitude is the origin's altitude minus `down`. The simulated
vehicle uses the same, so its GLOBAL_POSITION_INT and LOCAL_POSITION_NED agree
the way PX4's do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_371_000.0


class GeodesyError(ValueError):
    """A geodetic point is out of range or not finite."""


@dataclass(frozen=True)
class GeoPoint:
    """A WGS84 point: latitude and longitude in degrees, altitude in metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(x) for x in (self.lat_deg, self.lon_deg, self.alt_m)):
            raise GeodesyError(f"geodetic point must be finite, got {self}")
        if not -90.0 < self.lat_deg < 90.0:
            raise GeodesyError(f"lat_deg must be in (-90, 90), got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise GeodesyError(f"lon_deg must be in [-180, 180], got {self.lon_deg}")


# PX4 SITL's default home (Zurich).
DEFAULT_ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)


def ned_to_geodetic(
    north_m: float, east_m: float, down_m: float, origin: GeoPoint
) -> GeoPoint:
    """The geodetic point at local NED (m) about `origin` (PX4 `MapProjection::reproject`)."""
    lat0 = math.radians(origin.lat_deg)
    lon0 = math.radians(origin.lon_deg)
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c > 0.0:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
        lon = lon0 + math.atan2(
            y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c
        )
    else:
        lat, lon = lat0, lon0
    lon_deg = (math.degrees(lon) + 180.0) % 360.0 - 180.0
    return GeoPoint(math.degrees(lat), lon_deg, origin.alt_m - down_m)


def geodetic_to_ned(point: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """Local NED (m) of `point` about `origin` (PX4 `MapProjection::project`)."""
    lat0 = math.radians(origin.lat_deg)
    lon0 = math.radians(origin.lon_deg)
    lat = math.radians(point.lat_deg)
    dlon = math.radians(point.lon_deg) - lon0
    sin_lat, cos_lat, cos_dlon = math.sin(lat), math.cos(lat), math.cos(dlon)
    arg = min(1.0, max(-1.0, math.sin(lat0) * sin_lat + math.cos(lat0) * cos_lat * cos_dlon))
    c = math.acos(arg)
    k = 1.0 if abs(c) < 1e-12 else c / math.sin(c)
    north = k * (math.cos(lat0) * sin_lat - math.sin(lat0) * cos_lat * cos_dlon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(dlon) * EARTH_RADIUS_M
    return (north, east, origin.alt_m - point.alt_m)
