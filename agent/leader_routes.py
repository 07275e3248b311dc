"""Routes for the leader's assignment requests: the task assignment of planner.tasking
from the UAVs' current positions, around the known and the discovered obstacles, with a
nearest-first fallback when it fails. Pure (no I/O, no clock); runs in a worker thread.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping

from agent.leader import AssignRequest
from comms.messages import ObstacleDiscovered
from comms.obstacles import ObstacleMessageError, polytope_of
from planner.geometry import Polytope
from planner.scenario import Scenario
from planner.tasking import assignment_obstacles as tasking_obstacles
from planner.tasking import greedy_routes, push_out


def assignment_obstacles(
    scenario: Scenario, discovered: Mapping[str, ObstacleDiscovered]
) -> tuple[Polytope, ...]:
    """What the offline assignment routes around (:func:`planner.tasking.assignment_obstacles`:
    known obstacles enlarged, terrain, the outside of the keep-in), and every discovered
    one (a scenario obstacle by its id, else as reported; a report that does not fit the
    scenario is left out)."""
    obstacles = list(tasking_obstacles(scenario))
    unknown = {o.id: o for o in scenario.enlarged_obstacles() if not o.known}
    for report in discovered.values():
        with contextlib.suppress(ObstacleMessageError):
            obstacles.append(polytope_of(report, scenario.dim, scenario.safety_margin, unknown))
    return tuple(obstacles)


def solve_request(
    scenario: Scenario,
    request: AssignRequest,
    discovered: Mapping[str, ObstacleDiscovered] | None = None,
) -> tuple[dict[str, list[str]], str | None]:
    """Routes for a request (each pinned waypoint first) and, if the task assignment
    failed and the nearest-first fallback was used, why. Pure; may take seconds.

    Each route stays within its UAV's battery budget (`AssignRequest.budgets`, as the
    assignment's per-UAV endurance). When some waypoint fits no battery the assignment
    is infeasible and the nearest-first fallback, within the budgets too, leaves out what
    fits nobody: the leader reports those waypoints and keeps them for a later
    reassignment (agent.leader: `unflyable`)."""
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
                                waypoint_ids=request.waypoint_ids, obstacles=obstacles,
                                endurance=request.budgets)
            routes = {u: list(r) for u, r in ma.routes().items()}
            missing = set(request.waypoint_ids) - {w for r in routes.values() for w in r}
            if missing:
                raise RuntimeError(f"unassigned waypoints {sorted(missing)}")
        except (ValueError, RuntimeError) as exc:
            error = f"{type(exc).__name__}: {exc}"
            positions = {w.id: w.position for w in scenario.waypoints}
            speeds = {v.id: v.v_max for v in scenario.vehicles}
            routes = greedy_routes(starts, {w: positions[w] for w in request.waypoint_ids},
                                   speeds, request.budgets)
    for u, w in request.pinned.items():
        routes.setdefault(u, []).insert(0, w)
    return routes, error


__all__ = [
    "assignment_obstacles",
    "solve_request",
]
