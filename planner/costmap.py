"""Cost maps: distance to a goal from every obstacle vertex (paper §4.5.1, formulation.md §3).

The trajectory planner ends each horizon with a straight, free line to one
cost point ``x_i`` and adds that point's cost ``c_i``, the shortest
visibility-graph distance from ``x_i`` to the goal. One Dijkstra from the goal
gives every ``c_i``; the map is then reused at every step until the goal
changes, or rebuilt (cheaply, see :func:`planner.visibility.add_obstacles`)
when a new obstacle becomes known.

A :class:`CostMap` is plain data with a content ``digest`` (hex SHA-256 of its
arrays), so a recorded solve can name the map it used and a replay can check
it has the same one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike
from scipy.sparse.csgraph import dijkstra

from planner.geometry import FloatArray, Polytope
from planner.visibility import VisibilityError, VisibilityGraph, build_visibility_graph

_DIGEST_TAG = b"skein.costmap.v1"


def _frozen(a: ArrayLike, ndim: int) -> FloatArray:
    arr = np.array(a, dtype=np.float64, order="C")
    if arr.ndim != ndim:
        raise VisibilityError(f"cost map array must be {ndim}-D, got shape {arr.shape}")
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class CostMap:
    """Cost points of one goal: ``points[0]`` is the goal itself (cost 0), then the
    reachable obstacle vertices (and Steiner / floor points); ``costs[i]`` is the
    shortest graph distance in metres from ``points[i]`` to the goal.

    Two maps are equal when their digests are.
    """

    goal: FloatArray
    points: FloatArray
    costs: FloatArray
    digest: str = field(init=False)

    def __post_init__(self) -> None:
        goal = _frozen(self.goal, 1)
        points = _frozen(self.points, 2)
        costs = _frozen(self.costs, 1)
        if points.shape[0] != costs.shape[0] or (points.size and points.shape[1] != goal.size):
            raise VisibilityError(f"cost map shapes disagree: goal {goal.shape}, points "
                                  f"{points.shape}, costs {costs.shape}")
        if not (np.all(np.isfinite(points)) and np.all(np.isfinite(costs))):
            raise VisibilityError("cost map holds NaN or infinite values")
        object.__setattr__(self, "goal", goal)
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "costs", costs)
        h = hashlib.sha256(_DIGEST_TAG)
        h.update(np.array(points.shape, dtype="<i8").tobytes())
        for arr in (goal, points, costs):
            h.update(arr.astype("<f8").tobytes())
        object.__setattr__(self, "digest", h.hexdigest())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CostMap) and other.digest == self.digest

    def __hash__(self) -> int:
        return hash(self.digest)

    def __len__(self) -> int:
        return int(self.costs.shape[0])


def cost_map(
    source: VisibilityGraph | Sequence[Polytope],
    goal: ArrayLike,
    *,
    floor_z: float | None = None,
    steiner_per_edge: int = 0,
    node_spacing: float | None = None,
) -> CostMap:
    """The cost map of ``goal`` over a graph, or over a list of (enlarged) obstacles.

    The keyword options are used only when ``source`` is an obstacle list
    (a graph carries its own).
    """
    g = np.asarray(goal, dtype=np.float64)
    if isinstance(source, VisibilityGraph):
        return cost_maps(source, [g])[0]
    graph = build_visibility_graph(g[None, :], source, floor_z=floor_z,
                                   steiner_per_edge=steiner_per_edge, node_spacing=node_spacing)
    return cost_maps(graph, [g])[0]


def cost_maps(graph: VisibilityGraph, goals: Sequence[ArrayLike] | FloatArray) -> list[CostMap]:
    """Cost maps of several goals on one graph (one multi-source Dijkstra).

    A goal that is a node of the graph (e.g. a waypoint given to it) is used as
    is; any other goal is joined to the nodes it sees first.
    """
    goal_arr = np.array(goals, dtype=np.float64).reshape(-1, graph.dim)
    if not np.all(np.isfinite(goal_arr)):
        raise VisibilityError("cost map goal contains NaN or infinite values")
    index = []
    extra: list[FloatArray] = []
    for g in goal_arr:
        hits = np.nonzero(np.all(graph.nodes == g, axis=1))[0]
        if hits.size:
            index.append(int(hits[0]))
        else:
            index.append(graph.n_nodes + len(extra))
            extra.append(g)
    adjacency = graph.adjacency if not extra else _with_extra_nodes(graph, np.array(extra))
    dist = np.asarray(dijkstra(adjacency, directed=False, indices=index), dtype=np.float64)
    dist = dist.reshape(len(index), -1)
    out = []
    features = np.arange(graph.n_fixed, graph.n_nodes)
    for row, g in zip(dist, goal_arr, strict=True):
        sel = features[np.isfinite(row[features])]
        points = np.vstack([g[None, :], graph.nodes[sel]])
        costs = np.concatenate([[0.0], row[sel]])
        out.append(CostMap(g.copy(), points, costs))
    return out


def _with_extra_nodes(graph: VisibilityGraph, extra: FloatArray) -> sp.csr_matrix:
    """The adjacency with ``extra`` points appended as nodes, joined to every node they see
    (and to each other when they see each other)."""
    n = graph.n_nodes
    m = extra.shape[0]
    all_nodes = np.vstack([graph.nodes, extra])
    ii = np.repeat(np.arange(n, n + m), n + m)
    jj = np.tile(np.arange(n + m), m)
    take = (jj < n) | (jj > ii)
    ii, jj = ii[take], jj[take]
    free = graph.segments_free(all_nodes[ii], all_nodes[jj])
    ii, jj = ii[free], jj[free]
    w = np.linalg.norm(all_nodes[ii] - all_nodes[jj], axis=1)
    coo = graph.adjacency.tocoo()
    rows = np.concatenate([coo.row, ii, jj])
    cols = np.concatenate([coo.col, jj, ii])
    data = np.concatenate([coo.data, w, w])
    return sp.csr_matrix((data, (rows, cols)), shape=(n + m, n + m))
