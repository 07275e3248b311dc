"""Task assignment against brute force (every split, every order) on small random missions."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from planner.assignment import (
    AssignmentProblem,
    AssignmentResult,
    InfeasibleError,
    euclidean_problem,
    evaluate_routes,
    solve_assignment,
)

REL = 1e-7


def brute_force(problem: AssignmentProblem) -> float | None:
    """Least objective over all feasible assignments and orders (None if none is feasible)."""
    n, m = problem.n_wp, problem.n_uav
    best: float | None = None
    for owner in itertools.product(range(m), repeat=n):
        groups = [[i for i in range(n) if owner[i] == p] for p in range(m)]
        for routes in itertools.product(*(itertools.permutations(g) for g in groups)):
            ev = evaluate_routes(problem, routes)
            if ev.feasible and (best is None or ev.objective < best):
                best = ev.objective
    return best


coord = st.floats(-100.0, 100.0, allow_nan=False, width=32)
#: (waypoints, UAVs), the larger cases listed more than once so that they come up often.
SIZES = [(n, m) for n in range(6) for m in (1, 2, 3)] + [(n, m) for n in (4, 5) for m in (2, 3)] * 3


@st.composite
def problems(draw: st.DrawFn) -> AssignmentProblem:
    n, m = draw(st.sampled_from(SIZES))
    event(f"{n} waypoints x {m} UAVs")
    options = {
        "return_to_start": draw(st.booleans()),
        "alpha": draw(st.sampled_from([0.0, 0.25, 1.0, 3.0])),
    }
    speeds = draw(arrays(float, m, elements=st.floats(0.5, 4.0, width=32)))
    if draw(st.booleans()):
        options["endurance"] = draw(
            arrays(float, m, elements=st.sampled_from([np.inf, 40.0, 80.0, 160.0]))
        )
    if draw(st.integers(0, 4)) == 0:
        # Arbitrary symmetric distances: no triangle inequality.
        upper = draw(arrays(float, (n, n), elements=st.floats(0.0, 150.0, width=32)))
        w2w = np.triu(upper, 1) + np.triu(upper, 1).T
        s2w = draw(arrays(float, (m, n), elements=st.floats(0.0, 150.0, width=32)))
        return AssignmentProblem(
            start_to_waypoint=s2w, waypoint_to_waypoint=w2w, speeds=speeds, **options
        )
    dim = draw(st.sampled_from([2, 3]))
    starts = draw(arrays(float, (m, dim), elements=coord))
    wps = draw(arrays(float, (n, dim), elements=coord))
    return euclidean_problem(starts, wps, speeds, **options)


def check_result(problem: AssignmentProblem, r: AssignmentResult) -> None:
    """The result is a partition whose reported times are its own."""
    ev = evaluate_routes(problem, r.routes)
    assert ev.feasible
    assert r.route_times == pytest.approx(ev.route_times, rel=1e-12, abs=1e-12)
    assert r.objective == pytest.approx(ev.objective, rel=1e-12, abs=1e-12)
    assert r.makespan == pytest.approx(max(ev.route_times, default=0.0), rel=1e-12, abs=1e-12)
    assert [len(v) for v in r.visit_times] == [len(x) for x in r.routes]
    assert r.lower_bound <= r.objective + 1e-12
    assert 0.0 <= r.mip_gap <= 1.0
    if r.objective > 0:
        assert r.mip_gap == pytest.approx((r.objective - r.lower_bound) / r.objective, abs=1e-9)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems())
def test_enumeration_matches_brute_force(problem: AssignmentProblem) -> None:
    best = brute_force(problem)
    if best is None:
        with pytest.raises(InfeasibleError):
            solve_assignment(problem, method="enumeration")
        return
    r = solve_assignment(problem, method="enumeration")
    check_result(problem, r)
    assert r.objective == pytest.approx(best, rel=REL, abs=1e-9)
    assert r.status == "optimal"
    assert r.lower_bound <= best * (1 + REL) + 1e-9


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(problems(), st.integers(0, 3))
def test_scalable_is_valid_and_its_bound_is_proven(problem: AssignmentProblem, seed: int) -> None:
    best = brute_force(problem)
    try:
        r = solve_assignment(problem, method="ils", seed=seed, iterations=30)
    except InfeasibleError:
        # Either proven infeasible, or (with endurance) the search found nothing.
        assert best is None or np.any(np.isfinite(problem.endurance_limits))
        return
    assert best is not None
    check_result(problem, r)
    assert r.objective >= best * (1 - REL) - 1e-9
    assert r.lower_bound <= best * (1 + REL) + 1e-9
