"""Set-partitioning columns by Held-Karp dynamic programming (formulation.md §2, step 2).

For every UAV `p` and every waypoint subset `S` (bit mask, the empty set
included) the column holds the shortest flight time `c_j` over `S` from `p`'s
start, optionally back home. The DP is vectorised over all subsets of one size
at a time: `n² 2ⁿ` additions per table, in numpy.

Without return to start, one table serves every UAV: `h0[S, j]` is the shortest
path covering `S` that ends (by symmetry: starts) at `j`, and a UAV's cost is
`min_j d(start_p, j) + h0[S, j]`. With return, UAVs with the same start
distances share a table.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planner.assignment.problem import AssignmentInputError, AssignmentProblem

#: Beyond this many waypoints the 2^n tables are too large to be worth building.
MAX_ENUMERATION_WAYPOINTS = 16


@lru_cache(maxsize=8)
def _layers(n: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """For each subset size k = 2..n: (masks M, members J) with bit J set in M."""
    masks = np.arange(1 << n, dtype=np.int64)
    bits = (masks[:, None] >> np.arange(n)) & 1
    size = bits.sum(axis=1)
    m_idx, j_idx = np.nonzero(bits)
    out = []
    for k in range(2, n + 1):
        sel = size[m_idx] == k
        out.append((m_idx[sel], j_idx[sel]))
    return tuple(out)


def _held_karp(dist: np.ndarray, init: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """h[S, j]: shortest path covering S that ends at j ∈ S, starting with cost init[first].

    Returns (h, parent) where parent[S, j] is the waypoint before j (-1 for |S| = 1).
    """
    n = dist.shape[0]
    h = np.full((1 << n, n), np.inf)
    parent = np.full((1 << n, n), -1, dtype=np.int8)
    singles = np.arange(n)
    h[1 << singles, singles] = init
    for m_idx, j_idx in _layers(n):
        prev = m_idx ^ (1 << j_idx)
        cand = h[prev] + dist[:, j_idx].T
        arg = np.argmin(cand, axis=1)
        h[m_idx, j_idx] = cand[np.arange(arg.size), arg]
        parent[m_idx, j_idx] = arg
    return h, parent


def _walk_back(parent: np.ndarray, mask: int, last: int) -> list[int]:
    """Waypoints from `last` backwards to the first of the path stored in `parent`."""
    seq = [last]
    j = last
    while True:
        i = int(parent[mask, j])
        if i < 0:
            return seq
        mask ^= 1 << j
        j = i
        seq.append(j)


@dataclass(frozen=True)
class Columns:
    """All columns of one problem: `time[p, S]` [s], inf where infeasible."""

    problem: AssignmentProblem
    #: (n_uav, 2^n) shortest flight time [s] of UAV p over subset S (inf = infeasible:
    #: unreachable or beyond endurance). time[p, 0] = 0 (stay home).
    time: np.ndarray
    #: (n_uav, 2^n) distance [m] of the same routes (inf = unreachable).
    distance: np.ndarray
    #: The distances obey the triangle inequality, so dropping a waypoint from a
    #: column never makes it longer (shortest-path distances always do).
    metric: bool
    _end: np.ndarray  # (n_uav, 2^n) the waypoint the DP table's path ends at
    _table: tuple[int, ...]  # per UAV: index into _parents
    _parents: tuple[np.ndarray, ...]
    _forward: tuple[bool, ...]  # per table: True = path from the start (route = reversed walk)

    def route(self, p: int, mask: int) -> tuple[int, ...]:
        """Best visiting order of subset `mask` for UAV `p`."""
        if mask == 0:
            return ()
        t = self._table[p]
        seq = _walk_back(self._parents[t], int(mask), int(self._end[p, mask]))
        return tuple(reversed(seq)) if self._forward[t] else tuple(seq)

    def visit_times(self, p: int, mask: int) -> tuple[float, ...]:
        """T_ij: flight time [s] at which UAV p reaches each waypoint of column (p, mask)."""
        r = self.route(p, mask)
        if not r:
            return ()
        pr = self.problem
        legs = [pr.start_to_waypoint[p, r[0]]]
        legs += [pr.waypoint_to_waypoint[a, b] for a, b in itertools.pairwise(r)]
        return tuple(float(t) for t in np.cumsum(legs) / pr.speeds[p])


def build_columns(problem: AssignmentProblem) -> Columns:
    """Held-Karp columns for every UAV and subset (formulation.md §2, step 2)."""
    n, m = problem.n_wp, problem.n_uav
    if n > MAX_ENUMERATION_WAYPOINTS:
        raise AssignmentInputError(
            f"enumeration: {n} waypoints is beyond {MAX_ENUMERATION_WAYPOINTS}; "
            "use the scalable method"
        )
    size = 1 << n
    dist = np.empty((m, size))
    end = np.zeros((m, size), dtype=np.int8)
    tables: list[int] = []
    parents: list[np.ndarray] = []
    forward: list[bool] = []
    if n == 0:
        dist[:] = 0.0
    elif not problem.return_to_start:
        h0, parent = _held_karp(problem.waypoint_to_waypoint, np.zeros(n))
        parents.append(parent)
        forward.append(False)
        for p in range(m):
            total = h0 + problem.start_to_waypoint[p][None, :]
            end[p] = np.argmin(total, axis=1)
            dist[p] = total[np.arange(size), end[p]]
            tables.append(0)
    else:
        seen: dict[bytes, int] = {}
        back = problem.home_distance
        hs: list[np.ndarray] = []
        for p in range(m):
            key = problem.start_to_waypoint[p].tobytes() + back[:, p].tobytes()
            if key not in seen:
                h, parent = _held_karp(problem.waypoint_to_waypoint, problem.start_to_waypoint[p])
                seen[key] = len(parents)
                hs.append(h)
                parents.append(parent)
                forward.append(True)
            t = seen[key]
            total = hs[t] + back[:, p][None, :]
            end[p] = np.argmin(total, axis=1)
            dist[p] = total[np.arange(size), end[p]]
            tables.append(t)
    dist[:, 0] = 0.0
    time = dist / problem.speeds[:, None]
    time[time > problem.endurance_limits[:, None] * (1 + 1e-12)] = np.inf
    for arr in (time, dist, end):
        arr.setflags(write=False)
    return Columns(
        problem=problem,
        time=time,
        distance=dist,
        metric=is_metric(problem),
        _end=end,
        _table=tuple(tables) if n else (0,) * m,
        _parents=tuple(parents),
        _forward=tuple(forward),
    )


def is_metric(problem: AssignmentProblem, rtol: float = 1e-9) -> bool:
    """True when skipping a waypoint never lengthens a route (triangle inequality).

    Checked on waypoint legs, start legs and (with return) home legs.
    """
    w = problem.waypoint_to_waypoint
    if w.shape[0] == 0:
        return True
    scale = rtol * max(1.0, float(np.max(w[np.isfinite(w)], initial=0.0)))
    via = np.min(w[:, :, None] + w[None, :, :], axis=1)  # best i -> j -> k
    if np.any(w > via + scale):
        return False
    s = problem.start_to_waypoint
    if np.any(s > np.min(s[:, :, None] + w[None, :, :], axis=1) + scale):
        return False
    if problem.return_to_start:
        h = problem.back_distance  # (n_wp, n_uav)
        if np.any(h > np.min(w[:, :, None] + h[None, :, :], axis=1) + scale):
            return False
    return True
