"""Visibility graphs and shortest distances between starts and waypoints (paper §3.2).

Nodes are the given points (UAV starts, waypoints) followed by the vertices of
the obstacles, which the caller passes in already enlarged. An edge joins two
nodes whose segment enters no obstacle's interior (touching and sliding along
faces is allowed); its weight is the Euclidean length. Dijkstra on this graph
gives the travel distances of the task assignment (formulation.md §2) and the
cost maps of the trajectory planner (§3, :mod:`planner.costmap`).

2D: the graph over polygon vertices holds every shortest path exactly. 3D:
shortest paths bend on obstacle *edges*, not only at vertices, so the vertex
graph is an upper bound; ``steiner_per_edge`` points on every edge tighten it.

Terrain (many boxes sharing faces) needs three more things, all here:

* Obstacles that touch leave no gap between them: a segment lying in the
  common face of two boxes enters neither interior, yet passes through solid
  ground. Every free segment that runs along some obstacle's boundary is
  tested again, shifted by a tiny offset (``1e-6`` of the scene size) towards
  each of the ``2^d`` orthants; it is rejected when *every* shifted copy enters
  some interior (then it lies inside the union of the obstacles; a segment in
  free space always has a free side).
* Vertex nodes are dropped when strictly inside another obstacle, below the
  floor, or hidden inside the union of the obstacles; with ``prune`` (default)
  also box vertices that are no corner of the union -- flat spots and edge
  points where merged boxes meet, concave corners -- where no shortest path
  bends. The node set then depends on the union, not on how it was cut into
  boxes. In 3D with a floor (``z >= floor_z``) the points where obstacle edges
  cross the floor are added: paths that hug the floor bend around the feet of
  hills there. ``node_spacing`` thins the vertex nodes further to one per
  cube of that side, for fine terrain (an upper bound still: fewer nodes only
  lengthen paths, no edge becomes unsafe).
* Speed: all pairs are tested in vectorised batches; a bounding-box tree
  (:class:`ObstacleTree`) finds the obstacles a segment may meet, and in 3D a
  plan-view raster of boxes standing below every node (:class:`SolidRaster`)
  rejects most segments through the ground from a few samples, before the
  exact test. ``bench/visibility.py`` measures it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import dijkstra

from planner.geometry import EPS, FloatArray, Polytope

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

PAIR_BATCH = 262_144
"""Candidate segments tested at once (bounds the memory of the vectorised tests)."""

_SHIFT_RATIOS = np.array([1.0, 0.7548776662466927, 0.5698402909980532])
"""Unequal shift components (powers of the plastic number), so that no face normal
in common use is orthogonal to a shift direction."""


class VisibilityError(ValueError):
    """Inputs a visibility graph cannot be built from (shapes, dimensions, NaN)."""


# --------------------------------------------------------------------------------------
# Bounding-volume hierarchy over the obstacles: vectorised segment and point queries.


@dataclass(frozen=True, eq=False)
class ObstacleTree:
    """A bounding-box tree over obstacles for batched "does this segment enter any interior".

    Each query walks the tree with the whole batch of segments at once; a
    segment leaves the batch as soon as one obstacle blocks it.
    """

    obstacles: tuple[Polytope, ...]
    node_lo: FloatArray
    node_hi: FloatArray
    children: tuple[tuple[int, int], ...]  # (-1, -1) for a leaf
    leaf_items: tuple[tuple[int, ...], ...]

    @staticmethod
    def build(obstacles: Sequence[Polytope], leaf_size: int = 8) -> ObstacleTree:
        obs = tuple(obstacles)
        dims = {o.dim for o in obs}
        if len(dims) > 1:
            raise VisibilityError(f"obstacles mix dimensions {sorted(dims)}")
        d = dims.pop() if dims else 2
        lo = np.array([o.lo for o in obs]).reshape(-1, d)
        hi = np.array([o.hi for o in obs]).reshape(-1, d)
        node_lo: list[FloatArray] = []
        node_hi: list[FloatArray] = []
        children: list[tuple[int, int]] = []
        leaves: list[tuple[int, ...]] = []

        def make(items: IntArray) -> int:
            k = len(node_lo)
            node_lo.append(lo[items].min(axis=0) if items.size else np.zeros(d))
            node_hi.append(hi[items].max(axis=0) if items.size else np.zeros(d))
            children.append((-1, -1))
            leaves.append(())
            if items.size <= leaf_size:
                leaves[k] = tuple(int(i) for i in items)
                return k
            centres = 0.5 * (lo[items] + hi[items])
            axis = int(np.argmax(np.ptp(centres, axis=0)))
            order = items[np.argsort(centres[:, axis], kind="stable")]
            half = order.size // 2
            left = make(order[:half])
            right = make(order[half:])
            children[k] = (left, right)
            return k

        make(np.arange(len(obs), dtype=np.int64))
        return ObstacleTree(obs, np.array(node_lo), np.array(node_hi), tuple(children),
                            tuple(leaves))

    def segments_blocked(self, p: FloatArray, q: FloatArray, *, tol: float = EPS) -> BoolArray:
        """For ``(n, d)`` ends ``p``, ``q``: True where the segment enters an obstacle interior."""
        return self.segments_blocked_touching(p, q, tol=tol)[0]

    def segments_blocked_touching(
        self, p: FloatArray, q: FloatArray, *, tol: float = EPS, touch_len: float = 0.0
    ) -> tuple[BoolArray, BoolArray]:
        """Like :meth:`segments_blocked`, and for the free segments whether they run within
        ``tol`` of some obstacle's boundary over more than ``touch_len`` metres (only those
        can lie in a face shared by two obstacles)."""
        n = p.shape[0]
        blocked = np.zeros(n, dtype=bool)
        touched = np.zeros(n, dtype=bool)
        if n == 0 or not self.obstacles:
            return blocked, touched
        d = p.shape[1]
        pt = np.ascontiguousarray(p.T)
        with np.errstate(divide="ignore"):
            inv = np.ascontiguousarray(1.0 / (q - p).T)
        stack: list[tuple[int, IntArray]] = [(0, np.arange(n, dtype=np.int64))]
        while stack:
            node, idx = stack.pop()
            idx = idx[~blocked[idx]]
            if idx.size == 0:
                continue
            idx = idx[_slab_overlap(pt, inv, idx, self.node_lo[node], self.node_hi[node], d)]
            if idx.size == 0:
                continue
            left, right = self.children[node]
            if left >= 0:
                stack.append((right, idx))
                stack.append((left, idx))
                continue
            boxes, others = self._leaf_split[node]
            if boxes.size:
                hit, touch = _boxes_hit_touch(p[idx], q[idx], self._lo[boxes], self._hi[boxes],
                                              tol, max(tol, touch_len))
                blocked[idx[hit]] = True
                touched[idx[touch]] = True
            for k in others:
                sub = idx[~blocked[idx]]
                if sub.size:
                    o = self.obstacles[k]
                    sub = sub[_slab_overlap(pt, inv, sub, o.lo, o.hi, d)]
                    hit1 = o.segments_hit_interior(p[sub], q[sub], tol=tol)
                    blocked[sub[hit1]] = True
                    # Conservative: any contact with a general polytope counts.
                    touched[sub[o.segments_hit_interior(p[sub], q[sub], tol=-tol)]] = True
        touched &= ~blocked
        return blocked, touched

    @cached_property
    def _lo(self) -> FloatArray:
        d = self.node_lo.shape[1]
        return np.array([o.lo for o in self.obstacles]).reshape(-1, d)

    @cached_property
    def _hi(self) -> FloatArray:
        d = self.node_lo.shape[1]
        return np.array([o.hi for o in self.obstacles]).reshape(-1, d)

    @cached_property
    def _leaf_split(self) -> tuple[tuple[IntArray, tuple[int, ...]], ...]:
        """Per tree node: its box obstacles (tested together) and its other polytopes."""
        out = []
        for items in self.leaf_items:
            boxes = np.array([k for k in items if self.obstacles[k].is_box], dtype=np.int64)
            others = tuple(k for k in items if not self.obstacles[k].is_box)
            out.append((boxes, others))
        return tuple(out)

    def points_inside(self, points: FloatArray, *, tol: float = EPS) -> BoolArray:
        """True where a point lies strictly inside some obstacle (deeper than ``tol``)."""
        return self.segments_blocked(points, points, tol=tol)

    def near_non_box(self, points: FloatArray, radius: float) -> BoolArray:
        """True where a point is within ``radius`` of the bounding box of a non-box obstacle."""
        out = np.zeros(points.shape[0], dtype=bool)
        for o in self.obstacles:
            if not o.is_box:
                out |= np.all((points >= o.lo - radius) & (points <= o.hi + radius), axis=1)
        return out


def _boxes_hit_touch(
    p: FloatArray, q: FloatArray, lo: FloatArray, hi: FloatArray, tol: float, touch_len: float
) -> tuple[BoolArray, BoolArray]:
    """Segments ``(k, d)`` against boxes ``(m, d)``: which segments enter some box interior
    (the Cyrus-Beck test of :meth:`planner.geometry.Polytope.segments_hit_interior`, for
    boxes) and which stay within ``tol`` of some box for more than ``touch_len`` metres
    without entering any."""
    k, d = p.shape
    m = lo.shape[0]
    delta = q - p
    seg_len = np.sqrt(np.einsum("ij,ij->i", delta, delta))
    # (m, k) layout: the long axis innermost.
    t_in_lo = np.zeros((m, k))
    t_in_hi = np.ones((m, k))
    t_cl_lo = np.zeros((m, k))
    t_cl_hi = np.ones((m, k))
    with np.errstate(divide="ignore", invalid="ignore"):
        for a in range(d):
            pa = p[:, a]
            inv = 1.0 / delta[:, a]
            lo_a = lo[:, a, None] - pa
            hi_a = hi[:, a, None] - pa
            t1 = (lo_a + tol) * inv
            t2 = (hi_a - tol) * inv
            np.maximum(t_in_lo, np.fmin(t1, t2), out=t_in_lo)
            np.minimum(t_in_hi, np.fmax(t1, t2), out=t_in_hi)
            t1 = (lo_a - tol) * inv
            t2 = (hi_a + tol) * inv
            np.maximum(t_cl_lo, np.fmin(t1, t2), out=t_cl_lo)
            np.minimum(t_cl_hi, np.fmax(t1, t2), out=t_cl_hi)
    safe_len = np.maximum(seg_len, 1e-300)
    min_len = np.where(seg_len > 0.0, tol / safe_len, 0.0)
    touch_t = np.where(seg_len > 0.0, touch_len / safe_len, 0.0)
    hit = np.any(t_in_hi - t_in_lo > min_len, axis=0)
    touch = np.any(t_cl_hi - t_cl_lo > touch_t, axis=0) & ~hit
    return hit, touch


def _slab_overlap(
    pt: FloatArray, inv: FloatArray, idx: IntArray, lo: FloatArray, hi: FloatArray, d: int,
    pad: float = 1e-6,
) -> BoolArray:
    """Closed overlap of segments ``idx`` with the box ``[lo, hi]`` padded by ``pad``.

    ``pt``/``inv`` are ``(d, n)``: start points and inverse directions per axis. A
    conservative prefilter only (the exact test follows).
    """
    t_lo = np.zeros(idx.size)
    t_hi = np.ones(idx.size)
    with np.errstate(invalid="ignore"):
        for a in range(d):
            pa = pt[a][idx]
            ia = inv[a][idx]
            t1 = (lo[a] - pad - pa) * ia
            t2 = (hi[a] + pad - pa) * ia
            np.maximum(t_lo, np.fmin(t1, t2), out=t_lo)
            np.minimum(t_hi, np.fmax(t1, t2), out=t_hi)
    return np.asarray(t_lo <= t_hi)


@dataclass(frozen=True, eq=False)
class SolidRaster:
    """Plan-view raster of heights up to which a single box is solid (3D prefilter).

    ``top[iy, ix]`` is the highest top among the boxes that cover the whole
    cell and start below ``z_below`` (``-inf`` if none). A segment point at
    ``z >= z_below`` strictly inside a cell, more than ``2 tol`` below
    ``top`` and from the cell's sides, is strictly inside that box: the
    segment is blocked, whatever the exact test would find elsewhere.
    """

    origin: FloatArray
    cell: float
    top: FloatArray
    z_below: float

    @staticmethod
    def build(obstacles: Sequence[Polytope], z_below: float,
              max_cells: int = 1 << 20) -> SolidRaster | None:
        boxes = [o for o in obstacles
                 if o.is_box and o.dim == 3 and o.lo[2] < z_below - 1e-6]
        if not boxes:
            return None
        lo = np.array([o.lo[:2] for o in boxes])
        hi = np.array([o.hi[:2] for o in boxes])
        extent = hi.max(axis=0) - lo.min(axis=0)
        cell = 0.25 * float(np.median(np.min(hi - lo, axis=1)))
        cell = max(cell, float(np.sqrt(extent[0] * extent[1] / max_cells)))
        origin = lo.min(axis=0)
        shape = np.ceil(extent / cell).astype(np.int64) + 1
        top = np.full((int(shape[1]), int(shape[0])), -np.inf)
        first = np.ceil((lo - origin) / cell).astype(np.int64)
        last = np.floor((hi - origin) / cell).astype(np.int64)  # exclusive
        for k, o in enumerate(boxes):
            (ix0, iy0), (ix1, iy1) = first[k], last[k]
            if ix1 > ix0 and iy1 > iy0:
                view = top[iy0:iy1, ix0:ix1]
                np.maximum(view, o.hi[2], out=view)
        return SolidRaster(origin, cell, top, z_below)

    def blocked(self, p: FloatArray, q: FloatArray, n_samples: int = 16,
                tol: float = EPS) -> BoolArray:
        """True where some of ``n_samples`` points along the segment is provably blocked."""
        out = np.zeros(p.shape[0], dtype=bool)
        ny, nx = self.top.shape
        margin = 2.0 * tol / self.cell
        for k in range(n_samples):
            t = (k + 0.5) / n_samples
            x = p[:, 0] + t * (q[:, 0] - p[:, 0])
            y = p[:, 1] + t * (q[:, 1] - p[:, 1])
            z = p[:, 2] + t * (q[:, 2] - p[:, 2])
            u = (x - self.origin[0]) / self.cell
            v = (y - self.origin[1]) / self.cell
            iu = np.floor(u)
            iv = np.floor(v)
            fu = u - iu
            fv = v - iv
            inside = (iu >= 0) & (iu < nx) & (iv >= 0) & (iv < ny)
            inside &= (fu > margin) & (fu < 1.0 - margin) & (fv > margin) & (fv < 1.0 - margin)
            iu_c = np.clip(iu, 0, nx - 1).astype(np.int64)
            iv_c = np.clip(iv, 0, ny - 1).astype(np.int64)
            out |= inside & (z < self.top[iv_c, iu_c] - 2.0 * tol) & (z >= self.z_below)
        return out


# --------------------------------------------------------------------------------------
# Candidate vertex nodes.


def _edge_segments(obstacles: Sequence[Polytope]) -> tuple[FloatArray, FloatArray]:
    """Both ends ``(e, d)`` of every edge of every obstacle (boxes vectorised together)."""
    a_parts, b_parts = [], []
    by_shape: dict[tuple[int, int], list[Polytope]] = {}
    for o in obstacles:
        if o.is_box:
            by_shape.setdefault(o.vertices.shape, []).append(o)
        else:
            e = np.array(o.edges(), dtype=np.int64).reshape(-1, 2)
            a_parts.append(o.vertices[e[:, 0]])
            b_parts.append(o.vertices[e[:, 1]])
    for group in by_shape.values():
        v = np.stack([o.vertices for o in group])  # (m, 2^d, d)
        diff = np.count_nonzero(v[:, :, None, :] != v[:, None, :, :], axis=3)
        k, i, j = np.nonzero(np.triu(np.ones(diff.shape[1:], dtype=bool), 1)[None] & (diff == 1))
        a_parts.append(v[k, i])
        b_parts.append(v[k, j])
    d = obstacles[0].dim if obstacles else 2
    if not a_parts:
        return np.zeros((0, d)), np.zeros((0, d))
    return np.concatenate(a_parts), np.concatenate(b_parts)


def _edge_features(
    obstacles: Sequence[Polytope], floor_z: float | None, steiner_per_edge: int,
    floor_crossings: bool,
) -> tuple[list[FloatArray], list[FloatArray]]:
    """The points where edges cross the floor, and Steiner points along every edge."""
    out: list[FloatArray] = []
    steiner: list[FloatArray] = []
    if not obstacles:
        return out, steiner
    a, b = _edge_segments(obstacles)
    if floor_z is not None and a.shape[1] == 3:
        za, zb = a[:, 2], b[:, 2]
        keep = (za >= floor_z) | (zb >= floor_z)
        a, b, za, zb = a[keep], b[keep], za[keep], zb[keep]
        cross = (za < floor_z) != (zb < floor_z)
        if np.any(cross):
            t = (floor_z - za[cross]) / (zb[cross] - za[cross])
            c = a[cross] + t[:, None] * (b[cross] - a[cross])
            c[:, 2] = floor_z
            # Clip each crossing edge to its part above the floor before subdividing it.
            below_a = za[cross] < floor_z
            a_c, b_c = a[cross], b[cross]
            a_c[below_a] = c[below_a]
            b_c[~below_a] = c[~below_a]
            a[cross], b[cross] = a_c, b_c
            if floor_crossings:
                out.append(c)
    if steiner_per_edge > 0 and a.shape[0]:
        fractions = np.arange(1, steiner_per_edge + 1) / (steiner_per_edge + 1)
        pts = a[:, None, :] + fractions[None, :, None] * (b - a)[:, None, :]
        steiner.append(pts.reshape(-1, a.shape[1]))
    return out, steiner


def _dedupe(points: FloatArray, scale: float) -> IntArray:
    """Indices of the first occurrence of each distinct point (up to ``1e-9 * scale``)."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.round(points / (1e-9 * scale)).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


def _orthant_shifts(d: int, delta: float) -> FloatArray:
    signs = np.array(np.meshgrid(*[[1.0, -1.0]] * d, indexing="ij")).reshape(d, -1).T
    return np.asarray(signs * _SHIFT_RATIOS[:d] * delta)


def _useful_corner(occupied: BoolArray, d: int) -> BoolArray:
    """From orthant occupancy ``(n, 2^d)``: does the point lie on a convex edge/corner?

    2D: one occupied quadrant (a convex corner) or two opposite (a pinch).
    3D: for some half-axis, the four octants on that side hold one occupied
    octant (a convex edge runs that way) or two opposite ones.
    """
    signs = np.array(np.meshgrid(*[[1, -1]] * d, indexing="ij")).reshape(d, -1).T
    if d == 2:
        count = occupied.sum(axis=1)
        opposite = (occupied[:, 0] & occupied[:, 3] & ~occupied[:, 1] & ~occupied[:, 2]) | (
            occupied[:, 1] & occupied[:, 2] & ~occupied[:, 0] & ~occupied[:, 3])
        return np.asarray((count == 1) | opposite)
    useful = np.zeros(occupied.shape[0], dtype=bool)
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for side in (1, -1):
            cols = np.nonzero(signs[:, axis] == side)[0]  # four octants on this side
            sub = occupied[:, cols]
            count = sub.sum(axis=1)
            s = signs[cols][:, others]
            opp_pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)
                         if np.all(s[i] == -s[j])]
            opposite = np.zeros_like(useful)
            for i, j in opp_pairs:
                opposite |= (count == 2) & sub[:, i] & sub[:, j]
            useful |= (count == 1) | opposite
    return useful


def _thin(cand: FloatArray, kind: IntArray, occupied: BoolArray, spacing: float) -> BoolArray:
    """Keep one vertex or floor node per cube of side ``spacing`` (Steiner points all kept).

    Within a cube the node with the fewest occupied orthants (the sharpest convex
    corner) wins, then the lowest, then the first: deterministic.
    """
    keep: BoolArray = kind == 2
    pick = np.nonzero(~keep)[0]
    if pick.size == 0:
        return keep
    pts = cand[pick]
    keys = np.floor((pts - pts.min(axis=0)) / spacing).astype(np.int64)
    rank = np.lexsort((pick, pts[:, -1], occupied[pick].sum(axis=1)))
    _, first = np.unique(keys[rank], axis=0, return_index=True)
    keep[pick[rank[first]]] = True
    return keep


def _along_an_edge(occupied: BoolArray, d: int) -> BoolArray:
    """True where the orthant occupancy is the same on both sides along some axis: the
    point lies inside an edge or face of the union, not at a corner."""
    signs = np.array(np.meshgrid(*[[1, -1]] * d, indexing="ij")).reshape(d, -1).T
    out = np.zeros(occupied.shape[0], dtype=bool)
    for axis in range(d):
        flipped = signs.copy()
        flipped[:, axis] *= -1
        # Column of the orthant mirrored across this axis.
        mirror = [int(np.nonzero(np.all(signs == f, axis=1))[0][0]) for f in flipped]
        out |= np.all(occupied == occupied[:, mirror], axis=1)
    return out


# --------------------------------------------------------------------------------------
# The graph.


@dataclass(frozen=True)
class GraphOptions:
    """How the graph's nodes are chosen (see :func:`build_visibility_graph`)."""

    floor_z: float | None = None
    steiner_per_edge: int = 0
    prune: bool = True
    floor_crossings: bool = True
    node_spacing: float | None = None


@dataclass(frozen=True, eq=False)
class VisibilityGraph:
    """Nodes ``(n, d)``: the ``n_fixed`` given points first, then obstacle features.

    ``adjacency`` is a symmetric CSR matrix of edge lengths (an explicit 0 is an
    edge between coinciding points). Of the nodes after the fixed ones, the first
    ``n_vertex`` are obstacle vertices, the rest Steiner and floor-crossing points.
    """

    nodes: FloatArray
    n_fixed: int
    n_vertex: int
    adjacency: sp.csr_matrix
    obstacles: tuple[Polytope, ...]
    options: GraphOptions
    tree: ObstacleTree = field(repr=False)
    shift: float = field(repr=False, default=0.0)

    @property
    def dim(self) -> int:
        return int(self.nodes.shape[1])

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.adjacency.nnz // 2)

    @property
    def floor_z(self) -> float | None:
        return self.options.floor_z

    @property
    def fixed_points(self) -> FloatArray:
        return np.asarray(self.nodes[: self.n_fixed])

    def edges(self) -> tuple[IntArray, IntArray]:
        """Index arrays ``(i, j)`` with ``i < j`` of every edge."""
        coo = sp.triu(self.adjacency, k=1).tocoo()
        return coo.row.astype(np.int64), coo.col.astype(np.int64)

    def distances_from(self, sources: Sequence[int]) -> tuple[FloatArray, IntArray]:
        """Dijkstra from each source: distances ``(k, n)`` (inf if unreachable), predecessors."""
        dist, pred = dijkstra(self.adjacency, directed=False, indices=list(sources),
                              return_predecessors=True)
        return (np.asarray(dist, dtype=np.float64).reshape(len(sources), -1),
                np.asarray(pred, dtype=np.int64).reshape(len(sources), -1))

    def shortest_path(self, i: int, j: int) -> list[int]:
        """Node indices of a shortest path from ``i`` to ``j``; empty when unreachable."""
        _, pred = self.distances_from([i])
        return path_from_predecessors(pred[0], i, j)

    def segments_free(self, p: ArrayLike, q: ArrayLike) -> BoolArray:
        """Edge test of this graph for arbitrary segments ``(n, d)``: True where free."""
        p_a = np.asarray(p, dtype=np.float64).reshape(-1, self.dim)
        q_a = np.asarray(q, dtype=np.float64).reshape(-1, self.dim)
        if p_a.shape != q_a.shape:
            raise VisibilityError(f"segment ends disagree in shape: {p_a.shape} vs {q_a.shape}")
        out = np.empty(p_a.shape[0], dtype=bool)
        for start in range(0, p_a.shape[0], PAIR_BATCH):
            sl = slice(start, start + PAIR_BATCH)
            out[sl] = _free_segments(p_a[sl], q_a[sl], self.tree, self._raster, self.shift)
        return out

    @cached_property
    def _raster(self) -> SolidRaster | None:
        return _raster_for(self.nodes, self.tree)

    def with_obstacles(self, obstacles: Sequence[Polytope]) -> VisibilityGraph:
        """The graph rebuilt from scratch over the same given points for a new obstacle list."""
        return build_visibility_graph(self.fixed_points, obstacles, **_option_kwargs(self.options))


def _option_kwargs(o: GraphOptions) -> dict[str, Any]:
    return {"floor_z": o.floor_z, "steiner_per_edge": o.steiner_per_edge, "prune": o.prune,
            "floor_crossings": o.floor_crossings, "node_spacing": o.node_spacing}


def path_from_predecessors(pred: IntArray, i: int, j: int) -> list[int]:
    """Walk a Dijkstra predecessor row (from source ``i``) back from ``j``."""
    if i == j:
        return [i]
    if pred[j] < 0:
        return []
    path = [j]
    while path[-1] != i:
        path.append(int(pred[path[-1]]))
    return path[::-1]


def build_visibility_graph(
    points: ArrayLike,
    obstacles: Sequence[Polytope],
    *,
    floor_z: float | None = None,
    steiner_per_edge: int = 0,
    prune: bool = True,
    floor_crossings: bool = True,
    node_spacing: float | None = None,
) -> VisibilityGraph:
    """The visibility graph over ``points`` (kept first, in order) and obstacle vertices.

    ``obstacles`` are used as given (enlarge them first). ``floor_z`` (3D
    only): nodes below it are dropped; with ``floor_crossings`` the points
    where obstacle edges cross it are added. ``steiner_per_edge``: points
    subdividing every obstacle edge. ``prune``: drop box vertices that are no
    convex corner of the union of the obstacles (never changes a 2D distance).
    ``node_spacing`` (m): keep at most one vertex or floor node per cube of
    that side -- an upper bound still, far fewer nodes on fine terrain.
    """
    pts = np.array(points, dtype=np.float64)
    obs = tuple(obstacles)
    if pts.ndim == 1 and pts.size == 0:
        pts = pts.reshape(0, obs[0].dim if obs else 2)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise VisibilityError(f"points must be an (n, 2) or (n, 3) array, got shape {pts.shape}")
    d = pts.shape[1]
    if not np.all(np.isfinite(pts)):
        raise VisibilityError("points contain NaN or infinite values")
    for o in obs:
        if o.dim != d:
            raise VisibilityError(f"obstacle {o.id or '?'} is {o.dim}D but the points are {d}D")
    if steiner_per_edge < 0:
        raise VisibilityError(f"steiner_per_edge must be >= 0, got {steiner_per_edge}")
    if floor_z is not None and (d != 3 or not np.isfinite(floor_z)):
        raise VisibilityError(f"floor_z must be finite and is only meaningful in 3D, "
                              f"got {floor_z} in {d}D")
    if node_spacing is not None and not (np.isfinite(node_spacing) and node_spacing > 0):
        raise VisibilityError(f"node_spacing must be > 0, got {node_spacing}")
    options = GraphOptions(None if floor_z is None else float(floor_z), int(steiner_per_edge),
                           bool(prune), bool(floor_crossings),
                           None if node_spacing is None else float(node_spacing))
    tree = ObstacleTree.build(obs)
    nodes, n_vertex = _feature_nodes(pts, obs, tree, options)
    delta = _shift_size(nodes, obs)
    raster = _raster_for(nodes, tree)
    rows_out, cols_out = [], []
    for i, j in _pair_batches(nodes.shape[0]):
        free = _free_pairs(nodes, i, j, tree, raster, delta)
        rows_out.append(i[free])
        cols_out.append(j[free])
    rows = np.concatenate(rows_out) if rows_out else np.zeros(0, np.int64)
    cols = np.concatenate(cols_out) if cols_out else np.zeros(0, np.int64)
    nodes.flags.writeable = False
    return VisibilityGraph(nodes, pts.shape[0], n_vertex, _adjacency(nodes, rows, cols), obs,
                           options, tree, delta)


def _adjacency(nodes: FloatArray, rows: IntArray, cols: IntArray) -> sp.csr_matrix:
    """Symmetric CSR matrix of Euclidean edge lengths for the edges ``rows[k] - cols[k]``."""
    n = nodes.shape[0]
    weights = np.linalg.norm(nodes[cols] - nodes[rows], axis=1)
    return sp.csr_matrix(
        (np.concatenate([weights, weights]),
         (np.concatenate([rows, cols]), np.concatenate([cols, rows]))), shape=(n, n))


def _raster_for(nodes: FloatArray, tree: ObstacleTree) -> SolidRaster | None:
    if nodes.shape[1] != 3 or nodes.shape[0] == 0:
        return None
    return SolidRaster.build(tree.obstacles, float(nodes[:, 2].min()))


def _scene_scale(points: FloatArray, obstacles: Sequence[Polytope]) -> float:
    parts = [np.abs(points).reshape(-1)] + [np.abs(o.vertices).reshape(-1) for o in obstacles]
    return max(1.0, float(np.max(np.concatenate(parts))) if parts else 1.0)


def _shift_size(points: FloatArray, obstacles: Sequence[Polytope]) -> float:
    """Offset (m) of the shifted copies in the shared-face test and the orthant samples."""
    return 1e-6 * _scene_scale(points, obstacles)


def _feature_nodes(
    fixed: FloatArray, obstacles: tuple[Polytope, ...], tree: ObstacleTree,
    options: GraphOptions,
) -> tuple[FloatArray, int]:
    """The fixed points followed by the kept vertex nodes, floor-crossing and Steiner points."""
    d = fixed.shape[1]
    floor_z = options.floor_z
    crossings, steiner = _edge_features(obstacles, floor_z, options.steiner_per_edge,
                                        options.floor_crossings)
    scale = _scene_scale(fixed, obstacles)
    verts = [o.vertices for o in obstacles]
    groups: list[tuple[int, FloatArray]] = []
    for k, arrays in ((0, verts), (1, crossings), (2, steiner)):
        if arrays:
            pts_k = np.concatenate(arrays)
            groups.append((k, pts_k[_dedupe(pts_k, scale)]))
    if not groups:
        return fixed.copy(), 0
    cand = np.concatenate([g for _, g in groups])
    kind = np.concatenate([np.full(g.shape[0], k, dtype=np.int64) for k, g in groups])
    # Across kinds (a Steiner point on a vertex) and against the fixed points.
    both = np.concatenate([fixed, cand])
    first = _dedupe(both, scale)
    first = first[first >= fixed.shape[0]] - fixed.shape[0]
    cand, kind = cand[first], kind[first]

    keep = np.ones(cand.shape[0], dtype=bool)
    if floor_z is not None:
        keep &= cand[:, 2] >= floor_z - EPS
    keep &= ~tree.points_inside(cand)
    cand, kind = cand[keep], kind[keep]

    delta = _shift_size(fixed, obstacles)
    shifts = _orthant_shifts(d, delta)
    probes = (cand[:, None, :] + shifts[None, :, :]).reshape(-1, d)
    occ = tree.points_inside(probes, tol=0.1 * delta)
    if floor_z is not None:
        occ |= probes[:, 2] < floor_z
    occupied = occ.reshape(cand.shape[0], shifts.shape[0])
    keep = ~np.all(occupied, axis=1)  # hidden inside the union of the obstacles
    if options.prune:
        exempt = tree.near_non_box(cand, 4.0 * delta)
        # Vertex nodes must be corners of the union; points along an edge of the union
        # (where merged boxes meet) are only kept as Steiner or floor points.
        corner = _useful_corner(occupied, d) & ((kind != 0) | ~_along_an_edge(occupied, d))
        keep &= exempt | corner
    cand, kind, occupied = cand[keep], kind[keep], occupied[keep]
    if options.node_spacing is not None and cand.shape[0]:
        keep = _thin(cand, kind, occupied, options.node_spacing)
        cand, kind = cand[keep], kind[keep]
    order = np.argsort(kind, kind="stable")
    cand, kind = cand[order], kind[order]
    return np.concatenate([fixed, cand]), int(np.count_nonzero(kind == 0))


def _pair_batches(n: int, batch: int = PAIR_BATCH) -> Iterator[tuple[IntArray, IntArray]]:
    """All pairs ``i < j`` of ``n`` nodes in row blocks of about ``batch`` pairs."""
    r0 = 0
    while r0 < n - 1:
        r1 = r0 + 1
        count = n - r0 - 1
        while r1 < n - 1 and count + (n - r1 - 1) <= batch:
            count += n - r1 - 1
            r1 += 1
        rows = np.arange(r0, r1, dtype=np.int64)
        lengths = n - rows - 1
        i = np.repeat(rows, lengths)
        offsets = np.arange(i.size) - np.repeat(np.cumsum(lengths) - lengths, lengths)
        j = i + 1 + offsets
        yield i, j
        r0 = r1


def _free_pairs(
    nodes: FloatArray, i: IntArray, j: IntArray, tree: ObstacleTree,
    raster: SolidRaster | None, delta: float,
) -> BoolArray:
    """Which of the segments ``nodes[i] -> nodes[j]`` are free (see :func:`_free_segments`)."""
    return _free_segments(nodes[i], nodes[j], tree, raster, delta)


def _free_segments(
    p: FloatArray, q: FloatArray, tree: ObstacleTree, raster: SolidRaster | None, delta: float,
) -> BoolArray:
    """Which segments ``p -> q`` enter no obstacle interior and do not run inside the union
    of touching obstacles."""
    free = np.ones(p.shape[0], dtype=bool)
    if raster is not None:
        free &= ~raster.blocked(p, q, n_samples=8)
    idx = np.nonzero(free)[0]
    p, q = p[idx], q[idx]
    blocked, touched = tree.segments_blocked_touching(p, q, touch_len=delta)
    free[idx[blocked]] = False
    # Shared faces: a free segment that runs along some boundary is rejected when every
    # copy shifted towards an orthant enters some interior.
    cand = np.nonzero(touched)[0]
    for s in _orthant_shifts(p.shape[1], delta):
        if cand.size == 0:
            break
        hit = tree.segments_blocked(p[cand] + s, q[cand] + s, tol=0.1 * delta)
        cand = cand[hit]
    free[idx[cand]] = False
    return free


def add_obstacles(graph: VisibilityGraph, obstacles: Sequence[Polytope]) -> VisibilityGraph:
    """The graph with ``obstacles`` added, equal to a rebuild but cheaper.

    Adding obstacles never frees a blocked segment, so only the old edges near
    the new obstacles and the pairs with a new node are tested again.
    """
    new = tuple(obstacles)
    if not new:
        return graph
    for o in new:
        if o.dim != graph.dim:
            raise VisibilityError(f"obstacle {o.id or '?'} is {o.dim}D but the graph is "
                                  f"{graph.dim}D")
    obs = graph.obstacles + new
    tree = ObstacleTree.build(obs)
    fixed = graph.fixed_points
    nodes, n_vertex = _feature_nodes(fixed, obs, tree, graph.options)
    delta = _shift_size(nodes, obs)
    # Old index of every new node (-1 for a node that did not exist).
    old_index = {row.tobytes(): k for k, row in enumerate(graph.nodes)}
    mapping = np.array([old_index.get(row.tobytes(), -1) for row in nodes], dtype=np.int64)
    to_new = np.full(graph.n_nodes, -1, dtype=np.int64)
    to_new[mapping[mapping >= 0]] = np.nonzero(mapping >= 0)[0]
    # Old edges between surviving nodes, dropped if they now meet a new obstacle.
    oi, oj = graph.edges()
    ni, nj = to_new[oi], to_new[oj]
    keep = (ni >= 0) & (nj >= 0)
    ni, nj = ni[keep], nj[keep]
    near = np.zeros(ni.size, dtype=bool)
    if ni.size:
        p, q = nodes[ni], nodes[nj]
        pt = np.ascontiguousarray(p.T)
        with np.errstate(divide="ignore"):
            inv = np.ascontiguousarray(1.0 / (q - p).T)
        all_idx = np.arange(ni.size)
        for o in new:
            near |= _slab_overlap(pt, inv, all_idx, o.lo - delta, o.hi + delta, graph.dim)
    raster = _raster_for(nodes, tree)
    retest = np.nonzero(near)[0]
    ok = np.ones(ni.size, dtype=bool)
    ok[retest] = _free_pairs(nodes, ni[retest], nj[retest], tree, raster, delta)
    rows_out, cols_out = [np.minimum(ni[ok], nj[ok])], [np.maximum(ni[ok], nj[ok])]
    # Every pair with at least one new node.
    is_new = mapping < 0
    n = nodes.shape[0]
    if np.any(is_new):
        a_all = np.arange(n, dtype=np.int64)
        fresh = a_all[is_new]
        # (new, old) pairs and (new, later new) pairs, each once.
        ii = np.repeat(fresh, n)
        jj = np.tile(a_all, fresh.size)
        take = ~is_new[jj] | (jj > ii)
        ii, jj = ii[take], jj[take]
        for start in range(0, ii.size, PAIR_BATCH):
            bi, bj = ii[start:start + PAIR_BATCH], jj[start:start + PAIR_BATCH]
            free = _free_pairs(nodes, bi, bj, tree, raster, delta)
            rows_out.append(np.minimum(bi[free], bj[free]))
            cols_out.append(np.maximum(bi[free], bj[free]))
    rows = np.concatenate(rows_out)
    cols = np.concatenate(cols_out)
    nodes.flags.writeable = False
    return VisibilityGraph(nodes, graph.n_fixed, n_vertex, _adjacency(nodes, rows, cols), obs,
                           graph.options, tree, delta)


# --------------------------------------------------------------------------------------
# Distance tables for the task assignment.


@dataclass(frozen=True, eq=False)
class DistanceTables:
    """Shortest graph distances between starts (fixed nodes ``0..n_starts-1``) and waypoints
    (the next ``n_waypoints`` fixed nodes), shaped for the assignment (formulation.md §2)."""

    start_to_waypoint: FloatArray  # (n_uav, n_wp)
    waypoint_to_waypoint: FloatArray  # (n_wp, n_wp)
    waypoint_to_start: FloatArray  # (n_wp, n_uav)
    n_starts: int
    n_waypoints: int
    graph: VisibilityGraph = field(repr=False)
    predecessors: IntArray = field(repr=False)  # (n_fixed, n_nodes), one row per fixed source

    def start(self, k: int) -> int:
        """Fixed-node index of start ``k``."""
        return k

    def waypoint(self, k: int) -> int:
        """Fixed-node index of waypoint ``k``."""
        return self.n_starts + k

    def node_path(self, src: int, dst: int) -> list[int]:
        """Graph node indices of a shortest path between fixed nodes ``src`` and ``dst``."""
        return path_from_predecessors(self.predecessors[src], src, dst)

    def path_points(self, src: int, dst: int) -> FloatArray:
        """The ``(k, d)`` polyline of :meth:`node_path` (empty when unreachable)."""
        return np.asarray(self.graph.nodes[self.node_path(src, dst)])


def distance_tables(graph: VisibilityGraph, n_starts: int, n_waypoints: int) -> DistanceTables:
    """All-pairs start/waypoint distances (inf where unreachable) and their paths.

    The graph's fixed points must be the ``n_starts`` starts followed by the
    ``n_waypoints`` waypoints.
    """
    if n_starts < 0 or n_waypoints < 0 or n_starts + n_waypoints != graph.n_fixed:
        raise VisibilityError(f"graph has {graph.n_fixed} given points, not {n_starts} starts + "
                              f"{n_waypoints} waypoints")
    fixed = list(range(graph.n_fixed))
    if fixed:
        dist, pred = graph.distances_from(fixed)
    else:
        dist = np.zeros((0, graph.n_nodes))
        pred = np.zeros((0, graph.n_nodes), dtype=np.int64)
    d = dist[:, : graph.n_fixed]
    s, w = slice(0, n_starts), slice(n_starts, graph.n_fixed)
    return DistanceTables(
        start_to_waypoint=np.ascontiguousarray(d[s, w]),
        waypoint_to_waypoint=np.ascontiguousarray(d[w, w]),
        waypoint_to_start=np.ascontiguousarray(d[w, s]),
        n_starts=n_starts, n_waypoints=n_waypoints, graph=graph, predecessors=pred)
