"""The map between one vehicle's local NED frame and the scenario's ENU frame.

An autopilot (PX4) reports its position in local NED at its EKF origin, the geodetic point
it publishes as GPS_GLOBAL_ORIGIN; the scenario works in ENU at its own origin (the
scenario's ``origin``, else `planner.geo.DEFAULT_ORIGIN`). A position goes from one to the
other through the geodetic point (`planner.geo`, pymap3d, WGS-84)::

    p_scenario_enu = geodetic_to_enu(ned_to_geodetic(p_local_ned, O_vehicle), O_scenario)
                   ≈ offset_enu + ned_to_enu(p_local_ned),
    offset_enu     = geodetic_to_enu(O_vehicle, O_scenario)

(the approximation is off by the angle between the two tangent planes, d / R for origins
d apart: 500 m → 7.8e-5 rad, 8 cm at 1 km; the map uses the exact form). Velocities and
headings are only swapped between NED and ENU (`planner.frames`), not rotated by that
angle: a speed of 10 m/s is off by less than 1 mm/s for origins 500 m apart.

When both origins are the same point (to MAVLink's resolution, 1e-7 deg) the map is exactly
`planner.frames`' swap, so flights with one shared origin (recordings made before per-vehicle
origins) are unchanged bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from planner.frames import Vector3, enu_to_ned, ned_to_enu
from planner.geo import (
    DEFAULT_ORIGIN,
    GeoPoint,
    local_to_scenario,
    origin_offset_enu,
    scenario_to_local,
)

SAME_DEG = 1e-7
"""Two origins closer than this in latitude and longitude [deg] are one (MAVLink's step)."""
SAME_ALT_M = 0.01
"""... and closer than this in altitude [m] (GPS_GLOBAL_ORIGIN: mm; MAVSDK: float32)."""


@dataclass(frozen=True)
class FrameMap:
    """Vehicle local NED ↔ scenario ENU, for a vehicle whose EKF origin is ``vehicle_origin``."""

    vehicle_origin: GeoPoint
    scenario_origin: GeoPoint

    @property
    def shared(self) -> bool:
        """The vehicle's local frame is the scenario's: one origin, to MAVLink's resolution
        (GPS_GLOBAL_ORIGIN carries 1e-7 deg, under 1.2 cm, and millimetres)."""
        v, s = self.vehicle_origin, self.scenario_origin
        return (abs(v.latitude_deg - s.latitude_deg) <= SAME_DEG
                and abs(v.longitude_deg - s.longitude_deg) <= SAME_DEG
                and abs(v.altitude_m - s.altitude_m) <= SAME_ALT_M)

    @property
    def offset_enu_m(self) -> Vector3:
        """Where the vehicle's EKF origin lies in the scenario frame [m]."""
        if self.shared:
            return (0.0, 0.0, 0.0)
        return origin_offset_enu(self.vehicle_origin, self.scenario_origin)

    def position_to_scenario(self, ned_m: Sequence[float]) -> Vector3:
        """A local NED position [m] in the scenario's ENU frame [m]."""
        p = (float(ned_m[0]), float(ned_m[1]), float(ned_m[2]))
        if self.shared:
            return ned_to_enu(p)
        return local_to_scenario(p, self.vehicle_origin, self.scenario_origin)

    def position_to_local(self, enu_m: Sequence[float]) -> Vector3:
        """A scenario ENU position [m] (2 components: up 0) in the vehicle's local NED [m]."""
        p = (float(enu_m[0]), float(enu_m[1]), float(enu_m[2]) if len(enu_m) > 2 else 0.0)
        if self.shared:
            return enu_to_ned(p)
        return scenario_to_local(p, self.vehicle_origin, self.scenario_origin)

    @staticmethod
    def velocity_to_scenario(ned_m_s: Sequence[float]) -> Vector3:
        """A local NED velocity in the scenario's ENU frame (unrotated, see the module)."""
        return ned_to_enu(ned_m_s)

    @staticmethod
    def velocity_to_local(enu_m_s: Sequence[float]) -> Vector3:
        """A scenario ENU velocity in the vehicle's local NED frame (unrotated)."""
        return enu_to_ned(enu_m_s)


def scenario_origin(origin: GeoPoint | None) -> GeoPoint:
    """The geodetic point of a scenario's (0, 0, 0): its ``origin``, else the default."""
    return origin if origin is not None else DEFAULT_ORIGIN


def start_error(position_enu_m: Sequence[float], start: Sequence[float],
                tolerance_m: float) -> str | None:
    """Why a vehicle at `position_enu_m` (scenario frame) may not arm for `start`, or None.

    Horizontal distance only: a vehicle stands on the ground below its start."""
    distance = math.hypot(float(position_enu_m[0]) - float(start[0]),
                          float(position_enu_m[1]) - float(start[1]))
    if not math.isfinite(distance):
        return "vehicle position unknown: refusing to arm"
    if distance > tolerance_m:
        return (f"vehicle is {distance:.1f} m from its start ({float(start[0]):g}, "
                f"{float(start[1]):g}), more than start_tolerance_m {tolerance_m:g}: "
                f"refusing to arm")
    return None


__all__ = ["FrameMap", "scenario_origin", "start_error"]
