"""QGroundControl plans: `skein import` (waypoints, origin, fences) and `skein export`,
against .plan files written in QGC's format (tests/data/qgc/, examples/paper-2d.plan)."""

from __future__ import annotations

import copy
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
import pytest
import yaml

from agent.cli.main import main
from planner.fields import ScenarioError
from planner.horizon.keep_in import KeepIn
from planner.qgc import parse_plan, scenario_from_plan
from planner.scenario import Scenario, load_scenario

DATA = Path(__file__).parent / "data" / "qgc"
EXAMPLES = Path(__file__).parent.parent / "examples"
HOME = (47.397742, 8.545594, 488.0)


def _import(tmp_path: Path, plan: Path, fleet: Path) -> Path:
    out = tmp_path / f"{plan.stem}-imported.yaml"
    assert main(["import", str(plan), "--fleet", str(fleet), "--out", str(out)]) == 0
    return out


def _plan(tmp_path: Path, scenario: Path) -> dict[str, Any]:
    out = tmp_path / f"{scenario.stem}-result.json"
    assert main(["plan", str(scenario), "--out", str(out)]) == 0
    result: dict[str, Any] = json.loads(out.read_text())
    return result


def _enu(lat: float, lon: float, alt: float) -> np.ndarray:
    return np.array(pymap3d.geodetic2enu(lat, lon, alt, *HOME), dtype=np.float64)


def test_waypoints_land_within_a_centimetre_of_pymap3d(tmp_path: Path) -> None:
    s = load_scenario(_import(tmp_path, DATA / "fenced.plan", DATA / "fenced-fleet.yaml"))
    raw = json.loads((DATA / "fenced.plan").read_text())
    wps = [it for it in raw["mission"]["items"] if it["command"] == 16]
    assert [w.id for w in s.waypoints] == ["wp1", "wp2"]
    # frame 3: altitude above home; frame 0: above mean sea level (the same 503 m here)
    for w, it in zip(s.waypoints, wps, strict=True):
        p = it["params"]
        alt = p[6] + HOME[2] if it["frame"] == 3 else p[6]
        assert np.linalg.norm(np.array(w.position) - _enu(p[4], p[5], alt)[:2]) < 0.01
    assert s.origin is not None and (s.origin.latitude_deg, s.origin.longitude_deg) == HOME[:2]
    assert s.cruise_altitude_m == 15.0  # from NAV_TAKEOFF's altitude above home


def _inside_polygon(p: np.ndarray, ring: np.ndarray) -> bool:
    """Even-odd rule."""
    inside = False
    for a, b in zip(ring, np.roll(ring, -1, axis=0), strict=True):
        if (a[1] > p[1]) != (b[1] > p[1]):
            x = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            inside ^= bool(p[0] < x)
    return inside


def test_fences_become_convex_obstacles_and_keep_in(tmp_path: Path) -> None:
    s = load_scenario(_import(tmp_path, DATA / "fenced.plan", DATA / "fenced-fleet.yaml"))
    raw = json.loads((DATA / "fenced.plan").read_text())
    fence = raw["geoFence"]
    ell = np.array([_enu(lat, lon, HOME[2])[:2] for lat, lon in fence["polygons"][1]["polygon"]])
    parts = [o for o in s.obstacles if o.id.startswith("fence-polygon")]
    assert len(parts) >= 2  # the L is not convex: split
    # The parts cover the L exactly: every point of the L in some part, none outside it.
    grid = np.stack(np.meshgrid(np.linspace(35, 85, 51), np.linspace(-15, 35, 51)), -1)
    for p in grid.reshape(-1, 2):
        in_l = _inside_polygon(p, ell)
        in_parts = any(o.signed_distance_bound(p) < -1e-6 for o in parts)
        on_edge = min(abs(o.signed_distance_bound(p)) for o in parts) < 1e-3
        assert in_l == in_parts or on_edge, p
    # The circle: a circumscribed polygon, so every point of the circle is covered.
    circle = next(o for o in s.obstacles if o.id.startswith("fence-circle"))
    c = fence["circles"][0]["circle"]
    centre = _enu(c["center"][0], c["center"][1], HOME[2])[:2]
    t = np.linspace(0, 2 * math.pi, 720)
    rim = centre + c["radius"] * np.column_stack([np.cos(t), np.sin(t)])
    slack = circle.b[:, None] - circle.A @ rim.T
    assert np.all(slack >= -1e-9)
    # The inclusion polygon: keep_in, its vertices within a centimetre of pymap3d's.
    assert s.keep_in is not None
    want = np.array([_enu(lat, lon, HOME[2])[:2] for lat, lon in fence["polygons"][0]["polygon"]])
    got = s.keep_in.vertices
    for w in want:
        assert np.min(np.linalg.norm(got - w, axis=1)) < 0.01


def test_import_then_plan_flies_inside_keep_in_and_outside_the_fences(tmp_path: Path) -> None:
    path = _import(tmp_path, DATA / "fenced.plan", DATA / "fenced-fleet.yaml")
    s = load_scenario(path)
    result = _plan(tmp_path, path)
    assert result["completed"]
    pos = np.array(result["flights"]["uav1"]["position"])
    inner = s.planning_keep_in()
    assert inner is not None
    assert np.all(KeepIn.of(inner).violations(pos) <= 1e-6)  # samples; convex: segments too
    assert pos[:, 1].min() > -8.0  # the keep-in closes the short way round, to the south
    for o in s.obstacles:
        assert not any(o.segment_hits_interior(p, q) for p, q in itertools.pairwise(pos)), o.id


@pytest.mark.parametrize(("name", "message"), [
    ("bad-json", "error: bad-json.plan: not valid JSON (Expecting value at line 1 column 58)"),
    ("wrong-version", "error: wrong-version.plan: version: must be 1 (QGC's plan format), "
                      "got 2"),
    ("unknown-command", "error: unknown-command.plan: mission.items[3]: command 183 "
                        "(DO_SET_SERVO) is not supported"),
    ("nan", "error: nan.plan: NaN is not a number JSON allows"),
])
def test_hostile_plans_are_one_line_exit_2(tmp_path: Path, name: str, message: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "agent.cli", "import", str(DATA / f"{name}.plan"), "--fleet",
         str(DATA / "fenced-fleet.yaml"), "--out", str(tmp_path / "x.yaml")],
        capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(message), proc.stderr
    assert not (tmp_path / "x.yaml").exists()


def _fenced() -> tuple[dict[str, Any], dict[str, Any]]:
    plan = parse_plan((DATA / "fenced.plan").read_text(), "fenced.plan")
    fleet = yaml.safe_load((DATA / "fenced-fleet.yaml").read_text())
    return plan, fleet


def test_plan_items_and_fields_are_checked_by_name() -> None:
    plan, fleet = _fenced()

    def err(mutate: Any, fleet_extra: dict[str, Any] | None = None) -> str:
        p = copy.deepcopy(plan)
        mutate(p)
        with pytest.raises(ScenarioError) as exc:
            scenario_from_plan(p, {**fleet, **(fleet_extra or {})}, name="m.plan")
        assert "\n" not in str(exc.value)
        return str(exc.value)

    def set_param(p: dict[str, Any], k: int, v: object) -> None:
        p["mission"]["items"][2]["params"][k] = v

    assert err(lambda p: set_param(p, 4, 123.0)) == \
        "m.plan: mission.items[2].params: latitude must be in [-90, 90], got 123"
    assert err(lambda p: set_param(p, 5, "8.5")).startswith("m.plan: mission.items[2].params[5]")
    assert err(lambda p: p["mission"]["items"][2].update(frame=10)).startswith(
        "m.plan: mission.items[2].frame: must be 0")
    assert err(lambda p: p["mission"]["items"].append(
        {"type": "ComplexItem", "complexItemType": "survey"})) == \
        "m.plan: mission.items[5]: \"survey\" items are not supported (only SimpleItem)"
    assert err(lambda p: p["geoFence"]["polygons"][0]["polygon"].insert(
        2, [47.3978, 8.5465])).startswith("m.plan: geoFence.polygons[0]: inclusion fence: the "
                                          "polygon is not convex")
    assert err(lambda p: None, {"origin": {}}) == \
        "fleet: origin: comes from the plan; remove it from the fleet file"
    # NAV_RETURN_TO_LAUNCH: the routes end at the starts.
    p = copy.deepcopy(plan)
    p["mission"]["items"][-1].update(command=20, frame=2)
    assert scenario_from_plan(p, fleet)["assignment"]["return_to_start"] is True


def _assert_same_geometry(a: Scenario, b: Scenario) -> None:
    for va, vb in zip(a.vehicles, b.vehicles, strict=True):
        assert va.id == vb.id and np.linalg.norm(np.subtract(va.start, vb.start)) < 0.01
    for wa, wb in zip(a.waypoints, b.waypoints, strict=True):
        assert wa.id == wb.id and np.linalg.norm(np.subtract(wa.position, wb.position)) < 0.01
    assert len(a.obstacles) == len(b.obstacles)

    for oa, ob in zip(a.obstacles, b.obstacles, strict=True):
        assert oa.vertices.shape == ob.vertices.shape
        for v in ob.vertices:  # every corner within a centimetre of one of the other's
            assert np.min(np.linalg.norm(oa.vertices - v, axis=1)) < 0.01


def test_paper_mission_from_qgc_flies_like_the_metric_one(tmp_path: Path) -> None:
    path = _import(tmp_path, EXAMPLES / "paper-2d.plan", EXAMPLES / "paper-2d-fleet.yaml")
    geo, metric = load_scenario(path), load_scenario(EXAMPLES / "paper-2d.yaml")
    _assert_same_geometry(geo, metric)
    assert geo.cruise_altitude_m == 10.0
    a = _plan(tmp_path, path)
    b = _plan(tmp_path, EXAMPLES / "paper-2d.yaml")
    assert a["completed"] and b["completed"]
    assert a["mission_time_s"] == pytest.approx(b["mission_time_s"], rel=1e-9)
    for uav in b["flights"]:
        assert a["flights"][uav]["route"] == b["flights"][uav]["route"]
        assert a["flights"][uav]["visits_s"] == b["flights"][uav]["visits_s"]

    # export: one .plan per UAV, its waypoints back within a centimetre
    out = tmp_path / "qgc"
    result = tmp_path / f"{path.stem}-result.json"
    assert main(["export", str(result), "--qgc", str(out)]) == 0
    for uav, flight in a["flights"].items():
        plan = parse_plan((out / f"{uav}.plan").read_text(), uav)
        items = plan["mission"]["items"]
        assert [it["command"] for it in items] == [22] + [16] * len(flight["route"]) + [21]
        home = plan["mission"]["plannedHomePosition"]
        start = geo.vehicles[geo.vehicle_index(uav)].start
        e, n, _ = pymap3d.geodetic2enu(home[0], home[1], home[2], *HOME)
        assert math.hypot(e - start[0], n - start[1]) < 0.01
        for w, it in zip(flight["route"], items[1:-1], strict=True):
            assert it["frame"] == 3 and it["params"][6] == geo.cruise_altitude_m
            e, n, _ = pymap3d.geodetic2enu(it["params"][4], it["params"][5], HOME[2], *HOME)
            pos = geo.waypoints[geo.waypoint_index(w)].position
            assert math.hypot(e - pos[0], n - pos[1]) < 0.01
        assert len(plan["geoFence"]["polygons"]) == len(geo.obstacles)
        # and the exported plan imports again
        again = scenario_from_plan(plan, {"dimensions": 2, "vehicles": []})
        assert len(again["waypoints"]) == len(flight["route"])
