"""Scenario loading and validation: every mistake is one line naming the field."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from planner.scenario import ScenarioError, load_scenario, scenario_from_dict

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def base_2d() -> dict[str, Any]:
    return {
        "dimensions": 2,
        "safety_margin": 1.0,
        "vehicles": [
            {"id": "a", "start": [0, 0], "v_max": 5, "a_max": 2},
            {"id": "b", "start": [0, 10], "v_max": 4, "a_max": 2},
            {"id": "c", "start": [0, 20], "v_max": 4, "a_max": 2},
        ],
        "waypoints": [
            {"id": "w1", "position": [50, 0]},
            {"id": "w2", "position": [50, 20]},
        ],
        "obstacles": [
            {"id": "box1", "min": [20, -5], "max": [30, 5]},
            {"id": "tri", "A": [[-1, 0], [0, -1], [1, 1]], "b": [-35, -8, 50]},
        ],
    }


def base_3d() -> dict[str, Any]:
    return {
        "dimensions": 3,
        "vehicles": [{"id": "a", "start": [1, 1, 10], "v_max": 5, "a_max": 2}],
        "waypoints": [{"id": "w1", "position": [35, 15, 10]}],
        "terrain": {
            "heights": [[0, 0, 0, 0], [0, 20, 20, 0], [0, 0, 0, 0]],
            "cell_size": 10,
            "origin": [0, 0],
            "clearance": 3,
        },
    }


def test_examples_load() -> None:
    for path in sorted(EXAMPLES.glob("*.yaml")):
        if path.stem.endswith("-fleet"):  # a fleet for `skein import` (tests/test_qgc.py)
            assert path.with_name(path.stem.removesuffix("-fleet") + ".plan").is_file()
            continue
        s = load_scenario(path)
        assert s.vehicles and s.waypoints, path
        assert s.dim in (2, 3)


def test_paper_2d_has_the_papers_size() -> None:
    s = load_scenario(EXAMPLES / "paper-2d.yaml")
    assert (s.dim, len(s.vehicles), len(s.waypoints), len(s.obstacles)) == (2, 4, 8, 4)


def test_yaml_and_json_give_the_same_scenario(tmp_path: Path) -> None:
    data = base_2d()
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(data))
    (tmp_path / "m.json").write_text(json.dumps(data))
    a = load_scenario(tmp_path / "m.yaml")
    b = load_scenario(tmp_path / "m.json")
    assert a.vehicles == b.vehicles and a.waypoints == b.waypoints
    assert all((x.A == y.A).all() and (x.b == y.b).all() for x, y in
               zip(a.obstacles, b.obstacles, strict=True))


def test_defaults_and_enlargement() -> None:
    s = scenario_from_dict(base_2d())
    assert s.planning.horizon == 10 and s.planning.dt == 1.0
    big = s.enlarged_obstacles()[0]
    assert big.lo.tolist() == [19.0, -6.0] and big.hi.tolist() == [31.0, 6.0]
    # The triangle's rows are normalised, so b grows by exactly the margin.
    tri = s.obstacles[1]
    assert pytest.approx(1.0) == float((tri.A ** 2).sum(axis=1).max())


def test_3d_terrain_is_built() -> None:
    s = scenario_from_dict(base_3d())
    assert s.terrain is not None
    assert s.floor_z == pytest.approx(3.0)
    assert len(s.terrain_boxes()) >= 1
    assert s.vehicles[0].climb_max == 5.0


def _set(data: dict[str, Any], path: str, value: Any) -> None:
    """Set (or with value ... delete) a dotted/indexed path like ``vehicles.2.v_max``."""
    keys: list[Any] = [int(k) if k.isdigit() else k for k in path.split(".")]
    node: Any = data
    for k in keys[:-1]:
        node = node[k]
    if value is ...:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value


ERRORS_2D = [
    ("vehicles.2.v_max", -3, "vehicles[2].v_max: must be > 0, got -3"),
    ("vehicles.0.a_max", 0, "vehicles[0].a_max: must be > 0, got 0"),
    ("vehicles.1.v_max", "fast", "vehicles[1].v_max: must be a number, got a string"),
    ("vehicles.1.v_max", True, "vehicles[1].v_max: must be a number, got a boolean"),
    ("vehicles.0.v_max", math.nan, "vehicles[0].v_max: must be finite, got nan"),
    ("vehicles.0.start", [0, math.inf], "vehicles[0].start[1]: must be finite, got inf"),
    ("vehicles.0.start", [0, 0, 0], "vehicles[0].start: must have 2 components, got 3"),
    ("vehicles.0.start", ..., "vehicles[0].start: missing required field"),
    ("vehicles.0.colour", "red", "vehicles[0].colour: unknown field"),
    ("vehicles.1.id", "a", "vehicles[1].id: duplicate id 'a'"),
    ("vehicles.1.id", "a b", "vehicles[1].id: must be 1-64 letters, digits"),
    ("vehicles.0.endurance", -1, "vehicles[0].endurance: must be > 0, got -1"),
    ("vehicles", [], "vehicles: must not be empty"),
    ("vehicles", {"id": "a"}, "vehicles: must be a list, got a mapping"),
    ("waypoints.1.id", "w1", "waypoints[1].id: duplicate id 'w1'"),
    ("waypoints.0.position", ..., "waypoints[0].position: missing required field"),
    ("waypoints.0.position", [25, 0], "waypoints[0].position: (25, 0) is inside obstacle 'box1'"),
    ("waypoints.0.position", [30.5, 0],
     "waypoints[0].position: (30.5, 0) is within the safety margin (1 m) of obstacle 'box1'"),
    ("vehicles.0.start", [38, 10], "vehicles[0].start: (38, 10) is inside obstacle 'tri'"),
    ("obstacles.0.min", [35, -5], "obstacles[0].min: must be < max in every coordinate"),
    ("obstacles.0.max", [30, 5, 1], "obstacles[0].max: must have 2 components, got 3"),
    ("obstacles.1.b", [1, 2], "obstacles[1].b: must have 3 components, got 2"),
    ("obstacles.1.A", [[1, 0], [0, 1]], "obstacles[1].b: must have 2 components, got 3"),
    ("obstacles.1.A", [[1, 0], [0, 1], [-1, 0]], "obstacles[1]: polytope is unbounded"),
    ("obstacles.1.A", [[1, 0], [0, 1, 2], [-1, 0]],
     "obstacles[1].A[1]: must have 2 components, got 3"),
    ("obstacles.1.b", [-35, -8, -60], "obstacles[1]: polytope is empty"),
    ("obstacles.1.id", "box1", "obstacles[1].id: duplicate id 'box1'"),
    ("obstacles.0.known", "yes", "obstacles[0].known: must be true or false, got 'yes'"),
    ("obstacles.0.known", False, "sensor_range: missing required field"),
    ("dimensions", 4, "dimensions: must be 2 or 3, got 4"),
    ("dimensions", ..., "dimensions: missing required field"),
    ("safety_margin", -1, "safety_margin: must be >= 0, got -1"),
    ("sensor_range", 0, "sensor_range: must be > 0, got 0"),
    ("planning", {"dt": 0}, "planning.dt: must be > 0, got 0"),
    ("planning", {"horizon": 0}, "planning.horizon: must be >= 1, got 0"),
    ("planning", {"horizon": 2.5}, "planning.horizon: must be an integer, got 2.5"),
    ("planning", {"horizon": 5, "execution_horizon": 6},
     "planning.execution_horizon: must be <= horizon (5), got 6"),
    ("planning", {"budget": 2.0}, "planning.budget: must be <= dt (1 s), got 2"),
    ("planning", {"speed_sides": 3}, "planning.speed_sides: must be >= 4, got 3"),
    ("planning", {"hoizon": 3}, "planning.hoizon: unknown field"),
    ("planning", {"altitude_reference": 3}, "planning.altitude_reference: only allowed when"),
    ("assignment", {"method": "magic"}, "assignment.method: must be one of auto, enumeration"),
    ("assignment", {"return_to_start": 1}, "assignment.return_to_start: must be true or false"),
    ("weights", {"assignment": -0.1}, "weights.assignment: must be >= 0, got -0.1"),
    ("weights", {"altitude": math.nan}, "weights.altitude: must be finite, got nan"),
    ("terrain", {"heights": [[0]], "cell_size": 1, "origin": [0, 0]},
     "terrain: only allowed when dimensions is 3"),
    ("extra", 1, "extra: unknown field"),
]


@pytest.mark.parametrize(("path", "value", "message"), ERRORS_2D,
                         ids=[f"{p}={v!r}" for p, v, _ in ERRORS_2D])
def test_each_2d_mistake_is_one_line_naming_the_field(path: str, value: Any, message: str) -> None:
    data = base_2d()
    _set(data, path, value)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    text = str(info.value)
    assert "\n" not in text
    assert text.startswith(message), text


ERRORS_3D = [
    ("vehicles.0.start", [15, 15, 10], "vehicles[0].start: (15, 15, 10) is below the terrain "
                                       "clearance (needs z >= 23 m here)"),
    ("waypoints.0.position", [35, 15, 1], "waypoints[0].position: (35, 15, 1) is below the "
                                          "terrain clearance (needs z >= 3 m here)"),
    ("vehicles.0.climb_max", -1, "vehicles[0].climb_max: must be > 0, got -1"),
    ("terrain.cell_size", -2, "terrain.cell_size: must be > 0, got -2"),
    ("terrain.heights", [[0, 1], [2]], "terrain.heights: rows must all have the same"),
    ("terrain.heights", [[0, math.nan]], "terrain.heights[0][1]: must be finite, got nan"),
    ("terrain.file", "x.asc", "terrain: give exactly one of file"),
    ("terrain.origin", [0], "terrain.origin: must have 2 components, got 1"),
    ("terrain.clearance", -1, "terrain.clearance: must be >= 0, got -1"),
    ("terrain.colour", 1, "terrain.colour: unknown field"),
]


@pytest.mark.parametrize(("path", "value", "message"), ERRORS_3D,
                         ids=[f"{p}={v!r}" for p, v, _ in ERRORS_3D])
def test_each_3d_mistake_is_one_line_naming_the_field(path: str, value: Any, message: str) -> None:
    data = base_3d()
    _set(data, path, value)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data)
    assert str(info.value).startswith(message), str(info.value)


def test_terrain_file_errors_name_the_field(tmp_path: Path) -> None:
    data = base_3d()
    data["terrain"] = {"file": "missing.asc", "clearance": 2}
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path / "m.yaml")
    assert str(info.value).startswith("terrain.file: ")


def test_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("dimensions: [2\n")
    with pytest.raises(ScenarioError, match=r"not valid YAML \(line"):
        load_scenario(bad)
    badj = tmp_path / "bad.json"
    badj.write_text("{")
    with pytest.raises(ScenarioError, match="not valid JSON"):
        load_scenario(badj)
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n")
    with pytest.raises(ScenarioError, match="scenario: must be a mapping, got a list"):
        load_scenario(top)


def test_inputs_are_not_mutated() -> None:
    data = base_2d()
    before = copy.deepcopy(data)
    scenario_from_dict(data)
    assert data == before


@pytest.mark.integration
def test_cli_reports_one_line_and_exit_code_2(tmp_path: Path) -> None:
    data = base_2d()
    data["vehicles"][2]["v_max"] = -3
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "assign", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip() == "error: vehicles[2].v_max: must be > 0, got -3"
    assert "Traceback" not in proc.stderr
