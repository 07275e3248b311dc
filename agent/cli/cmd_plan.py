"""``skein plan``: the whole mission offline, assignment then closed-loop flight of every UAV."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

HELP = ("plan a whole mission offline: assignment, then every UAV's closed-loop receding-horizon "
        "flight against the point-mass model")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or JSON)")
    p.add_argument("--out", type=Path, required=True, metavar="RESULT.json",
                   help="write the result file here")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="draw the flown trajectories")
    p.add_argument("--record", type=Path, metavar="OUT.mcap",
                   help="record every solve to an MCAP file")
    p.add_argument("--altitude-weight", type=float, metavar="ALPHA",
                   help="override the scenario's altitude weight (3D) [s/m per step]")
    p.add_argument("--budget", dest="budget_s", type=float, metavar="S",
                   help="wall-clock limit per solve [s]; by default solves are not cut short, "
                        "so the result does not depend on the machine")
    p.add_argument("--timings", action="store_true",
                   help="add per-step solve times to the result (then it is not reproducible)")


def run(args: argparse.Namespace) -> int:
    from planner.fields import ScenarioError
    from planner.mission import fly_mission, mission_report
    from planner.scenario import load_scenario
    from planner.tasking import assign_mission, assignment_report

    scenario = load_scenario(args.scenario)
    if args.altitude_weight is not None and not args.altitude_weight >= 0:
        raise ScenarioError("--altitude-weight", f"must be >= 0, got {args.altitude_weight:g}")
    if args.budget_s is not None and not args.budget_s > 0:
        raise ScenarioError("--budget", f"must be > 0, got {args.budget_s:g}")
    overrides = {}
    if args.altitude_weight is not None:
        overrides["altitude_weight"] = args.altitude_weight
    t0 = time.perf_counter()
    ma = assign_mission(scenario)
    assign_wall = time.perf_counter() - t0
    recorder = None
    on_solve = None
    if args.record:
        from replay.recorder import IfExists
        from replay.solve_log import SolveRecorder

        recorder = SolveRecorder.open(args.record, scenario, source="skein plan",
                                      if_exists=IfExists.OVERWRITE)
        recorder.assignment(ma.routes(), makespan_s=ma.result.makespan,
                            mip_gap=ma.result.mip_gap, method=ma.result.method)
        on_solve = recorder.solve
    t1 = time.perf_counter()
    try:
        result = fly_mission(scenario, ma.routes(), budget_s=args.budget_s,
                             clock=time.perf_counter if args.timings or args.record else None,
                             on_solve=on_solve, **overrides)
        if recorder is not None:
            for uav, f in result.flights.items():
                for w, t in f.visits.items():
                    recorder.visit(uav, w, t)
    finally:
        if recorder is not None:
            recorder.close()
    fly_wall = time.perf_counter() - t1
    report = {
        "scenario": scenario.name,
        "scenario_file": str(args.scenario),
        "assignment": assignment_report(ma, wall_time_s=assign_wall if args.timings else None),
        **mission_report(result, timings=args.timings),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
    for uav, f in result.flights.items():
        visits = ", ".join(f"{w}@{t:.0f}s" for w, t in f.visits.items()) or "-"
        print(f"{uav}: {visits}{'' if f.completed else '  (incomplete)'}")
    status = " ".join(f"{k} {v}" for k, v in result.statuses().items())
    mt = f"{result.mission_time:.1f} s" if result.completed else "incomplete"
    print(f"mission time {mt}; steps: {status}; planned in {fly_wall:.1f} s")
    print(f"wrote {args.out}")
    if args.plot:
        from replay.plots import plot_trajectories

        args.plot.parent.mkdir(parents=True, exist_ok=True)
        plot_trajectories(scenario, {u: f.positions() for u, f in result.flights.items()},
                          args.plot, title=f"{scenario.name}: mission time {mt}")
        print(f"wrote {args.plot}")
    if args.record:
        print(f"wrote {args.record}")
    return 0 if result.completed else 1
