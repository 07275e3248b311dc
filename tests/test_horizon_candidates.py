"""The 3D cost-point shortlist: the k candidates with the least lower bound on time-to-go."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.horizon.prune import nearest_candidates


def test_keeps_the_k_with_the_least_bound_in_index_order() -> None:
    points = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0, 0], [5, 0, 0]])
    costs = np.array([0.0, 0.0, 0.0, 0.0, 100.0])
    lo, hi = np.array([-1.0, -1, -1]), np.array([1.0, 1, 1])
    out = nearest_candidates(points, costs, np.arange(5), lo, hi, 1.0, 2)
    # Bounds: 0, 9, 19, 29, 104 -> points 0 and 1.
    assert out.tolist() == [0, 1]
    # Fewer candidates than k: all of them, unchanged.
    assert nearest_candidates(points, costs, np.array([3, 4]), lo, hi, 1.0, 8).tolist() == [3, 4]


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 10))
def test_no_dropped_candidate_has_a_smaller_bound(seed: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    n = 25
    points = rng.uniform(-50, 50, size=(n, 3))
    costs = rng.uniform(0, 80, size=n)
    kept = np.sort(rng.choice(n, size=15, replace=False))
    lo = rng.uniform(-10, 0, size=3)
    hi = lo + rng.uniform(1, 10, size=3)
    out = nearest_candidates(points, costs, kept, lo, hi, 0.9, k)
    assert len(out) == min(k, kept.size) and set(out) <= set(kept)

    def bound(i: int) -> float:
        gap = np.maximum(np.maximum(lo - points[i], points[i] - hi), 0.0)
        return 0.9 * float(np.linalg.norm(gap)) + float(costs[i])

    worst_kept = max(bound(i) for i in out)
    assert all(bound(i) >= worst_kept - 1e-9 for i in set(kept) - set(out))
