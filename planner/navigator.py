"""One UAV's flight along its route, step by step: what the planner step needs between calls.

Shared by the offline mission (:mod:`planner.mission`) and the live agent, so
that both fly the same logic:

* :class:`WorldMap` holds the obstacles known now, the visibility graph over the
  waypoints and a cost map per waypoint (§4.5.1), rebuilt when an obstacle
  becomes known (the paper's case for a receding horizon).
* :class:`Navigator` holds one UAV's remaining route and its warm start, turns a
  measured state into a :class:`~planner.horizon.StepInput` and notices when a
  waypoint is reached.

Pure: no clocks, no I/O. Time enters as step indices or caller-given seconds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from planner.costmap import cost_maps
from planner.geometry import FloatArray, Polytope
from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    OtherPlan,
    StepInput,
    StepOptions,
    StepResult,
    VehicleLimits,
    WarmStart,
)
from planner.horizon.keep_in import KeepIn
from planner.scenario import Scenario
from planner.visibility import build_visibility_graph

VISIT_SLACK_M = 1e-3
"""A waypoint counts as reached within ε plus this [m]: the solver's feasibility tolerance
lets a planned sample sit a hair outside ε."""


def visit_reached(position: ArrayLike, waypoint: ArrayLike, waypoint_tolerance: float) -> bool:
    """``position`` is within ε (``waypoint_tolerance``, ∞-norm) plus :data:`VISIT_SLACK_M`
    of ``waypoint``: the one visit test of the offline mission and the live agent."""
    gap = np.max(np.abs(np.asarray(position, dtype=np.float64)
                        - np.asarray(waypoint, dtype=np.float64)))
    return bool(gap <= waypoint_tolerance + VISIT_SLACK_M)


class WorldMap:
    """Known obstacles, the graph over the waypoints, and the waypoints' cost maps.

    ``obstacles`` are the enlarged obstacles known now (terrain boxes included).
    Everything derived is rebuilt lazily after :meth:`add_obstacles`.
    """

    def __init__(
        self,
        waypoints: Mapping[str, ArrayLike],
        obstacles: Sequence[Polytope],
        *,
        floor_z: float | None = None,
        steiner_per_edge: int = 0,
        node_spacing: float | None = None,
        graph_walls: Sequence[Polytope] = (),
    ) -> None:
        self._ids = tuple(waypoints)
        self._walls = tuple(graph_walls)
        """Obstacles of the visibility graph only (the keep-in's outside)."""
        self._positions = np.array([np.asarray(waypoints[w], dtype=np.float64)
                                    for w in self._ids])
        self._obstacles: tuple[Polytope, ...] = tuple(obstacles)
        self._floor_z = floor_z
        self._steiner = steiner_per_edge
        self._node_spacing = node_spacing
        self.version = 0
        self._invalidate()

    @classmethod
    def of_scenario(cls, scenario: Scenario, *, steiner_per_edge: int = 0) -> WorldMap:
        """The scenario's waypoints and what is known at the start."""
        return cls({w.id: w.position for w in scenario.waypoints},
                   scenario.planning_obstacles(known_only=True),
                   floor_z=scenario.floor_z, steiner_per_edge=steiner_per_edge,
                   node_spacing=scenario.graph_node_spacing,
                   graph_walls=scenario.keep_in_walls())

    def _invalidate(self) -> None:
        self._set: ObstacleSet | None = None
        self._maps: dict[str, CostMapData] | None = None
        self._dist: FloatArray | None = None

    @property
    def obstacles(self) -> tuple[Polytope, ...]:
        return self._obstacles

    @property
    def obstacle_set(self) -> ObstacleSet:
        if self._set is None:
            self._set = ObstacleSet.of(self._obstacles)
        return self._set

    def knows(self, obstacle_id: str) -> bool:
        return any(o.id == obstacle_id for o in self._obstacles)

    def add_obstacles(self, new: Sequence[Polytope]) -> bool:
        """Include newly known obstacles; True (and a new version) when any was new."""
        fresh = [o for o in new if not self.knows(o.id)]
        if not fresh:
            return False
        self._obstacles = self._obstacles + tuple(fresh)
        self.version += 1
        self._invalidate()
        return True

    def position(self, waypoint_id: str) -> FloatArray:
        return np.asarray(self._positions[self._ids.index(waypoint_id)])

    def _derived(self) -> tuple[dict[str, CostMapData], FloatArray]:
        """Cost maps and waypoint distances for the current obstacles, built once per version."""
        if self._maps is None or self._dist is None:
            graph = build_visibility_graph(self._positions, self._obstacles + self._walls,
                                           floor_z=self._floor_z,
                                           steiner_per_edge=self._steiner,
                                           node_spacing=self._node_spacing)
            maps = cost_maps(graph, self._positions)
            self._maps = {w: CostMapData.of(m) for w, m in zip(self._ids, maps, strict=True)}
            dist, _ = graph.distances_from(list(range(len(self._ids))))
            self._dist = dist[:, : len(self._ids)]
        return self._maps, self._dist

    def prepare(self) -> None:
        """Build the visibility graph, every waypoint's cost map and the waypoint
        distances now (over terrain this takes seconds, which a first planning step
        could not spare)."""
        self._derived()

    def cost_map(self, waypoint_id: str) -> CostMapData:
        """The cost map of a waypoint for the obstacles known now (§4.5.1)."""
        return self._derived()[0][waypoint_id]

    def distance(self, a: str, b: str) -> float:
        """Shortest obstacle-free distance between two waypoints [m] (inf: none)."""
        return float(self._derived()[1][self._ids.index(a), self._ids.index(b)])


def newly_seen(unknown: Sequence[Polytope], position: ArrayLike, sensor_range: float,
               world: WorldMap) -> list[Polytope]:
    """Unknown obstacles that come within ``sensor_range`` of ``position`` and are not known.

    "Within range" uses ``max_f (A_f p - b_f) <= range``, a lower bound on the
    distance: near a corner an obstacle is seen up to ``√d`` times earlier.
    """
    p = np.asarray(position, dtype=np.float64)
    return [o for o in unknown
            if not world.knows(o.id) and o.signed_distance_bound(p) <= sensor_range]


def resample_plan(positions: ArrayLike, plan_t0: float, dt: float, t_now: float,
                  steps: int) -> FloatArray:
    """Another UAV's plan ``positions[k]`` at ``plan_t0 + k dt``, sampled at ``t_now + k dt``.

    Linear between samples; rows past the plan's end are left out, and before
    its start the first row is held. Returns ``(K, d)`` with ``K <= steps + 1``.
    """
    pos = np.asarray(positions, dtype=np.float64)
    ts = t_now + dt * np.arange(steps + 1)
    u = (ts - plan_t0) / dt
    keep = u <= (pos.shape[0] - 1) + 1e-9
    u = np.clip(u[keep], 0.0, pos.shape[0] - 1)
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, pos.shape[0] - 1)
    w = (u - i0)[:, None]
    return np.asarray((1.0 - w) * pos[i0] + w * pos[i1])


@dataclass(frozen=True)
class NavigatorSettings:
    """What a navigator needs besides its route: limits, step options (the budget
    ``options.budget_s`` included), separation, floor."""

    limits: VehicleLimits
    options: StepOptions
    d_sep: float = 0.0
    floor_z: float | None = None
    keep_in: KeepIn | None = None
    """The scenario's keep-in, shrunk by the safety margin."""

    @classmethod
    def of_scenario(cls, scenario: Scenario, uav_id: str, **option_overrides: object
                    ) -> NavigatorSettings:
        """The scenario's settings for ``uav_id``; ``option_overrides`` (e.g. ``budget_s``)
        replace step options."""
        v = scenario.vehicles[scenario.vehicle_index(uav_id)]
        return cls(VehicleLimits.of_vehicle(v, scenario.dim),
                   StepOptions.from_scenario(scenario, **option_overrides),
                   scenario.min_separation, scenario.floor_z,
                   None if (area := scenario.planning_keep_in()) is None else KeepIn.of(area))


class Navigator:
    """One UAV's remaining route, its warm start, and the step input it flies next."""

    def __init__(self, settings: NavigatorSettings, world: WorldMap,
                 route: Sequence[str] = ()) -> None:
        self.settings = settings
        self.world = world
        self._route: list[str] = list(route)
        self.warm: WarmStart | None = None
        self._warm_version = world.version

    @property
    def route(self) -> tuple[str, ...]:
        """Waypoints still to visit, in order."""
        return tuple(self._route)

    @property
    def done(self) -> bool:
        return not self._route

    def set_route(self, route: Sequence[str]) -> None:
        """A new assignment: fly ``route`` from here (the warm start is kept if it still fits)."""
        if list(route[:1]) != self._route[:1]:
            self.warm = None
        self._route = list(route)

    def step_input(self, position: ArrayLike, velocity: ArrayLike,
                   others: Sequence[OtherPlan] = ()) -> StepInput:
        """The planner step's input for the measured state (route must not be done)."""
        if not self._route:
            raise ValueError("route is done: nothing to plan")
        w1 = self._route[0]
        goals = [GoalSpec(self.world.position(w1), self.world.cost_map(w1))]
        route_distance = 0.0
        if len(self._route) > 1:
            w2 = self._route[1]
            goals.append(GoalSpec(self.world.position(w2), self.world.cost_map(w2)))
            d12 = self.world.distance(w1, w2)
            route_distance = d12 if np.isfinite(d12) else 0.0
        s = self.settings
        warm = self.warm if self._warm_version == self.world.version else None
        return StepInput(
            position=np.asarray(position, dtype=np.float64),
            velocity=np.asarray(velocity, dtype=np.float64),
            limits=s.limits, goals=tuple(goals), obstacles=self.world.obstacle_set,
            route_distance=route_distance, final=len(self._route) == 1, floor_z=s.floor_z,
            others=tuple(others), d_sep=s.d_sep, warm=warm, options=s.options,
            keep_in=s.keep_in,
        )

    def accept(self, inp: StepInput, result: StepResult) -> None:
        """Keep the step's result as the next warm start."""
        self.warm = result.warm_start(inp.obstacles.keys)
        self._warm_version = self.world.version

    def check_visit(self, position: ArrayLike) -> str | None:
        """Pop and return the next waypoint when ``position`` is within ε of it (∞-norm)."""
        if not self._route:
            return None
        w1 = self._route[0]
        if visit_reached(position, self.world.position(w1),
                         self.settings.options.waypoint_tolerance):
            self._route.pop(0)
            return w1
        return None
