"""Liveness: every mission over terrain completes, whatever the altitude weight.

The property test flies random missions over random DEMs (tests/terrain_missions.py:
hills and ridges up to 70 m, waypoints 3-40 m above the terrain, 1-3 UAVs), each
layout at α = 0, 0.02, 0.1 and 1, and asserts that every one completes, clean; it
prints each α's flown time against the α = 0 flight of the same layout. The unit
tests pin the rules of planner/horizon/liveness.py on the states that used to stall.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pytest

from planner.highs import run_highs
from planner.horizon import PlanStatus, StepInput, StepOptions, VehicleLimits, plan_step
from planner.horizon.liveness import (
    is_idle,
    keeps_promise,
    promise_weight,
    promised_step,
    with_earliness,
    with_promise,
)
from planner.horizon.model import altitude_cap, build_step_model, decode
from planner.horizon.reference import shifted_plan
from planner.horizon.types import CostMapData, GoalSpec, ObstacleSet
from planner.mission import flight_violations, fly_mission
from planner.scenario import scenario_from_dict
from planner.tasking import assign_mission
from tests.terrain_missions import ALPHAS, missions

LAYOUTS = 26
"""Random layouts flown at each of the 4 weights: 104 missions."""
SEED = 11

FREE = ObstacleSet.of([])
LIM = VehicleLimits(6.0, 3.0, climb_max=3.0, descent_max=3.0)


def _goal(w: np.ndarray) -> GoalSpec:
    return GoalSpec(w, CostMapData.goal_only(w, digest=f"free{w.tolist()}"))


@pytest.mark.slow
def test_random_missions_over_random_terrain_all_complete_at_every_altitude_weight() -> None:
    t0 = time.perf_counter()
    flown: dict[tuple[int, float], float] = {}
    failures: list[str] = []
    for i, alpha, data in missions(SEED, LAYOUTS, tiny=True):
        s = scenario_from_dict(data)
        res = fly_mission(s, assign_mission(s).routes())
        bad = [v for f in res.flights.values() for v in flight_violations(s, f)]
        if not res.completed or bad:
            failures.append(f"layout {i} α={alpha}: completed={res.completed} {bad[:1]}")
        flown[(i, alpha)] = res.mission_time
    wall = time.perf_counter() - t0
    ratios = {a: np.array([flown[(i, a)] / flown[(i, 0.0)] for i in range(LAYOUTS)
                           if np.isfinite(flown[(i, a)]) and np.isfinite(flown[(i, 0.0)])])
              for a in ALPHAS[1:]}
    print(f"\n{len(flown)} missions in {wall:.0f} s; flown time against α = 0:")
    for a, r in ratios.items():
        print(f"  α = {a:<4}: mean {r.mean():.3f}, max {r.max():.3f}, "
              f"slower in {int(np.sum(r > 1.0))}/{r.size}")
    assert len(flown) >= 100
    assert not failures, f"{len(failures)} missions did not complete: {failures}"


def _stall_input(alpha: float, warm_steps: int = 0) -> StepInput:
    """Under w1, 8 m below it, at rest, with w2 further on: the state that stalled."""
    opts = StepOptions(speed_sides=8, accel_sides=8, altitude_weight=alpha,
                       waypoint_tolerance=1.5)
    w1 = np.array([3.0, 0.0, 20.0])
    w2 = np.array([40.0, 0.0, 18.0])
    return StepInput(np.array([0.0, 0.0, 12.0]), np.zeros(3), LIM, (_goal(w1), _goal(w2)),
                     FREE, options=opts, route_distance=37.0, floor_z=0.0)


def test_the_altitude_penalty_counts_only_metres_above_the_route_in_view() -> None:
    inp = _stall_input(1.0)
    assert altitude_cap(inp) == 20.0
    model = build_step_model(inp)
    assert model.milp is not None
    run = run_highs(model.milp, time_limit_s=10.0, mip_rel_gap=1e-6, seed=0)
    assert run.x is not None
    dec = decode(model, run.x)
    # Climbing to w1 is free below its altitude: the plan goes at once and gets there.
    assert dec.reach_step >= 1
    assert dec.positions[1, 2] > inp.position[2] + 0.1
    # Flown until done, it completes, and never much above what the route needs.
    p, v, warm = inp.position, inp.velocity, None
    goals = list(inp.goals)
    top = 0.0
    for _ in range(40):
        step_inp = replace(inp, position=p, velocity=v, goals=tuple(goals), warm=warm,
                           final=len(goals) == 1,
                           route_distance=inp.route_distance if len(goals) == 2 else 0.0)
        res = plan_step(step_inp)
        assert res.status == PlanStatus.OPTIMAL
        p, v = res.positions[1].copy(), res.velocities[1].copy()
        top = max(top, float(p[2]))
        warm = res.warm_start(FREE.keys)
        if np.max(np.abs(p - goals[0].position)) <= 1.5:
            goals.pop(0)
            warm = None
            if not goals:
                break
    assert not goals, "the vehicle did not complete its route"
    assert top < 20.0 + 1.5


def test_a_promise_row_makes_the_plan_reach_w1_by_the_promised_step() -> None:
    inp = _stall_input(0.1)
    first = plan_step(inp)
    assert first.reach_step >= 2
    nxt = replace(inp, position=first.positions[1], velocity=first.velocities[1],
                  warm=first.warm_start(FREE.keys))
    ref = shifted_plan(nxt)
    model = build_step_model(nxt, ref)
    k = promised_step(nxt, model, ref)
    assert k == first.reach_step - 1
    assert keeps_promise(k, k) and keeps_promise(1, k)
    assert not keeps_promise(k + 1, k) and not keeps_promise(-1, k)
    weight = promise_weight(nxt, model)
    kept = with_promise(model, k, weight)
    assert kept.milp is not None and model.milp is not None
    assert kept.milp.n_cols == model.milp.n_cols + 1
    assert kept.milp.n_rows == model.milp.n_rows + 1
    run = run_highs(kept.milp, time_limit_s=10.0, mip_rel_gap=1e-6, seed=0)
    assert run.x is not None
    dec = decode(kept, run.x)
    assert 1 <= dec.reach_step <= k and run.x[-1] < 1e-6  # the witness keeps it: no slack
    assert run.objective is not None
    kept_objective = run.objective
    # A promise no plan can keep (w1 by step 1, from 7 m away) leaves the MILP feasible,
    # and its slack says it is broken.
    broken = with_promise(model, 1, weight)
    assert broken.milp is not None
    run = run_highs(broken.milp, time_limit_s=10.0, mip_rel_gap=1e-6, seed=0)
    assert run.x is not None and run.objective is not None
    assert run.x[-1] == pytest.approx(1.0, abs=1e-6)
    assert run.objective > kept_objective + 0.5 * weight


def test_an_idle_plan_is_detected_and_the_earliness_term_breaks_the_tie() -> None:
    inp = _stall_input(0.0)
    lim = inp.limits
    hold = np.repeat(inp.position[None, :], inp.options.horizon + 1, axis=0)
    assert is_idle(inp, hold)
    moving = hold.copy()
    moving[1, 0] += 0.5 * lim.a_max * inp.options.dt ** 2
    assert not is_idle(inp, moving)
    at_goal = replace(inp, position=inp.goals[0].position.copy())
    assert not is_idle(at_goal, np.repeat(at_goal.position[None, :], 11, axis=0))
    model = build_step_model(inp)
    early = with_earliness(model, lim.v_max)
    assert early.milp is not None and model.milp is not None
    assert early.milp.n_cols == model.milp.n_cols + 1
    run = run_highs(early.milp, time_limit_s=10.0, mip_rel_gap=1e-6, seed=0)
    assert run.x is not None
    dec = decode(early, run.x)
    assert not is_idle(inp, dec.positions)
    # The new column is the polygonal distance from p_{N-1} to x_opt.
    gap = float(np.max(np.abs(dec.positions[-2] - dec.cost_point))) if dec.cost_point is not None \
        else 0.0
    assert run.x[-1] >= gap * 0.9 - 1e-6


def test_unpruned_size_counts_the_altitude_excess_columns() -> None:
    for alpha in (0.0, 0.5):
        inp = _stall_input(alpha)
        inp = replace(inp, options=replace(inp.options, prune=False,
                                           first_segment_tangents=False))
        m = build_step_model(inp)
        assert (m.size.variables, m.size.binaries, m.size.rows) == (
            m.size_unpruned.variables, m.size_unpruned.binaries, m.size_unpruned.rows)
