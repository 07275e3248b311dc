"""Shared helpers for the receding-horizon tests (no tests here).

A local cost-map builder on top of :mod:`planner.visibility` (the step accepts
any object with ``goal``, ``points``, ``costs``, ``digest``), and a small
closed loop against the point-mass model.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from planner.geometry import Polytope, box, segment_is_free
from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    OtherPlan,
    StepInput,
    StepOptions,
    StepResult,
    VehicleLimits,
    plan_step,
)
from planner.pointmass import track_velocity
from planner.scenario import Scenario, load_scenario
from planner.visibility import build_visibility_graph

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def cost_map(goal: Sequence[float], obstacles: Sequence[Polytope],
             floor_z: float | None = None) -> CostMapData:
    """Shortest visibility distance from every obstacle vertex to ``goal``."""
    g = np.asarray(goal, dtype=np.float64)
    graph = build_visibility_graph([g], obstacles, floor_z=floor_z)
    dist = graph.distances_from([0])[0][0]
    digest = hashlib.sha256(np.asarray(graph.nodes).tobytes() + dist.tobytes()).hexdigest()[:16]
    return CostMapData(g, np.array(graph.nodes), dist, digest)


def path_distance(a: Sequence[float], b: Sequence[float], obstacles: Sequence[Polytope],
                  floor_z: float | None = None) -> float:
    graph = build_visibility_graph([a, b], obstacles, floor_z=floor_z)
    return float(graph.distances_from([0])[0][0][1])


@lru_cache(maxsize=4)
def scenario(name: str) -> Scenario:
    return load_scenario(EXAMPLES / name)


def paper2d() -> tuple[Scenario, ObstacleSet, dict[str, np.ndarray]]:
    sc = scenario("paper-2d.yaml")
    obs = ObstacleSet.of(sc.planning_obstacles())
    wps = {w.id: np.array(w.position, dtype=np.float64) for w in sc.waypoints}
    return sc, obs, wps


def wall_world() -> tuple[ObstacleSet, np.ndarray, CostMapData]:
    """A long wall between the origin and a goal at (40, 0), enlarged by 1 m."""
    wall = box([10.0, -8.0], [12.0, 8.0], id="wall").enlarged(1.0)
    obs = ObstacleSet((wall,))
    goal = np.array([40.0, 0.0])
    return obs, goal, cost_map(goal, obs.polytopes)


@dataclass
class Flight:
    """A closed-loop flight: states, results and the time each waypoint was reached."""

    positions: list[np.ndarray] = field(default_factory=list)
    velocities: list[np.ndarray] = field(default_factory=list)
    results: list[StepResult] = field(default_factory=list)
    inputs: list[StepInput] = field(default_factory=list)
    reached: list[float] = field(default_factory=list)

    @property
    def time(self) -> float:
        return self.reached[-1] if self.reached else float("inf")


def fly(route: Sequence[np.ndarray], start: np.ndarray, limits: VehicleLimits,
        obstacles: ObstacleSet, options: StepOptions, *, floor_z: float | None = None,
        max_steps: int = 200, budget_s: float = 30.0,
        others: tuple[OtherPlan, ...] = (), d_sep: float = 0.0) -> Flight:
    """Fly ``route`` against the point-mass model, replanning every step with warm starts."""
    obs_list = obstacles.polytopes
    maps = [cost_map(w, obs_list, floor_z) for w in route]
    dists = [path_distance(route[i], route[i + 1], obs_list, floor_z)
             for i in range(len(route) - 1)]
    d = start.shape[0]
    p = start.astype(np.float64).copy()
    v = np.zeros(d)
    flight = Flight([p.copy()], [v.copy()])
    warm = None
    i = 0
    for step in range(max_steps):
        final = i == len(route) - 1
        goals = (GoalSpec(route[i], maps[i]),) if final else (
            GoalSpec(route[i], maps[i]), GoalSpec(route[i + 1], maps[i + 1]))
        inp = StepInput(p, v, limits, goals, obstacles,
                        route_distance=0.0 if final else dists[i], final=final,
                        floor_z=floor_z, others=others, d_sep=d_sep, warm=warm,
                        options=replace(options, budget_s=budget_s))
        res = plan_step(inp)
        flight.inputs.append(inp)
        flight.results.append(res)
        p, v = track_velocity(p, v, res.setpoint.velocity, limits.a_max, options.dt,
                              limits.v_max)
        flight.positions.append(p.copy())
        flight.velocities.append(v.copy())
        warm = res.warm_start(obstacles.keys)
        if np.max(np.abs(p - route[i])) <= options.waypoint_tolerance:
            flight.reached.append((step + 1) * options.dt)
            i += 1
            if i == len(route):
                break
    return flight


def plan_is_free(obstacles: ObstacleSet, positions: np.ndarray) -> bool:
    """Every segment p_k -> p_{k+1} stays out of every obstacle's interior."""
    return all(segment_is_free(obstacles.polytopes, positions[k], positions[k + 1])
               for k in range(positions.shape[0] - 1))
