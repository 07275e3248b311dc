"""Timing and objective of a given set of routes (the reference every method is checked by)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.assignment.problem import AssignmentInputError, AssignmentProblem


@dataclass(frozen=True)
class RouteEvaluation:
    """Timing of a set of routes; times in s."""

    route_times: tuple[float, ...]
    visit_times: tuple[tuple[float, ...], ...]
    makespan: float
    total_time: float
    objective: float
    #: Every flight time within its UAV's endurance and every leg reachable.
    feasible: bool


def evaluate_routes(
    problem: AssignmentProblem, routes: Sequence[Sequence[int]]
) -> RouteEvaluation:
    """Flight times of `routes` (one ordered waypoint list per UAV).

    Raises AssignmentInputError unless the routes visit every waypoint exactly once.
    """
    if len(routes) != problem.n_uav:
        raise AssignmentInputError(f"routes: need {problem.n_uav} routes, got {len(routes)}")
    seen = sorted(int(i) for r in routes for i in r)
    if seen != list(range(problem.n_wp)):
        raise AssignmentInputError("routes: must visit every waypoint exactly once")
    back = problem.back_distance
    times: list[float] = []
    visits: list[tuple[float, ...]] = []
    feasible = True
    for p, route in enumerate(routes):
        r = np.asarray(route, dtype=int)
        v = float(problem.speeds[p])
        if r.size == 0:
            times.append(0.0)
            visits.append(())
            continue
        legs = np.concatenate(
            ([problem.start_to_waypoint[p, r[0]]], problem.waypoint_to_waypoint[r[:-1], r[1:]])
        )
        arrive = np.cumsum(legs) / v
        total = float(arrive[-1] + back[r[-1], p] / v)
        times.append(total)
        visits.append(tuple(float(t) for t in arrive))
        if not np.isfinite(total) or total > problem.endurance_limits[p] * (1 + 1e-12):
            feasible = False
    makespan = max(times) if times else 0.0
    total_time = float(sum(times))
    objective = makespan + problem.alpha / problem.n_uav * total_time
    return RouteEvaluation(
        route_times=tuple(times),
        visit_times=tuple(visits),
        makespan=float(makespan),
        total_time=total_time,
        objective=float(objective),
        feasible=feasible,
    )
