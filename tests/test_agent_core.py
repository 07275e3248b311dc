"""The agent's core without sockets: messages and telemetry in with the time, decisions out.

Planning outcomes come from the real planner (one receding-horizon step on HiGHS, solved
here in the test's thread, as the worker would)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.agent_core import (
    LINK_SETTLE_S,
    OFFBOARD_GRACE_S,
    ORDER_LISTEN_S,
    RECOVERY_RETRY_S,
    STALL_STEPS,
    Action,
    AgentCore,
    AssignmentRecord,
    BringUp,
    CoreSettings,
    VisitRecord,
)
from agent.planning_worker import PlanJob, PlanOutcome
from agent.vehicle import VehicleTelemetry
from comms.messages import (
    AgentMode,
    AssignedWaypoint,
    Assignment,
    BoxGeometry,
    Command,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    UavState,
    WaypointVisited,
    group_visits,
    visit_pairs,
)
from planner.horizon import plan_step
from planner.navigator import Navigator, NavigatorSettings, WorldMap
from planner.scenario import Scenario, load_scenario
from tests.agent_harness import write_scenario

LINK_TIMEOUT_S = 1.0
RATE_HZ = 20.0


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    return load_scenario(write_scenario(Path(tmp_path_factory.mktemp("core"))))


def _core(scenario: Scenario) -> AgentCore:
    core = AgentCore(scenario, "uav1", CoreSettings(
        dt_wall_s=1.0, budget_s=0.5, time_scale=1.0, setpoint_rate_hz=RATE_HZ,
        link_timeout_s=LINK_TIMEOUT_S))
    core.start(0.0)
    return core


def _tel(position: tuple[float, float, float] = (0.0, 0.0, 3.0), *,
         mode: str = "OFFBOARD", in_air: bool = True,
         armed: bool | None = None) -> VehicleTelemetry:
    return VehicleTelemetry(position_enu_m=position, velocity_enu_m_s=(0.0, 0.0, 0.0),
                            armed=in_air if armed is None else armed, in_air=in_air,
                            flight_mode=mode,
                            landed_state="IN_AIR" if in_air else "ON_GROUND", connected=True)


def _assignment(epoch: int, ids: list[str], command: Command = Command.FLY,
                known: tuple[tuple[str, str], ...] = ()) -> Assignment:
    pos = {"wp1": (20.0, 2.0), "wp2": (30.0, 14.0), "wp3": (15.0, 25.0)}
    return Assignment(mission_epoch=epoch, leader_id="leader", uav_id="uav1", command=command,
                      waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=pos[w])
                                      for w in ids), obstacle_map_version=0, stamp_ns=1,
                      known_visits=group_visits(known))


def _flying(scenario: Scenario, route: list[str] | None = None) -> AgentCore:
    """A core brought up in offboard at t = 0, flying `route` (wp1, wp2 by default)."""
    core = _core(scenario)
    assert core.bring_up(_tel(), 0.0) is BringUp.IN_AIR
    core.hold_up_m = 3.0
    assert core.offboard_started(0.0).replan
    core.on_assignment(_assignment(1, route or ["wp1", "wp2"]), 0.0)
    return core


def _outcome(scenario: Scenario, job: PlanJob, solve_s: float = 0.05) -> PlanOutcome:
    """One real planning step for `job`, as the worker computes it."""
    world = WorldMap.of_scenario(scenario)
    nav = Navigator(NavigatorSettings.of_scenario(scenario, "uav1"), world, job.route)
    inp = nav.step_input(job.position, job.velocity, job.others)
    return PlanOutcome(job, inp, plan_step(inp), solve_s, world.version)


def test_bring_up_modes_and_holding_details(scenario: Scenario) -> None:
    core = _core(scenario)
    assert core.mode is AgentMode.STARTING
    assert core.bring_up(_tel(in_air=False), 0.0) is BringUp.ON_GROUND
    core.checked(0.5)  # listening for orders first
    assert core.mode is AgentMode.STARTING and "listening" in core.detail
    ready = core.control_tick(ORDER_LISTEN_S, 1, 0.0, _tel(in_air=False))
    assert core.mode is AgentMode.READY and ready.out.status_now
    assert ready.action is Action.NOTHING  # never arms by itself
    core.offboard_started(1.0)
    assert core.mode is AgentMode.HOLDING and core.detail == "no assignment: holding"
    out = core.on_assignment(_assignment(1, ["wp1"]), 1.5)
    assert core.mode is AgentMode.FLYING and out.replan and out.record_received
    assert out.records == [AssignmentRecord(("wp1",), "epoch 1 fly")]
    assert core.counters.assignments_accepted == 1
    core.on_assignment(_assignment(2, ["wp1"], Command.HOLD), 2.0)
    assert core.mode is AgentMode.HOLDING and core.detail == "commanded to hold"
    older = core.on_assignment(_assignment(1, ["wp1"]), 2.5)
    assert not older.replan and core.route.epoch == 2 and core.route.ignored_older == 1
    assert any("older" in line for _, line in older.log)


def test_assignment_visits_are_learned_whatever_the_epoch(scenario: Scenario) -> None:
    core = _flying(scenario)
    core.on_assignment(_assignment(0, ["wp3"], known=(("uav2", "wp3"),)), 1.0)
    assert core.route.epoch == 1  # the epoch is older: the route stays
    assert set(visit_pairs(core.known_visits.groups())) == {("uav2", "wp3")}


def test_a_visit_is_published_recorded_and_known(scenario: Scenario) -> None:
    core = _flying(scenario)
    far = core.control_tick(0.1, 100, 0.0, _tel((5.0, 0.0, 3.0)))
    assert far.action is Action.SEND and not far.out.publish
    near = core.control_tick(4.0, 200, 0.0, _tel((20.5, 2.5, 3.0)))  # within ε = 1 m
    visits = [m for m in near.out.publish if isinstance(m, WaypointVisited)]
    assert [(v.waypoint_id, v.mission_epoch, v.stamp_ns) for v in visits] == [("wp1", 1, 200)]
    assert near.out.records == [VisitRecord("wp1", 4.0)]
    assert core.route.visited == ("wp1",) and core.known_visits.visited("wp1")
    state = core.state_message(_tel((20.5, 2.5, 3.0)), 300)
    assert state is not None and state.visited_waypoint_ids == ("wp1",)
    assert state.next_waypoint_id == "wp2" and state.position_enu_m == (20.5, 2.5)


def test_link_loss_zeroes_the_setpoint_then_recovery_takes_over(scenario: Scenario) -> None:
    core = _flying(scenario)
    lost = core.control_tick(0.1, 1, LINK_TIMEOUT_S + 0.1, _tel())
    assert core.mode is AgentMode.FAILSAFE and "link lost" in core.detail
    assert lost.action is Action.SEND and lost.setpoint == (0.0, 0.0, 0.0) and lost.pause_gap
    assert lost.out.status_now and core.counters.link_losses == 1
    core.control_tick(0.15, 1, LINK_TIMEOUT_S + 0.2, _tel())
    assert core.counters.link_losses == 1  # one loss, however long
    job, _ = core.plan_job(0.2, 0.2, _tel(), busy=False, submitted_s=0.0)
    assert job is None  # no planning without a link
    back_at = 0.25
    settling = core.control_tick(back_at, 1, 0.0, _tel(mode="HOLD"))
    assert settling.action is Action.NOTHING  # the mode may still be the one before the loss
    assert any("link back" in line for _, line in settling.out.log)
    t = back_at + LINK_SETTLE_S
    retry = core.control_tick(t, 1, 0.0, _tel(mode="HOLD"))
    assert retry.action is Action.RECOVER
    core.recovery_failed("denied")
    assert core.mode is AgentMode.FAILSAFE and "denied" in core.detail
    early = core.control_tick(t + RECOVERY_RETRY_S / 2, 1, 0.0, _tel(mode="HOLD"))
    assert early.action is Action.NOTHING  # one attempt per RECOVERY_RETRY_S
    again = core.control_tick(t + RECOVERY_RETRY_S, 1, 0.0, _tel(mode="HOLD"))
    assert again.action is Action.RECOVER
    back = core.offboard_started(t + RECOVERY_RETRY_S + 0.1)
    assert back.replan and core.mode is AgentMode.FLYING and core.counters.recoveries == 1


def test_a_late_tick_does_not_read_the_link_as_lost(scenario: Scenario) -> None:
    core = _flying(scenario)
    core.control_tick(0.0, 1, 0.0, _tel())
    starved = core.control_tick(LINK_TIMEOUT_S, 1, LINK_TIMEOUT_S + 0.1, _tel())
    assert starved.action is Action.SEND and core.mode is AgentMode.FLYING
    core.control_tick(LINK_TIMEOUT_S + 0.05, 1, LINK_TIMEOUT_S + 0.15, _tel())
    assert core.mode is AgentMode.FAILSAFE  # the next tick looks again


def test_leaving_offboard_after_the_grace_is_a_hand_over_or_the_agents_stall(
        scenario: Scenario) -> None:
    core = _flying(scenario)
    inside = core.control_tick(OFFBOARD_GRACE_S / 2, 1, 0.0, _tel(mode="HOLD"))
    assert inside.action is Action.SEND and core.mode is AgentMode.FLYING
    for k in range(round(OFFBOARD_GRACE_S * RATE_HZ) + 1):  # streaming: not the agent's drop
        core.setpoint_sent(k / RATE_HZ)
    out = core.control_tick(OFFBOARD_GRACE_S + 0.1, 1, 0.0, _tel(mode="POSCTL"))
    assert out.action is Action.NOTHING and out.out.status_now
    assert core.mode is AgentMode.OPERATOR and "autopilot in POSCTL" in core.detail
    assert not core.in_offboard
    stalled = _flying(scenario)  # no setpoint sent since offboard began: its own stall
    stalled.control_tick(OFFBOARD_GRACE_S + 0.1, 1, 0.0, _tel(mode="HOLD"))
    assert stalled.mode is AgentMode.FAILSAFE
    assert "left offboard (mode HOLD)" in stalled.detail


def test_land_command_lands_then_landed(scenario: Scenario) -> None:
    core = _flying(scenario)
    core.on_assignment(_assignment(2, [], Command.LAND), 1.0)
    tick = core.control_tick(1.1, 1, 0.0, _tel())
    assert tick.action is Action.LAND and not core.in_offboard
    core.landing()
    assert core.mode is AgentMode.LANDING
    assert core.control_tick(1.2, 1, 0.0, _tel()).action is Action.NOTHING
    core.control_tick(5.0, 1, 0.0, _tel(in_air=False))
    assert core.mode is AgentMode.LANDED
    lost = core.control_tick(9.0, 1, 9.0, _tel(in_air=False))
    assert core.mode is AgentMode.LANDED and lost.action is Action.NOTHING  # no failsafe
    refused = _flying(scenario)
    refused.on_assignment(_assignment(2, [], Command.LAND), 1.0)
    refused.control_tick(1.1, 1, 0.0, _tel())
    assert refused.land_refused("busy").status_now and refused.mode is AgentMode.FAILSAFE


def test_overruns_stall_then_a_step_in_time_flies_its_plan(scenario: Scenario) -> None:
    core = _flying(scenario)
    job, _ = core.plan_job(0.0, 1000.0, _tel(), busy=False, submitted_s=0.0)
    assert job is not None and job.step == 0 and job.route == ("wp1", "wp2")
    assert job.reset_warm and job.stamp_ns == 1000 * 10**9
    for k in range(STALL_STEPS):
        none, out = core.plan_job(1.0 + k, 1001.0 + k, _tel(), busy=True, submitted_s=0.0)
        assert none is None and core.counters.overruns == k + 1
    assert core.mode is AgentMode.STALLED and any("stalled" in m for _, m in out.log)
    assert core.control_tick(2.5, 1, 0.0, _tel()).setpoint[:2] == (0.0, 0.0)  # holds
    late = core.late_result(_outcome(scenario, job, 0.9), None)
    assert not late.log and core.counters.late_results == 1
    assert core.counters.solve_times_s[-1] == 0.9
    job2, _ = core.plan_job(3.0, 1003.0, _tel(), busy=False, submitted_s=0.0)
    assert job2 is not None and job2.step == 1 and not job2.reset_warm
    out = core.on_outcome(_outcome(scenario, job2), 3.0)
    assert core.mode is AgentMode.FLYING and core.counters.consecutive_overruns == 0
    plans = [m for m in out.publish if isinstance(m, PlannedHorizon)]
    assert len(plans) == 1 and plans[0].plan_step == 1 and plans[0].mission_epoch == 1
    assert plans[0].stamp_ns == job2.stamp_ns and core.track is not None
    assert core.last_status in (PlanStatus.OPTIMAL, PlanStatus.INCUMBENT)
    sp = core.control_tick(3.05, 1, 0.0, _tel())
    expected = core.track.velocity_at(3.05 + 1.0 / RATE_HZ)
    assert sp.action is Action.SEND and np.allclose(sp.setpoint[:2], expected)
    assert np.linalg.norm(sp.setpoint[:2]) > 0.1  # under way to wp1
    failed = core.step_failed(2, ArithmeticError("boom"))
    assert core.counters.failed_steps == 1 and any("boom" in m for _, m in failed.log)


def test_a_waypoint_reached_during_the_solve_asks_for_a_new_plan(scenario: Scenario) -> None:
    core = _flying(scenario)
    job, _ = core.plan_job(0.0, 10.0, _tel((19.0, 1.0, 3.0)), busy=False, submitted_s=0.0)
    assert job is not None
    core.control_tick(0.1, 1, 0.0, _tel((20.0, 2.0, 3.0)))  # wp1 reached meanwhile
    out = core.on_outcome(_outcome(scenario, job), 0.0)
    assert out.replan and core.track is None
    assert [m for m in out.publish if isinstance(m, PlannedHorizon)]  # still published


def test_obstacles_seen_reported_and_heard(scenario: Scenario) -> None:
    core = _flying(scenario, ["wp2"])
    quiet = core.control_tick(0.1, 1, 0.0, _tel((0.0, 0.0, 3.0)))
    assert not [m for m in quiet.out.publish if isinstance(m, ObstacleDiscovered)]
    seen = core.control_tick(0.2, 7, 0.0, _tel((22.0, 8.0, 3.0)))  # 'hidden' within 8 m
    reports = [m for m in seen.out.publish if isinstance(m, ObstacleDiscovered)]
    assert [(r.obstacle_id, r.reporter_id, r.stamp_ns) for r in reports] == [("hidden", "uav1", 7)]
    assert seen.out.replan and core.snapshot(0).obstacles_reported == ("hidden",)
    job, _ = core.plan_job(0.3, 10.0, _tel((22.0, 8.0, 3.0)), busy=False, submitted_s=0.0)
    assert job is not None and [o.id for o in job.new_obstacles] == ["hidden"]
    again = core.control_tick(0.4, 8, 0.0, _tel((22.0, 8.0, 3.0)))
    assert not [m for m in again.out.publish if isinstance(m, ObstacleDiscovered)]

    other = _flying(scenario)
    report = replace(reports[0], reporter_id="uav2")
    unplaced = other.on_obstacle(report, 1.0)  # no state of uav2 yet: cannot be checked
    assert not unplaced.replan and other.rejections.by_reason() == {"obstacle_out_of_range": 1}
    other.on_state(UavState(uav_id="uav2", stamp_ns=1, mission_epoch=1, mode=AgentMode.FLYING,
                            position_enu_m=(22.0, 8.0), velocity_enu_m_s=(0.0, 0.0),
                            next_waypoint_index=0, next_waypoint_id=None,
                            visited_waypoint_ids=()), 1.0)
    heard = other.on_obstacle(report, 1.5)
    assert heard.replan and heard.record_received and heard.dropped is None
    own = other.on_obstacle(reports[0], 1.5)
    assert not own.record_received and not own.replan
    bad = replace(report, obstacle_id="new",
                  geometry=BoxGeometry(min_enu_m=(0.0, 0.0), max_enu_m=(0.0, 1.0)))
    refused = other.on_obstacle(bad, 2.5)
    assert not refused.replan and other.rejections.by_reason()["obstacle_bad_shape"] == 1


def test_peer_messages_feed_the_plans_and_the_visit_book(scenario: Scenario) -> None:
    core = _flying(scenario)
    positions = np.array([[0.0, 40.0 - k] for k in range(9)])
    plan = PlannedHorizon.from_arrays(
        positions_enu_m=positions, velocities_enu_m_s=np.zeros_like(positions),
        uav_id="uav2", stamp_ns=10 * 10**9, mission_epoch=1, plan_step=0, dt_s=1.0,
        status=PlanStatus.OPTIMAL)
    assert core.on_plan(plan, 0.5).record_received
    assert not core.on_plan(replace(plan, uav_id="uav1"), 0.5).record_received
    job, _ = core.plan_job(1.0, 11.0, _tel(), busy=False, submitted_s=0.0)
    assert job is not None and [o.id for o in job.others] == ["uav2"]
    assert np.allclose(job.others[0].positions[0], (0.0, 39.0))  # resampled at t = 11 s
    state = UavState(uav_id="uav2", stamp_ns=1, mission_epoch=1, mode=AgentMode.FLYING,
                     position_enu_m=(0.0, 39.0), velocity_enu_m_s=(0.0, -1.0),
                     next_waypoint_index=0, next_waypoint_id=None,
                     visited_waypoint_ids=("wp3",))
    assert not core.on_state(state, 1.0).record_received
    core.on_visit(WaypointVisited(uav_id="uav2", waypoint_id="wp2", mission_epoch=1,
                                  stamp_ns=2, position_enu_m=(30.0, 14.0)), 1.0)
    assert set(visit_pairs(core.known_visits.groups())) == {("uav2", "wp3"), ("uav2", "wp2")}


def test_status_and_counters(scenario: Scenario) -> None:
    core = _flying(scenario)
    core.control_tick(0.0, 1, 0.0, _tel())
    core.setpoint_sent(0.0)
    core.setpoint_sent(0.2)
    status = core.status_message(5, dropped_messages=3)
    assert status.mode is AgentMode.FLYING and status.mission_epoch == 1
    assert status.dropped_message_count == 3 and status.max_setpoint_gap_s == pytest.approx(0.2)
    assert core.status_line() == "flying, epoch 1, 2 waypoints left"
    c = core.snapshot(3)
    assert c.setpoints_sent == 2 and c.assignments_accepted == 1 and c.dropped_messages == 3
    assert core.setpoint_status == "hold"  # no plan yet
    core.stopped(in_air=True)
    assert core.mode is AgentMode.HOLDING and core.detail == "agent stopped"


def test_a_failed_recording_write_stops_recording_not_the_flight(
        scenario: Scenario, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from agent.flight_recorder import GuardedRecorder, NullRecorder, open_recorder

    assert isinstance(open_recorder(None, scenario, "uav1"), NullRecorder)
    recorder = open_recorder(tmp_path / "rec" / "uav1.mcap", scenario, "uav1")
    assert isinstance(recorder, GuardedRecorder) and recorder.enabled
    recorder.state("uav1", 1, (0.0, 0.0), (0.0, 0.0))
    inner = recorder._rec
    assert inner is not None
    inner.close()  # the file is gone from under the agent: the next write raises
    recorder.setpoint("uav1", 2, (0.0, 0.0), "hold")
    assert not recorder.enabled and "recording failed" in caplog.text
    recorder.visit("uav1", "wp1", 1.0, 3)  # no more writes, no more errors
    recorder.close()
    assert (tmp_path / "rec" / "uav1.mcap").stat().st_size > 0


def test_a_far_future_plan_does_not_hide_later_real_ones(scenario: Scenario) -> None:
    core = _flying(scenario)
    now_ns = 10 * 10**9

    def plan(stamp_ns: int) -> PlannedHorizon:
        positions = np.array([[0.0, 40.0 - k] for k in range(9)])
        return PlannedHorizon.from_arrays(
            positions_enu_m=positions, velocities_enu_m_s=np.zeros_like(positions),
            uav_id="uav2", stamp_ns=stamp_ns, mission_epoch=1, plan_step=0, dt_s=1.0,
            status=PlanStatus.OPTIMAL)

    assert not core.on_plan(plan(now_ns + 3600 * 10**9), 0.5, now_ns).record_received
    assert core.on_plan(plan(now_ns), 0.5, now_ns).record_received
    assert core.on_plan(plan(now_ns + 10**8), 0.6, now_ns + 10**8).record_received
    assert core.rejections.by_reason() == {"future_stamp": 1}
    job, _ = core.plan_job(1.0, 10.1, _tel(), busy=False, submitted_s=0.0)
    assert job is not None and [o.id for o in job.others] == ["uav2"]
