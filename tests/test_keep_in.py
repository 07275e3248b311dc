"""keep_in: the scenario field, its constraints in the step MILP, the corridor QP and the
fixed-horizon planner, and `skein plan` flying inside it."""

from __future__ import annotations

import copy
import itertools
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from agent.cli.main import main
from planner.fields import ScenarioError
from planner.geometry import box
from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    StepInput,
    StepOptions,
    VehicleLimits,
    plan_step,
)
from planner.horizon.corridor import CorridorFaces, corridor_plan
from planner.horizon.fixed import FixedRoute, fixed_horizon_length, plan_fixed_horizon
from planner.horizon.keep_in import KeepIn
from planner.horizon.model import build_step_model
from planner.polygons import convex_polygon
from planner.scenario import scenario_from_dict

LIM = VehicleLimits(5.0, 2.5)

# The straight path is blocked by a wall whose short way round is south (y < -10);
# the keep-in (y >= -8) closes it, so a plan that respects it goes north (y > 30).
DETOUR: dict[str, Any] = {
    "name": "keep-in-detour", "dimensions": 2, "safety_margin": 1.0,
    "planning": {"dt": 1.0, "horizon": 10, "waypoint_tolerance": 1.0},
    "vehicles": [{"id": "uav1", "start": [0, 0], "v_max": 5.0, "a_max": 2.5}],
    "waypoints": [{"id": "wp1", "position": [100, 0]}],
    "obstacles": [{"id": "wall", "min": [40, -10], "max": [60, 30]}],
}
KEEP_IN = {"vertices": [[-10, -8], [110, -8], [110, 60], [-10, 60]]}


def _plan(tmp_path: Path, data: dict[str, Any], name: str) -> dict[str, Any]:
    scenario = tmp_path / f"{name}.yaml"
    scenario.write_text(yaml.safe_dump(data))
    out = tmp_path / f"{name}.json"
    assert main(["plan", str(scenario), "--out", str(out)]) == 0
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def test_skein_plan_flies_inside_keep_in(tmp_path: Path) -> None:
    free = _plan(tmp_path, DETOUR, "free")
    y_free = np.array(free["flights"]["uav1"]["position"])[:, 1]
    assert y_free.min() < -8.0  # without the keep-in it takes the short way, south

    data = copy.deepcopy(DETOUR)
    data["keep_in"] = KEEP_IN
    kept = _plan(tmp_path, data, "kept")
    assert kept["completed"]
    pos = np.array(kept["flights"]["uav1"]["position"])
    area = convex_polygon(KEEP_IN["vertices"])
    inner = KeepIn(area.A, area.b - 1.0)  # shrunk by the safety margin
    # Every flown sample inside; the area is convex, so every segment between them too.
    assert np.all(inner.violations(pos) <= 1e-6), inner.violations(pos).max()
    assert pos[:, 1].max() > 30.0  # round the north end of the wall
    wall = box([39, -11], [61, 31])
    assert not any(wall.segment_hits_interior(p, q) for p, q in itertools.pairwise(pos))


def _goal(g: np.ndarray) -> GoalSpec:
    return GoalSpec(g, CostMapData.goal_only(g, digest=f"g{g.tolist()}"))


def _strip() -> KeepIn:
    area = convex_polygon([[-50, -50], [200, -50], [200, 2], [-50, 2]])  # y <= 2
    return KeepIn.of(area)


def test_step_input_round_trips_keep_in_and_old_inputs_still_load() -> None:
    inp = StepInput(np.zeros(2), np.zeros(2), LIM, (_goal(np.array([50.0, 0.0])),),
                    ObstacleSet(()), keep_in=_strip())
    back = StepInput.from_dict(json.loads(json.dumps(inp.to_dict())))
    assert back.keep_in is not None
    np.testing.assert_allclose(back.keep_in.A, inp.keep_in.A)  # type: ignore[union-attr]
    old = inp.to_dict()
    del old["keep_in"]  # a recording made before keep_in existed
    assert StepInput.from_dict(old).keep_in is None


def test_step_milp_keeps_samples_inside_from_a_velocity_that_points_out() -> None:
    # Heading north at 5 m/s, 1 m from the edge y = 2: without the keep-in the plan goes
    # out; with it every sample stays inside (braking hard enough is feasible).
    opts = replace(StepOptions(), budget_s=30.0)
    base = dict(position=np.array([0.0, 1.0]), velocity=np.array([3.0, 2.0]), limits=LIM,
                goals=(_goal(np.array([150.0, 0.0])),), obstacles=ObstacleSet(()),
                options=opts)
    loose = plan_step(StepInput(**base))  # type: ignore[arg-type]
    assert loose.positions[:, 1].max() > 2.0 + 1e-3
    tight = plan_step(StepInput(**base, keep_in=_strip()))  # type: ignore[arg-type]
    assert tight.positions[1:, 1].max() <= 2.0 + 1e-6
    model = build_step_model(StepInput(**base, keep_in=_strip()))  # type: ignore[arg-type]
    assert model.milp.n_rows > build_step_model(StepInput(**base)).milp.n_rows  # type: ignore[arg-type]


def test_corridor_qp_keeps_samples_inside() -> None:
    opts = replace(StepOptions(), budget_s=30.0)
    inp = StepInput(np.array([0.0, 1.0]), np.array([3.0, 2.0]), LIM,
                    (_goal(np.array([150.0, 30.0])),), ObstacleSet(()), options=opts,
                    keep_in=_strip())
    n = opts.horizon
    ref = np.column_stack([3.0 * np.arange(n + 1), 1.0 + 3.0 * np.arange(n + 1)])  # goes out
    none = CorridorFaces(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    plan = corridor_plan(inp, ref, none, np.array([150.0, 30.0]))
    assert plan is not None
    assert plan.positions[1:, 1].max() <= 2.0 + 1e-3
    free = corridor_plan(replace(inp, keep_in=None), ref, none, np.array([150.0, 30.0]))
    assert free is not None and free.positions[:, 1].max() > 5.0


def test_fixed_horizon_planner_keeps_samples_inside() -> None:
    wps = np.array([[30.0, 1.0]])
    opts = replace(StepOptions(), budget_s=30.0)
    base = FixedRoute(np.array([0.0, 1.0]), np.array([2.0, 2.2]), wps, LIM, ObstacleSet(()),
                      options=opts)
    n = fixed_horizon_length(base, 30.0)
    loose = plan_fixed_horizon(base, n)
    assert loose.positions[:, 1].max() > 2.0 + 1e-3
    tight = plan_fixed_horizon(replace(base, keep_in=_strip()), n)
    assert tight.status == "optimal"
    assert tight.positions[:, 1].max() <= 2.0 + 1e-6


def test_keep_in_field_errors_are_one_line_naming_the_field() -> None:
    def err(**top: Any) -> str:
        data = copy.deepcopy(DETOUR)
        data.update(top)
        with pytest.raises(ScenarioError) as exc:
            scenario_from_dict(data)
        assert "\n" not in str(exc.value)
        return str(exc.value)

    assert err(keep_in={"vertices": [[-10, -8], [110, -8], [50, 20], [110, 60], [-10, 60]]}) \
        .startswith("keep_in.vertices: the polygon is not convex")
    assert err(keep_in={"vertices": [[-10, -8], [50, -8], [50, 60], [-10, 60]]}) \
        == "waypoints[0].position: (100, 0) is outside keep_in"
    assert "within the safety margin" in err(
        keep_in={"vertices": [[-10, -8], [100.5, -8], [100.5, 60], [-10, 60]]})
    assert err(keep_in={"vertices": [[0, 0], [1, 1], [0, 1], [1, 0]]}) \
        == "keep_in.vertices: the polygon crosses itself"
    assert err(keep_in={"geo": [[47, 8], [47.1, 8], [47.1, 8.1]]}).startswith(
        "keep_in.geo[0]: needs the scenario's origin")
    assert err(keep_in={"vertices": KEEP_IN["vertices"], "A": [[1, 0]]}) \
        == "keep_in: give exactly one of vertices, geo or A/b"
    s = scenario_from_dict({**DETOUR, "keep_in": {"A": [[0, -1], [0, 1], [1, 0], [-1, 0]],
                                                  "b": [8, 60, 110, 10]}})
    assert s.keep_in is not None and s.planning_keep_in() is not None


def test_3d_keep_in_is_a_vertical_prism(tmp_path: Path) -> None:
    # Round the hill: south without a keep-in (the example's own result), north with one.
    data = yaml.safe_load((Path(__file__).parent.parent / "examples" / "paper-3d-hill.yaml")
                          .read_text())
    data["keep_in"] = {"vertices": [[0, 52], [240, 52], [240, 140], [0, 140]]}
    result = _plan(tmp_path, data, "hill")
    assert result["completed"]
    pos = np.array(result["flights"]["uav1"]["position"])
    assert pos[:, 1].min() >= 53.0 - 1e-6  # the south edge, moved in by the 1 m margin
    assert pos[:, 1].max() > 80.0  # north of the hill, not over it (altitude weight 1)
