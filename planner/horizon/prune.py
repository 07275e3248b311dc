"""Vectorised obstacle tests and the sound pruning of cost-point candidates.

Pruning a candidate must never remove the MILP's optimum. Two rules are used,
both proven over the reachable box ``R_N`` of the terminal position ``p_N``:

1. **Shadow.** The set of points ``p`` whose segment ``p -> x`` enters a convex
   obstacle ``O`` is convex (if ``[x, p1]`` and ``[x, p2]`` both cross ``int O``,
   every ray from ``x`` to ``[p1, p2]`` crosses the chord between the two
   crossings, which lies in ``int O``). So when the segments from *all corners* of
   ``R_N`` to ``x_j`` cross one obstacle, no ``p_N`` sees ``x_j``: drop it.
2. **Dominance.** Suppose candidate ``i`` is seen from *every* point of ``R_N``
   with, per obstacle, one face that the whole hull of ``R_N`` and ``x_i`` lies
   beyond (so every piece of the MILP's line-of-sight test is satisfiable with the
   same face binary). If ``c_j >= c_i + |x_j - x_i|`` then for every ``p``,
   ``|p - x_j| + c_j >= |p - x_i| + c_i`` (triangle inequality; it also holds for
   the polygonal norm of ``l_line``, a norm no larger than the Euclidean one):
   ``i`` is never worse than ``j``, so ``j`` can go. Ties keep the lower index.
   In free space this leaves the goal alone.

Candidates with an infinite cost (no path to the goal) are dropped too.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS, Polytope
from planner.horizon.reach import box_min_dot
from planner.horizon.types import ObstacleSet

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


def expand_faces(obs: ObstacleSet, items: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """For each entry of ``items`` (obstacle indices): its faces, flattened.

    Returns ``(owner, face, local)``: ``owner`` indexes ``items``, ``face`` indexes
    ``obs.A``, ``local`` is the face's row within its obstacle.
    """
    starts = obs.face_start[items]
    counts = obs.face_start[items + 1] - starts
    owner = np.repeat(np.arange(items.shape[0]), counts)
    offsets = (np.cumsum(counts) - counts).astype(np.int64)
    local = np.arange(int(counts.sum()), dtype=np.int64) - np.repeat(offsets, counts)
    return owner, starts[owner] + local, local


def boxes_overlap(lo1: FloatArray, hi1: FloatArray, lo2: FloatArray, hi2: FloatArray
                  ) -> BoolArray:
    """``(n1, n2)``: open boxes overlap (touching is not overlapping)."""
    return np.asarray(np.all((lo1[:, None, :] < hi2[None, :, :] - EPS)
                             & (hi1[:, None, :] > lo2[None, :, :] + EPS), axis=2))


def segments_hit(obs: ObstacleSet, item: IntArray, p: FloatArray, q: FloatArray,
                 tol: float = EPS) -> BoolArray:
    """Segment ``p[s] -> q[s]`` enters the interior of obstacle ``item[s]`` (Cyrus-Beck).

    Same rule as :meth:`planner.geometry.Polytope.segments_hit_interior`, for many
    (segment, obstacle) pairs at once.
    """
    n = item.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool)
    owner, face, _ = expand_faces(obs, item)
    a = obs.A[face]
    num = (obs.b[face] - tol) - np.einsum("ij,ij->i", a, p[owner])
    den = np.einsum("ij,ij->i", a, q[owner] - p[owner])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = num / den
    pos = den > 0.0
    neg = den < 0.0
    zero = ~(pos | neg)
    starts = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=n))[:-1]])
    t_hi = np.minimum.reduceat(np.where(pos, ratio, 1.0), starts)
    t_lo = np.maximum.reduceat(np.where(neg, ratio, 0.0), starts)
    t_hi = np.minimum(t_hi, 1.0)
    t_lo = np.maximum(t_lo, 0.0)
    parallel_out = np.logical_or.reduceat(zero & (num <= 0.0), starts)
    seg_len = np.linalg.norm(q - p, axis=1)
    min_len = np.where(seg_len > 0.0, tol / np.maximum(seg_len, 1e-300), 0.0)
    return np.asarray((t_hi - t_lo > min_len) & ~parallel_out)


def silhouette_planes(poly: Polytope, p0: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Planes through ``p0`` that touch ``poly`` and have it on one side: ``a . p >= b``.

    For a fixed start ``p0`` outside a convex obstacle, the ends ``p1`` whose segment
    ``p0 -> p1`` misses the interior are exactly those beyond a face the start is
    beyond, or beyond one of these planes (the start lies on them). Adding them to the
    first segment's faces makes its inter-sample test exact: without them a vehicle
    sliding past a corner (within its margin of the corner's two faces) has no face
    that both ends of its first segment are beyond.
    """
    verts = poly.vertices
    d = verts.shape[1]
    rel = verts - p0
    if d == 2:
        normals = np.column_stack([-rel[:, 1], rel[:, 0]])
    else:
        if poly.is_box:  # edges join corners that differ in one coordinate
            diff = np.sum(verts[:, None, :] != verts[None, :, :], axis=2)
            i, j = np.nonzero(np.triu(diff == 1))
            edges = np.column_stack([i, j])
        else:
            edges = np.array(poly.edges(), dtype=np.int64).reshape(-1, 2)
        normals = np.cross(rel[edges[:, 0]], rel[edges[:, 1]])
    norm = np.linalg.norm(normals, axis=1)
    scale = max(1.0, float(np.max(np.abs(rel))))
    ok = norm > 1e-9 * scale * scale
    normals = normals[ok] / norm[ok, None]
    side = rel @ normals.T  # (n_vertices, n_planes)
    tol = 1e-9 * scale
    pos = np.all(side >= -tol, axis=0)
    neg = np.all(side <= tol, axis=0)
    a = np.vstack([-normals[pos], normals[neg & ~pos]])
    if a.shape[0] == 0:
        return np.zeros((0, d)), np.zeros(0)
    a = _unique_rows(a)
    return a, a @ p0


def _unique_rows(a: FloatArray) -> FloatArray:
    keys = np.round(a * 1e9).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return a[np.sort(idx)]


def inside_depth(obs: ObstacleSet, p: FloatArray) -> FloatArray:
    """Per obstacle, ``min_f (b_f - A_f p)``: > 0 inside, by how much (<= 0 outside)."""
    if len(obs) == 0:
        return np.zeros(0)
    slack = obs.b - obs.A @ p
    return np.asarray(np.minimum.reduceat(slack, obs.face_start[:-1]))


def prune_candidates(
    points: FloatArray, costs: FloatArray, r_lo: FloatArray, r_hi: FloatArray,
    obs: ObstacleSet, los_items: IntArray,
) -> IntArray:
    """Indices of the cost points that can be the MILP's optimum (see module doc).

    ``r_lo``/``r_hi`` bound ``p_N``; ``los_items`` are the obstacles that the MILP's
    line-of-sight test may include (a superset is fine).
    """
    keep = np.flatnonzero(np.isfinite(costs))
    if keep.size <= 1 or los_items.size == 0:
        return _dominance(points, costs, keep, np.ones(keep.size, dtype=bool))
    x = points[keep]
    corners = _box_corners(r_lo, r_hi)  # (2^d, d)
    # Candidate-obstacle pairs whose hull bounding box meets the obstacle's box.
    h_lo = np.minimum(x, r_lo)
    h_hi = np.maximum(x, r_hi)
    near = boxes_overlap(h_lo, h_hi, obs.lo[los_items], obs.hi[los_items])
    # 1. Shadow: the segments from every corner of R_N to x cross the same obstacle.
    #    (Only pairs whose segment from the centre of R_N crosses it can qualify.)
    ci, oi = np.nonzero(near)
    centre = 0.5 * (r_lo + r_hi)
    mid = segments_hit(obs, los_items[oi], np.tile(centre, (ci.size, 1)), x[ci])
    ci, oi = ci[mid], oi[mid]
    nc = corners.shape[0]
    hit = segments_hit(obs, np.repeat(los_items[oi], nc), np.tile(corners, (ci.size, 1)),
                       np.repeat(x[ci], nc, axis=0)).reshape(ci.size, nc)
    shadowed = np.zeros(keep.size, dtype=bool)
    shadowed[ci[np.all(hit, axis=1)]] = True
    # 2. Seen from all of R_N with one face per obstacle. A box apart by bounding box
    #    is apart by one of its own faces; any other polytope is checked face by face.
    is_box = obs.is_box[los_items]
    need = near | ~is_box[None, :]
    ni, no = np.nonzero(need)
    owner, face, _ = expand_faces(obs, los_items[no])
    a = obs.A[face]
    lo_f = np.minimum(r_lo[None, :], x[ni][owner])
    hi_f = np.maximum(r_hi[None, :], x[ni][owner])
    beyond = box_min_dot(a, lo_f, hi_f) >= obs.b[face] - EPS
    visible = np.ones(keep.size, dtype=bool)
    if ni.size:
        starts = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=ni.size))[:-1]])
        np.logical_and.at(visible, ni, np.logical_or.reduceat(beyond, starts))
    alive = ~shadowed
    return _dominance(points, costs, keep[alive], visible[alive])


def pieces_clear(obs: ObstacleSet, items: IntArray, p: FloatArray, x: FloatArray,
                 n_test: int) -> BoolArray:
    """``(c,)``: the line ``p -> x[c]`` passes the MILP's line-of-sight test (eqs. 17-18).

    The line is cut into ``n_test`` pieces; each piece must have both ends beyond one
    face of every obstacle of ``items`` (no margin, as in the MILP). This is the test
    the step model applies, not the exact one: a line can miss a box and still fail it.
    """
    c = x.shape[0]
    ok = np.ones(c, dtype=bool)
    if c == 0 or items.size == 0:
        return ok
    near = boxes_overlap(np.minimum(x, p), np.maximum(x, p), obs.lo[items], obs.hi[items])
    ci, oi = np.nonzero(near)
    if ci.size == 0:
        return ok
    owner, face, _ = expand_faces(obs, items[oi])
    a = obs.A[face]
    b = obs.b[face] - EPS
    ap = a @ p
    ax = np.einsum("ij,ij->i", a, x[ci[owner]])
    s = np.arange(n_test + 1) / n_test
    q = ap[:, None] + s[None, :] * (ax - ap)[:, None]  # (faces, n_test + 1)
    beyond = (q[:, :-1] >= b[:, None]) & (q[:, 1:] >= b[:, None])
    starts = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=ci.size))[:-1]])
    pair_ok = np.all(np.logical_or.reduceat(beyond, starts, axis=0), axis=1)
    np.logical_and.at(ok, ci, pair_ok)
    return ok


def nearest_candidates(
    points: FloatArray, costs: FloatArray, kept: IntArray, r_lo: FloatArray, r_hi: FloatArray,
    factor: float, k: int,
) -> IntArray:
    """The ``k`` of ``kept`` with the least lower bound ``factor |x - R_N| + c`` on
    ``l_line + c_opt`` (``|x - R_N|`` the distance from ``x`` to the box ``R_N``,
    ``factor`` the inscribed factor of ``l_line``'s polygonal norm); ties by the
    distance from the centre of ``R_N`` plus ``c``, then by index. Unlike the rules
    above it may drop the optimum, but it only removes choices: every plan of the
    smaller MILP is a plan of the full one (as safe, possibly slower).
    """
    if kept.size <= k:
        return kept
    x = points[kept]
    gap = np.maximum(np.maximum(r_lo - x, x - r_hi), 0.0)
    lb = factor * np.linalg.norm(gap, axis=1) + costs[kept]
    mid = np.linalg.norm(x - 0.5 * (r_lo + r_hi), axis=1) + costs[kept]
    order = np.lexsort((kept, mid, lb))
    return np.sort(kept[order[:k]])


def _dominance(points: FloatArray, costs: FloatArray, idx: IntArray, visible: BoolArray
               ) -> IntArray:
    if idx.size <= 1 or not visible.any():
        return idx
    x = points[idx]
    c = costs[idx]
    vi = np.flatnonzero(visible)
    dist = np.linalg.norm(x[None, :, :] - x[vi][:, None, :], axis=2)  # (n_vis, n)
    through = c[vi][:, None] + dist
    tol = 1e-9 * (1.0 + np.abs(c))[None, :]
    strict = through < c[None, :] - tol
    tie = (np.abs(through - c[None, :]) <= tol) & (vi[:, None] < np.arange(idx.size)[None, :])
    dominated = np.any(strict | tie, axis=0)
    kept: IntArray = idx[~dominated]
    return kept


def _box_corners(lo: FloatArray, hi: FloatArray) -> FloatArray:
    d = lo.shape[0]
    grid = np.array(np.meshgrid(*[[lo[i], hi[i]] for i in range(d)], indexing="ij"))
    return np.asarray(grid.reshape(d, -1).T)
