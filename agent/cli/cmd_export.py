"""``skein export``: a result's assigned routes as QGroundControl plans, one per UAV."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

HELP = "write each UAV's assigned route of a result file as a QGroundControl .plan"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("result", type=Path, help="a result file of `skein plan` (RESULT.json)")
    p.add_argument("--qgc", type=Path, required=True, metavar="DIR",
                   help="write DIR/<uav>.plan for every UAV")
    p.add_argument("--scenario", type=Path, metavar="SCENARIO.yaml",
                   help="the scenario (default: the result's scenario_file)")


def run(args: argparse.Namespace) -> int:
    from scipy.spatial import ConvexHull

    from planner.fields import ScenarioError, is_valid_id
    from planner.qgc import plan_of_route
    from planner.scenario import load_scenario
    from planner.scenario_text import read_document

    result = read_document(args.result)
    if not isinstance(result, dict) or not isinstance(result.get("flights"), dict):
        raise ScenarioError(str(args.result), "not a result file of `skein plan` (no flights)")
    scenario_path = args.scenario
    if scenario_path is None:
        name = result.get("scenario_file")
        if not isinstance(name, str):
            raise ScenarioError(f"{args.result}: scenario_file", "missing; give --scenario")
        scenario_path = Path(name)
    scenario = load_scenario(scenario_path)
    if scenario.origin is None:
        raise ScenarioError(f"{scenario_path}: origin", "needed to export geodetic plans")
    keep_in = None if scenario.keep_in is None else scenario.keep_in.vertices.tolist()
    footprints = []
    for o in scenario.obstacles:
        if o.known:
            xy = o.vertices[:, :2]
            footprints.append(xy[ConvexHull(xy).vertices].tolist())
    args.qgc.mkdir(parents=True, exist_ok=True)
    for uav, flight in result["flights"].items():
        if not is_valid_id(uav):
            raise ScenarioError(f"{args.result}: flights", f"bad UAV id {uav!r}")
        try:
            vehicle = scenario.vehicles[scenario.vehicle_index(uav)]
        except KeyError:
            raise ScenarioError(f"{args.result}: flights.{uav}", "not a vehicle of the "
                                                                 "scenario") from None
        route: list[Any] = flight.get("route", []) if isinstance(flight, dict) else []
        try:
            points = [scenario.waypoints[scenario.waypoint_index(w)].position for w in route]
        except (KeyError, TypeError):
            raise ScenarioError(f"{args.result}: flights.{uav}.route",
                                "names a waypoint the scenario does not have") from None
        plan = plan_of_route(scenario.origin, vehicle.start, points, dim=scenario.dim,
                             cruise_altitude_m=scenario.cruise_altitude_m,
                             cruise_speed_m_s=vehicle.v_max,
                             return_to_start=scenario.assignment.return_to_start,
                             keep_in=keep_in, obstacles=footprints)
        out = args.qgc / f"{uav}.plan"
        out.write_text(json.dumps(plan, indent=4, allow_nan=False) + "\n")
        print(f"{uav}: {len(points)} waypoints -> {out}")
    return 0
