"""Inputs and outputs of the step serialise to JSON and back exactly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner.geometry import box, polytope
from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    OtherPlan,
    PlanStatus,
    StepInput,
    StepInputError,
    StepOptions,
    StepResult,
    VehicleLimits,
    plan_step,
)
from planner.horizon.types import polytope_from_dict, polytope_to_dict
from tests.test_horizon_helpers import cost_map


def _input() -> StepInput:
    tri = polytope([[1, 0], [-1, 1], [-1, -1]], [30.0, -10.0, -10.0], id="tri").enlarged(0.5)
    wall = box([10.0, -8.0], [12.0, 8.0], id="wall").enlarged(1.0)
    obs = ObstacleSet((wall, tri))
    w1 = np.array([40.0, 0.1])
    w2 = np.array([60.0, 20.0])
    goals = (GoalSpec(w1, cost_map(w1, obs.polytopes)), GoalSpec(w2, cost_map(w2, obs.polytopes)))
    other = OtherPlan("uav9", np.column_stack([np.linspace(0, 9, 11), np.full(11, 30.0)]))
    return StepInput(np.array([0.1, 0.2]), np.array([1.0 / 3.0, 0.0]), VehicleLimits(5.0, 2.5),
                     goals, obs, route_distance=28.3, others=(other,), d_sep=4.0,
                     options=StepOptions(mip_rel_gap=1e-4, budget_s=30.0))


def _json_roundtrip(d: dict) -> dict:
    return json.loads(json.dumps(d, allow_nan=False))


def test_polytope_roundtrip_is_bit_exact() -> None:
    p = polytope([[1, 2], [-3, 1], [0.5, -1]], [7.0, 3.0, 1.0], id="p").enlarged(0.3)
    q = polytope_from_dict(_json_roundtrip(polytope_to_dict(p)))
    for name in ("A", "b", "vertices", "lo", "hi"):
        assert np.array_equal(getattr(p, name), getattr(q, name))
    assert (q.id, q.margin, q.is_box) == (p.id, p.margin, p.is_box)


def test_step_input_roundtrip_replays_bit_for_bit() -> None:
    inp = _input()
    again = StepInput.from_dict(_json_roundtrip(inp.to_dict()))
    assert json.dumps(again.to_dict()) == json.dumps(inp.to_dict())
    r1 = plan_step(inp)
    r2 = plan_step(again)
    assert r1.status in (PlanStatus.OPTIMAL, PlanStatus.INCUMBENT)
    assert json.dumps(r1.to_dict(include_timings=False)) == json.dumps(
        r2.to_dict(include_timings=False))
    # The warm start derived from a result serialises too, and gives the same next step.
    warm = r1.warm_start(inp.obstacles.keys)
    nxt = StepInput.from_dict({**inp.to_dict(), "warm": warm.to_dict()})
    nxt2 = StepInput.from_dict(_json_roundtrip(nxt.to_dict()))
    assert json.dumps(plan_step(nxt).to_dict(include_timings=False)) == json.dumps(
        plan_step(nxt2).to_dict(include_timings=False))


def test_step_result_roundtrip() -> None:
    res = plan_step(_input())
    back = StepResult.from_dict(_json_roundtrip(res.to_dict()))
    assert json.dumps(back.to_dict()) == json.dumps(res.to_dict())
    assert back.status is res.status
    assert np.array_equal(back.positions, res.positions)
    assert np.array_equal(back.binaries.traj_face, res.binaries.traj_face)


def test_infinite_values_survive_json() -> None:
    cm = CostMapData(np.zeros(2), np.array([[0.0, 0.0], [5.0, 5.0]]), np.array([0.0, math.inf]))
    back = CostMapData.from_dict(_json_roundtrip(cm.to_dict()))
    assert back.costs[1] == math.inf


@pytest.mark.parametrize("bad", [
    dict(position=np.array([np.nan, 0.0])),
    dict(velocity=np.array([0.0, 0.0, 0.0])),
    dict(d_sep=math.inf),
    dict(final=True),  # two goals but final
])
def test_malformed_inputs_are_rejected(bad: dict) -> None:
    base = _input()
    kw = dict(position=base.position, velocity=base.velocity, limits=base.limits,
              goals=base.goals, obstacles=base.obstacles, route_distance=1.0,
              options=base.options)
    kw.update(bad)
    with pytest.raises(StepInputError):
        StepInput(**kw)


def test_limits_and_options_are_checked() -> None:
    with pytest.raises(StepInputError):
        VehicleLimits(0.0, 1.0)
    with pytest.raises(StepInputError):
        StepOptions(horizon=0)
    with pytest.raises(StepInputError):
        StepOptions(waypoint_margin=2.0, waypoint_tolerance=1.0)
    assert StepOptions.from_dict(StepOptions(dt=0.5).to_dict()) == StepOptions(dt=0.5)


def test_compact_records_refer_to_obstacles_and_cost_maps_by_digest() -> None:
    inp = _input()
    compact = _json_roundtrip(inp.to_dict(include_obstacles=False, include_cost_maps=False))
    assert "polytopes" not in compact["obstacles"]
    assert all("points" not in g["cost_map"] for g in compact["goals"])
    maps = {g.cost_map.digest: g.cost_map for g in inp.goals}
    back = StepInput.from_dict(compact, obstacles=inp.obstacles, cost_maps=maps)
    assert json.dumps(back.to_dict()) == json.dumps(inp.to_dict())
    with pytest.raises(StepInputError):
        StepInput.from_dict(compact)  # the set is needed
    other = ObstacleSet(inp.obstacles.polytopes[:1])
    with pytest.raises(StepInputError):
        StepInput.from_dict(compact, obstacles=other, cost_maps=maps)
    # The digest names the content, not the object.
    rebuilt = ObstacleSet.from_dict(_json_roundtrip(inp.obstacles.to_dict()))
    assert rebuilt.digest == inp.obstacles.digest != other.digest
