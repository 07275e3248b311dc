"""Steps over terrain: the ground flag, the line of sight without terrain, the search tube,
the terrain floors of the far segments."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from planner.fields import ScenarioError
from planner.geometry import box
from planner.horizon import StepOptions, plan_step
from planner.horizon.corridor import CorridorFaces, corridor_plan
from planner.horizon.floors import terrain_floors
from planner.horizon.model import KIND_LOS, KIND_TRAJ, build_step_model
from planner.horizon.prune import pieces_clear, segments_hit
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
from planner.mission import SolveEvent, flight_violations, fly_mission
from planner.navigator import Navigator, NavigatorSettings, WorldMap
from planner.scenario import load_scenario, scenario_from_dict

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def hill_inputs(steps: int, **overrides: object) -> list[StepInput]:
    """The first ``steps`` inputs of paper-3d-hill flown on its own plans (warm started)."""
    s = load_scenario(EXAMPLES / "paper-3d-hill.yaml")
    world = WorldMap.of_scenario(s)
    nav = Navigator(NavigatorSettings.of_scenario(s, "uav1", budget_s=30.0, **overrides), world,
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


# ---------------------------------------------------------------- terrain floors (far segments)


def floor_inputs(steps: int, exact_segments: int | None = 3) -> list[StepInput]:
    """paper-3d-hill's first inputs with a search tube and, by default, terrain floors."""
    return hill_inputs(steps, line_of_sight_terrain=False, search_tube=15.0,
                       terrain_exact_segments=exact_segments)


def test_floored_segments_have_no_terrain_binaries_and_keep_above_the_terrain_under_them(
) -> None:
    inp = floor_inputs(7)[-1]  # at the foot of the hill
    exact = dataclasses.replace(
        inp, options=dataclasses.replace(inp.options, terrain_exact_segments=None))
    model = build_step_model(inp)
    full = build_step_model(exact)
    obs = inp.obstacles
    n = inp.options.horizon
    ground_slots = set(full.sep.slot[(full.sep.kind == KIND_TRAJ) & obs.ground[full.sep.item]])
    assert any(k >= 3 for k in ground_slots), "the hill should be under the far segments"
    assert model.z_floor is not None
    floored_slots = set(model.sep.slot[(model.sep.kind == KIND_TRAJ)
                                       & obs.ground[model.sep.item]])
    assert all(k < 3 or not np.isfinite(model.z_floor[k]) or not np.isfinite(
        model.z_floor[k + 1]) for k in floored_slots)
    assert model.size.binaries < full.size.binaries
    # Each floor is at least the highest terrain top under the segment's search boxes.
    delta = inp.options.numeric_margin
    ground = [p for p, g in zip(obs.polytopes, obs.ground, strict=True) if g]
    for j in range(3, n):
        if not (np.isfinite(model.z_floor[j]) and np.isfinite(model.z_floor[j + 1])):
            continue
        lo = np.minimum(model.reach.p_lo[j], model.reach.p_lo[j + 1])
        hi = np.maximum(model.reach.p_hi[j], model.reach.p_hi[j + 1])
        tops = [float(np.max(p.vertices[:, 2])) for p in ground
                if np.all(p.vertices[:, :2].min(axis=0) < hi[:2])
                and np.all(p.vertices[:, :2].max(axis=0) > lo[:2])]
        if tops:
            assert min(model.z_floor[j], model.z_floor[j + 1]) >= max(tops) + delta - 1e-9
    # The plan it gives misses every terrain box on every segment.
    res = plan_step(inp)
    assert res.status.value == "optimal"
    pos = res.positions
    items = np.flatnonzero(obs.ground)
    si = np.repeat(np.arange(n), items.size)
    oi = np.tile(items, n)
    assert not segments_hit(obs, oi, pos[si], pos[si + 1]).any()


def test_floors_leave_the_first_segment_a_low_goal_and_unreachable_floors_exact() -> None:
    lim = VehicleLimits(v_max=10.0, a_max=3.0, climb_max=3.0, descent_max=3.0)
    # From z = 10 climbing at most 3 m/s: sample 1 reaches z <= 11.5, sample 2 z <= 14.5.
    reach = reach_boxes(np.array([0.0, 0.0, 10.0]), np.array([8.0, 0.0, 0.0]), lim, 1.0, 6)
    hill = dataclasses.replace(box([12, -60, -1], [60, 60, 12], id="hill"), ground=True)
    tower = box([100, -5, 0], [105, 5, 40], id="tower")
    obs = ObstacleSet.of([hill, tower])
    delta = 1e-3
    out, floored = terrain_floors(reach, obs, 1, np.array([500.0, 0.0, 10.0]), 1.0, delta)
    # Segment 0 is always exact; segment 1 cannot climb above the hill by sample 1.
    assert floored.tolist() == [False, False, True, True, True, True]
    assert np.all(out.p_lo[2:, 2] >= 12.0 + delta - 1e-12)
    assert np.array_equal(out.p_lo[:2], reach.p_lo[:2])
    assert np.array_equal(out.p_hi, reach.p_hi)
    # A goal low beside the hill that the boxes of samples 5 and 6 hold: the segments
    # ending there stay exact (a floor of 12 m would keep the plan out of its ±1 m).
    _, near = terrain_floors(reach, obs, 1, np.array([45.0, 0.0, 8.0]), 1.0, delta)
    assert near.tolist() == [False, False, True, True, False, False]
    # Buildings never get a floor.
    _, none = terrain_floors(reach, ObstacleSet.of([tower]), 1, np.array([500.0, 0, 10]),
                             1.0, delta)
    assert not none.any()


def test_plan_step_solves_the_exact_model_when_the_floors_leave_no_plan(
        monkeypatch: pytest.MonkeyPatch) -> None:
    inp = floor_inputs(7)[-1]
    exact = dataclasses.replace(
        inp, options=dataclasses.replace(inp.options, terrain_exact_segments=None))
    import planner.horizon.model as model_mod

    real = model_mod.terrain_floors

    def impossible(*args: object, **kw: object) -> object:
        reach, floored = real(*args, **kw)  # type: ignore[arg-type]
        p_lo = reach.p_lo.copy()
        p_lo[-1, 2] = reach.p_hi[-1, 2] + 1.0  # no plan can meet this floor
        return dataclasses.replace(reach, p_lo=p_lo), floored

    monkeypatch.setattr(model_mod, "terrain_floors", impossible)
    res = plan_step(inp)
    want = plan_step(exact)
    assert res.status.value == want.status.value == "optimal"
    assert np.allclose(res.positions, want.positions, atol=1e-6)


def test_corridor_fallback_keeps_the_terrain_floors() -> None:
    inp = floor_inputs(7)[-1]
    model = build_step_model(inp)
    ref = shifted_plan(inp)
    assert ref is not None and model.z_floor is not None
    none = CorridorFaces(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros(0),
                         np.zeros(0))
    goal = inp.goals[0].position
    with_floors = corridor_plan(inp, ref.positions, none, goal, z_floor=model.z_floor)
    without = corridor_plan(inp, ref.positions, none, goal)
    assert with_floors is not None and without is not None
    has = np.isfinite(model.z_floor)
    assert np.all(with_floors.positions[has, 2] >= model.z_floor[has] - 1e-3)
    assert np.any(without.positions[has, 2] < model.z_floor[has] - 1e-3), \
        "the floors should bind somewhere, or this test shows nothing"


def test_a_mission_low_over_a_ridge_with_floors_is_clean_and_uses_them() -> None:
    """Across a ridge (16 x 8 cells of 10 m, up to 24 m) with floors after 2 segments:
    every flown segment clear of the terrain, within the limits, the waypoint reached."""
    x = (np.arange(16) + 0.5) * 10.0
    ridge = 24.0 * np.exp(-((x - 80.0) ** 2) / (2 * 20.0 ** 2))
    heights = np.round(np.tile(ridge, (8, 1)), 1).tolist()
    doc = {"name": "ridge", "dimensions": 3, "safety_margin": 1.0,
           "planning": {"speed_sides": 8, "accel_sides": 8, "waypoint_tolerance": 2.0,
                        "max_steps": 120, "line_of_sight_terrain": False, "search_tube": 20.0,
                        "terrain_exact_segments": 2},
           "weights": {"altitude": 0.05},
           "terrain": {"heights": heights, "cell_size": 10.0, "origin": [0.0, 0.0],
                       "clearance": 3.0, "height_step": 3.0},
           "vehicles": [{"id": "u", "start": [5.0, 40.0, 8.0], "v_max": 8.0, "a_max": 3.0}],
           "waypoints": [{"id": "w", "position": [155.0, 40.0, 8.0]}]}
    s = scenario_from_dict(doc)
    floored_steps = []

    def on_solve(ev: SolveEvent) -> None:
        if ev.step % 4 == 0:
            floored_steps.append(build_step_model(ev.inp).z_floor is not None)

    res = fly_mission(s, {"u": ["w"]}, on_solve=on_solve)
    assert res.completed
    assert flight_violations(s, res.flights["u"]) == []
    assert any(floored_steps)
    assert res.flights["u"].positions()[:, 2].max() >= 24.0  # it went over, not through


def test_terrain_exact_segments_is_3d_only_and_at_least_one() -> None:
    doc = {"name": "t", "dimensions": 2, "planning": {"terrain_exact_segments": 3},
           "vehicles": [{"id": "u", "start": [0, 0], "v_max": 5, "a_max": 2}],
           "waypoints": [{"id": "w", "position": [50, 0]}]}
    with pytest.raises(ScenarioError, match=r"planning\.terrain_exact_segments: only allowed"):
        scenario_from_dict(doc)
    doc3 = {**doc, "dimensions": 3,
            "vehicles": [{"id": "u", "start": [0, 0, 5], "v_max": 5, "a_max": 2}],
            "waypoints": [{"id": "w", "position": [50, 0, 5]}]}
    with pytest.raises(ScenarioError, match=r"planning\.terrain_exact_segments: must be >= 1"):
        scenario_from_dict({**doc3, "planning": {"terrain_exact_segments": 0}})
    with pytest.raises(StepInputError, match="terrain_exact_segments"):
        StepOptions(terrain_exact_segments=0)
    s = scenario_from_dict({**doc3, "planning": {"terrain_exact_segments": 2}})
    assert StepOptions.from_scenario(s).terrain_exact_segments == 2
