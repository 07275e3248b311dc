"""Inscribed speed/acceleration polytopes (corrected eqs. 10-13) and reachable boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import HalfspaceIntersection

from planner.horizon.limits import LimitsError, directions, inscribed_factor, polygon_rows
from planner.horizon.reach import reach_boxes
from planner.horizon.types import VehicleLimits


@pytest.mark.parametrize("n", [4, 8, 16, 32])
def test_2d_polygon_is_inscribed_with_vertices_on_the_circle(n: int) -> None:
    u, rhs = polygon_rows(2, n, 5.0)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0)
    assert inscribed_factor(2, n) == pytest.approx(math.cos(math.pi / n))
    angles = np.arctan2(u[:, 1], u[:, 0]) % (2 * math.pi)
    np.testing.assert_allclose(np.sort(angles), 2 * math.pi * np.arange(n) / n, atol=1e-12)
    verts = HalfspaceIntersection(np.hstack([u, -np.full((n, 1), rhs)]), np.zeros(2))
    radii = np.linalg.norm(verts.intersections, axis=1)
    assert radii.max() == pytest.approx(5.0, rel=1e-12)  # touches the circle ...
    assert np.all(radii <= 5.0 * (1 + 1e-12))  # ... and never leaves it


@pytest.mark.parametrize("n", [4, 6, 8, 12])
def test_3d_grid_has_poles_and_stays_inside_the_ball(n: int) -> None:
    u, rhs = polygon_rows(3, n, 2.0)
    assert any(np.allclose(r, [0, 0, 1]) for r in u)
    assert any(np.allclose(r, [0, 0, -1]) for r in u)
    assert u.shape[0] == n * (n // 2 - 1) + 2
    verts = HalfspaceIntersection(np.hstack([u, -np.full((u.shape[0], 1), rhs)]), np.zeros(3))
    radii = np.linalg.norm(verts.intersections, axis=1)
    assert radii.max() == pytest.approx(2.0, rel=1e-9)
    # Random points that satisfy the rows are within the ball.
    rng = np.random.default_rng(n)
    x = rng.uniform(-2.5, 2.5, size=(20000, 3))
    ok = np.all(x @ u.T <= rhs, axis=1)
    assert ok.sum() > 1000
    assert np.linalg.norm(x[ok], axis=1).max() <= 2.0 + 1e-12


def test_uninscribed_polygon_would_exceed_the_limit() -> None:
    """The paper's form (factor 1) lets the speed exceed v_max by 1/cos(pi/n)."""
    u = directions(2, 8)
    verts = HalfspaceIntersection(np.hstack([u, -np.ones((8, 1))]), np.zeros(2))
    assert np.linalg.norm(verts.intersections, axis=1).max() == pytest.approx(
        1 / math.cos(math.pi / 8))


def test_bad_direction_sets_are_rejected() -> None:
    with pytest.raises(LimitsError):
        directions(3, 5)
    with pytest.raises(LimitsError):
        directions(4, 8)


def test_reach_boxes_contain_every_feasible_trajectory() -> None:
    rng = np.random.default_rng(3)
    lim = VehicleLimits(5.0, 2.5, climb_max=2.0, descent_max=1.0)
    p0 = np.array([1.0, -2.0, 10.0])
    v0 = np.array([3.0, 1.0, 0.5])
    boxes = reach_boxes(p0, v0, lim, 1.0, 10)
    assert not boxes.empty
    for _ in range(200):
        p, v = p0.copy(), v0.copy()
        for k in range(1, 11):
            a = rng.normal(size=3)
            a *= rng.uniform(0, lim.a_max) / np.linalg.norm(a)
            v_new = v + a
            # Keep within the speed and climb limits by scaling the step.
            s = 1.0
            while (np.linalg.norm(v + s * a) > lim.v_max or (v + s * a)[2] > lim.climb
                   or (v + s * a)[2] < -lim.descent):
                s *= 0.5
            a *= s
            v_new = v + a
            p = p + v + 0.5 * a
            v = v_new
            assert np.all(p >= boxes.p_lo[k] - 1e-9) and np.all(p <= boxes.p_hi[k] + 1e-9)
            assert np.all(v >= boxes.v_lo[k] - 1e-9) and np.all(v <= boxes.v_hi[k] + 1e-9)


def test_reach_boxes_flag_an_impossible_start() -> None:
    lim = VehicleLimits(5.0, 1.0)
    assert reach_boxes(np.zeros(2), np.array([20.0, 0.0]), lim, 1.0, 10).empty
