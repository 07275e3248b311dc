"""``skein import``: a QGroundControl mission (``.plan``) and a fleet file into a scenario."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("turn a QGroundControl mission (.plan) and a fleet file (a partial scenario) into a "
        "scenario: waypoints, origin, fences as obstacles and keep_in")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plan", type=Path, help="the QGC plan file (JSON, version 1)")
    p.add_argument("--fleet", type=Path, required=True, metavar="FLEET.yaml",
                   help="a partial scenario: dimensions, vehicles, and optionally planning, "
                        "weights, safety_margin, ...")
    p.add_argument("--out", type=Path, required=True, metavar="SCENARIO.yaml",
                   help="write the scenario here")
    p.add_argument("--ceiling", type=float, default=None, metavar="M",
                   help="3D: the fence obstacles' top [m above the home position]; "
                        "default 120")


def read_plan_text(path: Path) -> str:
    """The plan file's text, within the size cap (one-line errors)."""
    from planner.qgc import MAX_PLAN_BYTES
    from planner.scenario_text import read_text

    return read_text(path, MAX_PLAN_BYTES)


def run(args: argparse.Namespace) -> int:
    import math

    import yaml

    from planner.fields import ScenarioError
    from planner.qgc import DEFAULT_FENCE_CEILING_M, parse_plan, scenario_from_plan
    from planner.scenario import scenario_from_dict
    from planner.scenario_text import read_document

    ceiling = DEFAULT_FENCE_CEILING_M if args.ceiling is None else args.ceiling
    if not (math.isfinite(ceiling) and ceiling > 0.0):
        raise ScenarioError("--ceiling", f"must be > 0, got {ceiling:g}")
    plan = parse_plan(read_plan_text(args.plan), args.plan.name)
    fleet = read_document(args.fleet)
    if not isinstance(fleet, dict):
        raise ScenarioError(str(args.fleet), "must be a mapping (a partial scenario)")
    if args.ceiling is not None and fleet.get("dimensions") != 3:
        raise ScenarioError("--ceiling", "only for 3D fleets")
    data = scenario_from_plan(plan, fleet, ceiling_m=ceiling, name=args.plan.name,
                              scenario_name=args.out.stem)
    scenario = scenario_from_dict(data, base_dir=args.fleet.parent, name=args.out.stem,
                                  source=str(args.out))
    header = (f"# Imported by `skein import` from {args.plan.name} with the fleet "
              f"{args.fleet.name}.\n# Positions are WGS-84 (geo: [lat, lon, alt AMSL]), "
              f"converted at load to ENU metres at the origin.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(data, sort_keys=False, width=100, default_flow_style=None)
    args.out.write_text(header + text)
    print(f"{len(scenario.waypoints)} waypoints, {len(scenario.obstacles)} obstacles"
          f"{', a keep-in' if scenario.keep_in is not None else ''}, "
          f"{len(scenario.vehicles)} vehicles")
    print(f"wrote {args.out}")
    return 0
