"""QGroundControl ``.plan`` files: a mission and its fences in, a UAV's route out.

Pure: text and mappings in, mappings out (the command line reads and writes the files).
The format is QGC's plan file, version 1 (``fileType: "Plan"``): ``mission.items`` of
``SimpleItem`` (``command``, ``frame``, ``params``: 7 values, latitude, longitude and
altitude in params 5..7), ``plannedHomePosition`` [lat, lon, alt AMSL], and ``geoFence``
(version 2) with ``polygons`` and ``circles``, each ``inclusion`` or not.

Import (:func:`scenario_from_plan`): ``NAV_WAYPOINT`` items become the waypoints (as
``geo:`` positions, converted at load), ``plannedHomePosition`` the origin, exclusion
polygons obstacles (non-convex ones split into convex parts), exclusion circles
circumscribed 16-gons (no keep-out area is lost), the inclusion polygon (or circle, as an
inscribed 16-gon) ``keep_in``. In 3D fence obstacles are prisms from ``FENCE_FLOOR_M``
to the stated ceiling. Every geodetic conversion goes through :mod:`planner.geo`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from planner.fields import ScenarioError, type_name
from planner.geo import GeoError, GeoPoint, enu_to_geodetic, geodetic_to_enu
from planner.geometry import GeometryError
from planner.polygons import as_polygon, circumscribed_polygon, convex_parts, convex_polygon

NAV_WAYPOINT = 16
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
DO_CHANGE_SPEED = 178

COMMAND_NAMES = {
    16: "NAV_WAYPOINT", 17: "NAV_LOITER_UNLIM", 18: "NAV_LOITER_TURNS", 19: "NAV_LOITER_TIME",
    20: "NAV_RETURN_TO_LAUNCH", 21: "NAV_LAND", 22: "NAV_TAKEOFF", 82: "NAV_SPLINE_WAYPOINT",
    84: "NAV_VTOL_TAKEOFF", 85: "NAV_VTOL_LAND", 93: "NAV_DELAY", 112: "CONDITION_DELAY",
    177: "DO_JUMP", 178: "DO_CHANGE_SPEED", 183: "DO_SET_SERVO", 189: "DO_LAND_START",
    201: "DO_SET_ROI", 203: "DO_DIGICAM_CONTROL", 205: "DO_MOUNT_CONTROL",
    206: "DO_SET_CAM_TRIGG_DIST", 2000: "IMAGE_START_CAPTURE", 2500: "VIDEO_START_CAPTURE",
}

FRAME_GLOBAL = 0
"""MAV_FRAME_GLOBAL: altitude above mean sea level."""
FRAME_GLOBAL_RELATIVE_ALT = 3
"""MAV_FRAME_GLOBAL_RELATIVE_ALT: altitude above the home position."""
MISSION_FRAME = 2
"""MAV_FRAME_MISSION: for items without a position (speed changes)."""

CIRCLE_SIDES = 16
"""Sides of the polygon a fence circle becomes."""
FENCE_FLOOR_M = -50.0
"""3D: fence obstacles start this far below the origin [m] (under any start)."""
DEFAULT_FENCE_CEILING_M = 120.0
"""3D: fence obstacles reach this high above the origin unless told [m]."""

MAX_PLAN_BYTES = 8 * 1024 * 1024
"""A .plan larger than this is refused before it is parsed."""
MAX_FENCE_VERTICES = 100
"""Vertices of one fence polygon (splitting one into convex parts is cubic in them)."""
MAX_FENCES = 200
"""Fence polygons plus circles in one plan."""

_FLEET_FORBIDDEN = ("origin", "waypoints", "keep_in")


class PlanFileError(ScenarioError):
    """A .plan file Skein cannot take: one line naming the item or field."""


def parse_plan(text: str, name: str = "plan") -> dict[str, Any]:
    """The JSON of a .plan file: finite numbers only (NaN and Infinity refused)."""
    if len(text) > MAX_PLAN_BYTES:
        raise PlanFileError(name, f"larger than {MAX_PLAN_BYTES} bytes")

    def constant(token: str) -> float:
        raise PlanFileError(name, f"{token} is not a number JSON allows")

    try:
        data = json.loads(text, parse_constant=constant)
    except json.JSONDecodeError as exc:
        raise PlanFileError(name, f"not valid JSON ({exc.msg} at line {exc.lineno} column "
                                  f"{exc.colno})") from None
    except RecursionError:
        raise PlanFileError(name, "nested too deeply") from None
    if not isinstance(data, dict):
        raise PlanFileError(name, f"must be a JSON object, got {type_name(data)}")
    if data.get("fileType") != "Plan":
        raise PlanFileError(f"{name}: fileType", f"must be \"Plan\", got "
                                                f"{_show(data.get('fileType'))}")
    if data.get("version") != 1:
        raise PlanFileError(f"{name}: version", f"must be 1 (QGC's plan format), got "
                                               f"{_show(data.get('version'))}")
    return data


def _show(value: object) -> str:
    text = json.dumps(value) if isinstance(value, str | int | float | bool) or value is None \
        else type_name(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(value: object, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or \
            not math.isfinite(value):
        raise PlanFileError(path, f"must be a finite number, got {_show(value)}")
    return float(value)


def _mapping(value: object, path: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise PlanFileError(path, f"must be an object, got {type_name(value)}")
    return value


def _list(value: object, path: str) -> list[Any]:
    if not isinstance(value, list):
        raise PlanFileError(path, f"must be a list, got {type_name(value)}")
    return value


def _geo(lat: float, lon: float, alt: float, path: str) -> GeoPoint:
    try:
        return GeoPoint(lat, lon, alt)
    except GeoError as exc:
        raise PlanFileError(path, str(exc)) from None


def _lat_lon(value: object, path: str) -> tuple[float, float]:
    pair = _list(value, path)
    if len(pair) < 2:
        raise PlanFileError(path, f"must be [latitude, longitude], got {len(pair)} values")
    return _number(pair[0], f"{path}[0]"), _number(pair[1], f"{path}[1]")


def _command_name(cmd: int) -> str:
    return COMMAND_NAMES.get(cmd, "unknown")


def scenario_from_plan(plan: Mapping[str, Any], fleet: Mapping[str, Any], *,
                       ceiling_m: float = DEFAULT_FENCE_CEILING_M,
                       name: str = "plan", scenario_name: str | None = None
                       ) -> dict[str, Any]:
    """A scenario mapping: the fleet's fields plus what the plan gives (module doc).

    ``plan``: from :func:`parse_plan`; ``fleet``: a partial scenario (no ``origin``,
    ``waypoints`` or ``keep_in``: the plan gives those). The result still goes through the
    scenario loader, which checks everything else. ``name``: the plan's, in errors;
    ``scenario_name``: the scenario's ``name`` unless the fleet gives one."""
    for key in _FLEET_FORBIDDEN:
        if key in fleet:
            raise ScenarioError(f"fleet: {key}", "comes from the plan; remove it from the fleet "
                                                 "file")
    dim = fleet.get("dimensions")
    if dim not in (2, 3):
        raise ScenarioError("fleet: dimensions", f"must be 2 or 3, got {_show(dim)}")
    home_raw = _list(plan.get("mission", {}).get("plannedHomePosition")
                     if isinstance(plan.get("mission"), Mapping) else None,
                     f"{name}: mission.plannedHomePosition")
    if len(home_raw) != 3:
        raise PlanFileError(f"{name}: mission.plannedHomePosition",
                            f"must be [latitude, longitude, altitude], got {len(home_raw)} values")
    lat, lon, alt = (_number(x, f"{name}: mission.plannedHomePosition[{i}]")
                     for i, x in enumerate(home_raw))
    home = _geo(lat, lon, alt, f"{name}: mission.plannedHomePosition")
    mission = _mapping(plan["mission"], f"{name}: mission")
    items = _list(mission.get("items", []), f"{name}: mission.items")

    out: dict[str, Any] = {k: v for k, v in fleet.items()}
    out.setdefault("name", scenario_name or name)
    out["origin"] = {"latitude_deg": home.latitude_deg, "longitude_deg": home.longitude_deg,
                     "altitude_m": home.altitude_m}
    waypoints: list[dict[str, Any]] = []
    takeoff_alt: float | None = None
    rtl = False
    for i, raw in enumerate(items):
        path = f"{name}: mission.items[{i}]"
        item = _mapping(raw, path)
        if item.get("type") != "SimpleItem":
            kind = item.get("complexItemType", item.get("type"))
            raise PlanFileError(path, f"{_show(kind)} items are not supported (only "
                                      f"SimpleItem)")
        cmd_raw = item.get("command")
        if isinstance(cmd_raw, bool) or not isinstance(cmd_raw, int):
            raise PlanFileError(f"{path}.command", f"must be an integer, got {_show(cmd_raw)}")
        cmd = cmd_raw
        if cmd == NAV_WAYPOINT:
            lat, lon, alt = _position(item, path, home)
            waypoints.append({"id": f"wp{len(waypoints) + 1}", "position": {"geo": [lat, lon,
                                                                                   alt]}})
        elif cmd == NAV_TAKEOFF:
            _, _, alt = _position(item, path, home, need_lat_lon=False)
            takeoff_alt = alt - home.altitude_m
        elif cmd == NAV_RETURN_TO_LAUNCH:
            rtl = True
        elif cmd in (DO_CHANGE_SPEED, NAV_LAND):
            pass  # speeds are each vehicle's v_max; every UAV lands at the end of its route
        else:
            raise PlanFileError(path, f"command {cmd} ({_command_name(cmd)}) is not supported: "
                                      f"Skein takes NAV_WAYPOINT (16), NAV_TAKEOFF (22), "
                                      f"DO_CHANGE_SPEED (178), NAV_RETURN_TO_LAUNCH (20) and "
                                      f"NAV_LAND (21)")
    if not waypoints:
        raise PlanFileError(f"{name}: mission.items", "has no NAV_WAYPOINT item")
    out["waypoints"] = waypoints
    if rtl:
        assignment = dict(_mapping(out.get("assignment", {}), "fleet: assignment"))
        assignment.setdefault("return_to_start", True)
        out["assignment"] = assignment
    if dim == 2 and takeoff_alt is not None and "cruise_altitude_m" not in out:
        out["cruise_altitude_m"] = round(takeoff_alt, 3)

    fence = plan.get("geoFence")
    if fence is not None:
        obstacles, keep_in = _fences(_mapping(fence, f"{name}: geoFence"), home, dim,
                                     ceiling_m, f"{name}: geoFence")
        out["obstacles"] = list(_list(out.get("obstacles", []), "fleet: obstacles")) + obstacles
        if keep_in is not None:
            out["keep_in"] = keep_in
    return out


def _position(item: Mapping[str, Any], path: str, home: GeoPoint, *,
              need_lat_lon: bool = True) -> tuple[float, float, float]:
    """An item's latitude, longitude and altitude above mean sea level."""
    params = _list(item.get("params"), f"{path}.params")
    if len(params) != 7:
        raise PlanFileError(f"{path}.params", f"must have 7 values, got {len(params)}")
    frame = item.get("frame")
    if frame not in (FRAME_GLOBAL, FRAME_GLOBAL_RELATIVE_ALT):
        raise PlanFileError(f"{path}.frame", f"must be 0 (altitude above mean sea level) or 3 "
                                             f"(above home), got {_show(frame)}")
    alt = _number(params[6], f"{path}.params[6]")
    alt_amsl = alt if frame == FRAME_GLOBAL else home.altitude_m + alt
    if not need_lat_lon:
        return home.latitude_deg, home.longitude_deg, alt_amsl
    lat = _number(params[4], f"{path}.params[4]")
    lon = _number(params[5], f"{path}.params[5]")
    _geo(lat, lon, alt_amsl, f"{path}.params")
    return lat, lon, alt_amsl


def _enu_ring(points: Sequence[tuple[float, float]], home: GeoPoint, path: str
              ) -> np.ndarray:
    ring = []
    for k, (lat, lon) in enumerate(points):
        e, n, _ = geodetic_to_enu(_geo(lat, lon, home.altitude_m, f"{path}[{k}]"), home)
        ring.append((e, n))
    return np.array(ring, dtype=np.float64)


def _rows(vertices: np.ndarray, dim: int, ceiling_m: float) -> dict[str, Any]:
    """A convex polygon's ``A``/``b`` (a prism from FENCE_FLOOR_M to the ceiling in 3D)."""
    poly = convex_polygon(vertices)
    A = [[float(a) for a in row] + ([0.0] if dim == 3 else []) for row in poly.A]
    b = [float(x) for x in poly.b]
    if dim == 3:
        A += [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]
        b += [ceiling_m, -FENCE_FLOOR_M]
    return {"A": A, "b": b}


def _fences(fence: Mapping[str, Any], home: GeoPoint, dim: int, ceiling_m: float, path: str
            ) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    if fence.get("version") != 2:
        raise PlanFileError(f"{path}.version", f"must be 2, got {_show(fence.get('version'))}")
    obstacles: list[dict[str, Any]] = []
    inclusion: list[tuple[str, np.ndarray]] = []
    polygons = _list(fence.get("polygons", []), f"{path}.polygons")
    circles = _list(fence.get("circles", []), f"{path}.circles")
    if len(polygons) + len(circles) > MAX_FENCES:
        raise PlanFileError(path, f"at most {MAX_FENCES} polygons and circles, got "
                                  f"{len(polygons) + len(circles)}")
    for i, raw in enumerate(polygons):
        at = f"{path}.polygons[{i}]"
        poly = _mapping(raw, at)
        ring_raw = _list(poly.get("polygon"), f"{at}.polygon")
        if len(ring_raw) > MAX_FENCE_VERTICES:
            raise PlanFileError(f"{at}.polygon", f"at most {MAX_FENCE_VERTICES} vertices, got "
                                                 f"{len(ring_raw)}")
        pts = [_lat_lon(p, f"{at}.polygon[{k}]") for k, p in enumerate(ring_raw)]
        ring = _enu_ring(pts, home, f"{at}.polygon")
        try:
            if _inclusion(poly, at):
                inclusion.append((at, as_polygon(ring)))
                continue
            parts = convex_parts(ring)
        except GeometryError as exc:
            raise PlanFileError(f"{at}.polygon", str(exc)) from None
        for k, part in enumerate(parts):
            suffix = "" if len(parts) == 1 else f"-{k + 1}"
            obstacles.append({"id": f"fence-polygon-{i + 1}{suffix}", **_rows(part, dim,
                                                                              ceiling_m)})
    for i, raw in enumerate(circles):
        at = f"{path}.circles[{i}]"
        circle = _mapping(_mapping(raw, at).get("circle"), f"{at}.circle")
        lat, lon = _lat_lon(circle.get("center"), f"{at}.circle.center")
        radius = _number(circle.get("radius"), f"{at}.circle.radius")
        if not radius > 0.0:
            raise PlanFileError(f"{at}.circle.radius", f"must be > 0, got {radius:g}")
        c = _enu_ring([(lat, lon)], home, f"{at}.circle.center")[0]
        if _inclusion(_mapping(raw, at), at):
            # inscribed: its vertices on the circle, so nothing outside the circle is allowed
            inner = circumscribed_polygon(c, radius * math.cos(math.pi / CIRCLE_SIDES),
                                          CIRCLE_SIDES)
            inclusion.append((at, inner))
            continue
        ring = circumscribed_polygon(c, radius, CIRCLE_SIDES)
        obstacles.append({"id": f"fence-circle-{i + 1}", **_rows(ring, dim, ceiling_m)})
    keep_in = None
    if len(inclusion) > 1:
        raise PlanFileError(inclusion[1][0], "a second inclusion fence: Skein takes one keep-in "
                                             "area (its intersection is not built)")
    if inclusion:
        at, ring = inclusion[0]
        try:
            convex_polygon(ring)
        except GeometryError as exc:
            raise PlanFileError(at, f"inclusion fence: {exc}; a keep-in must be one convex "
                                    f"polygon") from None
        keep_in = {"vertices": [[float(x), float(y)] for x, y in ring]}
    return obstacles, keep_in


def _inclusion(item: Mapping[str, Any], path: str) -> bool:
    value = item.get("inclusion")
    if not isinstance(value, bool):
        raise PlanFileError(f"{path}.inclusion", f"must be true or false, got {_show(value)}")
    return value


def _item(seq: int, command: int, frame: int, params: Sequence[float | None]
          ) -> dict[str, Any]:
    item: dict[str, Any] = {"autoContinue": True, "command": command, "doJumpId": seq,
                            "frame": frame, "params": list(params), "type": "SimpleItem"}
    if frame == FRAME_GLOBAL_RELATIVE_ALT:
        item.update(AMSLAltAboveTerrain=None, Altitude=params[6], AltitudeMode=1)
    return item


def plan_of_route(origin: GeoPoint, start_enu: Sequence[float],
                  route_enu: Sequence[Sequence[float]], *, dim: int, cruise_altitude_m: float,
                  cruise_speed_m_s: float, return_to_start: bool = False,
                  keep_in: Sequence[Sequence[float]] | None = None,
                  obstacles: Sequence[Sequence[Sequence[float]]] = ()) -> dict[str, Any]:
    """One UAV's route as a QGC plan: home at its start, a take-off, one ``NAV_WAYPOINT``
    per waypoint (altitudes above home: the cruise altitude in 2D, the waypoint's in 3D),
    then RTL or LAND; ``keep_in`` and ``obstacles`` (polygons [m, ENU]) as the fence."""
    def geo(p: Sequence[float]) -> GeoPoint:
        return enu_to_geodetic((float(p[0]), float(p[1]), float(p[2]) if dim == 3 else 0.0),
                               origin)

    home = geo(start_enu)

    def rel(p: Sequence[float]) -> float:
        return cruise_altitude_m if dim == 2 else round(geo(p).altitude_m - home.altitude_m, 3)

    takeoff_alt = cruise_altitude_m if dim == 2 else max(rel(start_enu), 1.0)
    items = [_item(1, NAV_TAKEOFF, FRAME_GLOBAL_RELATIVE_ALT,
                   [0, 0, 0, None, home.latitude_deg, home.longitude_deg, takeoff_alt])]
    for p in route_enu:
        g = geo(p)
        items.append(_item(len(items) + 1, NAV_WAYPOINT, FRAME_GLOBAL_RELATIVE_ALT,
                           [0, 0, 0, None, g.latitude_deg, g.longitude_deg, rel(p)]))
    end = NAV_RETURN_TO_LAUNCH if return_to_start else NAV_LAND
    items.append(_item(len(items) + 1, end, FRAME_GLOBAL_RELATIVE_ALT if end == NAV_LAND
                       else MISSION_FRAME, [0, 0, 0, None, 0, 0, 0] if end == NAV_LAND
                       else [0, 0, 0, 0, 0, 0, 0]))

    def ring(poly: Sequence[Sequence[float]]) -> list[list[float]]:
        out = []
        for x, y in poly:
            g = geo((x, y, 0.0))
            out.append([g.latitude_deg, g.longitude_deg])
        return out

    polygons = [{"inclusion": False, "polygon": ring(p), "version": 1} for p in obstacles]
    if keep_in is not None:
        polygons.insert(0, {"inclusion": True, "polygon": ring(keep_in), "version": 1})
    return {
        "fileType": "Plan", "groundStation": "Skein", "version": 1,
        "geoFence": {"circles": [], "polygons": polygons, "version": 2},
        "mission": {"cruiseSpeed": cruise_speed_m_s, "firmwareType": 12,
                    "globalPlanAltitudeMode": 1, "hoverSpeed": cruise_speed_m_s,
                    "items": items,
                    "plannedHomePosition": [home.latitude_deg, home.longitude_deg,
                                            home.altitude_m],
                    "vehicleType": 2, "version": 2},
        "rallyPoints": {"points": [], "version": 2},
    }


__all__ = [
    "DEFAULT_FENCE_CEILING_M",
    "FENCE_FLOOR_M",
    "PlanFileError",
    "parse_plan",
    "plan_of_route",
    "scenario_from_plan",
]
