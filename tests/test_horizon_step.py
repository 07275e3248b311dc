"""The receding-horizon step: known answers, goal switching, safety, warm start, determinism."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from planner.geometry import EPS, box, segment_is_free
from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    OtherPlan,
    PlanStatus,
    StepOptions,
    VehicleLimits,
    plan_step,
)
from planner.horizon import StepInput as _StepInput
from planner.horizon.model import build_step_model
from tests.test_horizon_helpers import (
    cost_map,
    fly,
    paper2d,
    path_distance,
    plan_is_free,
    wall_world,
)

LIM = VehicleLimits(5.0, 2.5)
FREE = ObstacleSet(())


def StepInput(*args: object, **kw: object) -> _StepInput:
    """A step input with a budget no solve here reaches: results must not depend on load."""
    options = kw.get("options", StepOptions())
    assert isinstance(options, StepOptions)
    kw["options"] = replace(options, budget_s=30.0)
    return _StepInput(*args, **kw)


def _free_goal(goal: np.ndarray) -> GoalSpec:
    return GoalSpec(goal, CostMapData.goal_only(goal, digest=f"free{goal.tolist()}"))


def test_free_space_accelerates_at_a_max_towards_a_far_goal() -> None:
    # Along a vertex of the 16-gons, where the inscribed polygons reach a_max and v_max.
    th = math.pi / 16
    u = np.array([math.cos(th), math.sin(th)])
    res = plan_step(StepInput(np.zeros(2), np.zeros(2), LIM, (_free_goal(200 * u),), FREE,
                              final=True))
    assert res.status == PlanStatus.OPTIMAL
    a0 = res.setpoint.acceleration
    assert np.linalg.norm(a0) == pytest.approx(LIM.a_max, rel=1e-6)
    assert float(a0 @ u) / np.linalg.norm(a0) == pytest.approx(1.0, abs=1e-6)
    # The horizon: full acceleration to v_max, then cruise straight at the goal.
    speeds = np.linalg.norm(res.velocities, axis=1)
    np.testing.assert_allclose(speeds[:3], [0.0, 2.5, 5.0], atol=1e-6)
    assert np.all(speeds[2:] >= 5.0 - 1e-6)
    off = res.positions - np.outer(res.positions @ u, u)
    assert np.abs(off).max() < 1e-6
    assert res.size.binaries < res.size_unpruned.binaries


def test_final_waypoint_is_reached_at_rest() -> None:
    goal = np.array([20.0, 0.0])
    res = plan_step(StepInput(np.zeros(2), np.zeros(2), LIM, (_free_goal(goal),), FREE,
                              final=True))
    assert res.status == PlanStatus.OPTIMAL
    k = res.reach_step
    assert 1 <= k <= 10
    eps = StepOptions().waypoint_tolerance
    assert np.all(np.max(np.abs(res.positions[k:] - goal), axis=1) <= eps + 1e-6)
    assert np.linalg.norm(res.velocities[-1]) < 1e-6
    # Rest-to-rest bang-bang over 20 m: 2 sqrt(L/a) = 5.66 s; the tolerance box lets it
    # arrive a little earlier, the sampling a little later.
    t_bb = 2 * math.sqrt((20.0 - 2 * eps) / LIM.a_max)
    assert t_bb - 1.0 <= k * 1.0 <= 2 * math.sqrt(20.0 / LIM.a_max) + 1.0


def test_goal_switches_when_w1_is_inside_the_horizon() -> None:
    w1 = np.array([20.0, 0.0])
    w2 = np.array([20.0, 40.0])
    inp = StepInput(np.zeros(2), np.array([5.0, 0.0]), LIM, (_free_goal(w1), _free_goal(w2)),
                    FREE, route_distance=40.0)
    res = plan_step(inp)
    assert res.status == PlanStatus.OPTIMAL
    assert 1 <= res.reach_step < 10
    eps = inp.options.planning_tolerance(LIM.a_max)
    assert np.max(np.abs(res.positions[res.reach_step] - w1)) <= eps + 1e-6
    assert res.binaries.cost_map == 1  # the cost point is on w2's map
    assert res.positions[-1][1] > 10.0  # and the horizon goes on towards w2
    # Without w2 in view (w1 far away) there is no switch.
    far = StepInput(np.zeros(2), np.zeros(2), LIM, (_free_goal(10 * w1), _free_goal(w2)), FREE,
                    route_distance=200.0)
    assert plan_step(far).reach_step == -1


def test_switching_is_consistent_with_time_to_go() -> None:
    """Reaching w1 on the way costs no more than not reaching it (same units: seconds)."""
    w1 = np.array([25.0, 0.0])
    w2 = np.array([80.0, 0.0])
    res = plan_step(StepInput(np.zeros(2), np.array([5.0, 0.0]), LIM,
                              (_free_goal(w1), _free_goal(w2)), FREE, route_distance=55.0))
    # Cruising at (about) v_max straight through w1: 10 s of horizon, then 30 m to go.
    speed_x = 5.0 * math.cos(math.pi / 16)
    assert res.reach_step >= 1
    assert res.objective == pytest.approx((80.0 - res.positions[-1][0]) / 5.0, abs=0.05)
    assert res.positions[-1][0] >= 10 * speed_x - 1.0


def test_both_goals_within_one_horizon_are_reached_soon_not_late() -> None:
    """With w1 and w2 inside one horizon and an altitude penalty, arriving at w2 by step N
    used to cost the same whenever it happened, so waiting low was optimal at every step
    and the vehicle never left. The arrival time at w2 now counts: it goes at once."""
    lim3 = VehicleLimits(6.0, 3.0, climb_max=3.0, descent_max=3.0)
    w1 = np.array([15.0, 0.0, 15.0])
    w2 = np.array([30.0, 0.0, 15.0])
    opts = StepOptions(speed_sides=8, accel_sides=8, altitude_weight=0.05,
                       waypoint_tolerance=2.0)
    p, v = np.array([0.0, 0.0, 5.0]), np.zeros(3)
    warm = None
    steps = 0
    for steps in range(1, 25):
        inp = StepInput(p, v, lim3, (_free_goal(w1), _free_goal(w2)), FREE, options=opts,
                        route_distance=15.0, warm=warm, floor_z=0.0)
        res = plan_step(inp)
        assert res.status == PlanStatus.OPTIMAL
        if steps == 1:
            model = build_step_model(inp)
            assert model.size.binaries > (model.g >= 0).sum() + model.lam_col.size
            d2 = np.max(np.abs(res.positions - w2), axis=1)
            assert d2.min() <= opts.planning_tolerance(lim3.a_max) + 1e-6
            assert int(np.argmax(d2 <= opts.planning_tolerance(lim3.a_max) + 1e-6)) < 10
        p, v = res.positions[1].copy(), res.velocities[1].copy()
        warm = res.warm_start(FREE.keys)
        if np.max(np.abs(p - w1)) <= opts.waypoint_tolerance:
            break
    assert np.max(np.abs(p - w1)) <= opts.waypoint_tolerance, f"w1 not reached in {steps} s"
    assert steps <= 8  # 15 m along and 10 m up at 6 m/s, 3 m/s²


def test_plans_around_a_wall_are_collision_free_between_samples() -> None:
    obs, goal, cm = wall_world()
    for y in (-3.0, 0.0, 2.5):
        res = plan_step(StepInput(np.array([0.0, y]), np.array([4.0, 0.0]), LIM,
                                  (GoalSpec(goal, cm),), obs, final=True))
        assert res.status == PlanStatus.OPTIMAL
        assert plan_is_free(obs, res.positions)
        assert segment_is_free(obs.polytopes, res.positions[-1], res.cost_point)


def test_closed_loop_paper_2d_route_is_safe_and_fast() -> None:
    sc, obs, wps = paper2d()
    v = sc.vehicles[0]
    lim = VehicleLimits.of_vehicle(v, 2)
    start = np.array(v.start)
    route = [wps["wp8"], wps["wp4"], wps["wp5"]]
    flight = fly(route, start, lim, obs, StepOptions.from_scenario(sc))
    assert len(flight.reached) == 3
    for res in flight.results:
        assert res.status in (PlanStatus.OPTIMAL, PlanStatus.INCUMBENT)
        assert plan_is_free(obs, res.positions)
    flown = np.array(flight.positions)
    assert plan_is_free(obs, flown)
    assert np.linalg.norm(np.array(flight.velocities), axis=1).max() <= lim.v_max + 1e-9
    # Against the physical bound L*/v_max + v_max / (2 a_max) along the shortest path.
    length = path_distance(start, route[0], obs.polytopes) + sum(
        path_distance(a, b, obs.polytopes) for a, b in itertools.pairwise(route))
    bound = length / lim.v_max + lim.v_max / (2 * lim.a_max)
    assert flight.time <= 1.15 * bound
    # The warm start made HiGHS start from an incumbent on (nearly) every step.
    assert sum(r.warm_start_accepted for r in flight.results) >= len(flight.results) - 2


def test_same_input_twice_gives_bit_identical_output() -> None:
    sc, obs, wps = paper2d()
    lim = VehicleLimits.of_vehicle(sc.vehicles[0], 2)
    w1, w2 = wps["wp1"], wps["wp2"]
    inp = StepInput(np.array([3.0, 21.0]), np.array([3.0, 0.5]), lim,
                    (GoalSpec(w1, cost_map(w1, obs.polytopes)),
                     GoalSpec(w2, cost_map(w2, obs.polytopes))), obs,
                    route_distance=path_distance(w1, w2, obs.polytopes),
                    options=StepOptions.from_scenario(sc, budget_s=30.0))
    a = plan_step(inp).to_dict(include_timings=False)
    b = plan_step(inp).to_dict(include_timings=False)
    assert json.dumps(a) == json.dumps(b)


def test_warm_start_is_accepted_by_highs() -> None:
    """With a zero budget only the MIP start can give a solution: it must be feasible."""
    sc, obs, wps = paper2d()
    v = sc.vehicles[0]
    lim = VehicleLimits.of_vehicle(v, 2)
    opts = StepOptions.from_scenario(sc)
    flight = fly([wps["wp8"], wps["wp4"]], np.array(v.start), lim, obs, opts, max_steps=12)
    accepted = 0
    for inp, res in zip(flight.inputs[1:], flight.results[1:], strict=True):
        zero = plan_step(replace(inp, options=replace(inp.options, budget_s=0.0)))
        if zero.status == PlanStatus.INCUMBENT:
            accepted += 1
            # The start is the shifted previous plan: close to optimal, never better.
            assert zero.objective >= res.objective - 1e-6
            assert zero.objective <= res.objective + 1.0
        cold = plan_step(replace(inp, warm=None, options=replace(
            inp.options, budget_s=0.0, use_warm_start=False)))
        assert cold.status in (PlanStatus.CORRIDOR, PlanStatus.BRAKE)
    assert accepted >= len(flight.inputs) - 2


def test_unreachable_or_overspeed_states_fall_back_within_limits() -> None:
    obs, goal, cm = wall_world()
    g = (GoalSpec(goal, cm),)
    # Heading into the wall too fast to stop outside its margin: no MILP solution, and
    # no corridor plan keeps out of the margin either (the old corridor plan flew 2 m
    # into it and out the far side): it says so and brakes at a_max.
    res = plan_step(StepInput(np.array([7.0, 0.0]), np.array([4.9, 0.0]), LIM, g, obs,
                              final=True))
    assert res.status == PlanStatus.BRAKE
    assert "enters obstacle 'wall'" in res.note and res.note.endswith("braking")
    np.testing.assert_allclose(res.setpoint.velocity, [4.9 - LIM.a_max, 0.0], atol=1e-6)
    # Stopped after its (sampled) braking distance, (4.9 + 2.4) / 2 + 2.4 / 2 m: not
    # through the wall.
    assert res.positions[:, 0].max() == pytest.approx(7.0 + 3.65 + 1.2, abs=1e-6)
    # Far over the speed limit: nothing but braking fits.
    res = plan_step(StepInput(np.array([-20.0, 0.0]), np.array([30.0, 0.0]), LIM, g, obs,
                              final=True))
    assert res.status == PlanStatus.BRAKE
    assert np.linalg.norm(res.setpoint.velocity) <= LIM.v_max
    assert np.linalg.norm(res.setpoint.acceleration) <= LIM.a_max
    assert res.setpoint.velocity[0] > 0  # still moving the way it was, slowing down


def test_a_vehicle_inside_a_margin_plans_its_way_out() -> None:
    obs, goal, cm = wall_world()
    p0 = np.array([9.5, 0.0])  # in the 1 m margin in front of the wall
    assert obs.polytopes[0].contains(p0)
    res = plan_step(StepInput(p0, np.zeros(2), LIM, (GoalSpec(goal, cm),), obs, final=True))
    assert res.status == PlanStatus.OPTIMAL
    assert res.recovery > 0.0
    inside = [obs.polytopes[0].signed_distance_bound(p) for p in res.positions]
    assert inside[-1] >= -EPS  # out by the end of the horizon
    assert max(inside[1:]) >= inside[0]  # never deeper than at the start


def test_deconfliction_keeps_separation_between_samples() -> None:
    d_sep = 4.0
    goal = np.array([40.0, 0.0])
    # Another UAV crossing the path at right angles, planned on the same time grid.
    q = np.column_stack([np.full(11, 13.6), 5.0 * (np.arange(11) - 3.0)])
    other = OtherPlan("b", q)
    res = plan_step(StepInput(np.zeros(2), np.array([5.0, 0.0]), LIM, (_free_goal(goal),), FREE,
                              final=True, others=(other,), d_sep=d_sep))
    assert res.status == PlanStatus.OPTIMAL
    rel = res.positions - q
    assert np.all(np.max(np.abs(rel), axis=1) >= d_sep - 1e-6)
    # Between samples both move linearly: the relative segment stays out of the box.
    box_ = box([-d_sep, -d_sep], [d_sep, d_sep])
    for k in range(10):
        assert not box_.segment_hits_interior(rel[k], rel[k + 1])
    # The same plan without the other UAV would have flown through it.
    alone = plan_step(StepInput(np.zeros(2), np.array([5.0, 0.0]), LIM, (_free_goal(goal),),
                                FREE, final=True))
    assert np.min(np.max(np.abs(alone.positions - q), axis=1)) < d_sep


def test_pruning_keeps_far_obstacles_out_and_the_optimum_unchanged() -> None:
    obs, goal, cm = wall_world()
    far = tuple(box([500.0 + 3 * i, 500.0], [501.0 + 3 * i, 501.0], id=f"far{i}")
                for i in range(300))
    many = ObstacleSet(obs.polytopes + far)
    base = StepInput(np.array([0.0, 1.0]), np.array([3.0, 0.0]), LIM, (GoalSpec(goal, cm),),
                     obs, final=True)
    big = StepInput(np.array([0.0, 1.0]), np.array([3.0, 0.0]), LIM, (GoalSpec(goal, cm),),
                    many, final=True)
    m1, m2 = build_step_model(base), build_step_model(big)
    assert m1.size == m2.size
    assert m2.size_unpruned.binaries > 100 * m1.size.binaries / 10
    r1, r2 = plan_step(base), plan_step(big)
    assert np.array_equal(r1.positions, r2.positions)
    unpruned = plan_step(_StepInput.from_dict({**base.to_dict(), "options": {
        **base.options.to_dict(), "prune": False}}))
    assert unpruned.objective == pytest.approx(r1.objective, rel=2e-3)


def test_unpruned_size_formula_matches_the_built_model() -> None:
    sc, obs, wps = paper2d()
    lim = VehicleLimits.of_vehicle(sc.vehicles[0], 2)
    w1, w2 = wps["wp1"], wps["wp2"]
    goals = (GoalSpec(w1, cost_map(w1, obs.polytopes)), GoalSpec(w2, cost_map(w2, obs.polytopes)))
    other = OtherPlan("b", np.column_stack([np.linspace(5, 15, 11), np.full(11, 22.0)]))
    for final, gl in ((False, goals), (True, goals[:1])):
        inp = StepInput(np.array([3.0, 21.0]), np.array([3.0, 0.5]), lim, gl, obs,
                        route_distance=50.0, final=final, others=(other,), d_sep=4.0,
                        options=StepOptions.from_scenario(sc, prune=False,
                                                          first_segment_tangents=False))
        m = build_step_model(inp)
        built = (m.size.variables, m.size.binaries, m.size.rows)
        formula = (m.size_unpruned.variables, m.size_unpruned.binaries, m.size_unpruned.rows)
        assert built == formula


def test_first_segment_past_a_corner_is_exact() -> None:
    """Sliding past a corner, the start is beyond one face and the next sample beyond the
    other: only the tangent planes through p_0 prove the first segment free."""
    corner = box([0.0, 0.0], [10.0, 10.0], id="blk")
    obs = ObstacleSet((corner,))
    goal = np.array([30.0, -3.0])
    inp = StepInput(np.array([-1.0, 0.16]), np.array([4.9, -0.98]), LIM, (_free_goal(goal),),
                    obs, final=True)
    res = plan_step(inp)
    assert res.status == PlanStatus.OPTIMAL
    assert plan_is_free(obs, res.positions)
    plain = plan_step(_StepInput.from_dict({**inp.to_dict(), "options": {
        **inp.options.to_dict(), "first_segment_tangents": False}}))
    assert plain.status in (PlanStatus.CORRIDOR, PlanStatus.BRAKE)
