"""Task assignment: solve time and optimality, exact enumeration and the scalable method.

- Enumeration (Held-Karp columns + set-partitioning MILP) on random missions of
  4..14 waypoints x 2..6 UAVs: median and worst wall time over a few instances,
  proven gap, columns given to HiGHS, HiGHS's own time. The paper's size (8 x 4)
  is checked against its 50 ms target.
- Enumeration against the scalable method at 10..14 waypoints (where "auto"
  switches from one to the other).
- The scalable method (iterated local search + Lagrangian bound) at 20, 30 and 50
  waypoints: makespan, proven lower bound and gap, time.
- The min-max mTSP instances eil51 and eil76 (m = 2, all UAVs at node 1, return
  to start, α = 0): longest tour against the reported optimum.

Wall time is measured here around `solve_assignment` (the planner reads no
clock); CPU time of this process is given beside it because the machine may be
shared.

    .venv/bin/python bench/assignment.py [--quick] [--json OUT] [--mtsplib DIR]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import highspy
import numpy as np

from planner.assignment import AUTO_ENUMERATION_MAX, AssignmentProblem, euclidean_problem
from planner.assignment import solve_assignment as solve

REPO = Path(__file__).resolve().parents[1]
MTSPLIB = {"eil51": 222.73, "eil76": 280.85}
MTSPLIB_ORTOOLS = {"eil51": 243.02, "eil76": 318.00}
PAPER_TARGET_S = 0.050


def mission(n_wp: int, n_uav: int, seed: int, **options: Any) -> AssignmentProblem:
    """Random mission in a 1 km square, heterogeneous speeds 8-12 m/s."""
    rng = np.random.default_rng(1000 * n_wp + 10 * n_uav + seed)
    return euclidean_problem(
        rng.uniform(0, 1000, (n_uav, 2)),
        rng.uniform(0, 1000, (n_wp, 2)),
        rng.uniform(8, 12, n_uav),
        **options,
    )


def timed(fn: Callable[[], Any]) -> tuple[Any, float, float]:
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def bench_enumeration(quick: bool) -> list[dict[str, Any]]:
    sizes = range(4, 15, 2) if quick else range(4, 15)
    fleets = (2, 4, 6) if quick else range(2, 7)
    instances = 1 if quick else 3
    rows = []
    cases: list[tuple[int, int, dict[str, Any]]] = [
        (n, m, {}) for n in sizes for m in fleets
    ]
    cases += [(8, 4, {"return_to_start": True}), (8, 4, {"alpha": 1.0})]
    if not quick:
        cases += [(12, 4, {"return_to_start": True}), (12, 4, {"alpha": 1.0})]
    for n, m, opts in cases:
        walls, cpus, highs, cols, gaps, statuses = [], [], [], [], [], []
        for seed in range(instances):
            pr = mission(n, m, seed, **opts)
            r, wall, cpu = timed(lambda pr=pr: solve(pr, method="enumeration", seed=0))
            walls.append(wall)
            cpus.append(cpu)
            highs.append(r.milp_time_s)
            cols.append(r.n_columns)
            gaps.append(r.mip_gap)
            statuses.append(r.status)
        rows.append({
            "n_wp": n, "n_uav": m, "return_to_start": opts.get("return_to_start", False),
            "alpha": opts.get("alpha", 0.0), "instances": instances,
            "wall_median_s": statistics.median(walls), "wall_max_s": max(walls),
            "cpu_median_s": statistics.median(cpus),
            "highs_median_s": statistics.median(highs),
            "columns_max": max(cols), "gap_max": max(gaps),
            "all_optimal": all(s == "optimal" for s in statuses),
        })
    return rows


def bench_crossover(quick: bool) -> list[dict[str, Any]]:
    """Enumeration vs the scalable method around the "auto" switch."""
    rows = []
    cases = [(n, m, 0.0) for n in (10, 12, 14) for m in (3, 5)]
    if not quick:
        cases = [(n, m, a) for n in (10, 12, 13, 14, 15, 16) for m in (3, 5) for a in (0.0, 1.0)]
    for n, m, alpha in cases:
        pr = mission(n, m, seed=0, alpha=alpha)
        exact, w_e, c_e = timed(lambda pr=pr: solve(pr, method="enumeration"))
        approx, w_s, c_s = timed(lambda pr=pr: solve(pr, method="ils"))
        rows.append({
            "n_wp": n, "n_uav": m, "alpha": alpha, "enum_status": exact.status,
            "enum_wall_s": w_e, "enum_cpu_s": c_e, "enum_objective": exact.objective,
            "ils_wall_s": w_s, "ils_cpu_s": c_s, "ils_objective": approx.objective,
            "ils_above_optimum": approx.objective / exact.objective - 1.0,
            "ils_gap": approx.mip_gap,
        })
    return rows


def bench_scalable(quick: bool) -> list[dict[str, Any]]:
    rows = []
    cases = [(20, 5), (30, 5), (50, 5)] if quick else [(20, 3), (20, 5), (30, 5), (50, 5)]
    for n, m in cases:
        for ret in (False, True):
            for seed in range(1 if quick else 2):
                pr = mission(n, m, seed, return_to_start=ret)
                r, wall, cpu = timed(lambda pr=pr: solve(pr, method="ils", seed=0))
                rows.append({
                    "n_wp": n, "n_uav": m, "return_to_start": ret, "instance": seed,
                    "wall_s": wall, "cpu_s": cpu, "makespan_s": r.makespan,
                    "lower_bound_s": r.lower_bound, "gap": r.mip_gap,
                    "bound_source": r.bound_source, "iterations": r.iterations,
                })
    return rows


def bench_mtsplib(folder: Path, quick: bool) -> list[dict[str, Any]]:
    rows = []
    for name, optimum in MTSPLIB.items():
        path = folder / f"{name}.csv"
        if not path.exists():
            print(f"mtsplib: {path} not found, skipped (use --mtsplib DIR)")
            continue
        xy = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(1, 2))
        pr = euclidean_problem(np.repeat(xy[:1], 2, axis=0), xy[1:], 1.0, return_to_start=True)
        for seed in (0,) if quick else (0, 1, 2):
            r, wall, cpu = timed(lambda pr=pr, seed=seed: solve(pr, method="ils", seed=seed))
            rows.append({
                "instance": name, "seed": seed, "longest_tour": r.makespan,
                "reported_optimum": optimum, "above_optimum": r.makespan / optimum - 1.0,
                "ortools_reported": MTSPLIB_ORTOOLS[name],
                "lower_bound": r.lower_bound, "gap": r.mip_gap,
                "wall_s": wall, "cpu_s": cpu, "iterations": r.iterations,
            })
    return rows


def print_table(title: str, rows: list[dict[str, Any]], cols: list[tuple[str, str, str]]) -> None:
    print(f"\n{title}")
    print("  ".join(f"{h:>{len(h) if len(h) > 7 else 7}}" for _, h, _ in cols))
    for row in rows:
        cells = []
        for key, head, fmt in cols:
            width = len(head) if len(head) > 7 else 7
            value = row.get(key, "")
            cells.append(f"{format(value, fmt) if value != '' else '':>{width}}")
        print("  ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer sizes and instances")
    ap.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "assignment.json")
    ap.add_argument(
        "--mtsplib", type=Path, default=REPO.parent / "shared" / "benchmarks" / "mtsplib",
        help="folder with eil51.csv and eil76.csv",
    )
    args = ap.parse_args()
    highspy.Highs()  # HiGHS prints its banner once per process, before the tables
    solve(mission(6, 2, 0))  # warm-up: imports, caches

    enum_rows = bench_enumeration(args.quick)
    for row in enum_rows:
        for k in ("wall_median_s", "wall_max_s", "cpu_median_s", "highs_median_s"):
            row[k.replace("_s", "_ms")] = 1e3 * row[k]
    title = "Enumeration (Held-Karp columns + set-partitioning MILP), random missions"
    print_table(title, enum_rows, [
        ("n_wp", "wp", "d"), ("n_uav", "uav", "d"), ("return_to_start", "return", ""),
        ("alpha", "alpha", ""), ("wall_median_ms", "wall med [ms]", ".1f"),
        ("wall_max_ms", "wall max [ms]", ".1f"), ("cpu_median_ms", "cpu med [ms]", ".1f"),
        ("highs_median_ms", "HiGHS med [ms]", ".1f"), ("columns_max", "columns", "d"),
        ("gap_max", "gap", ".1e"), ("all_optimal", "optimal", ""),
    ])
    paper = next(
        r for r in enum_rows
        if (r["n_wp"], r["n_uav"], r["return_to_start"], r["alpha"]) == (8, 4, False, 0.0)
    )
    paper_ok = paper["wall_max_s"] <= PAPER_TARGET_S
    print(f"paper size 8 x 4: worst {1e3 * paper['wall_max_s']:.1f} ms wall "
          f"(target {1e3 * PAPER_TARGET_S:.0f} ms): {'met' if paper_ok else 'NOT met'}")

    cross = bench_crossover(args.quick)
    print_table(f"Enumeration vs scalable (auto enumerates up to {AUTO_ENUMERATION_MAX})", cross, [
        ("n_wp", "wp", "d"), ("n_uav", "uav", "d"), ("alpha", "alpha", ""),
        ("enum_status", "enum", ""), ("enum_wall_s", "enum wall [s]", ".3f"),
        ("ils_wall_s", "ils wall [s]", ".3f"), ("ils_above_optimum", "ils above opt", ".2%"),
        ("ils_gap", "ils proven gap", ".1%"),
    ])

    scal = bench_scalable(args.quick)
    print_table("Scalable method (iterated local search + Lagrangian bound)", scal, [
        ("n_wp", "wp", "d"), ("n_uav", "uav", "d"), ("return_to_start", "return", ""),
        ("instance", "inst", "d"), ("wall_s", "wall [s]", ".2f"), ("cpu_s", "cpu [s]", ".2f"),
        ("makespan_s", "makespan [s]", ".2f"), ("lower_bound_s", "bound [s]", ".2f"),
        ("gap", "gap", ".1%"), ("bound_source", "bound from", ""),
    ])
    target_30 = [r for r in scal if r["n_wp"] == 30 and r["n_uav"] == 5]
    print(f"30 x 5: worst {max(r['wall_s'] for r in target_30):.2f} s wall (target 10 s)")

    mts = bench_mtsplib(args.mtsplib, args.quick)
    print_table("mtsplib min-max mTSP, m = 2 (longest tour)", mts, [
        ("instance", "instance", ""), ("seed", "seed", "d"), ("longest_tour", "tour", ".2f"),
        ("reported_optimum", "optimum", ".2f"), ("above_optimum", "above opt", ".2%"),
        ("ortools_reported", "OR-Tools", ".2f"), ("lower_bound", "bound", ".2f"),
        ("gap", "proven gap", ".2%"), ("wall_s", "wall [s]", ".1f"), ("cpu_s", "cpu [s]", ".1f"),
    ])

    out = {
        "machine": {
            "python": platform.python_version(), "numpy": np.__version__,
            "highs": f"{highspy.HIGHS_VERSION_MAJOR}.{highspy.HIGHS_VERSION_MINOR}."
                     f"{highspy.HIGHS_VERSION_PATCH}",
            "processor": platform.processor() or platform.machine(),
        },
        "quick": args.quick,
        "auto_enumeration_max": AUTO_ENUMERATION_MAX,
        "enumeration": enum_rows,
        "paper_size_target_met": paper_ok,
        "crossover": cross,
        "scalable": scal,
        "mtsplib": mts,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2, default=float))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
