"""Planar polygons: convexity, convex parts, circles as polygons (for keep-in and fences).

Vertices are ``(x, y)`` in metres, either orientation; results are counter-clockwise.
Pure numpy: ear clipping (Meisters' two-ears theorem) followed by Hertel-Mehlhorn merging,
which gives at most four times the fewest convex parts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.geometry import GeometryError, Polytope, polytope

FloatArray = NDArray[np.float64]

_AREA_EPS = 1e-9
"""Smallest cross product [m²] that counts as a turn (smaller: collinear)."""


def _cross(o: FloatArray, a: FloatArray, b: FloatArray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def signed_area(vertices: ArrayLike) -> float:
    """Shoelace area [m²]: positive counter-clockwise."""
    v = np.asarray(vertices, dtype=np.float64)
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def as_polygon(vertices: ArrayLike) -> FloatArray:
    """``(n, 2)`` finite vertices, counter-clockwise, no repeated closing vertex.

    Raises :class:`GeometryError` for fewer than 3 vertices, repeated vertices, a zero
    area or a polygon that crosses itself."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2:
        raise GeometryError(f"vertices must be (x, y) pairs, got shape {v.shape}")
    if v.shape[0] > 3 and np.allclose(v[0], v[-1]):
        v = v[:-1]  # a closed ring: drop the repeated first vertex
    if v.shape[0] < 3:
        raise GeometryError(f"a polygon needs at least 3 vertices, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise GeometryError("vertices must be finite")
    n = v.shape[0]
    step = np.linalg.norm(np.roll(v, -1, axis=0) - v, axis=1)
    if np.any(step <= 1e-9):
        i = int(np.argmax(step <= 1e-9))
        raise GeometryError(f"vertex {(i + 1) % n} repeats vertex {i}")
    if _self_intersects(v):
        raise GeometryError("the polygon crosses itself")
    area = signed_area(v)
    if abs(area) <= _AREA_EPS:
        raise GeometryError("the polygon has no area")
    return v[::-1].copy() if area < 0 else v


def _segments_cross(p1: FloatArray, p2: FloatArray, q1: FloatArray, q2: FloatArray) -> bool:
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    return ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and \
        min(abs(d1), abs(d2), abs(d3), abs(d4)) > _AREA_EPS


def _self_intersects(v: FloatArray) -> bool:
    n = v.shape[0]
    for i in range(n):
        for j in range(i + 2, n):
            if i == 0 and j == n - 1:
                continue  # neighbours through the closing edge
            if _segments_cross(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                return True
    return False


def reflex_vertex(v: FloatArray) -> int | None:
    """The first vertex of a counter-clockwise polygon that turns clockwise, else None."""
    n = v.shape[0]
    for i in range(n):
        if _cross(v[i - 1], v[i], v[(i + 1) % n]) < -_AREA_EPS:
            return i
    return None


def convex_polygon(vertices: ArrayLike, *, id: str = "") -> Polytope:
    """The convex polygon through ``vertices`` as a polytope ``A p <= b``.

    Raises :class:`GeometryError` naming the first reflex vertex of a non-convex one."""
    v = as_polygon(vertices)
    i = reflex_vertex(v)
    if i is not None:
        raise GeometryError(f"the polygon is not convex (it turns inward at vertex "
                            f"({v[i][0]:g}, {v[i][1]:g}))")
    return _polytope_of(v, id)


def _polytope_of(v: FloatArray, id: str) -> Polytope:
    edge = np.roll(v, -1, axis=0) - v
    A = np.column_stack([edge[:, 1], -edge[:, 0]])  # outward normals of a CCW polygon
    b = np.einsum("ij,ij->i", A, v)
    return polytope(A, b, id=id)


def _is_ear(v: FloatArray, idx: list[int], k: int) -> bool:
    a, b, c = v[idx[k - 1]], v[idx[k]], v[idx[(k + 1) % len(idx)]]
    if _cross(a, b, c) <= _AREA_EPS:
        return False
    for j in idx:
        p = v[j]
        if any(np.array_equal(p, q) for q in (a, b, c)):
            continue
        if _cross(a, b, p) >= 0 and _cross(b, c, p) >= 0 and _cross(c, a, p) >= 0:
            return False
    return True


def _triangulate(v: FloatArray) -> list[list[int]]:
    idx = list(range(v.shape[0]))
    tris: list[list[int]] = []
    while len(idx) > 3:
        for k in range(len(idx)):
            if _is_ear(v, idx, k):
                tris.append([idx[k - 1], idx[k], idx[(k + 1) % len(idx)]])
                del idx[k]
                break
        else:  # only collinear remnants are left
            raise GeometryError("cannot split the polygon into convex parts")
    tris.append(idx)
    return tris


def _merge(v: FloatArray, parts: list[list[int]]) -> list[list[int]]:
    """Hertel-Mehlhorn: join two parts across a shared edge while the union stays convex."""
    merged = True
    while merged:
        merged = False
        for i in range(len(parts)):
            for j in range(i + 1, len(parts)):
                joined = _join(parts[i], parts[j])
                if joined is not None and reflex_vertex(v[joined]) is None:
                    parts[i] = joined
                    del parts[j]
                    merged = True
                    break
            if merged:
                break
    return parts


def _join(p: list[int], q: list[int]) -> list[int] | None:
    """The union ring of two CCW rings sharing an edge (a, b) in p as (b, a) in q."""
    for i in range(len(p)):
        a, b = p[i], p[(i + 1) % len(p)]
        for j in range(len(q)):
            if q[j] == b and q[(j + 1) % len(q)] == a:
                # walk p from b round to a, then q from a round to b (exclusive ends)
                ring = [p[(i + 1 + k) % len(p)] for k in range(len(p))]  # b ... a
                rest = [q[(j + 2 + k) % len(q)] for k in range(len(q) - 2)]
                return ring + rest
    return None


def convex_parts(vertices: ArrayLike) -> list[FloatArray]:
    """Counter-clockwise convex polygons whose union is the polygon (the polygon itself
    when it is convex)."""
    v = as_polygon(vertices)
    if reflex_vertex(v) is None:
        return [v]
    return [v[p] for p in _merge(v, _triangulate(v))]


def circumscribed_polygon(center: Sequence[float], radius: float, sides: int = 16
                          ) -> FloatArray:
    """A regular ``sides``-gon containing the circle: its apothem is ``radius``."""
    if not (math.isfinite(radius) and radius > 0.0):
        raise GeometryError(f"radius must be finite and > 0, got {radius}")
    r = radius / math.cos(math.pi / sides)
    t = 2.0 * math.pi * np.arange(sides) / sides
    return np.column_stack([center[0] + r * np.cos(t), center[1] + r * np.sin(t)])


def outside_walls(area: Polytope, reach: float, *, z_range: tuple[float, float] | None = None,
                  id_prefix: str = "keep_in-wall") -> tuple[Polytope, ...]:
    """Convex slabs covering the outside of the convex polygon ``area`` out to ``reach`` [m]
    (one per edge, ``reach`` deep, extended by ``reach`` along the edge both ways so that
    neighbours overlap past the corners); with ``z_range`` prisms over it (3D)."""
    v = as_polygon(area.vertices)
    walls = []
    for i in range(v.shape[0]):
        p, q = v[i], v[(i + 1) % v.shape[0]]
        t = (q - p) / np.linalg.norm(q - p)
        nrm = np.array([t[1], -t[0]])  # outward for a counter-clockwise polygon
        ring = [p - reach * t, q + reach * t, q + reach * t + reach * nrm,
                p - reach * t + reach * nrm]
        slab = _polytope_of(as_polygon(ring), f"{id_prefix}-{i}")
        if z_range is not None:
            A = np.vstack([np.column_stack([slab.A, np.zeros(slab.n_faces)]),
                           [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]])
            b = np.concatenate([slab.b, [z_range[1], -z_range[0]]])
            slab = polytope(A, b, id=slab.id)
        walls.append(slab)
    return tuple(walls)


__all__ = [
    "as_polygon",
    "circumscribed_polygon",
    "convex_parts",
    "convex_polygon",
    "outside_walls",
    "reflex_vertex",
    "signed_area",
]
