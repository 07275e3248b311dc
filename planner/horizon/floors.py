"""Far segments over terrain: a height floor in place of the terrain boxes' binaries.

Over a DEM the terrain boxes near a low-flying vehicle bring most of a 3D step's
binaries, and most of them sit on the far segments of the horizon, where the
search box of each sample is widest. Those segments matter to the plan's
cost-to-go but are never flown: the plan is made again one step later. For the
segments from ``exact_segments`` on, :func:`terrain_floors` replaces "outside
every terrain box" (formulation.md §1, a disjunction per box) by one convex bound:

    z_j, z_{j+1} >= F_j + δ,   F_j = the highest top of the terrain boxes whose
                               footprint meets the footprint of box_j ∪ box_{j+1}

where ``box_k`` is sample ``k``'s search box (reachable box cut to the search tube).
Both ends lie in their boxes, so the segment's footprint lies in the footprint of
their union, and the whole segment is above every terrain box it could meet: the
bound is conservative, never optimistic. Buildings (obstacles without the ground
flag) keep their binaries on every segment.

A segment keeps its exact binaries where the floor would empty its boxes, or where
its boxes come within the goal's tolerance of w1 and the floor would lift the plan
out of it (a waypoint low among hills would otherwise never be reached). The
floors only remove plans; when they leave none, :func:`planner.horizon.step.plan_step`
solves the exact model instead.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.horizon.reach import ReachBoxes, steps_near
from planner.horizon.types import ObstacleSet

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def terrain_floors(reach: ReachBoxes, obs: ObstacleSet, exact_segments: int,
                   goal: FloatArray, goal_tolerance: float, margin: float
                   ) -> tuple[ReachBoxes, BoolArray]:
    """``reach`` with the floors of the far segments as lower ``z`` bounds, and which
    segments (``0 .. N-1``) got a floor (they need no terrain binaries).

    ``goal``, ``goal_tolerance``: w1 and the ∞-norm distance within which the plan
    reaches it; segments whose boxes come that close stay exact.
    ``margin``: δ, the clearance planned samples keep beyond an obstacle's face.
    """
    n = reach.p_lo.shape[0] - 1
    floored = np.zeros(n, dtype=bool)
    ground = np.flatnonzero(obs.ground) if len(obs) else np.zeros(0, dtype=np.int64)
    first = max(int(exact_segments), 1)  # segment 0 starts at p_0: always exact
    if ground.size == 0 or first >= n:
        return reach, floored
    g_lo = obs.lo[ground, :2]
    g_hi = obs.hi[ground, :2]
    g_top = obs.hi[ground, 2]
    p_lo = reach.p_lo.copy()
    hi_z = reach.p_hi[:, 2]
    at_goal = steps_near(reach, goal, goal_tolerance)
    near_goal = at_goal[:-1] | at_goal[1:]
    for j in range(first, n):
        lo = np.minimum(reach.p_lo[j, :2], reach.p_lo[j + 1, :2]) - margin
        hi = np.maximum(reach.p_hi[j, :2], reach.p_hi[j + 1, :2]) + margin
        under = np.all((lo < g_hi - EPS) & (hi > g_lo + EPS), axis=1)
        if not under.any():
            floored[j] = True  # no terrain box under this segment: nothing to avoid
            continue
        z_floor = float(np.max(g_top[under])) + margin
        if z_floor > min(hi_z[j], hi_z[j + 1]):
            continue
        if near_goal[j] and z_floor > goal[2] + goal_tolerance:
            continue  # the floor would lift the plan out of w1's tolerance box
        floored[j] = True
        p_lo[j, 2] = max(p_lo[j, 2], z_floor)
        p_lo[j + 1, 2] = max(p_lo[j + 1, 2], z_floor)
    return ReachBoxes(p_lo, reach.p_hi, reach.v_lo, reach.v_hi, reach.empty), floored
