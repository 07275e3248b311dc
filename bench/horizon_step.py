"""Per-step figures of the receding-horizon step alone (no mission loop, no other UAVs).

Each UAV of a scenario flies its assigned route in closed loop against the
point-mass model (simulated time, the step in the loop, warm starts on). Every
step's input is kept and solved again:

- warm (as flown) and cold (no MIP start): wall time of the whole step and
  HiGHS's own time, median / p95 / max;
- with the scenario's budget replaced by 50, 100 and 200 ms (time limit = budget
  less build time): the share of steps that needed the corridor or brake;
- the MILP size per step (variables, binaries, rows) after pruning and without it.

Flights use the scenario's budget; "step" is the whole call (build, MIP start,
HiGHS, fallback), "HiGHS" is HiGHS's own run time, "cpu" the process CPU time of the
call (less sensitive to other load on the machine than wall time).

Run:  .venv/bin/python bench/horizon_step.py [--scenario examples/paper-2d.yaml ...]
          [--out bench/results/horizon_step.json] [--cpu 0]

Prints a table and writes JSON. Times depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    PlanStatus,
    StepInput,
    StepOptions,
    StepResult,
    VehicleLimits,
    plan_step,
)
from planner.pointmass import track_velocity
from planner.scenario import Scenario, load_scenario
from planner.visibility import build_visibility_graph

ROOT = Path(__file__).resolve().parent.parent
BUDGETS = (0.05, 0.1, 0.2)
CPU: dict[int, float] = {}
"""CPU seconds of each plan_step call, by id of its result."""


def cost_map(goal: np.ndarray, obstacles: tuple, floor_z: float | None) -> CostMapData:
    graph = build_visibility_graph([goal], obstacles, floor_z=floor_z)
    dist = graph.distances_from([0])[0][0]
    digest = hashlib.sha256(np.asarray(graph.nodes).tobytes() + dist.tobytes()).hexdigest()
    return CostMapData(goal, np.array(graph.nodes), dist, digest[:16])


def routes_of(sc: Scenario) -> dict[str, list[str]]:
    """The assignment's routes, or (without the assignment module) waypoints dealt in turn."""
    try:
        from planner.tasking import assign_mission
        return {k: list(v) for k, v in assign_mission(sc).routes().items()}
    except ImportError:  # the assignment is another part of the project
        ids = [w.id for w in sc.waypoints]
        return {v.id: ids[i::len(sc.vehicles)] for i, v in enumerate(sc.vehicles)}


def fly(sc: Scenario, uav: str, route: list[str], budget_s: float, max_steps: int
        ) -> tuple[list[StepInput], list[StepResult], float | None]:
    obs_polys = sc.planning_obstacles()
    obs = ObstacleSet.of(obs_polys)
    floor = sc.floor_z
    v = sc.vehicles[sc.vehicle_index(uav)]
    lim = VehicleLimits.of_vehicle(v, sc.dim)
    opts = StepOptions.from_scenario(sc, budget_s=budget_s)
    pos = {w.id: np.array(w.position, dtype=np.float64) for w in sc.waypoints}
    maps = {w: cost_map(pos[w], obs_polys, floor) for w in route}
    graph = build_visibility_graph([pos[w] for w in route], obs_polys, floor_z=floor)
    dist = graph.distances_from(list(range(len(route))))[0]
    p = np.array(v.start, dtype=np.float64)
    vel = np.zeros(sc.dim)
    warm = None
    i = 0
    inputs: list[StepInput] = []
    results: list[StepResult] = []
    for step in range(max_steps):
        final = i == len(route) - 1
        w1 = route[i]
        goals = (GoalSpec(pos[w1], maps[w1]),)
        d12 = 0.0
        if not final:
            w2 = route[i + 1]
            goals += (GoalSpec(pos[w2], maps[w2]),)
            d12 = float(dist[i, i + 1])
        inp = StepInput(p, vel, lim, goals, obs, route_distance=d12, final=final,
                        floor_z=floor, warm=warm, options=opts)
        c0 = time.process_time()
        res = plan_step(inp, clock=time.perf_counter)
        CPU[id(res)] = time.process_time() - c0
        inputs.append(inp)
        results.append(res)
        p, vel = track_velocity(p, vel, res.setpoint.velocity, lim.a_max, opts.dt, lim.v_max)
        warm = res.warm_start(obs.keys)
        if np.max(np.abs(p - pos[w1])) <= opts.waypoint_tolerance:
            i += 1
            if i == len(route):
                return inputs, results, (step + 1) * opts.dt
    return inputs, results, None


def stats(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, dtype=np.float64)
    return {"median_ms": float(np.median(a) * 1e3), "p95_ms": float(np.percentile(a, 95) * 1e3),
            "max_ms": float(a.max() * 1e3), "n": int(a.size)}


def resolve(inputs: list[StepInput], **changes: Any) -> list[StepResult]:
    out = []
    for inp in inputs:
        d = inp.to_dict()
        opts = {**d["options"], **{k: v for k, v in changes.items() if k in d["options"]}}
        d.update({k: v for k, v in changes.items() if k not in d["options"]})
        d["options"] = opts
        c0 = time.process_time()
        res = plan_step(StepInput.from_dict(d), clock=time.perf_counter)
        CPU[id(res)] = time.process_time() - c0
        out.append(res)
    return out


def bench_scenario(path: Path, max_steps: int) -> dict[str, Any]:
    sc = load_scenario(path)
    routes = routes_of(sc)
    flown_in: list[StepInput] = []
    flown: list[StepResult] = []
    missions: dict[str, float | None] = {}
    for uav, route in routes.items():
        if not route:
            continue
        ins, res, t = fly(sc, uav, route, budget_s=sc.planning.budget_s, max_steps=max_steps)
        flown_in += ins
        flown += res
        missions[uav] = t
    cold = resolve(flown_in, warm=None, use_warm_start=False)

    def timing(rs: list[StepResult]) -> dict[str, Any]:
        return {"step": stats([r.timings.total_s or 0.0 for r in rs]),
                "cpu": stats([CPU[id(r)] for r in rs]),
                "highs": stats([r.timings.milp_s or 0.0 for r in rs]),
                "build": stats([r.timings.build_s or 0.0 for r in rs]),
                "statuses": dict(Counter(r.status.value for r in rs)),
                "nodes_median": float(np.median([r.nodes for r in rs]))}

    budgets = {}
    for b in BUDGETS:
        rs = resolve(flown_in, budget_s=b)
        fallback = sum(r.status in (PlanStatus.CORRIDOR, PlanStatus.BRAKE) for r in rs)
        budgets[f"{int(b * 1e3)}ms"] = {
            "fallback_share": fallback / len(rs),
            "incumbent_share": sum(r.status == PlanStatus.INCUMBENT for r in rs) / len(rs),
            "step": stats([r.timings.total_s or 0.0 for r in rs]),
        }

    def sizes(attr: str) -> dict[str, float]:
        s = [getattr(r, attr) for r in flown]
        return {k: float(np.median([getattr(x, k) for x in s]))
                for k in ("variables", "binaries", "rows")} | {
                    "binaries_max": float(max(x.binaries for x in s))}

    return {
        "scenario": sc.name, "steps": len(flown), "routes": routes,
        "mission_time_s": missions, "warm": timing(flown), "cold": timing(cold),
        "warm_start_accepted_share": sum(r.warm_start_accepted for r in flown) / len(flown),
        "budgets": budgets, "milp_size_pruned": sizes("size"),
        "milp_size_unpruned": sizes("size_unpruned"),
        "obstacles": len(sc.planning_obstacles()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", action="append", type=Path,
                    help="scenario files (default: paper-2d and paper-3d-hill)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "horizon_step.json")
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU")
    args = ap.parse_args()
    if args.cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})
    paths = args.scenario or [ROOT / "examples" / "paper-2d.yaml",
                              ROOT / "examples" / "paper-3d-hill.yaml"]
    report = {"machine": platform.platform(), "python": platform.python_version(),
              "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
              "scenarios": [bench_scenario(p, args.max_steps) for p in paths]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"{'scenario':16s} {'start':5s} {'step med':>9s} {'p95':>7s} {'max':>7s} "
          f"{'cpu med':>8s} {'p95':>7s} {'HiGHS med':>9s} {'p95':>7s} {'build':>6s}  statuses")
    for s in report["scenarios"]:
        for kind in ("warm", "cold"):
            t = s[kind]
            print(f"{s['scenario']:16s} {kind:5s} {t['step']['median_ms']:8.1f}ms "
                  f"{t['step']['p95_ms']:6.1f}ms {t['step']['max_ms']:6.1f}ms "
                  f"{t['cpu']['median_ms']:6.1f}ms {t['cpu']['p95_ms']:6.1f}ms "
                  f"{t['highs']['median_ms']:8.1f}ms {t['highs']['p95_ms']:6.1f}ms "
                  f"{t['build']['median_ms']:5.1f}ms  {t['statuses']}")
        fb = ", ".join(f"{k}: {v['fallback_share']:.0%} fallback / "
                       f"{v['incumbent_share']:.0%} incumbent" for k, v in s["budgets"].items())
        print(f"{'':16s} budgets  {fb}")
        pr, un = s["milp_size_pruned"], s["milp_size_unpruned"]
        print(f"{'':16s} MILP median (pruned / unpruned): variables {pr['variables']:.0f} / "
              f"{un['variables']:.0f}, binaries {pr['binaries']:.0f} / {un['binaries']:.0f}, "
              f"rows {pr['rows']:.0f} / {un['rows']:.0f}; steps {s['steps']}, "
              f"mission times {s['mission_time_s']}")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
