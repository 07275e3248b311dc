"""The scalable method (iterated local search + Lagrangian bound) on missions of 10-30 waypoints."""

from __future__ import annotations

import numpy as np
import pytest

from planner.assignment import (
    AssignmentProblem,
    euclidean_problem,
    evaluate_routes,
    solve_assignment,
)
from planner.assignment.bounds import BoundSettings, lower_bound
from planner.assignment.local_search import SearchSettings, iterated_local_search


def mission(n_wp: int, n_uav: int, seed: int, **options: object) -> AssignmentProblem:
    rng = np.random.default_rng(seed)
    return euclidean_problem(
        rng.uniform(0, 1000, (n_uav, 2)),
        rng.uniform(0, 1000, (n_wp, 2)),
        rng.uniform(8, 12, n_uav),
        **options,
    )


@pytest.mark.parametrize("ret", [False, True])
def test_result_is_a_partition_above_its_bound(ret: bool) -> None:
    pr = mission(25, 4, seed=1, return_to_start=ret)
    r = solve_assignment(pr, method="ils", iterations=60)
    assert sorted(i for route in r.routes for i in route) == list(range(25))
    ev = evaluate_routes(pr, r.routes)
    assert r.objective == pytest.approx(ev.objective)
    assert r.lower_bound > 0
    assert r.makespan >= r.lower_bound
    assert r.mip_gap == pytest.approx((r.objective - r.lower_bound) / r.objective)
    assert r.status == ("optimal" if r.mip_gap <= 1e-9 else "feasible")
    assert r.bound_source in ("lagrangian", "waypoint")
    assert r.iterations == 60


def test_same_seed_same_routes() -> None:
    pr = mission(20, 3, seed=2, alpha=0.5)
    a = solve_assignment(pr, method="ils", iterations=40, seed=7)
    b = solve_assignment(pr, method="ils", iterations=40, seed=7)
    assert a.routes == b.routes
    assert a.lower_bound == b.lower_bound


@pytest.mark.parametrize(("ret", "alpha"), [(False, 0.0), (True, 0.0), (False, 1.0)])
def test_agrees_with_enumeration_within_its_gap(ret: bool, alpha: float) -> None:
    pr = mission(10, 3, seed=5, return_to_start=ret, alpha=alpha)
    exact = solve_assignment(pr, method="enumeration")
    assert exact.status == "optimal"
    approx = solve_assignment(pr, method="ils", iterations=150)
    assert approx.lower_bound <= exact.objective * (1 + 1e-9)
    assert approx.objective >= exact.objective * (1 - 1e-9)
    # The optimum lies inside the reported interval, so the gap covers the difference.
    assert (approx.objective - exact.objective) / approx.objective <= approx.mip_gap + 1e-12
    # A good search finds this optimum.
    assert approx.objective == pytest.approx(exact.objective, rel=1e-6)


def test_search_improves_on_its_construction() -> None:
    pr = mission(30, 5, seed=3)
    start = iterated_local_search(pr, SearchSettings(iterations=0))
    more = iterated_local_search(pr, SearchSettings(iterations=60))
    t0 = evaluate_routes(pr, start.routes).objective
    t1 = evaluate_routes(pr, more.routes).objective
    assert t1 <= t0
    assert more.iterations == 60


def test_warm_start_is_never_made_worse() -> None:
    pr = mission(15, 3, seed=8)
    exact = solve_assignment(pr, method="enumeration")
    r = iterated_local_search(pr, SearchSettings(iterations=5), start=exact.routes)
    assert evaluate_routes(pr, r.routes).objective == pytest.approx(exact.objective)


def test_bound_on_identical_uavs_sharing_a_depot() -> None:
    # Two UAVs at the centre of a ring of 16 waypoints, returning home: in the
    # optimum each flies out along a spoke, round half of the ring and back.
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.c_[np.cos(angles), np.sin(angles)] * 100.0
    pr = euclidean_problem(np.zeros((2, 2)), ring, 1.0, return_to_start=True)
    lb = lower_bound(pr, BoundSettings())
    r = solve_assignment(pr, method="ils", iterations=100)
    side = 2 * 100.0 * np.sin(np.pi / 16)
    # Optimum: each UAV flies a spoke, 7 sides and a spoke back.
    assert r.makespan == pytest.approx(200.0 + 7 * side, rel=1e-9)
    assert lb.makespan <= r.makespan
    # Exactly two tours of 8 waypoints: 4 spokes and 14 sides in all, split evenly.
    assert lb.makespan >= (4 * 100.0 + 14 * side) / 2 * (1 - 0.02)
