"""The scenario: fleet, waypoints, obstacles, terrain and settings, loaded and checked.

A scenario file is YAML or JSON with the same structure (see the README for a
complete example). :func:`load_scenario` reads and validates it before anything
runs: every mistake is a :class:`ScenarioError` whose text is one line naming
the field, e.g. ``vehicles[2].v_max: must be > 0, got -3``.

Units are SI throughout: metres, seconds, m/s, m/s². Frame: ENU (x east,
y north, z up).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from planner import limits
from planner import terrain as terrain_mod
from planner.assignment.problem import AssignmentMethod
from planner.fields import (
    Fields,
    ScenarioError,
    as_bool,
    as_float,
    as_int,
    as_list,
    as_str,
    as_vector,
    is_valid_id,
    join,
    non_negative,
    positive,
)
from planner.geo import GeoError, GeoPoint, check_geodetic, geodetic_to_enu
from planner.geometry import GeometryError, Polytope, box, polytope
from planner.horizon.types import StepOptions, StepSettingError
from planner.polygons import convex_polygon, outside_walls
from planner.scenario_text import read_document
from planner.settings import SettingError, check, setting, spec_of

__all__ = [
    "DEFAULT_CRUISE_ALTITUDE_M",
    "DEFAULT_RESERVE_S",
    "STEP_KEYS",
    "AssignmentSettings",
    "OnAbort",
    "PlanningError",
    "PlanningSettings",
    "Scenario",
    "ScenarioError",
    "Vehicle",
    "Waypoint",
    "Weights",
    "load_scenario",
    "scenario_from_dict",
]


DEFAULT_CRUISE_ALTITUDE_M = 10.0
"""2D scenarios: the default ``cruise_altitude_m`` [m above each UAV's start]."""
DEFAULT_RESERVE_S = 30.0
"""The default ``reserve_s``: flight time [s] every UAV keeps in its battery for the way
home; the leader sends a UAV home when its estimate falls to it."""
MAX_RESERVE_S = 3600.0


class OnAbort(StrEnum):
    """What the operator's abort makes every UAV do (the scenario's ``on_abort``)."""

    RTL = "rtl"  # return to launch (the autopilot's RTL: climb, fly home, land)
    LAND = "land"  # land where it is


@dataclass(frozen=True)
class Vehicle:
    """One UAV of the fleet."""

    id: str
    start: tuple[float, ...]
    """Start position, ENU [m]."""
    v_max: float
    """Maximum speed [m/s]."""
    a_max: float
    """Maximum acceleration [m/s²]."""
    climb_max: float
    """Maximum climb rate [m/s] (3D; equals ``v_max`` in 2D)."""
    descent_max: float
    """Maximum descent rate [m/s] (3D; equals ``v_max`` in 2D)."""
    endurance: float = math.inf
    """Longest flight time the UAV can be assigned [s]."""


@dataclass(frozen=True)
class Waypoint:
    id: str
    position: tuple[float, ...]
    """ENU [m]."""


STEP_KEYS: dict[str, str] = {
    "dt": "dt", "horizon": "horizon", "budget": "budget_s", "speed_sides": "speed_sides",
    "accel_sides": "accel_sides", "line_of_sight_tests": "line_of_sight_tests",
    "line_of_sight_terrain": "line_of_sight_terrain",
    "waypoint_tolerance": "waypoint_tolerance", "smoothing": "smoothing",
    "search_tube": "search_tube", "terrain_exact_segments": "terrain_exact_segments",
}
"""The step settings a scenario's ``planning`` section may set: file key → field of
:class:`planner.horizon.StepOptions`, where each is declared (unit, range, default)."""

_FILE_KEY = {field_name: key for key, field_name in STEP_KEYS.items()}


class PlanningError(SettingError):
    """A planning setting that breaks a rule between settings (``planning.<name>``)."""


def _planning_error(name: str, reason: str) -> PlanningError:
    return PlanningError(name, reason, "planning.")


@dataclass(frozen=True)
class PlanningSettings:
    """Receding-horizon settings (formulation.md §3): the step's, and the mission's own.

    The step settings (Δt, N, the budget, polygon sides, ...) are declared once, with
    unit, range and default, in :class:`~planner.horizon.StepOptions`; ``dt``,
    ``horizon`` and ``budget_s`` read them. Validated when built: the budget must fit in
    a step, N_E in the horizon.
    """

    step: StepOptions = field(default_factory=StepOptions)
    """The step settings the file gives (:data:`STEP_KEYS`), defaults for the rest."""
    execution_horizon: int = setting(1, unit="steps", lo=1)
    """Execution horizon N_E [steps], 1 … N."""
    max_steps: int = setting(2000, unit="steps", lo=1)
    """Safety cap on steps per UAV in an offline mission, >= 1."""
    altitude_reference: float | None = setting(None, unit="m", kind=float)
    """z_ref of the altitude penalty [m] (3D); the terrain floor (or 0) when unset."""

    def __post_init__(self) -> None:
        check(self, _planning_error)
        if self.execution_horizon > self.horizon:
            raise _planning_error("execution_horizon", f"must be <= horizon ({self.horizon}), "
                                                       f"got {self.execution_horizon}")
        if not self.budget_s > 0.0:
            raise _planning_error("budget_s", f"must be > 0, got {self.budget_s:g}")
        if self.budget_s > self.dt:
            raise _planning_error("budget_s", f"must be <= dt ({self.dt:g} s), "
                                              f"got {self.budget_s:g}")

    @property
    def dt(self) -> float:
        """Δt [s] (``step.dt``)."""
        return self.step.dt

    @property
    def horizon(self) -> int:
        """N [steps] (``step.horizon``)."""
        return self.step.horizon

    @property
    def budget_s(self) -> float:
        """Wall-clock budget per step [s, scenario time], > 0 and <= Δt (``step.budget_s``)."""
        return self.step.budget_s


@dataclass(frozen=True)
class AssignmentSettings:
    return_to_start: bool = False
    method: AssignmentMethod = AssignmentMethod.AUTO
    """``auto``, ``enumeration`` or ``scalable`` in the file."""
    time_limit_s: float = 10.0
    """Safety stop of each HiGHS solve of the assignment [s], > 0 (file key
    ``time_limit``); the scalable method is bounded by iterations, not by a clock."""


@dataclass(frozen=True)
class Weights:
    assignment: float = 0.0
    """α of eq. 8: weight of the summed flight time against the makespan, >= 0."""
    altitude: float = 0.0
    """α of eq. 21: time-to-go penalty per metre of altitude per step [s/m], >= 0."""


@dataclass(frozen=True)
class Scenario:
    """A validated mission. Obstacles are stored as given; use :meth:`planning_obstacles`."""

    name: str
    dim: int
    vehicles: tuple[Vehicle, ...]
    waypoints: tuple[Waypoint, ...]
    obstacles: tuple[Polytope, ...]
    """As written in the file, not enlarged."""
    safety_margin: float = 0.0
    min_separation: float = 0.0
    sensor_range: float = math.inf
    planning: PlanningSettings = field(default_factory=PlanningSettings)
    assignment: AssignmentSettings = field(default_factory=AssignmentSettings)
    weights: Weights = field(default_factory=Weights)
    terrain: terrain_mod.TerrainModel | None = None
    source: str = ""
    origin: GeoPoint | None = None
    """The geodetic point at the ENU frame's (0, 0, 0) (WGS-84, altitude above mean sea
    level); None: the scenario is in metres only."""
    keep_in: Polytope | None = None
    """The area every UAV must stay inside: a convex polygon ``A (x, y) <= b`` (2D
    polytope, also in 3D, where it is the vertical prism over it); None: no keep-in."""
    cruise_altitude_m: float = DEFAULT_CRUISE_ALTITUDE_M
    """2D: the altitude a UAV flies at, metres above its start (its take-off spot); the
    simulator's take-off and the agent's take-off both climb to it. 3D: unused (each
    start gives its altitude)."""
    on_abort: OnAbort = OnAbort.RTL
    """What the operator's abort makes every UAV do."""
    reserve_s: float = DEFAULT_RESERVE_S
    """Flight time [s] kept in every battery: the leader assigns no route a UAV cannot
    finish with it left, and sends a UAV home (RTL) when its estimate falls to it."""

    def keep_in_walls(self) -> tuple[Polytope, ...]:
        """The outside of the shrunk keep-in as obstacles, for the visibility graphs only
        (assignment distances and cost maps route inside it; the step enforces it as
        linear rows). In 3D prisms from 100 m below the lowest point to 500 m above the
        highest."""
        inner = self.planning_keep_in()
        if inner is None:
            return ()
        pts = np.array([v.start for v in self.vehicles] + [w.position for w in self.waypoints])
        span = np.vstack([inner.vertices, pts[:, :2]])
        reach = 4.0 * float(np.linalg.norm(span.max(axis=0) - span.min(axis=0))) + 100.0
        z_range = None if self.dim == 2 else (float(pts[:, 2].min()) - 100.0,
                                              float(pts[:, 2].max()) + 500.0)
        return outside_walls(inner, reach, z_range=z_range)

    def planning_keep_in(self) -> Polytope | None:
        """The keep-in shrunk by the safety margin (every sample must lie inside it)."""
        if self.keep_in is None or self.safety_margin == 0.0:
            return self.keep_in
        return _shrunk(self.keep_in, self.safety_margin)

    @property
    def floor_z(self) -> float | None:
        """The lowest altitude a UAV may fly at (3D with terrain), else ``None``."""
        return None if self.terrain is None else self.terrain.floor_z

    @property
    def graph_node_spacing(self) -> float | None:
        """Node thinning of visibility graphs: two DEM cells over terrain, none otherwise.

        On the 120 × 100-cell example DEM this keeps 1,571 of 4,346 nodes, builds the
        graph 6× faster and changes distances by at most 0.16 % (bench/visibility.py).
        """
        return None if self.terrain is None else 2.0 * self.terrain.dem.cellsize

    def enlarged_obstacles(self, *, known_only: bool = False) -> tuple[Polytope, ...]:
        """The scenario's obstacles grown by the safety margin (terrain boxes not included)."""
        obs = (o for o in self.obstacles if o.known or not known_only)
        return tuple(o.enlarged(self.safety_margin) for o in obs)

    def terrain_boxes(self) -> tuple[Polytope, ...]:
        """Terrain as boxes from the ground to height + clearance (clearance is their margin)."""
        return () if self.terrain is None else tuple(self.terrain.boxes)

    def planning_obstacles(self, *, known_only: bool = True) -> tuple[Polytope, ...]:
        """Everything a UAV must stay out of: enlarged obstacles plus terrain boxes."""
        return self.enlarged_obstacles(known_only=known_only) + self.terrain_boxes()

    def vehicle_index(self, uav_id: str) -> int:
        for i, v in enumerate(self.vehicles):
            if v.id == uav_id:
                return i
        raise KeyError(uav_id)

    def waypoint_index(self, waypoint_id: str) -> int:
        for i, w in enumerate(self.waypoints):
            if w.id == waypoint_id:
                return i
        raise KeyError(waypoint_id)


def load_scenario(path: str | Path) -> Scenario:
    """Read a YAML or JSON scenario file and validate it (raises :class:`ScenarioError`).

    The file is read within the caps of :mod:`planner.limits` (size, nesting, values,
    aliases refused: see :mod:`planner.scenario_text`).
    """
    p = Path(path)
    data = read_document(p)
    return scenario_from_dict(data, base_dir=p.parent, name=p.stem, source=str(p))


def scenario_from_dict(
    data: Any, *, base_dir: Path | None = None, name: str = "scenario", source: str = ""
) -> Scenario:
    """Validate a parsed scenario mapping and build the :class:`Scenario`."""
    top = Fields(data, "")
    dim = top.get("dimensions", as_int)
    if dim not in (2, 3):
        raise ScenarioError("dimensions", f"must be 2 or 3, got {dim}")
    scenario_name = top.get("name", as_str, name)
    margin = non_negative(top.get("safety_margin", as_float, 0.0), "safety_margin")
    separation = non_negative(top.get("min_separation", as_float, 0.0), "min_separation")
    sensor_range = top.get("sensor_range", as_float, math.inf)
    if "sensor_range" in data:
        positive(sensor_range, "sensor_range")

    planning = _planning(top.sub("planning"), dim)
    _check_planning_limits(planning)
    assignment = _assignment(top.sub("assignment"))
    weights = _weights(top.sub("weights"))
    origin = _origin(top.sub("origin")) if top.has("origin") else None
    point = _PointReader(dim, origin)
    vehicles = _vehicles(top.raw("vehicles"), point)
    waypoints = _waypoints(top.raw("waypoints"), point)
    obstacles = _obstacles(top.raw("obstacles", []), point)
    keep_in = _keep_in(Fields(top.raw("keep_in"), "keep_in"), dim, origin) \
        if top.has("keep_in") else None
    cruise = DEFAULT_CRUISE_ALTITUDE_M
    if top.has("cruise_altitude_m"):
        if dim != 2:
            raise ScenarioError("cruise_altitude_m", "only allowed when dimensions is 2 (in 3D "
                                                     "every start gives its altitude)")
        cruise = top.get("cruise_altitude_m", as_float)
        limits.check_at_least(cruise, MIN_CRUISE_ALTITUDE_M, "cruise_altitude_m")
        limits.check_at_most(cruise, MAX_CRUISE_ALTITUDE_M, "cruise_altitude_m")
    on_abort_text = top.get("on_abort", as_str, OnAbort.RTL.value)
    if on_abort_text not in {a.value for a in OnAbort}:
        raise ScenarioError("on_abort", f"must be one of {', '.join(a.value for a in OnAbort)}"
                                        f", got {on_abort_text!r}")
    reserve_s = non_negative(top.get("reserve_s", as_float, DEFAULT_RESERVE_S), "reserve_s")
    limits.check_at_most(reserve_s, MAX_RESERVE_S, "reserve_s")
    terrain_raw = top.raw("terrain", None)
    top.done()

    if any(not o.known for o in obstacles) and not math.isfinite(sensor_range):
        raise ScenarioError("sensor_range", "missing required field (some obstacles are unknown)")

    terrain = None
    if terrain_raw is not None:
        if dim != 3:
            raise ScenarioError("terrain", "only allowed when dimensions is 3")
        terrain = _terrain(Fields(terrain_raw, "terrain"), base_dir)

    scenario = Scenario(
        name=scenario_name, dim=dim, vehicles=vehicles, waypoints=waypoints,
        obstacles=obstacles, safety_margin=margin, min_separation=separation,
        sensor_range=sensor_range, planning=planning, assignment=assignment,
        weights=weights, terrain=terrain, source=source, origin=origin, keep_in=keep_in,
        cruise_altitude_m=cruise, on_abort=OnAbort(on_abort_text), reserve_s=reserve_s,
    )
    _check_free_points(scenario)
    _check_inside_keep_in(scenario)
    return scenario


def _origin(f: Fields) -> GeoPoint:
    """The ``origin`` section: a WGS-84 point, altitude above mean sea level."""
    lat = f.get("latitude_deg", as_float)
    lon = f.get("longitude_deg", as_float)
    alt = f.get("altitude_m", as_float)
    f.done()
    try:
        return GeoPoint(lat, lon, alt)
    except GeoError as exc:
        key = {"latitude": "latitude_deg", "longitude": "longitude_deg"}.get(exc.field,
                                                                             "altitude_m")
        raise ScenarioError(f.at(key), exc.reason) from None


MIN_CRUISE_ALTITUDE_M = 1.0
MAX_CRUISE_ALTITUDE_M = 500.0
"""Range of ``cruise_altitude_m`` [m above the start]."""


class _PointReader:
    """A position field: ``dim`` numbers [m, ENU], or ``{geo: [lat, lon, alt_m]}`` (WGS-84,
    altitude above mean sea level; needs the scenario's ``origin``), converted here, once,
    to the ENU frame at the origin. In 2D the geo altitude only enters the conversion."""

    def __init__(self, dim: int, origin: GeoPoint | None) -> None:
        self.dim = dim
        self.origin = origin

    def __call__(self, value: object, path: str) -> tuple[float, ...]:
        if not isinstance(value, Mapping):
            return as_vector(value, path, self.dim)
        f = Fields(value, path)
        lat, lon, alt = f.get("geo", lambda v, p: as_vector(v, p, 3))
        f.done()
        enu = geo_to_enu((lat, lon, alt), self.origin, f.at("geo"))
        return enu[:self.dim]


def geo_to_enu(lat_lon_alt: tuple[float, float, float], origin: GeoPoint | None,
               path: str) -> tuple[float, float, float]:
    """A ``geo:`` triple in the ENU frame at ``origin`` (errors name ``path``)."""
    if origin is None:
        raise ScenarioError(path, "needs the scenario's origin (origin: {latitude_deg, "
                                  "longitude_deg, altitude_m})")
    try:
        check_geodetic(*lat_lon_alt)
        return geodetic_to_enu(GeoPoint(*lat_lon_alt), origin)
    except GeoError as exc:
        raise ScenarioError(path, str(exc)) from None


def _keep_in(f: Fields, dim: int, origin: GeoPoint | None) -> Polytope:
    """``keep_in``: a convex polygon as ``vertices`` [[x, y], ...] [m], ``geo`` [[lat, lon],
    ...] (at the origin's altitude), or ``A``/``b`` (rows of 2 numbers: horizontal)."""
    given = [k for k in ("vertices", "geo", "A") if f.has(k)]
    if len(given) != 1:
        raise ScenarioError(f.path, "give exactly one of vertices, geo or A/b")
    kind = given[0]
    try:
        if kind == "A":
            rows = _non_empty_list(f.raw("A"), f.at("A"))
            limits.check_count(rows, limits.MAX_POLYTOPE_ROWS, f.at("A"))
            A = [as_vector(r, join(f.at("A"), k), 2) for k, r in enumerate(rows)]
            b = as_vector(f.raw("b"), f.at("b"), len(A))
            f.done()
            return polytope(A, b, id="keep_in")
        items = _non_empty_list(f.raw(kind), f.at(kind))
        limits.check_count(items, limits.MAX_POLYTOPE_ROWS, f.at(kind))
        pts = [as_vector(v, join(f.at(kind), k), 2) for k, v in enumerate(items)]
        if kind == "geo":
            pts = [geo_to_enu((lat, lon, origin.altitude_m if origin else 0.0), origin,
                              join(f.at("geo"), k))[:2] for k, (lat, lon) in enumerate(pts)]
        f.done()
        return convex_polygon(pts, id="keep_in")
    except GeometryError as exc:
        raise ScenarioError(f.at(kind), f"{exc}; a keep-in must be one convex polygon"
                            if "convex" in str(exc) else str(exc)) from None


def _shrunk(area: Polytope, r: float) -> Polytope:
    """``area`` moved in by ``r`` on every face (raises GeometryError when nothing is left)."""
    return polytope(area.A, area.b - r, id=area.id)


def _check_inside_keep_in(s: Scenario) -> None:
    """Starts and waypoints must lie inside the keep-in shrunk by the safety margin."""
    if s.keep_in is None:
        return
    try:
        inner = s.planning_keep_in()
    except GeometryError:
        raise ScenarioError("keep_in", f"nothing is left of it inside the safety margin "
                                       f"({s.safety_margin:g} m)") from None
    assert inner is not None
    points: list[tuple[str, tuple[float, ...]]] = [
        (f"vehicles[{i}].start", v.start) for i, v in enumerate(s.vehicles)
    ] + [(f"waypoints[{i}].position", w.position) for i, w in enumerate(s.waypoints)]
    for path, p in points:
        if inner.signed_distance_bound(p[:2]) > 1e-9:
            where = "outside keep_in" if s.keep_in.signed_distance_bound(p[:2]) > 1e-9 \
                else f"within the safety margin ({s.safety_margin:g} m) of keep_in's edge"
            raise ScenarioError(path, f"{_fmt(p)} is {where}")


def _planning(f: Fields, dim: int) -> PlanningSettings:
    """The ``planning`` section: types here, ranges where each setting is declared."""
    convert: dict[type, Callable[[Any, str], Any]] = {float: as_float, int: as_int,
                                                      bool: as_bool}
    step: dict[str, Any] = {}
    for key, name in STEP_KEYS.items():
        spec = spec_of(StepOptions, name)
        assert spec is not None
        if f.has(key):
            step[name] = f.get(key, convert[spec.kind])
    for key in ("line_of_sight_terrain", "terrain_exact_segments"):
        if dim != 3 and f.has(key) and (key != "line_of_sight_terrain" or not step[key]):
            raise ScenarioError(f.at(key), "only allowed when dimensions is 3")
    own: dict[str, Any] = {}
    for key, kind in (("execution_horizon", as_int), ("max_steps", as_int),
                      ("altitude_reference", as_float)):
        if f.has(key):
            own[key] = f.get(key, kind)
    if "altitude_reference" in own and dim != 3:
        raise ScenarioError(f.at("altitude_reference"), "only allowed when dimensions is 3")
    f.done()
    try:
        options = StepOptions(**step)
        if "budget_s" not in step:  # the default budget, but never more than a step
            options = replace(options, budget_s=min(options.budget_s, options.dt))
        if dim == 3:
            for name in ("speed_sides", "accel_sides"):
                if getattr(options, name) % 2:
                    raise StepSettingError(name, "must be even in 3D, got "
                                                 f"{getattr(options, name)}")
        return PlanningSettings(options, **own)
    except SettingError as exc:
        raise ScenarioError(f.at(_FILE_KEY.get(exc.name, exc.name)), exc.reason) from None


_METHODS = ("auto", "enumeration", "scalable")


def _assignment(f: Fields) -> AssignmentSettings:
    d = AssignmentSettings()
    ret = f.get("return_to_start", as_bool, d.return_to_start)
    method = f.get("method", as_str, d.method)
    if method not in _METHODS:
        raise ScenarioError(f.at("method"), f"must be one of {', '.join(_METHODS)}, got {method!r}")
    limit = positive(f.get("time_limit", as_float, d.time_limit_s), f.at("time_limit"))
    f.done()
    return AssignmentSettings(ret, AssignmentMethod(method), limit)


def _weights(f: Fields) -> Weights:
    a = non_negative(f.get("assignment", as_float, 0.0), f.at("assignment"))
    z = non_negative(f.get("altitude", as_float, 0.0), f.at("altitude"))
    f.done()
    return Weights(a, z)


def _check_id(value: object, path: str, seen: dict[str, str]) -> str:
    ident = as_str(value, path)
    if not is_valid_id(ident):
        raise ScenarioError(path, f"must be 1-64 letters, digits, '_', '.' or '-' starting with "
                                  f"a letter or digit, got {ident!r}")
    if ident in seen:
        raise ScenarioError(path, f"duplicate id {ident!r} (also {seen[ident]})")
    seen[ident] = path
    return ident


def _non_empty_list(value: object, path: str) -> list[Any]:
    items = as_list(value, path)
    if not items:
        raise ScenarioError(path, "must not be empty")
    return items


def _vehicles(value: object, point: _PointReader) -> tuple[Vehicle, ...]:
    dim = point.dim
    seen: dict[str, str] = {}
    out = []
    items = _non_empty_list(value, "vehicles")
    limits.check_count(items, limits.MAX_VEHICLES, "vehicles")
    for i, item in enumerate(items):
        f = Fields(item, join("vehicles", i))
        ident = _check_id(f.raw("id"), f.at("id"), seen)
        start = f.get("start", point)
        v_max = positive(f.get("v_max", as_float), f.at("v_max"))
        a_max = positive(f.get("a_max", as_float), f.at("a_max"))
        if dim == 3:
            climb = positive(f.get("climb_max", as_float, v_max), f.at("climb_max"))
            descent = positive(f.get("descent_max", as_float, v_max), f.at("descent_max"))
        else:
            climb = descent = v_max
        endurance = positive(f.get("endurance", as_float, math.inf), f.at("endurance")) \
            if f.has("endurance") else math.inf
        f.done()
        out.append(Vehicle(ident, start, v_max, a_max, climb, descent, endurance))
    return tuple(out)


def _waypoints(value: object, point: _PointReader) -> tuple[Waypoint, ...]:
    seen: dict[str, str] = {}
    out = []
    items = _non_empty_list(value, "waypoints")
    limits.check_count(items, limits.MAX_WAYPOINTS, "waypoints")
    for i, item in enumerate(items):
        f = Fields(item, join("waypoints", i))
        ident = _check_id(f.raw("id"), f.at("id"), seen)
        pos = f.get("position", point)
        f.done()
        out.append(Waypoint(ident, pos))
    return tuple(out)


def _obstacles(value: object, point: _PointReader) -> tuple[Polytope, ...]:
    dim = point.dim
    seen: dict[str, str] = {}
    out = []
    items = as_list(value, "obstacles")
    limits.check_count(items, limits.MAX_OBSTACLES, "obstacles")
    for i, item in enumerate(items):
        f = Fields(item, join("obstacles", i))
        ident = _check_id(f.raw("id", f"obstacle-{i + 1}"), f.at("id"), seen)
        known = f.get("known", as_bool, True)
        is_box = f.has("min") or f.has("max")
        is_poly = f.has("A") or f.has("b")
        if is_box and is_poly:
            raise ScenarioError(f.path, "give either min/max (a box) or A/b (a polytope), not both")
        if not (is_box or is_poly):
            raise ScenarioError(f.path, "missing required field: min/max for a box or A/b for a "
                                        "polytope")
        if is_box:
            lo = f.get("min", point)
            hi = f.get("max", point)
            for k in range(dim):
                if not lo[k] < hi[k]:
                    raise ScenarioError(f.at("min"), f"must be < max in every coordinate, got "
                                                     f"min[{k}] = {lo[k]:g} >= max[{k}] = "
                                                     f"{hi[k]:g}")
            obstacle = box(lo, hi, id=ident, known=known)
        else:
            rows = as_list(f.raw("A"), f.at("A"))
            if not rows:
                raise ScenarioError(f.at("A"), "must not be empty")
            limits.check_count(rows, limits.MAX_POLYTOPE_ROWS, f.at("A"))
            A = [as_vector(r, join(f.at("A"), k), dim) for k, r in enumerate(rows)]
            b = as_vector(f.raw("b"), f.at("b"), len(A))
            try:
                obstacle = polytope(A, b, id=ident, known=known)
            except GeometryError as exc:
                raise ScenarioError(f.path, str(exc)) from None
        f.done()
        out.append(obstacle)
    return tuple(out)


def _terrain(f: Fields, base_dir: Path | None) -> terrain_mod.TerrainModel:
    has_file = f.has("file")
    has_grid = f.has("heights")
    if has_file == has_grid:
        raise ScenarioError(f.path, "give exactly one of file (an ESRI ASCII grid) or heights")
    clearance = non_negative(f.get("clearance", as_float, 0.0), f.at("clearance"))
    step = positive(f.get("height_step", as_float, 1.0), f.at("height_step"))
    if has_file:
        rel = f.get("file", as_str)
        path = _dem_path(rel, base_dir, f.at("file"))
        try:
            dem = terrain_mod.read_esri_ascii(path, max_cells=limits.MAX_TERRAIN_CELLS,
                                              max_bytes=limits.MAX_DEM_BYTES)
        except terrain_mod.TerrainError as exc:
            # Never a byte of the file in the message: it may not be the user's to read.
            problem = exc.without_quote.replace(os.fspath(path), rel)
            raise ScenarioError(f.at("file"), problem) from None
        # The file's header gives cell size and corner; an origin here moves the grid.
        if f.has("origin"):
            dem = terrain_mod.dem_from_array(dem.heights, dem.cellsize,
                                             f.get("origin", _pair))
    else:
        rows = _non_empty_list(f.raw("heights"), f.at("heights"))
        cells = sum(len(r) if isinstance(r, list) else 1 for r in rows)
        if cells > limits.MAX_TERRAIN_CELLS:
            raise ScenarioError(f.at("heights"), f"at most {limits.MAX_TERRAIN_CELLS} cells "
                                                 f"allowed, got {cells}")
        grid_rows = [as_vector(r, join(f.at("heights"), k)) for k, r in enumerate(rows)]
        widths = {len(r) for r in grid_rows}
        if len(widths) != 1 or 0 in widths:
            raise ScenarioError(f.at("heights"), "rows must all have the same, non-zero length")
        cell = positive(f.get("cell_size", as_float), f.at("cell_size"))
        origin = f.get("origin", _pair)
        dem = terrain_mod.dem_from_array(np.array(grid_rows, dtype=np.float64), cell, origin)
    f.done()
    try:
        return terrain_mod.build_terrain(dem, clearance=clearance, height_step=step,
                                         id_prefix="terrain",
                                         max_boxes=limits.MAX_TERRAIN_BOXES)
    except terrain_mod.TerrainError as exc:
        raise ScenarioError(f.path, exc.without_quote.removeprefix("terrain: ")) from None


def _dem_path(rel: str, base_dir: Path | None, field_path: str) -> Path:
    """The DEM file: an absolute path as given, a relative one inside the scenario's folder."""
    path = Path(rel)
    if path.is_absolute() or base_dir is None:
        return path
    folder = base_dir.resolve()
    try:
        inside = (folder / path).resolve()
    except (OSError, RuntimeError):
        raise ScenarioError(field_path, "cannot resolve the path") from None
    if not inside.is_relative_to(folder):
        raise ScenarioError(field_path, "a relative path must stay inside the scenario's "
                                        "folder (give an absolute path to read another)")
    return inside


def _pair(value: object, path: str) -> tuple[float, float]:
    x, y = as_vector(value, path, 2)
    return (x, y)


def _check_planning_limits(p: PlanningSettings) -> None:
    """The caps of :mod:`planner.limits` on the planning settings."""
    limits.check_at_least(p.dt, limits.MIN_DT, "planning.dt")
    limits.check_at_most(p.dt, limits.MAX_DT, "planning.dt")
    limits.check_at_most(p.horizon, limits.MAX_HORIZON, "planning.horizon")
    limits.check_at_most(p.max_steps, limits.MAX_MISSION_STEPS, "planning.max_steps")
    for name in ("speed_sides", "accel_sides", "line_of_sight_tests"):
        limits.check_at_most(getattr(p.step, name), limits.MAX_POLYGON_SIDES, f"planning.{name}")


def _check_free_points(s: Scenario) -> None:
    """Starts and waypoints must lie outside every enlarged obstacle and above the terrain."""
    enlarged = s.enlarged_obstacles()
    points: list[tuple[str, tuple[float, ...]]] = [
        (f"vehicles[{i}].start", v.start) for i, v in enumerate(s.vehicles)
    ] + [(f"waypoints[{i}].position", w.position) for i, w in enumerate(s.waypoints)]
    for path, p in points:
        for o in enlarged:
            if o.contains(p):
                how = "inside" if o.margin == 0 or o.enlarged(-s.safety_margin).contains(p) \
                    else f"within the safety margin ({s.safety_margin:g} m) of"
                raise ScenarioError(path, f"{_fmt(p)} is {how} obstacle {o.id!r}")
        if s.terrain is not None:
            need = s.terrain.top_at(p[0], p[1])
            if p[2] < need - 1e-9:
                raise ScenarioError(path, f"{_fmt(p)} is below the terrain clearance (needs "
                                          f"z >= {need:g} m here)")
            for t in s.terrain.boxes:
                if t.contains(p):
                    raise ScenarioError(path, f"{_fmt(p)} is inside terrain box {t.id!r}")


def _fmt(p: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{x:g}" for x in p) + ")"


def scenario_summary(s: Scenario) -> Mapping[str, object]:
    """A few numbers describing the scenario, for reports."""
    return {
        "name": s.name,
        "dimensions": s.dim,
        "vehicles": len(s.vehicles),
        "waypoints": len(s.waypoints),
        "obstacles": len(s.obstacles),
        "terrain_cells": 0 if s.terrain is None else s.terrain.cell_count,
        "terrain_boxes": 0 if s.terrain is None else len(s.terrain.boxes),
    }
