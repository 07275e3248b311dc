"""The fence the agent gives its autopilot as a backstop: the scenario's keep-in and
exclusion zones as lat/lon polygons (MAVLink fence items, MAVSDK's geofence plugin).

- ``keep_in`` (if the scenario has one): an inclusion polygon, its horizontal footprint.
- every known obstacle of a 2D scenario, as given (not grown by the safety margin, so the
  planner's margin lies between a planned track and the fence): an exclusion polygon.
  A 3D scenario's obstacles are not fenced: an autopilot's fence polygons are 2D (no
  floor, no ceiling) and the planner may fly over an obstacle.

Footprints are convex (scenario polytopes are): the convex hull of the vertices projected
on the ground, counter-clockwise. Vertices go to WGS-84 through the scenario's origin
(`planner.geo`), so they are where the scenario means them whatever the vehicle's EKF origin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from planner.geo import GeoPoint, enu_to_geodetic
from planner.geometry import Polytope
from planner.scenario import Scenario


@dataclass(frozen=True)
class FenceArea:
    """One fence polygon: inclusion (keep in) or exclusion (keep out), vertices (east, north)
    in the scenario frame [m], counter-clockwise."""

    inclusion: bool
    vertices_enu_m: tuple[tuple[float, float], ...]
    name: str = ""

    def geodetic(self, origin: GeoPoint) -> tuple[tuple[float, float], ...]:
        """The vertices as (latitude, longitude) [deg], `origin` being the scenario's."""
        out = []
        for east, north in self.vertices_enu_m:
            p = enu_to_geodetic((east, north, 0.0), origin)
            out.append((p.latitude_deg, p.longitude_deg))
        return tuple(out)


def footprint(poly: Polytope) -> tuple[tuple[float, float], ...]:
    """The horizontal footprint of a convex polytope, counter-clockwise."""
    xy = np.asarray(poly.vertices, dtype=np.float64)[:, :2]
    hull = ConvexHull(xy)  # 2D: vertices come counter-clockwise
    return tuple((float(xy[i, 0]), float(xy[i, 1])) for i in hull.vertices)


def fence_areas(scenario: Scenario) -> tuple[FenceArea, ...]:
    """The scenario's fence: the keep-in first, then one exclusion per known obstacle (2D)."""
    areas = []
    if scenario.keep_in is not None:
        areas.append(FenceArea(True, footprint(scenario.keep_in), "keep_in"))
    if scenario.dim == 2:
        areas.extend(FenceArea(False, footprint(o), o.id)
                     for o in scenario.obstacles if o.known and not o.ground)
    return tuple(areas)


__all__ = ["FenceArea", "fence_areas", "footprint"]
