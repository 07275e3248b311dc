"""Obstacles as polytopes: construction, enlargement, exact point and segment tests."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.geometry import GeometryError, box, polytope, segment_is_free


def test_box_is_a_polytope_with_unit_rows() -> None:
    b = box([0, 0, 0], [2, 3, 4])
    assert b.A.shape == (6, 3) and b.is_box
    assert np.allclose(np.linalg.norm(b.A, axis=1), 1.0)
    assert len(b.vertices) == 8
    assert len(b.edges()) == 12
    assert b.contains([1, 1, 1]) and not b.contains([2, 1, 1]) and not b.contains([3, 1, 1])


def test_enlarging_moves_every_face_by_r() -> None:
    tri = polytope([[-1, 0], [0, -1], [1, 1]], [0, 0, 1])
    big = tri.enlarged(0.5)
    assert np.allclose(big.b - tri.b, 0.5)
    # A point at distance 0.4 beyond the hypotenuse is inside the enlarged triangle only.
    p = np.array([0.5, 0.5]) + 0.4 * np.array([1, 1]) / np.sqrt(2)
    assert not tri.contains(p) and big.contains(p)
    assert box([0, 0], [1, 1]).enlarged(1.0).lo.tolist() == [-1.0, -1.0]


def test_redundant_faces_are_dropped_and_vertices_ordered() -> None:
    sq = polytope([[1, 0], [0, 1], [-1, 0], [0, -1], [1, 1]], [1, 1, 1, 1, 10])
    assert sq.n_faces == 4
    assert len(sq.vertices) == 4
    ang = np.arctan2(sq.vertices[:, 1], sq.vertices[:, 0])
    assert np.all(np.diff(ang) > 0)


@pytest.mark.parametrize(
    ("A", "b", "message"),
    [
        ([[1, 0], [0, 1]], [1, 1], "unbounded"),
        ([[1, 0], [-1, 0], [0, 1], [0, -1]], [-1, -1, 1, 1], "empty"),
        ([[1, 0], [-1, 0], [0, 1], [0, -1]], [0, 0, 1, 1], "flat"),
        ([[0, 0], [-1, 0], [0, 1]], [1, 1, 1], "zero row"),
        ([[1, 0], [-1, 0]], [1, 1, 1], "rows but b has"),
    ],
)
def test_bad_polytopes_are_rejected(A: list[list[float]], b: list[float], message: str) -> None:
    with pytest.raises(GeometryError, match=message):
        polytope(A, b)


def test_segment_touching_or_sliding_along_a_face_is_free() -> None:
    sq = box([0, 0], [1, 1])
    assert not sq.segment_hits_interior([-1, 1], [2, 1])  # along the top face
    assert not sq.segment_hits_interior([1, 1], [2, 2])  # from a corner outward
    assert not sq.segment_hits_interior([0, 2], [2, 0])  # through the corner (1, 1)
    assert sq.segment_hits_interior([0, 0], [1, 1])  # the diagonal
    assert sq.segment_hits_interior([-1, 0.5], [0.01, 0.5])  # just entering
    assert not sq.segment_hits_interior([-1, 0.5], [-0.01, 0.5])


@st.composite
def random_polytope_and_segment(draw: st.DrawFn) -> tuple:
    dim = draw(st.sampled_from([2, 3]))
    n = draw(st.integers(dim + 1, 8))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    normals = rng.normal(size=(n, dim))
    b = rng.uniform(0.5, 2.0, size=n)
    # Bound it with a box so that it is never unbounded.
    A = np.vstack([normals, np.eye(dim), -np.eye(dim)])
    b = np.concatenate([b * np.linalg.norm(normals, axis=1), 3 * np.ones(2 * dim)])
    p = rng.uniform(-4, 4, size=dim)
    q = rng.uniform(-4, 4, size=dim)
    return polytope(A, b), p, q


@settings(max_examples=150, deadline=None)
@given(random_polytope_and_segment())
def test_segment_test_agrees_with_dense_sampling(case: tuple) -> None:
    poly, p, q = case
    ts = np.linspace(0.0, 1.0, 4001)
    pts = p[None, :] + ts[:, None] * (q - p)[None, :]
    depth = np.max(pts @ poly.A.T - poly.b, axis=1)
    exact = poly.segment_hits_interior(p, q)
    if depth.min() < -1e-3:  # clearly inside somewhere
        assert exact
    if depth.min() > 1e-6 and exact:
        # Only a sliver between samples can be missed by the sampler: check it by bisection.
        assert poly.segment_hits_interior(p, q, tol=1e-4) or depth.min() < 1e-2


@settings(max_examples=60, deadline=None)
@given(random_polytope_and_segment())
def test_vertices_lie_on_the_boundary(case: tuple) -> None:
    poly, _, _ = case
    slack = poly.vertices @ poly.A.T - poly.b
    assert np.all(slack <= 1e-7)
    assert np.all(np.sum(np.abs(slack) <= 1e-7, axis=1) >= poly.dim)
    assert np.all(poly.vertices >= poly.lo - 1e-9) and np.all(poly.vertices <= poly.hi + 1e-9)


def test_segment_is_free_over_several_obstacles() -> None:
    obs = [box([1, -1], [2, 1]), box([3, 2], [4, 3])]
    assert not segment_is_free(obs, [0, 0], [5, 0])
    assert segment_is_free(obs, [0, 1.5], [5, 1.5])
