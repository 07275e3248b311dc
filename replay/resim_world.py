"""The world a re-flown UAV knew, as the recording shows it (:mod:`replay.resim`)."""

from __future__ import annotations

import numpy as np

from planner.horizon import CostMapData, ObstacleSet, OtherPlan
from planner.navigator import WorldMap, resample_plan
from replay.replayer import RecordedSolve
from replay.resim_recording import TIME_EPS_S, RecordedMaps, WorldSpec


class RecordedWorld(WorldMap):
    """The world as the recording knew it: one recorded obstacle set, the recorded cost maps
    and route distances (computed like the flight did for what the recording never met)."""

    def __init__(self, spec: WorldSpec, obstacles: ObstacleSet, maps: RecordedMaps,
                 version: int) -> None:
        super().__init__(spec.waypoints, obstacles.polytopes, floor_z=spec.floor_z,
                         node_spacing=spec.node_spacing)
        self._recorded_set = obstacles
        self._recorded = maps
        self.version = version

    @property
    def obstacle_set(self) -> ObstacleSet:
        return self._recorded_set

    def cost_map(self, waypoint_id: str) -> CostMapData:
        key = (self._recorded_set.digest, self.position(waypoint_id).tobytes())
        found = self._recorded.cost_maps.get(key)
        return found if found is not None else super().cost_map(waypoint_id)

    def distance(self, a: str, b: str) -> float:
        key = (self._recorded_set.digest, self.position(a).tobytes(), self.position(b).tobytes())
        found = self._recorded.distances.get(key)
        return found if found is not None else super().distance(a, b)


def others_at(base: RecordedSolve, t: float) -> tuple[OtherPlan, ...]:
    """The other UAVs' horizons ``base`` saw, on the time grid of a step at ``t``."""
    if abs(base.t_s - t) <= TIME_EPS_S:
        return base.inp.others
    o = base.inp.options
    out = []
    for other in base.inp.others:
        q = resample_plan(other.positions, base.t_s, o.dt, t, o.horizon)
        if q.shape[0] < 2:  # its horizon ran out: it holds its last planned point
            q = np.repeat(other.positions[-1:], o.horizon + 1, axis=0)
        out.append(OtherPlan(other.id, q))
    return tuple(out)
