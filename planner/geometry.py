"""Convex obstacles (formulation.md §1, paper §2): boxes and polytopes ``A p <= b``.

Every obstacle is stored as a convex polytope with unit-norm rows, so that
enlarging it by a safety margin ``r`` is ``b + r`` and the big-M avoidance
constraints of the trajectory planner read the same for boxes and polytopes.
Point and segment tests here are exact up to a tolerance of ``EPS`` metres:
touching a face or sliding along it is *not* an intersection, entering the
interior is.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection

FloatArray = NDArray[np.float64]

EPS = 1e-7
"""Geometric tolerance in metres for interior and touching tests."""


class GeometryError(ValueError):
    """An obstacle description that is not a bounded, non-empty convex polytope."""


def _as_float_array(x: ArrayLike, ndim: int) -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != ndim:
        raise GeometryError(f"expected a {ndim}-dimensional array, got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Polytope:
    """A bounded convex polytope ``{p : A p <= b}`` with unit-norm rows of ``A``.

    Construct with :func:`box` or :func:`polytope`; both normalise the rows,
    check boundedness and compute the vertices once.
    """

    A: FloatArray
    b: FloatArray
    vertices: FloatArray
    lo: FloatArray
    hi: FloatArray
    id: str = ""
    known: bool = True
    is_box: bool = False
    margin: float = 0.0
    _edges: tuple[tuple[int, int], ...] | None = field(default=None, repr=False)
    ground: bool = False
    """A terrain box: it stands on the ground, so a vehicle can always pass over it."""

    @property
    def dim(self) -> int:
        return int(self.A.shape[1])

    @property
    def n_faces(self) -> int:
        return int(self.A.shape[0])

    def enlarged(self, r: float) -> Polytope:
        """The polytope grown by ``r`` on every face: ``b <- b + r`` (formulation.md §1)."""
        if r == 0.0:
            return self
        if self.is_box:
            grown = box(self.lo - r, self.hi + r, id=self.id, known=self.known,
                        margin=self.margin + r)
        else:
            grown = _from_normalised(
                self.A, self.b + r, id=self.id, known=self.known, is_box=False,
                margin=self.margin + r,
            )
        return replace(grown, ground=True) if self.ground else grown

    def with_visibility(self, known: bool) -> Polytope:
        """The same obstacle, marked as known or unknown to the planner at the start."""
        return Polytope(self.A, self.b, self.vertices, self.lo, self.hi, self.id, known,
                        self.is_box, self.margin, self._edges, self.ground)

    def signed_distance_bound(self, p: ArrayLike) -> float:
        """``max_f (A_f p - b_f)``: negative inside, positive outside.

        Outside, it is a lower bound on the Euclidean distance to the polytope.
        """
        return float(np.max(self.A @ np.asarray(p, dtype=np.float64) - self.b))

    def contains(self, p: ArrayLike, *, tol: float = EPS) -> bool:
        """True when ``p`` lies strictly inside, deeper than ``tol`` behind every face."""
        return self.signed_distance_bound(p) < -tol

    def contains_points(self, points: ArrayLike, *, tol: float = EPS) -> NDArray[np.bool_]:
        """Vectorised :meth:`contains` for an ``(n, d)`` array of points."""
        pts = np.asarray(points, dtype=np.float64)
        return np.asarray(np.max(pts @ self.A.T - self.b, axis=1) < -tol)

    def segment_hits_interior(self, p: ArrayLike, q: ArrayLike, *, tol: float = EPS) -> bool:
        """True when the segment ``p -> q`` passes through the interior (Cyrus-Beck clipping)."""
        hits = self.segments_hit_interior(np.asarray(p)[None], np.asarray(q)[None], tol=tol)
        return bool(hits[0])

    def segments_hit_interior(
        self, p: ArrayLike, q: ArrayLike, *, tol: float = EPS
    ) -> NDArray[np.bool_]:
        """Vectorised Cyrus-Beck test for ``n`` segments given as ``(n, d)`` start and end arrays.

        The segment enters the interior when some ``t`` in ``[0, 1]`` satisfies
        ``A_f (p + t (q - p)) < b_f - tol`` on every face at once.
        """
        p = np.asarray(p, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        num = (self.b - tol)[None, :] - p @ self.A.T  # (n, m): need  den * t < num
        den = (q - p) @ self.A.T
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = num / den
        pos = den > 0.0
        neg = den < 0.0
        zero = ~(pos | neg)
        t_hi = np.min(np.where(pos, ratio, 1.0), axis=1, initial=1.0)
        t_lo = np.max(np.where(neg, ratio, 0.0), axis=1, initial=0.0)
        parallel_outside = np.any(zero & (num <= 0.0), axis=1)
        # A positive-length open interval means the segment is strictly inside there.
        seg_len = np.linalg.norm(q - p, axis=1)
        min_len = np.where(seg_len > 0.0, tol / np.maximum(seg_len, 1e-300), 0.0)
        return np.asarray((t_hi - t_lo > min_len) & ~parallel_outside)

    def edges(self) -> tuple[tuple[int, int], ...]:
        """Index pairs of vertices joined by an edge of the polytope (2D: the polygon sides)."""
        if self._edges is not None:
            return self._edges
        edges = _compute_edges(self.A, self.b, self.vertices)
        object.__setattr__(self, "_edges", edges)
        return edges


def box(
    lo: ArrayLike, hi: ArrayLike, *, id: str = "", known: bool = True, margin: float = 0.0
) -> Polytope:
    """An axis-aligned box ``[lo, hi]`` as a polytope ``A = [I; -I]``, ``b = [hi; -lo]``."""
    lo_a = _as_float_array(lo, 1)
    hi_a = _as_float_array(hi, 1)
    if lo_a.shape != hi_a.shape or lo_a.size not in (2, 3):
        raise GeometryError(f"box corners must both have 2 or 3 components, got {lo_a.size}"
                            f" and {hi_a.size}")
    if not np.all(hi_a > lo_a):
        raise GeometryError("box min must be < max in every coordinate")
    d = lo_a.size
    A = np.vstack([np.eye(d), -np.eye(d)])
    b = np.concatenate([hi_a, -lo_a])
    corners = np.array(np.meshgrid(*[[lo_a[i], hi_a[i]] for i in range(d)], indexing="ij"))
    vertices = corners.reshape(d, -1).T.copy()
    if d == 2:  # counter-clockwise order, like every 2D polygon here
        vertices = vertices[[0, 2, 3, 1]]
    return Polytope(A, b, vertices, lo_a.copy(), hi_a.copy(), id, known, True, margin)


def polytope(
    A: ArrayLike, b: ArrayLike, *, id: str = "", known: bool = True, margin: float = 0.0
) -> Polytope:
    """A convex polytope ``{p : A p <= b}``; rows are normalised to unit length.

    Raises :class:`GeometryError` when shapes mismatch, a row is zero, or the
    set is empty, flat or unbounded.
    """
    A_a = _as_float_array(A, 2)
    b_a = _as_float_array(b, 1)
    if A_a.shape[0] != b_a.shape[0]:
        raise GeometryError(f"A has {A_a.shape[0]} rows but b has {b_a.shape[0]} entries")
    if A_a.shape[1] not in (2, 3):
        raise GeometryError(f"A must have 2 or 3 columns, got {A_a.shape[1]}")
    norms = np.linalg.norm(A_a, axis=1)
    if np.any(norms <= 1e-12):
        raise GeometryError("A has a zero row")
    return _from_normalised(A_a / norms[:, None], b_a / norms, id=id, known=known,
                            is_box=False, margin=margin)


def _from_normalised(
    A: FloatArray, b: FloatArray, *, id: str, known: bool, is_box: bool, margin: float
) -> Polytope:
    d = A.shape[1]
    # Chebyshev centre: the deepest interior point, needed by HalfspaceIntersection.
    res = linprog(
        c=np.concatenate([np.zeros(d), [-1.0]]),
        A_ub=np.hstack([A, np.ones((A.shape[0], 1))]),
        b_ub=b,
        bounds=[(None, None)] * d + [(None, None)],
        method="highs",
    )
    if res.status == 3:
        raise GeometryError("polytope is unbounded")
    if res.status != 0:
        raise GeometryError("polytope is empty")
    radius = float(res.x[-1])
    if radius <= 1e-9:
        raise GeometryError("polytope is empty or flat (no interior)")
    # Boundedness: every coordinate must be bounded in both directions.
    lo = np.empty(d)
    hi = np.empty(d)
    for i in range(d):
        for sign in (1.0, -1.0):
            c = np.zeros(d)
            c[i] = -sign
            r = linprog(c=c, A_ub=A, b_ub=b, bounds=[(None, None)] * d, method="highs")
            if r.status == 3:
                raise GeometryError("polytope is unbounded")
            if r.status != 0:
                raise GeometryError("polytope is empty")
            if sign > 0:
                hi[i] = r.x[i]
            else:
                lo[i] = r.x[i]
    centre = res.x[:d]
    hs = HalfspaceIntersection(np.hstack([A, -b[:, None]]), centre)
    vertices = _unique_rows(hs.intersections)
    hull = ConvexHull(vertices)
    vertices = vertices[hull.vertices] if d == 2 else vertices[np.unique(hull.simplices)]
    if d == 2:
        ang = np.arctan2(vertices[:, 1] - centre[1], vertices[:, 0] - centre[0])
        vertices = vertices[np.argsort(ang)]
    # Drop redundant faces: a face with no vertex on it does not bound the set.
    on_face = np.abs(vertices @ A.T - b[None, :]) <= 1e-7 * max(1.0, float(np.max(np.abs(b))))
    keep = on_face.sum(axis=0) >= d
    return Polytope(A[keep], b[keep], vertices, lo, hi, id, known, is_box, margin)


def _unique_rows(points: FloatArray) -> FloatArray:
    scale = max(1.0, float(np.max(np.abs(points))))
    keys = np.round(points / (scale * 1e-9)).astype(np.int64)
    _, idx = np.unique(keys, axis=0, return_index=True)
    return points[np.sort(idx)]


def _compute_edges(
    A: FloatArray, b: FloatArray, vertices: FloatArray
) -> tuple[tuple[int, int], ...]:
    n, d = vertices.shape
    if d == 2:
        return tuple((i, (i + 1) % n) for i in range(n))
    tol = 1e-7 * max(1.0, float(np.max(np.abs(b))))
    on_face = np.abs(vertices @ A.T - b[None, :]) <= tol  # (n_vertices, n_faces)
    edges = []
    for i in range(n):
        for j in range(i + 1, n):
            shared = on_face[i] & on_face[j]
            if np.count_nonzero(shared) >= 2:
                # Two faces in common and independent normals: an edge, not a diagonal.
                normals = A[shared]
                if np.linalg.matrix_rank(normals, tol=1e-9) >= 2:
                    edges.append((i, j))
    return tuple(edges)


def any_contains(obstacles: Sequence[Polytope], p: ArrayLike, *, tol: float = EPS) -> bool:
    """True when ``p`` is strictly inside any of ``obstacles``."""
    return any(o.contains(p, tol=tol) for o in obstacles)


def segment_is_free(
    obstacles: Iterable[Polytope], p: ArrayLike, q: ArrayLike, *, tol: float = EPS
) -> bool:
    """True when the segment ``p -> q`` enters no obstacle's interior."""
    p_a = np.asarray(p, dtype=np.float64)
    q_a = np.asarray(q, dtype=np.float64)
    seg_lo = np.minimum(p_a, q_a)
    seg_hi = np.maximum(p_a, q_a)
    for o in obstacles:
        if np.any(seg_hi <= o.lo) or np.any(seg_lo >= o.hi):
            continue
        if o.segment_hits_interior(p_a, q_a, tol=tol):
            return False
    return True
