"""Steps over terrain: the ground flag, the line of sight without terrain, the search tube."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from planner.fields import ScenarioError
from planner.geometry import box
from planner.horizon import StepOptions, plan_step
from planner.horizon.model import KIND_LOS, KIND_TRAJ, build_step_model
from planner.horizon.prune import pieces_clear
from planner.horizon.reach import reach_boxes, tube_boxes
from planner.horizon.reference import shifted_plan
from planner.horizon.types import (
    ObstacleSet,
    StepInput,
    StepInputError,
    VehicleLimits,
    polytope_from_dict,
    polytope_to_dict,
)
from planner.navigator import Navigator, NavigatorSettings, WorldMap
from planner.scenario import load_scenario, scenario_from_dict

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def hill_inputs(steps: int, **overrides: object) -> list[StepInput]:
    """The first ``steps`` inputs of paper-3d-hill flown on its own plans (warm started)."""
    s = load_scenario(EXAMPLES / "paper-3d-hill.yaml")
    world = WorldMap.of_scenario(s)
    nav = Navigator(NavigatorSettings.of_scenario(s, "uav1", budget=30.0, **overrides), world,
                    ["goal"])
    p = np.array(s.vehicles[0].start, dtype=np.float64)
    v = np.zeros(3)
    out = []
    for _ in range(steps):
        inp = nav.step_input(p, v)
        res = plan_step(inp)
        nav.accept(inp, res)
        out.append(inp)
        p, v = res.positions[1].copy(), res.velocities[1].copy()
    return out


def test_terrain_boxes_are_ground_and_the_flag_survives_enlarging_and_round_trips() -> None:
    s = load_scenario(EXAMPLES / "paper-3d-hill.yaml")
    assert s.terrain is not None and s.terrain.boxes
    t = s.terrain.boxes[0]
    assert t.ground and t.enlarged(1.0).ground and t.with_visibility(False).ground
    assert polytope_from_dict(polytope_to_dict(t)).ground
    building = box([0, 0, 0], [1, 1, 1], id="b")
    assert not building.ground and "ground" not in polytope_to_dict(building)
    assert not polytope_from_dict(polytope_to_dict(building)).ground
    obs = ObstacleSet.of([building, t])
    assert obs.ground.tolist() == [False, True]
    # The flag is part of the set's identity, and sets without terrain keep their digest.
    flipped = ObstacleSet.of([building, dataclasses.replace(t, ground=False)])
    assert flipped.digest != obs.digest
    assert ObstacleSet.of([building]).digest == ObstacleSet.of([box([0, 0, 0], [1, 1, 1],
                                                                    id="b")]).digest


def test_line_of_sight_without_terrain_pairs_no_ground_box() -> None:
    with_terrain = hill_inputs(7, line_of_sight_terrain=True)[-1]  # at the foot of the hill
    without = dataclasses.replace(
        with_terrain,
        options=dataclasses.replace(with_terrain.options, line_of_sight_terrain=False))
    ground = with_terrain.obstacles.ground
    m_on = build_step_model(with_terrain)
    m_off = build_step_model(without)
    los_on = m_on.sep.item[m_on.sep.kind == KIND_LOS]
    los_off = m_off.sep.item[m_off.sep.kind == KIND_LOS]
    assert ground[los_on].any(), "the hill should lie across the first line of sight"
    assert not ground[los_off].any()
    # The trajectory itself is still kept out of the terrain.
    assert ground[m_off.sep.item[m_off.sep.kind == KIND_TRAJ]].any()
    assert m_off.size.binaries < m_on.size.binaries


def test_tube_bounds_every_planned_position_and_contains_the_reference() -> None:
    half = 15.0
    inputs = hill_inputs(6, line_of_sight_terrain=False)
    inp = inputs[-1]
    tubed = dataclasses.replace(inp, options=dataclasses.replace(inp.options, search_tube=half))
    ref = shifted_plan(tubed)
    assert ref is not None
    n = tubed.options.horizon
    model = build_step_model(tubed)
    full = build_step_model(inp)
    k = np.arange(n + 1)[:, None]
    r = np.maximum(half * k / n, tubed.limits.a_max * tubed.options.dt ** 2)
    assert np.all(model.reach.p_lo >= np.minimum(ref.positions - r, full.reach.p_lo) - 1e-9)
    assert np.all(model.reach.p_hi <= np.maximum(ref.positions + r, full.reach.p_hi) + 1e-9)
    assert np.all(model.reach.p_lo <= ref.positions + 1e-9)
    assert np.all(ref.positions <= model.reach.p_hi + 1e-9)
    res = plan_step(tubed)
    assert res.status.value in ("optimal", "incumbent")
    assert np.all(res.positions >= model.reach.p_lo - 1e-6)
    assert np.all(res.positions <= model.reach.p_hi + 1e-6)
    assert model.size.binaries <= full.size.binaries


def test_tube_boxes_never_empty_and_fall_back_per_axis() -> None:
    lim = VehicleLimits(v_max=5.0, a_max=2.0, climb_max=2.0, descent_max=2.0)
    reach = reach_boxes(np.zeros(3), np.zeros(3), lim, 1.0, 4)
    far = np.full((5, 3), 1000.0)  # a reference outside the reachable boxes (never real)
    out = tube_boxes(reach, far, 1.0, lim.a_max, 1.0)
    assert np.all(out.p_lo <= out.p_hi)
    assert np.array_equal(out.p_lo[1:], reach.p_lo[1:])
    near = tube_boxes(reach, np.zeros((5, 3)), 4.0, lim.a_max, 1.0)
    assert np.allclose(near.p_hi[4], np.minimum(reach.p_hi[4], 4.0))
    assert np.allclose(near.p_hi[1], np.minimum(reach.p_hi[1], 2.0))  # at least a_max Δt²


def test_pieces_clear_matches_a_box_in_the_way() -> None:
    wall = ObstacleSet.of([box([4, -1, -1], [6, 1, 1])])
    items = np.array([0])
    p = np.zeros(3)
    x = np.array([[10.0, 0, 0], [10.0, 5, 0], [0.0, 10, 0]])
    assert pieces_clear(wall, items, p, x, 4).tolist() == [False, True, True]
    assert pieces_clear(wall, np.zeros(0, dtype=np.int64), p, x, 4).all()


def test_3d_candidates_include_one_the_warm_start_can_see() -> None:
    """Along the approach to the hill some point is in sight of the shifted plan's end;
    one of them is a candidate, so the warm start always has a cost point to aim at."""
    for inp in hill_inputs(5, line_of_sight_terrain=True)[1:]:
        ref = shifted_plan(inp)
        assert ref is not None
        model = build_step_model(inp)
        seen = pieces_clear(inp.obstacles, np.arange(len(inp.obstacles)),
                            ref.positions[inp.options.horizon],
                            model.lam_x[model.lam_map == 0], inp.options.line_of_sight_tests)
        assert seen.any()
        assert plan_step(inp).warm_start_accepted


@pytest.mark.parametrize(("planning", "message"), [
    ({"search_tube": -1.0}, "planning.search_tube: must be > 0"),
    ({"search_tube": "wide"}, "planning.search_tube"),
    ({"line_of_sight_terrain": "no"}, "planning.line_of_sight_terrain"),
])
def test_scenario_planning_errors_name_the_field(planning: dict[str, object], message: str
                                                 ) -> None:
    doc = {"name": "t", "dimensions": 3, "planning": planning,
           "vehicles": [{"id": "u", "start": [0, 0, 5], "v_max": 5, "a_max": 2}],
           "waypoints": [{"id": "w", "position": [50, 0, 5]}]}
    with pytest.raises(ScenarioError, match=message.replace(".", r"\.")):
        scenario_from_dict(doc)


def test_line_of_sight_terrain_is_3d_only_and_options_check_the_tube() -> None:
    doc = {"name": "t", "dimensions": 2, "planning": {"line_of_sight_terrain": False},
           "vehicles": [{"id": "u", "start": [0, 0], "v_max": 5, "a_max": 2}],
           "waypoints": [{"id": "w", "position": [50, 0]}]}
    with pytest.raises(ScenarioError, match="only allowed when dimensions is 3"):
        scenario_from_dict(doc)
    with pytest.raises(StepInputError, match="search_tube"):
        StepOptions(search_tube=0.0)
    s = scenario_from_dict({**doc, "dimensions": 3, "planning": {"search_tube": 30.0},
                            "vehicles": [{"id": "u", "start": [0, 0, 5], "v_max": 5,
                                          "a_max": 2}],
                            "waypoints": [{"id": "w", "position": [50, 0, 5]}]})
    assert StepOptions.from_scenario(s).search_tube == 30.0
