"""Benchmark: terrain boxes, visibility graph, distance tables and cost maps.

For ``examples/terrain-3d.yaml`` (and ``paper-2d.yaml`` for scale) it reports
the DEM's cells against the merged boxes of each method, then for several
node spacings the graph size, the time to build it, the Dijkstra time of the
all-pairs start/waypoint table and of one cost map per waypoint, and how far
the distances move from those of the full graph. Also: adding one obstacle
incrementally against a rebuild. Prints a table, writes JSON.

    python bench/visibility.py [--json out/bench-visibility.json] [--repeat 1]

Times are wall-clock (``wall_s``) and CPU of this process (``cpu_s``); on a
shared machine the CPU figure is the steadier one.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from planner.costmap import cost_maps
from planner.geometry import box
from planner.scenario import Scenario, load_scenario
from planner.terrain import build_terrain
from planner.visibility import add_obstacles, build_visibility_graph, distance_tables

ROOT = Path(__file__).resolve().parents[1]
T = TypeVar("T")


def timed(fn: Callable[[], T], repeat: int) -> tuple[T, float, float]:
    """Result of ``fn`` and its best wall and CPU seconds over ``repeat`` runs."""
    best_wall = best_cpu = float("inf")
    result: Any = None
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        result = fn()
        best_wall = min(best_wall, time.perf_counter() - w0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return result, best_wall, best_cpu


def terrain_rows(s: Scenario, repeat: int) -> list[dict[str, Any]]:
    if s.terrain is None:
        return []
    rows = []
    for method in ("greedy", "layered", "quadtree"):
        model, wall, cpu = timed(lambda m=method: build_terrain(  # type: ignore[misc]
            s.terrain.dem, clearance=s.terrain.clearance, height_step=s.terrain.height_step,
            method=m), repeat)
        rows.append({"method": method, "cells": model.cell_count, "boxes": model.box_count,
                     "clearance_m": model.clearance, "height_step_m": model.height_step,
                     "wall_s": wall, "cpu_s": cpu})
    return rows


def graph_row(s: Scenario, spacing: float | None, steiner: int, repeat: int,
              reference: np.ndarray | None) -> tuple[dict[str, Any], np.ndarray]:
    obstacles = s.planning_obstacles()
    starts = [v.start for v in s.vehicles]
    wps = [w.position for w in s.waypoints]
    graph, b_wall, b_cpu = timed(lambda: build_visibility_graph(
        starts + wps, obstacles, floor_z=s.floor_z, steiner_per_edge=steiner,
        node_spacing=spacing), repeat)
    tables, d_wall, d_cpu = timed(lambda: distance_tables(graph, len(starts), len(wps)), repeat)
    maps, c_wall, c_cpu = timed(lambda: cost_maps(graph, wps), repeat)
    table = np.hstack([tables.start_to_waypoint.ravel(), tables.waypoint_to_waypoint.ravel()])
    row: dict[str, Any] = {
        "scenario": s.name, "node_spacing_m": spacing, "steiner_per_edge": steiner,
        "obstacles": len(obstacles), "nodes": graph.n_nodes, "vertex_nodes": graph.n_vertex,
        "edges": graph.n_edges, "pairs_tested": graph.n_nodes * (graph.n_nodes - 1) // 2,
        "build_wall_s": b_wall, "build_cpu_s": b_cpu,
        "tables_wall_s": d_wall, "tables_cpu_s": d_cpu,
        "cost_maps": len(maps), "cost_points_per_map": int(np.mean([len(m) for m in maps])),
        "cost_maps_wall_s": c_wall, "cost_maps_cpu_s": c_cpu,
        "total_wall_s": b_wall + d_wall + c_wall, "total_cpu_s": b_cpu + d_cpu + c_cpu,
        "unreachable_pairs": int(np.count_nonzero(~np.isfinite(table))),
    }
    if reference is not None:
        ok = np.isfinite(reference) & (reference > 0)
        rel = (table[ok] - reference[ok]) / reference[ok]
        row["distance_vs_full_max_pct"] = float(100 * rel.max()) if rel.size else 0.0
        row["distance_vs_full_mean_pct"] = float(100 * rel.mean()) if rel.size else 0.0
    return row, table


def incremental_row(s: Scenario, spacing: float | None, repeat: int) -> dict[str, Any]:
    """A new building becomes known: add it to the graph vs rebuild from scratch."""
    obstacles = list(s.planning_obstacles())
    pts = [v.start for v in s.vehicles] + [w.position for w in s.waypoints]
    graph = build_visibility_graph(pts, obstacles, floor_z=s.floor_z, node_spacing=spacing)
    lo = np.array(pts).min(axis=0)
    hi = np.array(pts).max(axis=0)
    c = 0.5 * (lo + hi) + np.array([37.0, -23.0, 0.0][: len(lo)])
    size = np.array([30.0, 40.0, 0.0][: len(lo)])
    if len(lo) == 3:
        new = box([c[0], c[1], (s.floor_z or 0.0) - 5.0], [c[0] + size[0], c[1] + size[1], 70.0])
    else:
        new = box(c, c + size)
    grown, a_wall, a_cpu = timed(lambda: add_obstacles(graph, [new]), repeat)
    rebuilt, r_wall, r_cpu = timed(lambda: graph.with_obstacles([*obstacles, new]), repeat)
    same = bool(np.array_equal(grown.nodes, rebuilt.nodes)
                and (grown.adjacency != rebuilt.adjacency).nnz == 0)
    return {"scenario": s.name, "node_spacing_m": spacing, "nodes": grown.n_nodes,
            "add_wall_s": a_wall, "add_cpu_s": a_cpu, "rebuild_wall_s": r_wall,
            "rebuild_cpu_s": r_cpu, "equal_to_rebuild": same}


def print_table(title: str, rows: list[dict[str, Any]], cols: list[str]) -> None:
    print(f"\n{title}")
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in cols]
    print("  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True)))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).rjust(w) for c, w in zip(cols, widths, strict=True)))


def _fmt(v: object) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", type=Path, default=ROOT / "out" / "bench-visibility.json")
    ap.add_argument("--repeat", type=int, default=1, help="runs per timing (best is kept)")
    ap.add_argument("--spacings", default="none,15,20,25,30",
                    help="node spacings in m for terrain-3d, 'none' = full graph")
    args = ap.parse_args()

    terrain3d = load_scenario(ROOT / "examples" / "terrain-3d.yaml")
    paper2d = load_scenario(ROOT / "examples" / "paper-2d.yaml")
    t_rows = terrain_rows(terrain3d, args.repeat)
    g_rows = []
    reference = None
    for token in args.spacings.split(","):
        spacing = None if token.strip().lower() == "none" else float(token)
        row, table = graph_row(terrain3d, spacing, 0, args.repeat, reference)
        if spacing is None:
            reference = table
        g_rows.append(row)
    g_rows.append(graph_row(terrain3d, 20.0, 1, args.repeat, reference)[0])
    g_rows.append(graph_row(paper2d, None, 0, max(args.repeat, 3), None)[0])
    i_rows = [incremental_row(terrain3d, 20.0, args.repeat),
              incremental_row(paper2d, None, max(args.repeat, 3))]

    print_table("terrain: DEM cells vs merged boxes", t_rows,
                ["method", "cells", "boxes", "clearance_m", "height_step_m", "cpu_s"])
    print_table("visibility graph, all-pairs table and one cost map per waypoint", g_rows,
                ["scenario", "node_spacing_m", "steiner_per_edge", "obstacles", "nodes", "edges",
                 "build_cpu_s", "build_wall_s", "tables_cpu_s", "cost_maps_cpu_s",
                 "total_cpu_s", "total_wall_s", "distance_vs_full_max_pct"])
    print_table("a new obstacle becomes known", i_rows,
                ["scenario", "node_spacing_m", "nodes", "add_cpu_s", "rebuild_cpu_s",
                 "equal_to_rebuild"])
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({
        "machine": {"python": platform.python_version(), "processor": platform.processor(),
                    "system": platform.system()},
        "terrain": t_rows, "graphs": g_rows, "incremental": i_rows}, indent=2))
    print(f"\nwrote {args.json}")


if __name__ == "__main__":
    main()
