"""Task assignment: known answers, Held-Karp columns, input errors, infeasibility."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from planner.assignment import (
    AUTO_ENUMERATION_MAX,
    AssignmentInputError,
    AssignmentProblem,
    AssignmentResult,
    InfeasibleError,
    euclidean_problem,
    evaluate_routes,
    solve_assignment,
)
from planner.assignment.columns import build_columns, is_metric

METHODS = ["enumeration", "ils"]


def solve(problem: AssignmentProblem, method: str, **kwargs: object) -> AssignmentResult:
    """solve_assignment with a small search budget for the scalable method (tiny cases)."""
    if method == "ils":
        kwargs.setdefault("iterations", 60)
    return solve_assignment(problem, method=method, **kwargs)  # type: ignore[arg-type]


def line(xs: list[float]) -> np.ndarray:
    return np.array([[x, 0.0] for x in xs])


# ---- known answers ----------------------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_collinear_single_uav_visits_in_order(method: str) -> None:
    pr = euclidean_problem(line([0.0]), line([3.0, 1.0, 2.0, 4.0]), 2.0)
    r = solve(pr, method)
    assert r.routes == ((1, 2, 0, 3),)
    assert r.makespan == pytest.approx(2.0)
    assert r.visit_times[0] == pytest.approx((0.5, 1.0, 1.5, 2.0))
    assert r.status == "optimal"
    assert r.mip_gap == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_collinear_return_to_start_doubles_the_flight(method: str) -> None:
    pr = euclidean_problem(line([0.0]), line([3.0, 1.0, 2.0, 4.0]), 2.0, return_to_start=True)
    r = solve(pr, method)
    assert r.makespan == pytest.approx(4.0)
    assert r.route_times == pytest.approx((4.0,))
    assert sorted(r.routes[0]) == [0, 1, 2, 3]
    # Any optimal tour flies straight out to x = 4 (waypoint 3) and straight back.
    assert r.visit_times[0][r.routes[0].index(3)] == pytest.approx(2.0)
    assert list(r.visit_times[0]) == sorted(r.visit_times[0])


@pytest.mark.parametrize("method", METHODS)
def test_two_uavs_take_their_own_side(method: str) -> None:
    pr = euclidean_problem(line([0.0, 10.0]), line([1.0, 2.0, 8.0, 9.0]), 1.0)
    r = solve(pr, method)
    assert r.routes == ((0, 1), (3, 2))
    assert r.makespan == pytest.approx(2.0)
    assert r.route_times == pytest.approx((2.0, 2.0))


@pytest.mark.parametrize("method", METHODS)
def test_alpha_trades_makespan_for_total_time(method: str) -> None:
    # Both UAVs at the origin. Splitting: makespan sqrt(104), total 10 + sqrt(104).
    # One UAV for both: makespan 12, total 12. One UAV wins once alpha > 0.44.
    starts = np.zeros((2, 2))
    wps = np.array([[10.0, 0.0], [10.0, 2.0]])
    split = solve(euclidean_problem(starts, wps, 1.0, alpha=0.0), method)
    assert split.makespan == pytest.approx(math.sqrt(104.0))
    assert sorted(len(r) for r in split.routes) == [1, 1]
    one = solve(euclidean_problem(starts, wps, 1.0, alpha=1.0), method)
    assert sorted(len(r) for r in one.routes) == [0, 2]
    assert one.makespan == pytest.approx(12.0)
    assert one.objective == pytest.approx(12.0 + 0.5 * 12.0)


@pytest.mark.parametrize("method", METHODS)
def test_faster_uav_takes_more(method: str) -> None:
    # Fast (2 m/s) and slow (1 m/s) UAV at 0, waypoints at 10 and 20: the fast one
    # does both in 10 s; splitting also takes 10 s but flies twice as long in total.
    pr = euclidean_problem(line([0.0, 0.0]), line([10.0, 20.0]), [2.0, 1.0])
    r = solve(pr, method)
    assert r.routes == ((0, 1), ())
    assert r.makespan == pytest.approx(10.0)
    assert r.total_time == pytest.approx(10.0)


def test_tie_break_prefers_least_total_time() -> None:
    pr = euclidean_problem(line([0.0, 0.0]), line([10.0, 11.0]), 1.0)
    r = solve_assignment(pr, method="enumeration", tie_break=True)
    assert r.makespan == pytest.approx(11.0)
    assert r.total_time == pytest.approx(11.0)
    assert sorted(len(route) for route in r.routes) == [0, 2]


@pytest.mark.parametrize("method", METHODS)
def test_endurance_forces_the_slow_uav_to_fly_far(method: str) -> None:
    # The fast UAV would need 10 s to reach 20 m but may only fly 8 s.
    pr = euclidean_problem(
        line([0.0, 0.0]), line([10.0, 20.0]), [2.0, 1.0], endurance=[8.0, np.inf]
    )
    r = solve(pr, method)
    assert 1 not in r.routes[0]
    assert r.route_times[0] <= 8.0
    assert r.makespan == pytest.approx(20.0)


@pytest.mark.parametrize("method", METHODS)
def test_no_waypoints(method: str) -> None:
    pr = euclidean_problem(line([0.0, 5.0]), np.zeros((0, 2)), 1.0)
    r = solve(pr, method)
    assert r.routes == ((), ())
    assert r.makespan == 0.0
    assert r.status == "optimal"


@pytest.mark.parametrize("method", METHODS)
def test_more_uavs_than_waypoints(method: str) -> None:
    pr = euclidean_problem(line([0.0, 7.0, 20.0]), line([9.0]), [1.0, 1.0, 5.0])
    r = solve(pr, method)
    # UAV 1 needs 2 s, UAV 2 needs 11 / 5 = 2.2 s.
    assert r.routes == ((), (0,), ())
    assert r.makespan == pytest.approx(2.0)


@pytest.mark.parametrize("method", METHODS)
def test_unreachable_pair_is_avoided(method: str) -> None:
    s2w = np.array([[np.inf, 1.0], [5.0, 5.0]])
    w2w = np.array([[0.0, 50.0], [50.0, 0.0]])
    pr = AssignmentProblem(start_to_waypoint=s2w, waypoint_to_waypoint=w2w, speeds=[1.0, 1.0])
    r = solve(pr, method)
    assert 0 in r.routes[1]
    assert r.makespan == pytest.approx(5.0)


def test_named_routes_use_ids() -> None:
    pr = euclidean_problem(
        line([0.0, 10.0]), line([1.0, 9.0]), 1.0, uav_ids=("a", "b"), waypoint_ids=("w1", "w9")
    )
    r = solve_assignment(pr)
    assert r.named_routes() == {"a": ["w1"], "b": ["w9"]}
    d = r.as_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["routes"] == {
        "a": {"waypoints": ["w1"], "visit_times_s": [1.0], "flight_time_s": 1.0},
        "b": {"waypoints": ["w9"], "visit_times_s": [1.0], "flight_time_s": 1.0},
    }
    assert d["makespan_s"] == pytest.approx(1.0)


def test_auto_enumerates_small_missions() -> None:
    rng = np.random.default_rng(0)
    small = euclidean_problem(rng.uniform(0, 100, (3, 2)), rng.uniform(0, 100, (6, 2)), 1.0)
    assert solve_assignment(small).method == "enumeration"
    big = euclidean_problem(
        rng.uniform(0, 100, (3, 2)), rng.uniform(0, 100, (AUTO_ENUMERATION_MAX + 1, 2)), 1.0
    )
    assert solve_assignment(big, iterations=20).method == "ils"


def test_enumeration_is_deterministic() -> None:
    rng = np.random.default_rng(4)
    pr = euclidean_problem(rng.uniform(0, 100, (4, 2)), rng.uniform(0, 100, (9, 2)), 1.0)
    a = solve_assignment(pr, method="enumeration", seed=3)
    b = solve_assignment(pr, method="enumeration", seed=3)
    assert a.routes == b.routes
    assert a.objective == b.objective


# ---- Held-Karp columns ----------------------------------------------------------------


@pytest.mark.parametrize("ret", [False, True])
def test_held_karp_matches_all_permutations(ret: bool) -> None:
    rng = np.random.default_rng(11)
    n = 6
    pr = euclidean_problem(
        rng.uniform(0, 50, (2, 2)), rng.uniform(0, 50, (n, 2)), [1.5, 0.7], return_to_start=ret
    )
    cols = build_columns(pr)
    for p in range(2):
        for mask in range(1 << n):
            members = [i for i in range(n) if mask >> i & 1]
            best = min(
                _route_time(pr, p, order) for order in itertools.permutations(members)
            ) if members else 0.0
            assert cols.time[p, mask] == pytest.approx(best, rel=1e-12, abs=1e-12)
            route = cols.route(p, mask)
            assert sorted(route) == members
            if route:
                assert _route_time(pr, p, route) == pytest.approx(best, rel=1e-12, abs=1e-12)
                assert cols.visit_times(p, mask)[-1] == pytest.approx(
                    _route_time(pr, p, route) - (
                        pr.home_distance[route[-1], p] / pr.speeds[p] if ret else 0.0
                    )
                )


def _route_time(pr: AssignmentProblem, p: int, order: tuple[int, ...] | list[int]) -> float:
    """Flight time of UAV p along `order` (non-empty), the reference for Held-Karp."""
    d = pr.start_to_waypoint[p, order[0]]
    d += sum(pr.waypoint_to_waypoint[a, b] for a, b in itertools.pairwise(order))
    if pr.return_to_start:
        d += pr.home_distance[order[-1], p]
    return float(d / pr.speeds[p])


def test_endurance_removes_long_columns() -> None:
    pr = euclidean_problem(line([0.0]), line([1.0, 5.0]), 1.0, endurance=[3.0])
    cols = build_columns(pr)
    assert cols.time[0, 0b01] == pytest.approx(1.0)
    assert math.isinf(cols.time[0, 0b10])
    assert math.isinf(cols.time[0, 0b11])


def test_metric_detection() -> None:
    rng = np.random.default_rng(2)
    assert is_metric(euclidean_problem(rng.uniform(0, 1, (2, 3)), rng.uniform(0, 1, (5, 3)), 1.0))
    w2w = np.array([[0.0, 1.0, 10.0], [1.0, 0.0, 1.0], [10.0, 1.0, 0.0]])
    pr = AssignmentProblem(start_to_waypoint=np.ones((1, 3)), waypoint_to_waypoint=w2w, speeds=[1])
    assert not is_metric(pr)


# ---- infeasibility and input errors ----------------------------------------------


@pytest.mark.parametrize("method", METHODS)
def test_waypoint_out_of_reach_is_infeasible(method: str) -> None:
    pr = euclidean_problem(
        line([0.0, 1.0]), line([5.0, 50.0]), 1.0, endurance=[20.0, 20.0],
        waypoint_ids=("near", "far"),
    )
    with pytest.raises(InfeasibleError, match="far"):
        solve(pr, method)


@pytest.mark.parametrize("method", METHODS)
def test_endurance_too_short_for_all_waypoints_together(method: str) -> None:
    # Each waypoint alone is reachable (10 s), both together are not (30 s > 15 s).
    pr = euclidean_problem(line([0.0]), line([10.0, -10.0]), 1.0, endurance=[15.0])
    with pytest.raises(InfeasibleError, match="endurance"):
        solve(pr, method)


def test_unreachable_everywhere_is_infeasible() -> None:
    pr = AssignmentProblem(
        start_to_waypoint=np.array([[1.0, np.inf]]),
        waypoint_to_waypoint=np.array([[0.0, np.inf], [np.inf, 0.0]]),
        speeds=[1.0],
        waypoint_ids=("a", "b"),
    )
    with pytest.raises(InfeasibleError, match="b"):
        solve_assignment(pr)


def test_infeasible_error_is_a_runtime_error() -> None:
    assert issubclass(InfeasibleError, RuntimeError)
    assert issubclass(AssignmentInputError, ValueError)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"start_to_waypoint": np.ones(3)}, "start_to_waypoint"),
        ({"start_to_waypoint": np.ones((0, 2))}, "start_to_waypoint"),
        ({"waypoint_to_waypoint": np.ones((3, 3))}, "waypoint_to_waypoint"),
        ({"waypoint_to_waypoint": np.array([[0.0, 1.0], [2.0, 0.0]])}, "symmetric"),
        ({"waypoint_to_waypoint": np.array([[0.0, np.nan], [np.nan, 0.0]])}, "NaN"),
        ({"start_to_waypoint": np.array([[1.0, -1.0]])}, "start_to_waypoint"),
        ({"speeds": [0.0]}, "speeds"),
        ({"speeds": [1.0, 2.0]}, "speeds"),
        ({"speeds": [np.inf]}, "speeds"),
        ({"alpha": -1.0}, "alpha"),
        ({"alpha": np.nan}, "alpha"),
        ({"endurance": [0.0]}, "endurance"),
        ({"waypoint_to_start": np.ones((3, 1))}, "waypoint_to_start"),
        ({"uav_ids": ("a", "b")}, "uav_ids"),
        ({"waypoint_ids": ("a",)}, "waypoint_ids"),
        ({"start_to_waypoint": [["x", 1.0]]}, "start_to_waypoint"),
    ],
)
def test_bad_input_names_the_field(kwargs: dict[str, object], field: str) -> None:
    base: dict[str, object] = {
        "start_to_waypoint": np.array([[1.0, 2.0]]),
        "waypoint_to_waypoint": np.array([[0.0, 1.0], [1.0, 0.0]]),
        "speeds": [1.0],
    }
    base.update(kwargs)
    with pytest.raises(AssignmentInputError, match=field):
        AssignmentProblem(**base)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"method": "magic"}, "method"),
        ({"time_limit_s": 0.0}, "time_limit_s"),
        ({"iterations": -1}, "iterations"),
    ],
)
def test_bad_solver_arguments(kwargs: dict[str, object], field: str) -> None:
    pr = euclidean_problem(line([0.0]), line([1.0]), 1.0)
    with pytest.raises(AssignmentInputError, match=field):
        solve_assignment(pr, **kwargs)  # type: ignore[arg-type]


def test_evaluate_routes_rejects_a_non_partition() -> None:
    pr = euclidean_problem(line([0.0, 1.0]), line([1.0, 2.0]), 1.0)
    with pytest.raises(AssignmentInputError, match="exactly once"):
        evaluate_routes(pr, [(0,), (0,)])
    with pytest.raises(AssignmentInputError, match="routes"):
        evaluate_routes(pr, [(0, 1)])


def test_planner_assignment_reads_no_clock() -> None:
    src = Path(__file__).resolve().parents[1] / "planner" / "assignment"
    for path in src.glob("*.py"):
        text = path.read_text()
        for banned in ("import time", "from time", "datetime", "perf_counter", "monotonic"):
            assert banned not in text, f"{path.name} uses {banned}"


def test_problem_keeps_its_own_read_only_copy() -> None:
    s2w = np.array([[1.0, 2.0]])
    pr = AssignmentProblem(
        start_to_waypoint=s2w, waypoint_to_waypoint=np.array([[0.0, 1.0], [1.0, 0.0]]), speeds=[1.0]
    )
    s2w[0, 0] = 99.0
    assert pr.start_to_waypoint[0, 0] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        pr.start_to_waypoint[0, 0] = 5.0
    np.testing.assert_array_equal(pr.home_distance, [[1.0], [2.0]])
