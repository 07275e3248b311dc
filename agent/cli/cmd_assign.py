"""``skein assign``: split a scenario's waypoints between its UAVs and show the routes."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

HELP = "assign the scenario's waypoints to its UAVs (visibility graph + MILP)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or JSON)")
    p.add_argument("--json", type=Path, metavar="OUT", help="write the assignment as JSON")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="draw the routes (paper Fig. 4)")
    p.add_argument("--method", choices=("auto", "enumeration", "scalable"),
                   help="override the scenario's assignment method")
    p.add_argument("--steiner", type=int, default=0, metavar="K",
                   help="3D: Steiner points per obstacle edge in the visibility graph")


def run(args: argparse.Namespace) -> int:
    from planner.scenario import load_scenario
    from planner.tasking import assign_mission, assignment_report

    scenario = load_scenario(args.scenario)
    t0 = time.perf_counter()
    ma = assign_mission(scenario, method=args.method, steiner_per_edge=args.steiner)
    wall = time.perf_counter() - t0
    report = assignment_report(ma, wall_time_s=wall)
    print(format_table(report))
    print(f"\nmakespan {report['makespan_s']:.2f} s, objective {report['objective_s']:.2f} s, "
          f"gap {100 * report['mip_gap']:.2f} % ({report['method']}, {report['columns']} "
          f"columns), solved in {1000 * wall:.0f} ms")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        doc = {"scenario": scenario.name, "assignment": report}
        args.json.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        from replay.plots import plot_assignment

        args.plot.parent.mkdir(parents=True, exist_ok=True)
        paths = {uav: ma.path(p) for p, uav in enumerate(ma.uav_ids)}
        labels = {uav: " → ".join(r["waypoints"]) or "(stays)"
                  for uav, r in report["routes"].items()}
        plot_assignment(scenario, paths, labels, args.plot,
                        title=f"{scenario.name}: assignment, makespan "
                              f"{report['makespan_s']:.1f} s")
        print(f"wrote {args.plot}")
    return 0


def format_table(report: dict[str, Any]) -> str:
    rows = [("UAV", "route", "visit times [s]", "flight time [s]")]
    for uav, r in report["routes"].items():
        rows.append((uav, " → ".join(r["waypoints"]) or "-",
                     " ".join(f"{t:.1f}" for t in r["visit_times_s"]) or "-",
                     f"{r['flight_time_s']:.2f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
