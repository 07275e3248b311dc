"""Small random missions over random DEMs, for the liveness property test and bench.

A mission: a DEM of 7-9 cells (6-7 when ``tiny``) of 10 m a side with one or two
hills or ridges up to 70 m, 1-3 UAVs and 1-3 waypoints (1-2 when ``tiny``) 3-40 m
above the terrain the planner sees (the
quantised terrain boxes, see :mod:`planner.terrain`), with the terrain settings of
``examples/terrain-3d.yaml`` (a search tube, terrain floors after 3 exact segments,
no terrain in the aim line). Everything is drawn from one ``numpy`` generator, so a
seed names a mission.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

ALPHAS = (0.0, 0.02, 0.1, 1.0)
"""Altitude weights each layout is flown with (α of eq. 21, s per metre per step)."""

CELL = 10.0
CLEARANCE = 2.0
HEIGHT_STEP = 4.0
MARGIN = 0.5


def random_dem(rng: np.random.Generator, cells: tuple[int, int] = (7, 9)) -> np.ndarray:
    """Heights [m] of a small grid (``cells`` a side, inclusive range): one or two hills
    or ridges, the highest up to 70 m."""
    n = int(rng.integers(cells[0], cells[1] + 1))
    c = (np.arange(n) + 0.5) * CELL
    xx, yy = np.meshgrid(c, c)
    heights = np.zeros((n, n))
    for _ in range(int(rng.integers(1, 3))):
        cx, cy = rng.uniform(0.2, 0.8, size=2) * n * CELL
        top = float(rng.uniform(10.0, 70.0))
        if rng.random() < 0.5:  # hill
            s = rng.uniform(8.0, 18.0)
            bump = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
        else:  # ridge: a long crest at a random heading
            th = rng.uniform(0.0, math.pi)
            across = -(xx - cx) * math.sin(th) + (yy - cy) * math.cos(th)
            along = (xx - cx) * math.cos(th) + (yy - cy) * math.sin(th)
            s = rng.uniform(6.0, 12.0)
            bump = np.exp(-across ** 2 / (2 * s * s)) * np.exp(-along ** 2 / (2 * (3 * s) ** 2))
        heights += top * bump
    return np.round(np.minimum(heights, 70.0), 1)


def terrain_tops(heights: np.ndarray) -> np.ndarray:
    """Top of the terrain box over each cell as the planner builds it (clearance added,
    rounded up to the height step above the floor)."""
    floor = float(heights.min()) + CLEARANCE
    true_tops = heights + CLEARANCE
    return floor + np.ceil((true_tops - floor) / HEIGHT_STEP - 1e-9) * HEIGHT_STEP


def random_terrain_mission(rng: np.random.Generator, i: int, alpha: float, *,
                           tiny: bool = False) -> dict[str, Any]:
    """One mission as a scenario dict (``scenario_from_dict``), flown with weight ``alpha``.

    ``tiny`` (the test suite's): a DEM of 6-7 cells, 1-2 waypoints, a horizon of 6.
    """
    heights = random_dem(rng, (6, 7) if tiny else (7, 9))
    tops = terrain_tops(heights)
    n = heights.shape[0]
    span = n * CELL

    def point(used: list[list[float]]) -> list[float]:
        while True:
            x, y = rng.uniform(5.0, span - 5.0, size=2)
            ix, iy = int(x // CELL), int(y // CELL)
            ground = float(tops[max(iy - 1, 0):iy + 2, max(ix - 1, 0):ix + 2].max())
            q = [float(x), float(y), ground + MARGIN + float(rng.uniform(3.0, 40.0))]
            if all(math.dist(q, u) > 8.0 for u in used):
                used.append(q)
                return q

    used: list[list[float]] = []
    n_uav = int(rng.integers(1, 4))
    vehicles = [{"id": f"u{k}", "start": point(used), "v_max": float(rng.uniform(4.0, 8.0)),
                 "a_max": float(rng.uniform(2.0, 4.0))} for k in range(n_uav)]
    waypoints = [{"id": f"w{k}", "position": point(used)}
                 for k in range(int(rng.integers(1, 3 if tiny else 4)))]
    return {"name": f"dem-{i}", "dimensions": 3, "safety_margin": MARGIN,
            "min_separation": 3.0,
            "planning": {"horizon": 6 if tiny else 8, "speed_sides": 8, "accel_sides": 8,
                         "waypoint_tolerance": 1.5, "max_steps": 150,
                         "line_of_sight_terrain": False, "search_tube": 30.0,
                         "terrain_exact_segments": 3},
            "weights": {"altitude": alpha},
            "terrain": {"heights": heights.tolist(), "cell_size": CELL, "origin": [0.0, 0.0],
                        "clearance": CLEARANCE, "height_step": HEIGHT_STEP},
            "vehicles": vehicles, "waypoints": waypoints, "obstacles": []}


def missions(seed: int, layouts: int, *, tiny: bool = False
             ) -> list[tuple[int, float, dict[str, Any]]]:
    """``layouts`` random missions, each at every α of :data:`ALPHAS` (same layout)."""
    out = []
    for i in range(layouts):
        for alpha in ALPHAS:
            rng = np.random.default_rng([seed, i])
            out.append((i, alpha, random_terrain_mission(rng, i, alpha, tiny=tiny)))
    return out
