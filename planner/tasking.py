"""Task assignment of a scenario: visibility graph → distance table → routes (paper §3).

This module joins :mod:`planner.visibility` and :mod:`planner.assignment` for a
:class:`~planner.scenario.Scenario`. The leader calls it again mid-mission with
the UAVs' current positions and only the waypoints not yet visited.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planner.assignment import (
    AssignmentMethod,
    AssignmentProblem,
    AssignmentResult,
    solve_assignment,
)
from planner.geometry import FloatArray, Polytope
from planner.scenario import Scenario
from planner.visibility import DistanceTables, build_visibility_graph, distance_tables


@dataclass(frozen=True, eq=False)
class MissionAssignment:
    """The assignment of a scenario's waypoints to its UAVs, with the paths behind it."""

    result: AssignmentResult
    tables: DistanceTables = field(repr=False)
    uav_ids: tuple[str, ...]
    waypoint_ids: tuple[str, ...]
    starts: FloatArray
    return_to_start: bool = False

    def routes(self) -> dict[str, list[str]]:
        """UAV id → ordered waypoint ids."""
        return self.result.named_routes()

    def path(self, uav: int) -> FloatArray:
        """The visibility-graph polyline UAV ``uav`` flies along its route, start first."""
        route = self.result.routes[uav]
        points = [self.starts[uav][None, :]]
        src = self.tables.start(uav)
        for i in route:
            dst = self.tables.waypoint(i)
            points.append(self.tables.path_points(src, dst)[1:])
            src = dst
        if route and self.return_to_start:
            points.append(self.tables.path_points(src, self.tables.start(uav))[1:])
        return np.vstack(points)


def assignment_obstacles(scenario: Scenario) -> tuple[Polytope, ...]:
    """What the assignment routes around: the known obstacles, enlarged, the terrain, and
    the outside of the keep-in."""
    return scenario.planning_obstacles(known_only=True) + scenario.keep_in_walls()


def assign_mission(
    scenario: Scenario,
    *,
    starts: Mapping[str, Sequence[float]] | None = None,
    uav_ids: Sequence[str] | None = None,
    waypoint_ids: Sequence[str] | None = None,
    obstacles: Sequence[Polytope] | None = None,
    steiner_per_edge: int = 0,
    method: AssignmentMethod | str | None = None,
    seed: int = 0,
    endurance: Mapping[str, float] | None = None,
) -> MissionAssignment:
    """Split ``scenario``'s waypoints between its UAVs, minimising the longest route (eq. 6-8).

    ``starts`` overrides start positions by UAV id (e.g. current positions when
    reassigning); ``uav_ids`` and ``waypoint_ids`` restrict the fleet and the
    waypoints (in scenario order when omitted); ``obstacles`` replaces the
    scenario's known obstacles (for instance once more of them are known).
    ``endurance`` lowers UAVs' flight-time limits [s] by id (e.g. what a battery has left
    above its reserve): each UAV's limit is the lower of it and the scenario's
    ``endurance`` (eqs. 6-7); a limit <= 0 leaves the UAV nothing to fly.
    """
    fleet = [scenario.vehicles[scenario.vehicle_index(u)] for u in uav_ids] \
        if uav_ids is not None else list(scenario.vehicles)
    wps = [scenario.waypoints[scenario.waypoint_index(w)] for w in waypoint_ids] \
        if waypoint_ids is not None else list(scenario.waypoints)
    start_points = np.array(
        [starts[v.id] if starts is not None and v.id in starts else v.start for v in fleet],
        dtype=np.float64,
    ).reshape(len(fleet), scenario.dim)
    wp_points = np.array([w.position for w in wps], dtype=np.float64).reshape(len(wps),
                                                                               scenario.dim)
    obs = tuple(obstacles) if obstacles is not None else assignment_obstacles(scenario)
    graph = build_visibility_graph(
        np.vstack([start_points, wp_points]), obs, floor_z=scenario.floor_z,
        steiner_per_edge=steiner_per_edge if scenario.dim == 3 else 0,
        node_spacing=scenario.graph_node_spacing,
    )
    tables = distance_tables(graph, len(fleet), len(wps))
    problem = AssignmentProblem(
        start_to_waypoint=tables.start_to_waypoint,
        waypoint_to_waypoint=tables.waypoint_to_waypoint,
        waypoint_to_start=tables.waypoint_to_start,
        speeds=np.array([v.v_max for v in fleet]),
        alpha=scenario.weights.assignment,
        return_to_start=scenario.assignment.return_to_start,
        endurance=np.array([_endurance(v.endurance, endurance, v.id) for v in fleet]),
        uav_ids=tuple(v.id for v in fleet),
        waypoint_ids=tuple(w.id for w in wps),
    )
    result = solve_assignment(
        problem, method=method or scenario.assignment.method,
        time_limit_s=scenario.assignment.time_limit_s, seed=seed,
    )
    return MissionAssignment(result, tables, problem.uav_ids, problem.waypoint_ids,
                             start_points, scenario.assignment.return_to_start)


_NO_FLIGHT_S = 1e-9
"""The limit given a UAV whose battery allows no flight (the problem wants limits > 0)."""


def _endurance(own: float, overrides: Mapping[str, float] | None, uav_id: str) -> float:
    if overrides is None or uav_id not in overrides:
        return own
    return max(min(own, float(overrides[uav_id])), _NO_FLIGHT_S)


def assignment_report(ma: MissionAssignment, *, wall_time_s: float | None = None) -> dict[str, Any]:
    """The assignment part of the result file (README, "Result format")."""
    r = ma.result
    routes: dict[str, Any] = {}
    for p, uav in enumerate(ma.uav_ids):
        routes[uav] = {
            "waypoints": [ma.waypoint_ids[i] for i in r.routes[p]],
            "visit_times_s": [round(float(t), 6) for t in r.visit_times[p]],
            "flight_time_s": round(float(r.route_times[p]), 6),
            "path_enu_m": np.round(ma.path(p), 6).tolist(),
        }
    report: dict[str, Any] = {
        "method": r.method.value,
        "status": r.status.value,
        "objective_s": r.objective,
        "makespan_s": r.makespan,
        "total_flight_time_s": r.total_time,
        "lower_bound_s": r.lower_bound,
        "mip_gap": r.mip_gap,
        "bound_source": r.bound_source,
        "columns": r.n_columns,
        "milp_time_s": r.milp_time_s,
        "routes": routes,
        "visibility_graph": {
            "nodes": ma.tables.graph.n_nodes,
            "edges": ma.tables.graph.n_edges,
        },
    }
    if wall_time_s is not None:
        report["solve_time_s"] = wall_time_s
    return report


def push_out(point: Sequence[float], obstacles: Sequence[Polytope],
             clearance: float = 0.05) -> tuple[float, ...]:
    """`point`, moved just outside any obstacle it lies in (through the nearest face),
    so that the visibility graph can start from it. A UAV may fly inside an obstacle's
    safety margin."""
    p = np.asarray(point, dtype=np.float64)
    for _ in range(4):
        inside = [o for o in obstacles if o.contains(p)]
        if not inside:
            break
        for o in inside:
            depth = o.b - o.A @ p  # >= 0 on every face when inside
            face = int(np.argmin(depth))
            p = p + (depth[face] + clearance) * o.A[face]
    return tuple(float(x) for x in p)


def greedy_routes(
    starts: Mapping[str, Sequence[float]],
    waypoints: Mapping[str, Sequence[float]],
    speeds: Mapping[str, float],
    budgets: Mapping[str, float] | None = None,
) -> dict[str, list[str]]:
    """Nearest-first fallback (straight-line times): repeatedly give the waypoint that
    ends earliest to the UAV that reaches it earliest, never beyond a UAV's flight-time
    budget [s] (``budgets``, by id; no entry: no limit). Waypoints no UAV can reach
    within its budget are left out."""
    ends = {u: np.asarray(p, dtype=np.float64) for u, p in starts.items()}
    times = dict.fromkeys(starts, 0.0)
    routes: dict[str, list[str]] = {u: [] for u in starts}
    limit = {u: float("inf") if budgets is None or u not in budgets else float(budgets[u])
             for u in starts}
    left = dict(waypoints)
    while left and ends:
        options = [
            (t, u, w) for u in ends for w, q in left.items()
            if (t := times[u] + float(np.linalg.norm(np.asarray(q) - ends[u])) / speeds[u])
            <= limit[u]
        ]
        if not options:
            break
        t, u, w = min(options)
        routes[u].append(w)
        times[u] = t
        ends[u] = np.asarray(left.pop(w), dtype=np.float64)
    return routes
