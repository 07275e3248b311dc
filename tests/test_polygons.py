"""Planar polygons: convexity checks, convex parts, circles as polygons."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.geometry import GeometryError
from planner.polygons import (
    circumscribed_polygon,
    convex_parts,
    convex_polygon,
    outside_walls,
    reflex_vertex,
    signed_area,
)


def _star(n: int) -> np.ndarray:
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    r = np.where(np.arange(n) % 2 == 0, 100.0, 40.0)
    return np.column_stack([r * np.cos(t), r * np.sin(t)])


@pytest.mark.parametrize("ring", [
    _star(20), _star(100)[::-1],  # either orientation
    np.array([[0, 0], [30, 0], [30, 10], [10, 10], [10, 30], [0, 30]], dtype=float),  # an L
])
def test_convex_parts_are_convex_and_tile_the_polygon(ring: np.ndarray) -> None:
    parts = convex_parts(ring)
    assert len(parts) > 1
    assert all(reflex_vertex(p) is None and signed_area(p) > 0 for p in parts)
    assert sum(signed_area(p) for p in parts) == pytest.approx(abs(signed_area(ring)), rel=1e-9)


def test_a_convex_polygon_is_one_part_and_a_polytope() -> None:
    sq = np.array([[0, 0], [0, 10], [10, 10], [10, 0]], dtype=float)  # clockwise
    assert len(convex_parts(sq)) == 1
    poly = convex_polygon(sq)
    assert poly.contains([5, 5]) and not poly.contains([11, 5])
    with pytest.raises(GeometryError, match="not convex"):
        convex_polygon(_star(10))
    with pytest.raises(GeometryError, match="crosses itself"):
        convex_polygon([[0, 0], [1, 1], [0, 1], [1, 0]])
    with pytest.raises(GeometryError, match="at least 3"):
        convex_polygon([[0, 0], [1, 1]])


def test_circumscribed_polygon_contains_the_circle() -> None:
    poly = convex_polygon(circumscribed_polygon((3.0, -2.0), 5.0, 16))
    t = np.linspace(0, 2 * math.pi, 1000)
    rim = np.column_stack([3 + 5 * np.cos(t), -2 + 5 * np.sin(t)])
    assert np.all(np.max(rim @ poly.A.T - poly.b, axis=1) <= 1e-9)
    # and no more than needed: its apothem is the radius
    assert np.max(poly.b - poly.A @ np.array([3.0, -2.0])) == pytest.approx(5.0)


def test_outside_walls_cover_the_outside_and_not_the_inside() -> None:
    area = convex_polygon([[0, 0], [100, 0], [100, 50], [0, 50]])
    walls = outside_walls(area, 200.0)
    rng = np.random.default_rng(1)
    pts = rng.uniform(-150, 250, size=(4000, 2))
    inside = np.max(pts @ area.A.T - area.b, axis=1) < -1e-6
    covered = np.zeros(len(pts), dtype=bool)
    for w in walls:
        covered |= np.max(pts @ w.A.T - w.b, axis=1) <= 1e-6
    assert not np.any(covered & inside)
    assert np.all(covered | inside)
