"""Receding-horizon missions measured (issue: trajectory planner targets), on one core.

Prints tables and writes JSON (default bench/results/horizon.json):

* per-step solve time on paper-2d (N = 10): median and p95, warm against cold start;
  terrain-3d p95 (with its terrain floors, and without them at its budget);
* the share of steps needing the fallback at budgets of 50, 100 and 200 ms;
* mission time against the fixed-horizon optimum on small single-UAV cases, and
  against the bound ``L*/v_max + v_max/(2 a_max)`` on the 2D examples;
* MILP size per step before and after pruning;
* safety on every example and on random 2D and 3D scenarios (and random missions low
  over a random DEM, with terrain floors): flown segments collision-free, within
  v_max and a_max, every waypoint reached;
* liveness: the share of random missions over random DEMs (hills and ridges up to
  70 m, each layout at α = 0, 0.02, 0.1, 1) that complete, and the time cost of α
  (flown time against the α = 0 flight).

    .venv/bin/python bench/horizon.py [--quick] [--json OUT] [--random N] [--liveness N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from planner.horizon import StepOptions, VehicleLimits
from planner.horizon.fixed import FixedRoute, fixed_horizon_length, plan_fixed_horizon
from planner.mission import MissionResult, flight_violations, fly_mission
from planner.scenario import Scenario, load_scenario, scenario_from_dict
from planner.tasking import assign_mission

ROOT = Path(__file__).resolve().parent.parent

EXAMPLES = ROOT / "examples"


def solve_times(result: MissionResult) -> np.ndarray:
    return np.array([s.solve_time_s for f in result.flights.values() for s in f.steps
                     if s.solve_time_s is not None])


def fly(s: Scenario, *, budget_s: float | None = None, **overrides: Any) -> MissionResult:
    routes = assign_mission(s).routes()
    return fly_mission(s, routes, budget_s=budget_s, clock=time.perf_counter, **overrides)


def stats_ms(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {"median_ms": float("nan"), "p95_ms": float("nan"), "max_ms": float("nan")}
    return {"median_ms": 1000 * float(np.median(x)), "p95_ms": 1000 * float(np.percentile(x, 95)),
            "max_ms": 1000 * float(np.max(x)), "steps": int(x.size)}


def bound_ratio(s: Scenario, result: MissionResult) -> list[dict[str, Any]]:
    """Flown time of each route against L*/v_max + v_max/(2 a_max) (L*: shortest path)."""
    ma = assign_mission(s)
    rows = []
    for p, uav in enumerate(ma.uav_ids):
        if not ma.result.routes[p]:
            continue
        v = s.vehicles[s.vehicle_index(uav)]
        length = float(np.sum(np.linalg.norm(np.diff(ma.path(p), axis=0), axis=1)))
        bound = length / v.v_max + v.v_max / (2 * v.a_max)
        flown = max(result.flights[uav].visits.values(), default=float("inf"))
        rows.append({"uav": uav, "bound_s": bound, "flown_s": flown, "ratio": flown / bound})
    return rows


def fixed_reference(s: Scenario, uav: str, route: list[str]) -> dict[str, Any]:
    """The fixed-horizon optimum of one UAV's route against its receding-horizon flight."""
    v = s.vehicles[s.vehicle_index(uav)]
    opts = StepOptions.from_scenario(s)
    fr = FixedRoute(np.array(v.start), np.zeros(s.dim),
                    np.array([s.waypoints[s.waypoint_index(w)].position for w in route]),
                    VehicleLimits.of_vehicle(v, s.dim), s.planning_obstacles(), s.floor_z, opts)
    ma = assign_mission(s)
    length = float(np.sum(np.linalg.norm(np.diff(ma.path(ma.uav_ids.index(uav)), axis=0),
                                         axis=1)))
    t0 = time.perf_counter()
    fixed = plan_fixed_horizon(fr, fixed_horizon_length(fr, length), time_limit_s=120.0)
    wall = time.perf_counter() - t0
    rh = fly_mission(s, {uav: route})
    rh_time = rh.mission_time
    return {"uav": uav, "route": route, "fixed_status": fixed.status,
            "fixed_arrival_s": fixed.arrival_time, "fixed_gap": fixed.mip_gap,
            "fixed_wall_s": wall, "receding_s": rh_time,
            "ratio": (rh_time / fixed.arrival_time) if fixed.arrival_time else None}


def random_scenario(rng: np.random.Generator, dim: int, i: int) -> dict[str, Any]:
    """A random mission: boxes scattered in a 200 m square, 1-2 UAVs, 2-4 waypoints."""
    n_obs = int(rng.integers(2, 7))
    obstacles = []
    for k in range(n_obs):
        c = rng.uniform(30, 170, size=2)
        half = rng.uniform(5, 18, size=2)
        lo = (c - half).tolist()
        hi = (c + half).tolist()
        if dim == 3:
            lo.append(0.0)
            hi.append(float(rng.uniform(10, 40)))
        obstacles.append({"id": f"o{k}", "min": lo, "max": hi})

    def free_point() -> list[float]:
        while True:
            p = rng.uniform(0, 200, size=2)
            z = [float(rng.uniform(3, 15))] if dim == 3 else []
            q = p.tolist() + z
            if all(not (all(o["min"][j] - 3 <= q[j] <= o["max"][j] + 3 for j in range(dim)))
                   for o in obstacles):
                return q

    n_uav = int(rng.integers(1, 3))
    vehicles = [{"id": f"u{k}", "start": free_point(), "v_max": float(rng.uniform(3, 8)),
                 "a_max": float(rng.uniform(1.5, 4))} for k in range(n_uav)]
    waypoints = [{"id": f"w{k}", "position": free_point()} for k in range(int(rng.integers(2, 5)))]
    return {"name": f"random-{dim}d-{i}", "dimensions": dim, "safety_margin": 1.0,
            "min_separation": 2.0, "planning": {"speed_sides": 16 if dim == 2 else 8,
                                                "accel_sides": 16 if dim == 2 else 8,
                                                "max_steps": 300},
            "vehicles": vehicles, "waypoints": waypoints, "obstacles": obstacles}


def random_terrain_scenario(rng: np.random.Generator, i: int) -> dict[str, Any]:
    """A random mission low over hills: a 24 x 24-cell DEM (10 m cells) of 2-4 bumps up to
    35 m, 0-2 buildings, 1-2 UAVs, 2-3 waypoints, with the terrain settings of terrain-3d
    (no terrain in the aim line, a search tube, terrain floors after 3 segments)."""
    n_cells, cell, clearance = 24, 10.0, 3.0
    c = (np.arange(n_cells) + 0.5) * cell
    xx, yy = np.meshgrid(c, c)
    heights = np.zeros((n_cells, n_cells))
    for _ in range(int(rng.integers(2, 5))):
        cx, cy = rng.uniform(40, 200, size=2)
        sigma = rng.uniform(20, 45)
        heights += rng.uniform(10, 35) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2)
                                               / (2 * sigma ** 2))
    heights = np.round(heights, 1)
    buildings = []
    for k in range(int(rng.integers(0, 3))):
        cx, cy = rng.uniform(40, 200, size=2)
        h = float(heights[int(cy // cell), int(cx // cell)] + rng.uniform(15, 30))
        buildings.append({"id": f"b{k}", "min": [cx - 6, cy - 6, 0.0],
                          "max": [cx + 6, cy + 6, h]})

    def free_point() -> list[float]:
        while True:
            x, y = rng.uniform(10, 230, size=2)
            ix, iy = int(x // cell), int(y // cell)
            ground = heights[max(iy - 1, 0):iy + 2, max(ix - 1, 0):ix + 2].max()
            q = [float(x), float(y), float(ground + clearance + rng.uniform(4, 10))]
            if all(not all(b["min"][j] - 3 <= q[j] <= b["max"][j] + 3 for j in range(3))
                   for b in buildings):
                return q

    vehicles = [{"id": f"u{k}", "start": free_point(), "v_max": float(rng.uniform(6, 12)),
                 "a_max": float(rng.uniform(2, 4))} for k in range(int(rng.integers(1, 3)))]
    waypoints = [{"id": f"w{k}", "position": free_point()}
                 for k in range(int(rng.integers(2, 4)))]
    return {"name": f"random-terrain-{i}", "dimensions": 3, "safety_margin": 1.0,
            "min_separation": 4.0,
            "planning": {"speed_sides": 8, "accel_sides": 8, "waypoint_tolerance": 2.0,
                         "max_steps": 300, "line_of_sight_terrain": False,
                         "search_tube": 30.0, "terrain_exact_segments": 3},
            "weights": {"altitude": 0.02},
            "terrain": {"heights": heights.tolist(), "cell_size": cell, "origin": [0.0, 0.0],
                        "clearance": clearance, "height_step": 3.0},
            "vehicles": vehicles, "waypoints": waypoints, "obstacles": buildings}


def liveness(layouts: int, seed: int = 3) -> dict[str, Any]:
    """Random missions over random DEMs (tests/terrain_missions.py), each layout at every
    altitude weight: the share that completes (target 100 %) and each α's flown time
    against the α = 0 flight of the same layout (the time cost of α)."""
    sys.path.insert(0, str(ROOT))
    from tests.terrain_missions import ALPHAS, missions

    flown: dict[tuple[int, float], float] = {}
    failed = []
    t0 = time.perf_counter()
    for i, alpha, data in missions(seed, layouts):
        s = scenario_from_dict(data)
        res = fly(s)
        clean = not [v for f in res.flights.values() for v in flight_violations(s, f)]
        flown[(i, alpha)] = res.mission_time
        if not (res.completed and clean):
            failed.append({"layout": i, "alpha": alpha, "completed": res.completed,
                           "clean": clean})
    wall = time.perf_counter() - t0
    out: dict[str, Any] = {"missions": len(flown), "completed_share": 1 - len(failed) / len(flown),
                           "failures": failed, "wall_s": wall, "time_cost": {}}
    print(f"liveness: {len(flown) - len(failed)}/{len(flown)} random DEM missions complete "
          f"({100 * out['completed_share']:.1f} %), {wall:.0f} s")
    for a in ALPHAS[1:]:
        r = np.array([flown[(i, a)] / flown[(i, 0.0)] for i in range(layouts)
                      if np.isfinite(flown[(i, a)]) and np.isfinite(flown[(i, 0.0)])])
        out["time_cost"][str(a)] = {"mean_ratio": float(r.mean()), "max_ratio": float(r.max()),
                                    "slower": int(np.sum(r > 1.0)), "layouts": int(r.size)}
        print(f"  alpha {a:<4}: flown time / alpha-0 flight: mean {r.mean():.3f}, "
              f"max {r.max():.3f}, slower in {int(np.sum(r > 1.0))}/{r.size} layouts")
    for f in failed:
        print(f"  layout {f['layout']} alpha {f['alpha']}: completed={f['completed']} "
              f"clean={f['clean']}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer scenarios and budgets")
    ap.add_argument("--random", type=int, default=50, help="random scenarios per dimension")
    ap.add_argument("--liveness", type=int, default=40,
                    help="random DEM layouts for the liveness share (x4 altitude weights)")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "horizon.json")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as on a UAV
    out: dict[str, Any] = {}

    paper = load_scenario(EXAMPLES / "paper-2d.yaml")
    warm = fly(paper)
    cold = fly(paper, use_warm_start=False)
    out["paper_2d"] = {"warm": stats_ms(solve_times(warm)), "cold": stats_ms(solve_times(cold)),
                       "statuses": warm.statuses(), "mission_time_s": warm.mission_time,
                       "bound": bound_ratio(paper, warm)}
    sizes = [(s.variables, s.binaries, s.rows, s.variables_unpruned, s.binaries_unpruned,
              s.rows_unpruned) for f in warm.flights.values() for s in f.steps]
    med = np.median(np.array(sizes), axis=0).tolist()
    out["paper_2d"]["milp_size_median"] = {
        "pruned": {"variables": med[0], "binaries": med[1], "rows": med[2]},
        "unpruned": {"variables": med[3], "binaries": med[4], "rows": med[5]}}
    print("paper-2d per-step solve time  warm: median {median_ms:.1f} ms, p95 {p95_ms:.1f} ms"
          .format(**out["paper_2d"]["warm"]))
    print("                              cold: median {median_ms:.1f} ms, p95 {p95_ms:.1f} ms"
          .format(**out["paper_2d"]["cold"]))
    print(f"MILP size (median) pruned {med[:3]} / unpruned {med[3:]} (vars, binaries, rows)")
    for r in out["paper_2d"]["bound"]:
        print(f"  {r['uav']}: flown {r['flown_s']:.1f} s, bound {r['bound_s']:.1f} s, "
              f"ratio {r['ratio']:.3f}")

    budgets = (0.05, 0.1, 0.2)
    out["fallback_share"] = {}
    for b in budgets:
        res = fly(paper, budget_s=b)
        st = res.statuses()
        n = sum(st.values())
        share = (st["corridor"] + st["brake"]) / n
        out["fallback_share"][f"{int(b * 1000)}ms"] = {"statuses": st, "fallback_share": share,
                                                        "incumbent_share": st["incumbent"] / n}
        print(f"budget {b * 1000:.0f} ms: fallback {100 * share:.1f} %, incumbent "
              f"{100 * st['incumbent'] / n:.1f} % of {n} steps")

    if not args.quick:
        terrain = load_scenario(EXAMPLES / "terrain-3d.yaml")
        tres = fly(terrain)
        out["terrain_3d"] = {"solve": stats_ms(solve_times(tres)), "statuses": tres.statuses(),
                             "completed": tres.completed, "mission_time_s": tres.mission_time}
        print("terrain-3d per-step: median {median_ms:.1f} ms, p95 {p95_ms:.1f} ms".format(
            **out["terrain_3d"]["solve"]), f"mission {tres.mission_time} s", tres.statuses())
        # The same without terrain floors (every segment exact), at the scenario's budget:
        # solved to optimality these steps take seconds.
        budget_s = terrain.planning.budget_s
        eres = fly(terrain, budget_s=budget_s, terrain_exact_segments=None)
        out["terrain_3d_exact"] = {"budget_s": budget_s, "solve": stats_ms(solve_times(eres)),
                                   "statuses": eres.statuses(), "completed": eres.completed,
                                   "mission_time_s": eres.mission_time}
        print("terrain-3d without floors, budget {b:.2f} s: median {median_ms:.1f} ms, "
              "p95 {p95_ms:.1f} ms".format(b=budget_s, **out["terrain_3d_exact"]["solve"]),
              f"mission {eres.mission_time} s", eres.statuses())

    # Fixed-horizon reference on small single-UAV cases (every obstacle known).
    base = {"dimensions": 2, "safety_margin": 1.0,
            "vehicles": [{"id": "u", "start": [0, 0], "v_max": 5, "a_max": 2.5}]}
    small = {
        "one-box": {**base, "waypoints": [{"id": "a", "position": [50, 4]}],
                    "obstacles": [{"id": "o", "min": [20, -8], "max": [30, 10]}]},
        "two-waypoints": {**base, "waypoints": [{"id": "a", "position": [40, 10]},
                                                {"id": "b", "position": [60, -15]}],
                          "obstacles": [{"id": "o", "min": [15, -10], "max": [25, 12]}]},
        "two-boxes": {**base, "waypoints": [{"id": "a", "position": [70, 0]}],
                      "obstacles": [{"id": "o1", "min": [15, -12], "max": [25, 6]},
                                    {"id": "o2", "min": [40, -6], "max": [50, 14]}]},
    }
    out["fixed_horizon"] = []
    for name, data in small.items():
        s = scenario_from_dict(data, name=name)
        route = [w.id for w in s.waypoints]
        out["fixed_horizon"].append({"case": name, **fixed_reference(s, "u", route)})
    for r in out["fixed_horizon"]:
        print(f"fixed horizon {r['case']}: optimum {r['fixed_arrival_s']} s ({r['fixed_status']}),"
              f" receding {r['receding_s']} s, ratio {r['ratio']}")

    # Safety on every example and random scenarios.
    rng = np.random.default_rng(7)
    n_rand = 5 if args.quick else args.random
    cases: list[tuple[str, Scenario]] = [
        (p.name, load_scenario(p)) for p in sorted(EXAMPLES.glob("*.yaml"))
        if args.quick is False or p.name != "terrain-3d.yaml"]
    for dim in (2, 3):
        for i in range(n_rand):
            cases.append((f"random-{dim}d-{i}", scenario_from_dict(random_scenario(rng, dim, i))))
    for i in range(max(3, n_rand // 2)):  # their cost maps over the DEM take seconds each
        cases.append((f"random-terrain-{i}", scenario_from_dict(random_terrain_scenario(rng, i))))
    safety = []
    for name, s in cases:
        res = fly(s)
        violations = [v for f in res.flights.values() for v in flight_violations(s, f)]
        safety.append({"case": name, "completed": res.completed, "violations": len(violations),
                       "first": violations[:1], "statuses": res.statuses()})
    bad = [r for r in safety if not r["completed"] or r["violations"]]
    out["safety"] = {"cases": len(safety), "failures": bad}
    print(f"safety: {len(safety) - len(bad)}/{len(safety)} missions complete and clean")
    for r in bad:
        print(f"  {r['case']}: completed={r['completed']} violations={r['violations']} "
              f"{r['first']}")

    out["liveness"] = liveness(layouts=8 if args.quick else args.liveness)

    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1, default=float) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
