"""The trust rules (agent.trust) one by one, and in the cores that use them: the leader
(LeaderCore), the agent's peer table and assignment check. No sockets."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from agent.leader import LeaderSettings
from agent.trust import (
    EPOCH_LIMIT,
    ObstacleGate,
    Rejection,
    RejectionCounter,
    TrustLimits,
    check_assignment,
    check_epoch,
    check_obstacle,
    check_obstacle_bounds,
    check_stamp,
    gossip_corroborated,
    guarded,
    next_epoch,
    rebuild_epoch,
)
from comms.fields import INT64_MAX
from comms.messages import (
    AgentMode,
    AgentStatus,
    Assignment,
    BoxGeometry,
    Command,
    ObstacleDiscovered,
    PolytopeGeometry,
    RejectionCount,
)
from tests.test_leader import POS, UAVS, Driver, arrive, routes_of, started, state, visit

S = 1_000_000_000
NOW_NS = 1_800_000_000 * S


def assignment(leader: str = "leader", epoch: int = 1, stamp_ns: int = NOW_NS) -> Assignment:
    return Assignment(mission_epoch=epoch, leader_id=leader, uav_id="u1",
                      command=Command.LAND, waypoints=(), obstacle_map_version=0,
                      stamp_ns=stamp_ns)


def box_report(reporter: str, oid: str, lo: tuple[float, ...], hi: tuple[float, ...],
               stamp_ns: int = 0) -> ObstacleDiscovered:
    return ObstacleDiscovered(reporter_id=reporter, obstacle_id=oid, obstacle_map_version=0,
                              stamp_ns=stamp_ns, geometry=BoxGeometry(min_enu_m=lo, max_enu_m=hi))


# --- the rules -----------------------------------------------------------------------


def test_epochs_stay_in_a_window_and_never_overflow() -> None:
    assert check_epoch(5, None) is None and check_epoch(EPOCH_LIMIT, None) is None
    assert check_epoch(EPOCH_LIMIT + 1, None) is Rejection.EPOCH_OUT_OF_WINDOW
    assert check_epoch(INT64_MAX, 3) is Rejection.EPOCH_OUT_OF_WINDOW
    assert check_epoch(3 + 10_000, 3) is None
    assert check_epoch(3 + 10_001, 3) is Rejection.EPOCH_OUT_OF_WINDOW
    assert check_epoch(2, 3) is None  # older: the route rules ignore it, not a trust matter
    assert next_epoch(3, 7) == 8
    with pytest.raises(OverflowError):
        next_epoch(EPOCH_LIMIT)
    # one UAV claiming an epoch far ahead does not drag a restarted leader along
    assert rebuild_epoch([0, 12, 14, EPOCH_LIMIT]) == 14
    assert rebuild_epoch([]) == 0 and rebuild_epoch([0, 0]) == 0


def test_stamps_from_the_future_beyond_the_skew_are_refused() -> None:
    limits = TrustLimits(clock_skew_s=2.0)
    assert check_stamp(NOW_NS + 2 * S, NOW_NS, limits) is None
    assert check_stamp(NOW_NS + 2 * S + 1, NOW_NS, limits) is Rejection.FUTURE_STAMP
    assert check_stamp(0, NOW_NS, limits) is None


def test_assignments_only_from_the_configured_leader() -> None:
    ok = dict(leader_id="leader", current_epoch=4, now_ns=NOW_NS)
    assert check_assignment(assignment(), **ok) is None  # type: ignore[arg-type]
    assert check_assignment(assignment("mallory"), **ok) is Rejection.NOT_LEADER  # type: ignore[arg-type]
    assert check_assignment(assignment(epoch=INT64_MAX), **ok) \
        is Rejection.EPOCH_OUT_OF_WINDOW  # type: ignore[arg-type]
    assert check_assignment(assignment(stamp_ns=NOW_NS + 60 * S), **ok) \
        is Rejection.FUTURE_STAMP  # type: ignore[arg-type]


def test_gossip_needs_every_other_reporter_up_to_two() -> None:
    assert gossip_corroborated(["u1"], present_others=1)
    assert not gossip_corroborated(["u1"], present_others=2)
    assert gossip_corroborated(["u1", "u2"], present_others=5)
    assert gossip_corroborated(["u1", "u1"], present_others=0)


def test_obstacle_reports_are_capped_in_rate_and_count_per_uav() -> None:
    gate = ObstacleGate(TrustLimits(obstacle_rate_per_s=1.0, obstacle_burst=2,
                                    obstacles_per_uav=3))
    for oid in ("a", "b"):
        assert gate.admit("u1", oid, 0.0) is None
        gate.accept("u1", oid)
    assert gate.admit("u1", "c", 0.0) is Rejection.OBSTACLE_RATE
    assert gate.admit("u1", "a", 0.0) is None  # a repeat costs nothing
    assert gate.admit("u2", "c", 0.0) is None  # another UAV has its own bucket
    assert gate.admit("u1", "c", 1.0) is None
    assert gate.admit("u1", "x", 2.0) is None  # admitted, refused later: not counted
    gate.accept("u1", "c")
    assert gate.admit("u1", "d", 10.0) is Rejection.OBSTACLE_COUNT


def test_obstacles_must_be_small_and_within_the_reporters_sensor_range() -> None:
    limits = TrustLimits(obstacle_max_extent_m=100.0, sensor_slack_m=5.0)
    assert check_obstacle_bounds((10, 0), (20, 5), (0.0, 0.0), 8.0, limits) is None
    assert check_obstacle_bounds((20, 0), (30, 5), (0.0, 0.0), 8.0, limits) \
        is Rejection.OBSTACLE_OUT_OF_RANGE
    assert check_obstacle_bounds((-1e7, -1e7), (1e7, 1e7), (0.0, 0.0), 8.0, limits) \
        is Rejection.OBSTACLE_TOO_LARGE
    assert check_obstacle_bounds((10, 0), (20, 5), None, 8.0, limits) \
        is Rejection.OBSTACLE_OUT_OF_RANGE  # nowhere known: not plausible
    assert check_obstacle_bounds((1e6, 0), (1e6 + 1, 1), (0.0, 0.0), math.inf, limits) is None
    wrong = box_report("u1", "o", (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert check_obstacle(wrong, 2, (0.0, 0.0), 8.0) is Rejection.OBSTACLE_BAD_SHAPE
    unbounded = ObstacleDiscovered(
        reporter_id="u1", obstacle_id="o", obstacle_map_version=0, stamp_ns=0,
        geometry=PolytopeGeometry.from_ab([[1, 0], [0, 1], [1, 1]], [1, 1, 1]))
    assert check_obstacle(unbounded, 2, (0.0, 0.0), 8.0) is Rejection.OBSTACLE_BAD_SHAPE


def test_counter_logs_each_reason_once_and_guarded_never_raises() -> None:
    lines: list[str] = []
    counter = RejectionCounter(lines.append)
    counter.count(Rejection.NOT_LEADER, "from mallory")
    counter.count(Rejection.NOT_LEADER)

    def boom(item: int) -> None:
        raise OverflowError(f"item {item}")

    safe = guarded(boom, counter)
    safe(1)
    safe(2)
    assert counter.by_reason() == {"handler_error": 2, "not_leader": 2}
    assert counter.total == 4
    assert len(lines) == 2 and "OverflowError: item 1" in lines[1]


def test_limits_are_checked() -> None:
    for bad in ({"epoch_window": 0}, {"clock_skew_s": math.nan}, {"obstacle_burst": 0},
                {"visit_slack_m": -1.0}):
        with pytest.raises(ValueError):
            TrustLimits(**bad)  # type: ignore[arg-type]


def test_agent_status_carries_the_refusals_by_reason() -> None:
    status = AgentStatus(
        uav_id="u1", stamp_ns=1, mode=AgentMode.FLYING, mission_epoch=1, plan_step=0,
        last_plan_status=None, last_solve_s=None, max_solve_s=None, max_setpoint_gap_s=None,
        fallback_count=0, consecutive_overruns=0, dropped_message_count=0, detail="",
        rejected_by_reason=(RejectionCount(reason="not_leader", count=3),))
    assert status.rejected_by_reason[0].count == 3
    with pytest.raises(ValueError):
        replace(status, rejected_by_reason=(RejectionCount(reason="x", count=1),) * 2)


# --- in the leader -------------------------------------------------------------------


def test_an_epoch_at_the_int64_limit_does_not_kill_the_leader() -> None:
    """The attack of the issue: one state with mission_epoch 2^63-1; the next Assignment
    used to overflow the schema."""
    d, _ = started()
    hostile = state("u1", epoch=INT64_MAX, mode=AgentMode.FLYING)
    d.core.on_state(hostile, d.now)
    d.core.on_token("u2", False, d.now)  # forces a new epoch
    d.refresh(["u1", "u3"])
    new = d.tick()
    assert {a.mission_epoch for a in new.assignments} == {2}
    assert d.core.rejections.by_reason() == {"epoch_out_of_window": 1}


def test_a_restarted_leader_is_not_dragged_ahead_by_one_uav() -> None:
    d = Driver(LeaderSettings(rebuild_window_s=0.5))
    for u, epoch in zip(UAVS, (7, 7, EPOCH_LIMIT), strict=True):
        d.core.on_token(u, True, d.now)
        d.core.on_state(state(u, epoch=epoch, mode=AgentMode.HOLDING), d.now)
    d.tick()
    out = d.tick(0.5)
    assert {a.mission_epoch for a in out.assignments} == {8}


def test_the_leader_refuses_future_stamps() -> None:
    d, _ = started()
    future = replace(state("u1"), stamp_ns=NOW_NS + 3600 * S)
    d.core.on_state(future, d.now, NOW_NS)
    assert d.core.rejections.by_reason() == {"future_stamp": 1}


def test_a_visit_far_from_the_visitors_own_states_is_refused() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    owner = next(u for u, r in routes.items() if r)
    w = routes[owner][0]
    d.core.on_visit(visit(owner, w), d.now)  # its states are still at its start: waits
    assert w not in d.core.visits
    d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING), d.now)
    d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING), d.now)
    d.tick(3.0)
    d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING), d.now)
    assert w not in d.core.visits
    assert d.core.rejections.by_reason() == {"visit_far": 1}
    arrive(d, owner, w)  # it really gets there
    assert d.core.visits[w].uav_id == owner


def test_a_visit_waits_for_the_state_that_shows_it() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    owner = next(u for u, r in routes.items() if r)
    w = routes[owner][0]
    report = visit(owner, w)
    d.core.on_visit(report, d.now)
    d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING, position=POS[w]), d.now)
    assert d.core.visits[w].uav_id == owner and d.core.rejections.by_reason() == {}


def test_obstacle_floods_are_capped_and_absurd_boxes_refused() -> None:
    d, _ = started()
    start = d.core.views["u1"].state
    assert start is not None
    x, y = start.position_enu_m
    for i in range(200):
        d.core.on_obstacle(box_report("u1", f"o{i}", (x + 1, y + 1), (x + 2, y + 2)), d.now)
    d.core.on_obstacle(box_report("u2", "huge", (-1e7, -1e7), (1e7, 1e7)), d.now)
    assert len(d.core.obstacles) == TrustLimits().obstacle_burst
    assert d.core.rejections.by_reason() == {
        "obstacle_rate": 200 - TrustLimits().obstacle_burst, "obstacle_too_large": 1}


