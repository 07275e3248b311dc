"""The geodetic frame: WGS-84 points and the ENU/NED frames tangent at an origin.

Every geodetic ↔ local conversion of Skein goes through this module, and this module
goes through **pymap3d** (maintained, pure Python, exact on the WGS-84 ellipsoid), so a
scenario's `geo:` points, a QGroundControl plan, a vehicle's EKF origin and the offset
between two origins all agree.

Altitudes are metres above mean sea level, as in a scenario's `origin`, a `.plan` file
and MAVLink's `GPS_GLOBAL_ORIGIN`. pymap3d works with heights above the ellipsoid; both
sides of every conversion here use the same kind of altitude, so the geoid's undulation
cancels except for its change across the mission area (centimetres over kilometres).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d

from planner.frames import enu_to_ned, ned_to_enu


class GeoError(ValueError):
    """A geodetic value out of range or not finite (``field``: what it is)."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field} {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class GeoPoint:
    """A WGS-84 point: latitude and longitude [deg], altitude [m above mean sea level]."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float

    def __post_init__(self) -> None:
        check_geodetic(self.latitude_deg, self.longitude_deg, self.altitude_m)


def check_geodetic(latitude_deg: float, longitude_deg: float, altitude_m: float) -> None:
    """Raise :class:`GeoError` naming the first component out of range."""
    for name, value in (("latitude", latitude_deg), ("longitude", longitude_deg),
                        ("altitude", altitude_m)):
        if not math.isfinite(value):
            raise GeoError(name, f"must be finite, got {value}")
    if not -90.0 <= latitude_deg <= 90.0:
        raise GeoError("latitude", f"must be in [-90, 90], got {latitude_deg:g}")
    if abs(latitude_deg) > 89.9:  # the tangent frame degenerates at the poles
        raise GeoError("latitude", f"must be within 89.9 deg of the equator, "
                                   f"got {latitude_deg:g}")
    if not -180.0 <= longitude_deg <= 180.0:
        raise GeoError("longitude", f"must be in [-180, 180], got {longitude_deg:g}")
    if not -1000.0 <= altitude_m <= 20000.0:
        raise GeoError("altitude", f"must be in [-1000, 20000] m, got {altitude_m:g}")


DEFAULT_ORIGIN = GeoPoint(47.397742, 8.545594, 488.0)
"""Where a scenario without an ``origin`` lies: PX4 SITL's default home (Zurich). The
simulator puts its vehicles there and the agent reads the scenario frame there."""


def geodetic_to_enu(point: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """`point` in the ENU frame tangent at `origin` [m]."""
    e, n, u = pymap3d.geodetic2enu(point.latitude_deg, point.longitude_deg, point.altitude_m,
                                   origin.latitude_deg, origin.longitude_deg, origin.altitude_m)
    return float(e), float(n), float(u)


def enu_to_geodetic(enu_m: tuple[float, float, float], origin: GeoPoint) -> GeoPoint:
    """The geodetic point at `enu_m` [m] in the ENU frame tangent at `origin`."""
    lat, lon, alt = pymap3d.enu2geodetic(enu_m[0], enu_m[1], enu_m[2], origin.latitude_deg,
                                         origin.longitude_deg, origin.altitude_m)
    return GeoPoint(float(lat), float(lon), float(alt))


def geodetic_to_ned(point: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """`point` in the NED frame tangent at `origin` [m] (a vehicle's local frame)."""
    return enu_to_ned(geodetic_to_enu(point, origin))


def ned_to_geodetic(ned_m: tuple[float, float, float], origin: GeoPoint) -> GeoPoint:
    """The geodetic point at `ned_m` [m] in the NED frame tangent at `origin`."""
    return enu_to_geodetic(ned_to_enu(ned_m), origin)


def origin_offset_enu(vehicle_origin: GeoPoint,
                      scenario_origin: GeoPoint) -> tuple[float, float, float]:
    """Where a vehicle's EKF origin lies in the scenario's ENU frame [m].

    A vehicle's local position ``p_ned`` is then at ``offset + ned_to_enu(p_ned)`` in the
    scenario frame, up to the angle between the two tangent planes, d / R for origins d
    apart: for d = 500 m, 8 cm at 1 km from the vehicle's origin. :func:`local_to_scenario`
    is exact (through the geodetic point)."""
    return geodetic_to_enu(vehicle_origin, scenario_origin)


def local_to_scenario(ned_m: tuple[float, float, float], vehicle_origin: GeoPoint,
                      scenario_origin: GeoPoint) -> tuple[float, float, float]:
    """A vehicle's local NED position [m, at its EKF origin] in the scenario's ENU frame."""
    return geodetic_to_enu(ned_to_geodetic(ned_m, vehicle_origin), scenario_origin)


def scenario_to_local(enu_m: tuple[float, float, float], vehicle_origin: GeoPoint,
                      scenario_origin: GeoPoint) -> tuple[float, float, float]:
    """A scenario ENU position [m] in a vehicle's local NED frame [m, at its EKF origin]."""
    return geodetic_to_ned(enu_to_geodetic(enu_m, scenario_origin), vehicle_origin)


__all__ = [
    "DEFAULT_ORIGIN",
    "GeoError",
    "GeoPoint",
    "check_geodetic",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "geodetic_to_ned",
    "local_to_scenario",
    "ned_to_geodetic",
    "origin_offset_enu",
    "scenario_to_local",
]
