"""Routes for the leader's assignment requests: the task assignment of planner.tasking
from the UAVs' current positions, around the known and the discovered obstacles, with a
nearest-first fallback when it fails. Pure (no I/O, no clock); runs in a worker thread.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping, Sequence

import numpy as np

from agent.leader import AssignRequest
from agent.obstacles import ObstacleMessageError, polytope_of
from comms.messages import ObstacleDiscovered
from planner.geometry import Polytope
from planner.scenario import Scenario


def assignment_obstacles(
    scenario: Scenario, discovered: Mapping[str, ObstacleDiscovered]
) -> tuple[Polytope, ...]:
    """Known obstacles (enlarged), terrain, and every discovered one (a scenario obstacle
    by its id, else as reported; a report that does not fit the scenario is left out)."""
    obstacles = list(scenario.planning_obstacles(known_only=True))
    unknown = {o.id: o for o in scenario.enlarged_obstacles() if not o.known}
    for report in discovered.values():
        with contextlib.suppress(ObstacleMessageError):
            obstacles.append(polytope_of(report, scenario.dim, scenario.safety_margin, unknown))
    return tuple(obstacles)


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
) -> dict[str, list[str]]:
    """Nearest-first fallback (straight-line times): repeatedly give the waypoint that
    ends earliest to the UAV that reaches it earliest."""
    ends = {u: np.asarray(p, dtype=np.float64) for u, p in starts.items()}
    times = dict.fromkeys(starts, 0.0)
    routes: dict[str, list[str]] = {u: [] for u in starts}
    left = dict(waypoints)
    while left and ends:
        best = min(
            ((times[u] + float(np.linalg.norm(np.asarray(q) - ends[u])) / speeds[u], u, w)
             for u in ends for w, q in left.items()),
        )
        t, u, w = best
        routes[u].append(w)
        times[u] = t
        ends[u] = np.asarray(left.pop(w), dtype=np.float64)
    return routes


def solve_request(
    scenario: Scenario,
    request: AssignRequest,
    discovered: Mapping[str, ObstacleDiscovered] | None = None,
) -> tuple[dict[str, list[str]], str | None]:
    """Routes for a request (each pinned waypoint first) and, if the task assignment
    failed and the nearest-first fallback was used, why. Pure; may take seconds."""
    from planner.tasking import assign_mission

    obstacles = assignment_obstacles(scenario, discovered or {})
    starts = {u: push_out(p, obstacles) for u, p in request.starts.items()}
    error: str | None = None
    routes: dict[str, list[str]]
    if not request.waypoint_ids or not request.uav_ids:
        routes = {u: [] for u in request.uav_ids}
    else:
        try:
            ma = assign_mission(scenario, starts=starts, uav_ids=request.uav_ids,
                                waypoint_ids=request.waypoint_ids, obstacles=obstacles)
            routes = {u: list(r) for u, r in ma.routes().items()}
            missing = set(request.waypoint_ids) - {w for r in routes.values() for w in r}
            if missing:
                raise RuntimeError(f"unassigned waypoints {sorted(missing)}")
        except (ValueError, RuntimeError) as exc:
            error = f"{type(exc).__name__}: {exc}"
            positions = {w.id: w.position for w in scenario.waypoints}
            speeds = {v.id: v.v_max for v in scenario.vehicles}
            routes = greedy_routes(starts, {w: positions[w] for w in request.waypoint_ids},
                                   speeds)
    for u, w in request.pinned.items():
        routes.setdefault(u, []).insert(0, w)
    return routes, error


__all__ = [
    "assignment_obstacles",
    "greedy_routes",
    "push_out",
    "solve_request",
]
