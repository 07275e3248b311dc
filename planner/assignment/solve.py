"""`solve_assignment`: exact enumeration for small missions, a scalable method beyond."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from planner.assignment.bounds import BoundSettings, lower_bound
from planner.assignment.columns import build_columns
from planner.assignment.evaluate import evaluate_routes
from planner.assignment.local_search import SearchSettings, iterated_local_search
from planner.assignment.mask_search import search_masks
from planner.assignment.problem import (
    AssignmentInputError,
    AssignmentMethod,
    AssignmentProblem,
    AssignmentResult,
    AssignmentStatus,
    InfeasibleError,
    metric_closure,
)
from planner.assignment.set_partition import feasible_partition, solve_set_partition

#: "auto" enumerates up to this many waypoints (measured: bench/assignment.py).
AUTO_ENUMERATION_MAX = 16
#: Gaps below this are reported as optimal.
_GAP_TOL = 1e-9


def default_search_settings(n_wp: int, n_uav: int) -> SearchSettings:
    """Iteration budget of the scalable method by problem size (counts, not seconds).

    An iteration costs more with more UAVs (more route pairs to search); the
    budget shrinks accordingly. Measured (bench/assignment.py): about 5 s of one
    core for 30 waypoints x 5 UAVs, 12 s for eil76 (75 waypoints x 2).
    """
    base = min(3000, max(200, 40 * n_wp))
    iterations = int(base * (2 / max(2, n_uav)) ** 1.3)
    return SearchSettings(iterations=iterations, restarts=_restarts(iterations))


def _restarts(iterations: int) -> int:
    """Three independent starts once each gets 50 iterations (measured: more robust)."""
    return 3 if iterations >= 150 else 1


def solve_assignment(
    problem: AssignmentProblem,
    *,
    method: AssignmentMethod | str = AssignmentMethod.AUTO,
    time_limit_s: float = 10.0,
    seed: int = 0,
    iterations: int | None = None,
    tie_break: bool = True,
) -> AssignmentResult:
    """Assign every waypoint to one UAV and order each UAV's route (formulation.md §2).

    method: an :class:`AssignmentMethod` or its name ("enumeration": Held-Karp columns +
    set-partitioning MILP, exact; "ils" or "scalable": iterated local search with a
    Lagrangian lower bound, for large missions; "auto": enumeration up to
    AUTO_ENUMERATION_MAX waypoints).
    `time_limit_s` is a safety stop for each HiGHS solve only; results do not
    depend on it unless it is reached (then `status` is "feasible"). The
    scalable method is bounded by `iterations` (default by size,
    `default_search_settings`), never by a clock: a seed gives one result.
    With α = 0, `tie_break` picks the least total flight time among
    makespan-optimal assignments (the scalable method always prefers it).

    Raises InfeasibleError when no assignment visits every waypoint within the
    UAVs' endurance, AssignmentInputError on a bad argument.
    """
    try:
        method = AssignmentMethod(method)
    except ValueError:
        names = ", ".join(m.value for m in AssignmentMethod)
        raise AssignmentInputError(f"method: must be one of {names}, got {method!r}") from None
    if not np.isfinite(time_limit_s) or time_limit_s <= 0:
        raise AssignmentInputError(f"time_limit_s: must be finite and > 0, got {time_limit_s}")
    if iterations is not None and iterations < 0:
        raise AssignmentInputError(f"iterations: must be >= 0, got {iterations}")
    if method is AssignmentMethod.AUTO:
        method = (AssignmentMethod.ENUMERATION if problem.n_wp <= AUTO_ENUMERATION_MAX
                  else AssignmentMethod.ILS)
    _check_reachable(problem)
    if method is AssignmentMethod.ENUMERATION:
        return _enumeration(problem, time_limit_s=time_limit_s, seed=seed, tie_break=tie_break)
    return _scalable(problem, seed=seed, iterations=iterations)


def _check_reachable(problem: AssignmentProblem) -> None:
    """Every waypoint reachable (and home, with return) by some UAV within its endurance."""
    problem = metric_closure(problem)
    d = problem.start_to_waypoint
    if problem.return_to_start:
        d = d + problem.back_distance.T
    t = d / problem.speeds[:, None]
    ok = np.any(np.isfinite(t) & (t <= problem.endurance_limits[:, None] * (1 + 1e-12)), axis=0)
    if not np.all(ok):
        missing = ", ".join(problem.waypoint_ids[i] for i in np.nonzero(~ok)[0])
        why = " and back" if problem.return_to_start else ""
        raise InfeasibleError(
            f"assignment: no UAV can fly to waypoint(s) {missing}{why} within its endurance"
        )


def _enumeration(
    problem: AssignmentProblem, *, time_limit_s: float, seed: int, tie_break: bool
) -> AssignmentResult:
    columns = build_columns(problem)
    # With α = 0 the MILP's threshold loop repairs a weak start cheaply; with α > 0
    # the start's objective prunes the columns, so a stronger search pays off.
    effort = {"restarts": 1, "kicks": 0} if problem.alpha == 0 else {"restarts": 2, "kicks": 6}
    start = search_masks(columns, seed=seed, **effort)
    if start is None:
        start = feasible_partition(columns, seed=seed, time_limit_s=time_limit_s)
    sol = solve_set_partition(
        columns, start, seed=seed, time_limit_s=time_limit_s, tie_break=tie_break
    )
    routes = tuple(columns.route(p, s) for p, s in enumerate(sol.masks))
    return _result(
        problem,
        routes,
        lower=sol.lower_bound,
        method=AssignmentMethod.ENUMERATION,
        bound_source=sol.bound_source,
        n_columns=sol.n_columns,
        milp_time_s=sol.run_time_s,
        iterations=0,
        proven_status=sol.status,
    )


def _scalable(problem: AssignmentProblem, *, seed: int, iterations: int | None) -> AssignmentResult:
    settings = default_search_settings(problem.n_wp, problem.n_uav)
    if iterations is not None:
        settings = SearchSettings(iterations=iterations, restarts=_restarts(iterations))
    found = iterated_local_search(problem, settings, seed=seed)
    ev = evaluate_routes(problem, found.routes)
    if not ev.feasible:
        raise InfeasibleError(
            "assignment: the search found no routes within every UAV's endurance "
            "(not proven infeasible; try method='enumeration' if the mission is small)"
        )
    distance = float(np.sum(np.asarray(ev.route_times) * problem.speeds))
    lb = lower_bound(
        problem, BoundSettings(), upper_makespan=ev.makespan, upper_distance=distance
    )
    return _result(
        problem,
        found.routes,
        lower=lb.objective,
        method=AssignmentMethod.ILS,
        bound_source=lb.source,
        n_columns=0,
        milp_time_s=0.0,
        iterations=found.iterations,
        proven_status=AssignmentStatus.FEASIBLE,
    )


def _result(
    problem: AssignmentProblem,
    routes: Sequence[Sequence[int]],
    *,
    lower: float,
    method: AssignmentMethod,
    bound_source: str,
    n_columns: int,
    milp_time_s: float,
    iterations: int,
    proven_status: AssignmentStatus,
) -> AssignmentResult:
    ev = evaluate_routes(problem, routes)
    if not ev.feasible:
        raise InfeasibleError("assignment: no routes within every UAV's endurance")
    lower = min(float(lower), ev.objective)
    gap = max(0.0, (ev.objective - lower) / ev.objective) if ev.objective > 0 else 0.0
    # HiGHS's proof holds within its tolerances; a bound that meets the objective is a proof.
    status = (AssignmentStatus.OPTIMAL
              if proven_status is AssignmentStatus.OPTIMAL or gap <= _GAP_TOL
              else AssignmentStatus.FEASIBLE)
    return AssignmentResult(
        routes=tuple(tuple(int(i) for i in r) for r in routes),
        visit_times=ev.visit_times,
        route_times=ev.route_times,
        makespan=ev.makespan,
        total_time=ev.total_time,
        objective=ev.objective,
        lower_bound=lower,
        mip_gap=gap,
        method=method,
        status=status,
        bound_source=bound_source,
        n_columns=n_columns,
        milp_time_s=milp_time_s,
        iterations=iterations,
        uav_ids=problem.uav_ids,
        waypoint_ids=problem.waypoint_ids,
    )
