"""The fixed-horizon reference (§4.4) and the corridor fallback QP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.geometry import box
from planner.horizon import (
    CostMapData,
    FixedRoute,
    GoalSpec,
    ObstacleSet,
    StepInput,
    StepOptions,
    VehicleLimits,
    fixed_horizon_length,
    plan_fixed_horizon,
)
from planner.horizon.corridor import CorridorFaces, corridor_plan
from planner.horizon.limits import inside_polygon
from tests.test_horizon_helpers import fly, path_distance, plan_is_free, wall_world

LIM = VehicleLimits(5.0, 2.5)


def _bang_bang(distance: float, v: float, a: float) -> float:
    """Minimum rest-to-rest time over ``distance`` with |v| <= v, |a| <= a."""
    if distance >= v * v / a:
        return distance / v + v / a
    return 2.0 * math.sqrt(distance / a)


@pytest.mark.parametrize("distance", [12.0, 60.0])
def test_fixed_horizon_arrival_is_the_bang_bang_minimum_time(distance: float) -> None:
    th = math.pi / 16  # a vertex of the 16-gons: there the polygons reach v_max and a_max
    goal = distance * np.array([math.cos(th), math.sin(th)])
    route = FixedRoute(np.zeros(2), np.zeros(2), goal[None, :], LIM, ObstacleSet(()))
    res = plan_fixed_horizon(route, fixed_horizon_length(route, distance))
    assert res.status == "optimal"
    eps = route.options.waypoint_tolerance
    # Arrival is when the ε-box is entered; the vehicle must then stop inside it.
    lower = _bang_bang(distance - 2 * eps, LIM.v_max, LIM.a_max) - route.options.dt
    upper = _bang_bang(distance, LIM.v_max, LIM.a_max) + route.options.dt
    assert lower <= res.arrival_time <= upper
    assert np.linalg.norm(res.velocities[-1]) < 1e-6
    assert np.all(np.linalg.norm(res.velocities, axis=1) <= LIM.v_max + 1e-6)


def test_fixed_horizon_visits_in_order_around_obstacles() -> None:
    obs, goal, _ = wall_world()
    wps = np.array([[20.0, 12.0], goal])
    route = FixedRoute(np.zeros(2), np.zeros(2), wps, LIM, obs)
    length = path_distance(np.zeros(2), wps[0], obs.polytopes) + path_distance(
        wps[0], wps[1], obs.polytopes)
    res = plan_fixed_horizon(route, fixed_horizon_length(route, length), time_limit_s=60.0)
    assert res.solved
    assert 0 < res.reach_steps[0] < res.reach_steps[1]
    assert np.max(np.abs(res.positions[res.reach_steps[0]] - wps[0])) <= 1.0 + 1e-6
    assert plan_is_free(obs, res.positions)
    assert res.arrival_time >= length / LIM.v_max


def test_too_short_a_horizon_is_infeasible() -> None:
    route = FixedRoute(np.zeros(2), np.zeros(2), np.array([[100.0, 0.0]]), LIM, ObstacleSet(()))
    res = plan_fixed_horizon(route, 5)
    assert not res.solved and res.status == "infeasible"


def test_receding_horizon_is_close_to_the_fixed_horizon_optimum() -> None:
    obs, goal, _ = wall_world()
    opts = StepOptions()
    route = FixedRoute(np.array([0.0, 2.0]), np.zeros(2), goal[None, :], LIM, obs, options=opts)
    length = path_distance(route.position, goal, obs.polytopes)
    ref = plan_fixed_horizon(route, fixed_horizon_length(route, length), time_limit_s=60.0)
    assert ref.solved
    flight = fly([goal], route.position, LIM, obs, opts)
    assert flight.reached
    # The receding horizon cannot beat the optimum (up to the sampling of "reached") and
    # should be within a few percent of it.
    assert flight.time >= ref.arrival_time - 1.0
    assert flight.time <= 1.10 * ref.arrival_time + 1.0


def test_corridor_qp_respects_a_feasible_corridor_and_the_limits() -> None:
    wall = box([10.0, -8.0], [12.0, 8.0]).enlarged(1.0)
    obs = ObstacleSet((wall,))
    goal = np.array([40.0, 0.0])
    inp = StepInput(np.array([0.0, 12.0]), np.array([4.0, 0.0]), LIM,
                    (GoalSpec(goal, CostMapData.goal_only(goal)),), obs, final=True)
    n = inp.options.horizon
    ref = np.array([[4.0 * k, 12.0] for k in range(n + 1)])
    # Stay above the wall's top face (y >= 9) on every segment.
    top = np.array([0.0, 1.0])
    faces = CorridorFaces(np.arange(n), np.tile(top, (n, 1)), np.full(n, 9.0), np.full(n, 9.0))
    cp = corridor_plan(inp, ref, faces, goal)
    assert cp is not None
    assert cp.slack < 1e-3
    assert np.all(cp.positions[1:, 1] >= 9.0 - 1e-3)
    speeds = np.linalg.norm(cp.velocities, axis=1)
    assert speeds.max() <= LIM.v_max
    assert np.linalg.norm(cp.accelerations, axis=1).max() <= LIM.a_max
    # Rolled out exactly: the double integrator holds to rounding.
    p, v = cp.positions, cp.velocities
    np.testing.assert_allclose(p[1:], p[:-1] + v[:-1] + 0.5 * cp.accelerations, atol=1e-9)
    assert cp.positions[-1][0] > 20.0  # it reaches towards the goal
    assert inside_polygon(cp.accelerations, 2, 16, LIM.a_max, tol=1e-3)


def test_corridor_qp_uses_slack_when_the_corridor_is_impossible() -> None:
    inp = StepInput(np.zeros(2), np.zeros(2), LIM,
                    (GoalSpec(np.array([40.0, 0.0]), CostMapData.goal_only([40.0, 0.0])),),
                    ObstacleSet(()), final=True)
    n = inp.options.horizon
    ref = np.zeros((n + 1, 2))
    # Demand x >= 100 on the first segment: impossible within a_max, so slack is used.
    faces = CorridorFaces(np.array([0]), np.array([[1.0, 0.0]]), np.array([100.0]),
                          np.array([100.0]))
    cp = corridor_plan(inp, ref, faces, np.array([40.0, 0.0]))
    assert cp is not None
    assert cp.slack > 90.0
    assert np.linalg.norm(cp.accelerations, axis=1).max() <= LIM.a_max
