"""The simulated vehicle's geodesy: its EKF origin and local NED ↔ WGS-84.

A simulated vehicle's local frame is NED tangent at its EKF origin (as PX4's). Its
local ↔ global conversions (GLOBAL_POSITION_INT, HOME_POSITION, DO_REPOSITION, fence
vertices) go through :mod:`planner.geo` (pymap3d, WGS-84 ellipsoid), the same module
the agent maps frames with, so the simulator is an *ideal* PX4: a fence vertex lands in
the vehicle's local frame exactly where the agent meant it.

Real PX4 (``lib/geo`` ``MapProjection``) uses an azimuthal equidistant projection on a
sphere of radius 6 371 000 m instead; at mid latitudes it differs from the ellipsoid's
tangent plane by up to 0.3 % of the distance from the EKF origin (east-west, 1.5 m at
500 m at 47° N). The README's PX4 section says what that means for a real vehicle.
"""

from __future__ import annotations

from planner.geo import DEFAULT_ORIGIN, GeoPoint, geodetic_to_ned, ned_to_geodetic

__all__ = ["DEFAULT_ORIGIN", "GeoPoint", "geodetic_to_ned", "ned_to_geodetic"]
