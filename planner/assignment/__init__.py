"""Task assignment (paper §3, formulation.md §2): who visits which waypoints, in what order.

Works on travel distances only (from the visibility graph, or straight lines):

    problem = AssignmentProblem(start_to_waypoint=..., waypoint_to_waypoint=..., speeds=...)
    result = solve_assignment(problem)   # exact up to AUTO_ENUMERATION_MAX waypoints, else
                                         # iterated local search with a proven gap
    result.routes, result.visit_times, result.makespan, result.mip_gap
"""

from planner.assignment.columns import MAX_ENUMERATION_WAYPOINTS
from planner.assignment.evaluate import RouteEvaluation, evaluate_routes
from planner.assignment.problem import (
    AssignmentInputError,
    AssignmentMethod,
    AssignmentProblem,
    AssignmentResult,
    AssignmentStatus,
    InfeasibleError,
    euclidean_problem,
)
from planner.assignment.solve import AUTO_ENUMERATION_MAX, solve_assignment

__all__ = [
    "AUTO_ENUMERATION_MAX",
    "MAX_ENUMERATION_WAYPOINTS",
    "AssignmentInputError",
    "AssignmentMethod",
    "AssignmentProblem",
    "AssignmentResult",
    "AssignmentStatus",
    "InfeasibleError",
    "RouteEvaluation",
    "euclidean_problem",
    "evaluate_routes",
    "solve_assignment",
]
