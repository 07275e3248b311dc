"""The operator's lifecycle on the agent's core (no sockets): flight orders and their trust
rules, READY without arming, the go, pause, land and return to launch, the hand-over to
the operator against the agent's own stall, the release, a restart in the air, the
battery estimate, and routes minus the waypoints known visited."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from agent.agent_core import (
    LINK_SETTLE_S,
    OFFBOARD_GRACE_S,
    ORDER_LISTEN_S,
    STALL_LOOKBACK_S,
    STREAM_STALL_S,
    Action,
    AgentCore,
    BringUp,
    Control,
    CoreSettings,
    Ctl,
)
from agent.route import RouteState
from agent.vehicle import VehicleTelemetry
from comms.messages import (
    MAX_FLIGHT_TIME_S,
    AgentMode,
    AssignedWaypoint,
    Assignment,
    Command,
    FlightOrder,
    FlightPhase,
    WaypointVisited,
    group_visits,
)
from planner.scenario import Scenario, load_scenario
from tests.agent_harness import SCENARIO_YAML, write_scenario

RATE_HZ = 20.0
NOW_NS = 1_000 * 10**9
WAYPOINTS = {"wp1": (20.0, 2.0), "wp2": (30.0, 14.0), "wp3": (15.0, 25.0)}


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    return load_scenario(write_scenario(Path(tmp_path_factory.mktemp("orders"))))


def _core(scenario: Scenario) -> AgentCore:
    core = AgentCore(scenario, "uav1", CoreSettings(
        dt_wall_s=1.0, budget_s=0.5, time_scale=1.0, setpoint_rate_hz=RATE_HZ,
        link_timeout_s=1.0))
    core.start(0.0)
    return core


def _tel(mode: str = "OFFBOARD", *, in_air: bool = True, armed: bool | None = None,
         battery: float | None = None, time_left: float | None = None) -> VehicleTelemetry:
    return VehicleTelemetry(
        position_enu_m=(0.0, 0.0, 3.0 if in_air else 0.0), velocity_enu_m_s=(0.0, 0.0, 0.0),
        armed=in_air if armed is None else armed, in_air=in_air, flight_mode=mode,
        landed_state="IN_AIR" if in_air else "ON_GROUND", connected=True,
        battery_remaining=battery, battery_time_left_s=time_left)


def _order(seq: int, phase: FlightPhase, release: int = 0, **change: object) -> FlightOrder:
    order = FlightOrder(leader_id="leader", uav_id="uav1", order_seq=seq, phase=phase,
                        release_seq=release, stamp_ns=NOW_NS)
    return replace(order, **change)  # type: ignore[arg-type]


def _assignment(epoch: int, ids: list[str], known: tuple[tuple[str, str], ...] = ()
                ) -> Assignment:
    return Assignment(mission_epoch=epoch, leader_id="leader", uav_id="uav1",
                      command=Command.FLY,
                      waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=WAYPOINTS[w])
                                      for w in ids), obstacle_map_version=0, stamp_ns=1,
                      known_visits=group_visits(known))


def _tick(core: AgentCore, now: float, tel: VehicleTelemetry, link_age_s: float = 0.0
          ) -> Control:
    return core.control_tick(now, NOW_NS, link_age_s, tel)


def _ready(scenario: Scenario, *, heard: FlightOrder | None = None) -> AgentCore:
    """A core checked on the ground and READY at t = ORDER_LISTEN_S (having heard `heard`
    while it listened)."""
    core = _core(scenario)
    assert core.bring_up(_tel(in_air=False), 0.0) is BringUp.ON_GROUND
    if heard is not None:
        core.on_flight_order(heard, 0.5, NOW_NS)
    core.checked(1.0)
    assert core.mode is AgentMode.STARTING
    _tick(core, ORDER_LISTEN_S, _tel(in_air=False))
    assert core.mode is AgentMode.READY
    return core


def _stream(core: AgentCore, t0: float, t1: float) -> None:
    """Setpoints sent at the setpoint rate from t0 to t1 (a healthy stream)."""
    for k in range(round((t1 - t0) * RATE_HZ) + 1):
        core.setpoint_sent(t0 + k / RATE_HZ)


def _offboard(scenario: Scenario, phase: FlightPhase = FlightPhase.FLY) -> AgentCore:
    """A core flying in offboard since t = 10 on order 1 (`phase`), route wp1 wp2."""
    core = _ready(scenario)
    core.on_flight_order(_order(1, FlightPhase.FLY), 2.0, NOW_NS)
    assert _tick(core, 2.0, _tel(in_air=False)).action is Action.TAKE_OFF
    core.took_off(9.0, 3.0)
    assert _tick(core, 9.5, _tel("HOLD")).action is Action.RECOVER
    core.offboard_started(10.0)
    core.on_assignment(_assignment(1, ["wp1", "wp2"]), 10.0)
    if phase is not FlightPhase.FLY:
        core.on_flight_order(_order(2, phase), 10.0, NOW_NS)
    _stream(core, 10.0, 12.0)
    return core


# ---- orders and their trust rules ------------------------------------------------------

def test_an_order_is_taken_only_from_the_leader_for_this_uav_and_in_sequence(
        scenario: Scenario) -> None:
    core = _core(scenario)
    for bad, reason in [
            (_order(1, FlightPhase.FLY, leader_id="rogue"), "not_leader"),
            (_order(1, FlightPhase.FLY, uav_id="uav2"), "not_for_this_uav"),
            (_order(1, FlightPhase.FLY, stamp_ns=NOW_NS + 10 * 10**9), "future_stamp"),
            (_order(2**60, FlightPhase.FLY), "order_seq_out_of_window")]:
        out = core.on_flight_order(bad, 0.0, NOW_NS)
        assert not out.record_received and core.order is None
        assert core.rejections.by_reason()[reason] == 1
    applied = core.on_flight_order(_order(5, FlightPhase.WAIT), 0.1, NOW_NS)
    assert applied.record_received and applied.status_now and core.order_seq == 5
    resent = core.on_flight_order(_order(5, FlightPhase.FLY), 0.2, NOW_NS)
    assert not resent.record_received and core.phase is FlightPhase.WAIT  # a re-send: no-op
    older = core.on_flight_order(_order(4, FlightPhase.LAND), 0.3, NOW_NS)
    assert not older.record_received and core.phase is FlightPhase.WAIT
    assert core.rejections.by_reason()["order_seq_old"] == 1
    far = core.on_flight_order(_order(5 + 20_000, FlightPhase.FLY), 0.4, NOW_NS)
    assert not far.record_received and core.rejections.by_reason()["order_seq_out_of_window"] == 2
    core.on_flight_order(_order(6, FlightPhase.PAUSE), 0.5, NOW_NS)
    state = core.state_message(_tel(in_air=False), NOW_NS)
    assert state is not None and state.order_seq == 6


# ---- ready, the go, and the phases on the ground -----------------------------------------

def test_ready_on_the_ground_never_arms_until_a_new_go(scenario: Scenario) -> None:
    standing = _order(3, FlightPhase.FLY)  # the go of a mission already under way
    core = _ready(scenario, heard=standing)
    assert "waiting for the operator's go" in core.detail
    for t in (2.0, 5.0, 30.0):
        assert _tick(core, t, _tel(in_air=False)).action is Action.NOTHING
    for k, phase in enumerate((FlightPhase.WAIT, FlightPhase.PAUSE, FlightPhase.LAND,
                               FlightPhase.RTL)):
        core.on_flight_order(_order(4 + k, phase), 31.0, NOW_NS)
        assert _tick(core, 31.0 + k, _tel(in_air=False)).action is Action.NOTHING
        assert core.mode is AgentMode.READY
    core.on_flight_order(_order(9, FlightPhase.FLY), 40.0, NOW_NS)
    go = _tick(core, 40.0, _tel(in_air=False))
    assert go.action is Action.TAKE_OFF and core.mode is AgentMode.TAKING_OFF
    assert _tick(core, 40.1, _tel(in_air=False)).action is Action.NOTHING  # once


def test_a_refused_bring_up_is_idle_and_never_ready(scenario: Scenario) -> None:
    core = _core(scenario)
    core.bring_up(_tel(in_air=False), 0.0)
    core.refuse("vehicle 9.0 m from its start (tolerance 5.0 m): refusing to arm")
    core.on_flight_order(_order(1, FlightPhase.FLY), 2.0, NOW_NS)
    assert _tick(core, 3.0, _tel(in_air=False)).action is Action.NOTHING
    assert core.mode is AgentMode.IDLE and "refusing to arm" in core.detail
    status = core.status_message(NOW_NS, 0)
    assert status.mode is AgentMode.IDLE and "from its start" in status.detail


def test_a_failed_take_off_needs_a_new_go(scenario: Scenario) -> None:
    core = _ready(scenario)
    core.on_flight_order(_order(1, FlightPhase.FLY), 2.0, NOW_NS)
    assert _tick(core, 2.0, _tel(in_air=False)).action is Action.TAKE_OFF
    core.takeoff_failed("arm failed: DENIED", _tel(in_air=False), 2.5)
    assert core.mode is AgentMode.READY and "take-off failed" in core.detail
    assert _tick(core, 3.0, _tel(in_air=False)).action is Action.NOTHING
    core.on_flight_order(_order(2, FlightPhase.FLY), 4.0, NOW_NS)
    assert _tick(core, 4.0, _tel(in_air=False)).action is Action.TAKE_OFF


def test_taken_off_the_agent_enters_offboard_and_holds_until_an_assignment(
        scenario: Scenario) -> None:
    core = _ready(scenario)
    core.on_flight_order(_order(1, FlightPhase.FLY), 2.0, NOW_NS)
    _tick(core, 2.0, _tel(in_air=False))
    core.took_off(8.0, 3.0)
    assert core.hold_up_m == 3.0 and core.mode is AgentMode.TAKING_OFF
    assert _tick(core, 8.05, _tel("TAKEOFF")).action is Action.NOTHING  # not holding yet
    assert _tick(core, 8.1, _tel("HOLD")).action is Action.RECOVER
    core.recovery_failed("DENIED")
    assert _tick(core, 8.2, _tel("HOLD")).action is Action.NOTHING  # retried later
    assert _tick(core, 9.2, _tel("HOLD")).action is Action.RECOVER
    core.offboard_started(9.3)
    assert core.mode is AgentMode.HOLDING and core.detail == "no assignment: holding"
    sp = _tick(core, 9.35, _tel())
    assert sp.action is Action.SEND and sp.setpoint[:2] == (0.0, 0.0)


# ---- pause, land, return to launch -------------------------------------------------------

def test_pause_holds_in_offboard_with_the_route_kept_and_fly_resumes(
        scenario: Scenario) -> None:
    core = _offboard(scenario)
    assert core.mode is AgentMode.FLYING and core.can_plan()
    out = core.on_flight_order(_order(2, FlightPhase.PAUSE), 12.0, NOW_NS)
    assert out.status_now and core.mode is AgentMode.PAUSED and core.track is None
    assert core.detail == "paused by the operator"
    sp = _tick(core, 12.05, _tel())
    assert sp.action is Action.SEND and sp.setpoint == (0.0, 0.0, 0.0)
    assert not core.can_plan()
    job, _ = core.plan_job(12.1, 100.0, _tel(), busy=False, submitted_s=0.0)
    assert job is None and core.route.remaining == ("wp1", "wp2")
    resume = core.on_flight_order(_order(3, FlightPhase.FLY), 13.0, NOW_NS)
    assert resume.replan and core.mode is AgentMode.FLYING and core.can_plan()
    job, _ = core.plan_job(13.0, 101.0, _tel(), busy=False, submitted_s=0.0)
    assert job is not None and job.route == ("wp1", "wp2") and job.reset_warm


@pytest.mark.parametrize(("phase", "action", "mode", "autopilot"), [
    (FlightPhase.LAND, Action.LAND, AgentMode.LANDING, "LAND"),
    (FlightPhase.RTL, Action.RTL, AgentMode.RETURNING, "RETURN_TO_LAUNCH"),
])
def test_land_and_rtl_stop_the_stream_and_end_landed(
        scenario: Scenario, phase: FlightPhase, action: Action, mode: AgentMode,
        autopilot: str) -> None:
    core = _offboard(scenario)
    core.on_flight_order(_order(2, phase), 12.0, NOW_NS)
    tick = _tick(core, 12.05, _tel())
    assert tick.action is action and not core.in_offboard
    if action is Action.LAND:
        core.landing()
    else:
        core.returning()
    assert core.mode is mode
    for t in (12.1, 13.0, 20.0):  # the autopilot's mode: nothing more to do
        assert _tick(core, t, _tel(autopilot)).action is Action.NOTHING
    assert core.mode is mode
    assert _tick(core, 21.0, _tel("LAND", in_air=False, armed=True)).action is Action.NOTHING
    assert core.mode is mode  # on the ground, still armed
    _tick(core, 22.0, _tel("LAND", in_air=False, armed=False))
    assert core.mode is AgentMode.LANDED
    core.on_flight_order(_order(3, FlightPhase.FLY), 23.0, NOW_NS)
    assert _tick(core, 23.0, _tel("LAND", in_air=False, armed=False)).action is Action.NOTHING


def test_an_operator_mode_change_during_a_return_is_a_hand_over(scenario: Scenario) -> None:
    core = _offboard(scenario)
    core.on_flight_order(_order(2, FlightPhase.RTL), 12.0, NOW_NS)
    _tick(core, 12.05, _tel())
    core.returning()
    assert _tick(core, 12.5, _tel("POSCTL")).action is Action.NOTHING  # within the grace
    assert core.mode is AgentMode.RETURNING
    _tick(core, 12.1 + OFFBOARD_GRACE_S, _tel("POSCTL"))
    assert core.mode is AgentMode.OPERATOR and "POSCTL" in core.detail


def test_a_wait_order_in_the_air_leaves_the_vehicle_alone(scenario: Scenario) -> None:
    core = _core(scenario)
    assert core.bring_up(_tel("HOLD"), 0.0) is BringUp.IN_AIR
    core.on_flight_order(_order(1, FlightPhase.WAIT), 0.5, NOW_NS)
    for t in (1.0, 3.0, 10.0):
        assert _tick(core, t, _tel("HOLD")).action is Action.NOTHING
    assert core.mode is AgentMode.STARTING and "leaving the vehicle alone" in core.detail


# ---- hand-over against the agent's own stall ---------------------------------------------

def test_an_operator_mode_change_is_a_hand_over_never_overridden(scenario: Scenario) -> None:
    core = _offboard(scenario)
    out = _tick(core, 12.05, _tel("HOLD"))  # streaming till 12.0: not the agent's stall
    assert out.action is Action.NOTHING and out.out.status_now
    assert core.mode is AgentMode.OPERATOR and core.detail == \
        "operator took over: autopilot in HOLD"
    assert not core.in_offboard and core.track is None
    status = core.status_message(NOW_NS, 0)
    assert status.mode is AgentMode.OPERATOR and "HOLD" in status.detail
    # the vehicle holding, the order FLY, the link fine: still the operator's, for ever
    core.on_flight_order(_order(2, FlightPhase.FLY), 13.0, NOW_NS)  # same release_seq
    for t in (13.0, 14.0, 20.0, 60.0):
        assert _tick(core, t, _tel("HOLD")).action is Action.NOTHING
    assert core.mode is AgentMode.OPERATOR
    assert not core.can_plan()


def test_a_drop_after_the_agents_own_stream_gap_is_recovered(scenario: Scenario) -> None:
    core = _offboard(scenario)
    core.setpoint_sent(12.0 + STREAM_STALL_S + 0.3)  # the process starved: a gap
    _tick(core, 12.9, _tel("HOLD"))
    assert core.mode is AgentMode.FAILSAFE and "gap in the setpoint stream" in core.detail
    assert _tick(core, 13.0, _tel("HOLD")).action is Action.RECOVER  # as PX4's failsafe holds
    core.offboard_started(13.1)
    assert core.mode is AgentMode.FLYING and core.counters.recoveries == 1
    # long after the gap, a healthy stream, then a mode change: the operator's
    _stream(core, 13.1, 13.1 + STALL_LOOKBACK_S + 1.0)
    _tick(core, 13.2 + STALL_LOOKBACK_S + 1.0, _tel("POSCTL"))
    assert core.mode is AgentMode.OPERATOR


def test_a_drop_after_a_link_loss_is_the_agents_and_an_odd_mode_after_it_the_operators(
        scenario: Scenario) -> None:
    core = _offboard(scenario)
    lost = _tick(core, 12.05, _tel(), link_age_s=1.5)
    assert core.mode is AgentMode.FAILSAFE and lost.action is Action.SEND
    assert _tick(core, 12.5, _tel("HOLD")).action is Action.NOTHING  # settling
    assert _tick(core, 12.5 + LINK_SETTLE_S, _tel("HOLD")).action is Action.RECOVER
    other = _offboard(scenario)
    _tick(other, 12.05, _tel(), link_age_s=1.5)
    _tick(other, 12.5, _tel("POSCTL"))
    _tick(other, 12.5 + LINK_SETTLE_S, _tel("POSCTL"))
    assert other.mode is AgentMode.OPERATOR and "POSCTL after a failsafe" in other.detail


# ---- the release ---------------------------------------------------------------------------

def test_a_release_in_the_air_takes_the_vehicle_back_from_any_mode(scenario: Scenario) -> None:
    core = _offboard(scenario)
    _tick(core, 12.05, _tel("POSCTL"))
    assert core.mode is AgentMode.OPERATOR
    core.on_flight_order(_order(2, FlightPhase.FLY, release=0), 13.0, NOW_NS)
    assert _tick(core, 13.0, _tel("POSCTL")).action is Action.NOTHING
    core.on_flight_order(_order(3, FlightPhase.FLY, release=1), 14.0, NOW_NS)
    released = _tick(core, 14.0, _tel("POSCTL"))
    assert released.out.status_now and core.mode is AgentMode.HOLDING
    assert "released" in core.detail
    assert _tick(core, 14.05, _tel("POSCTL")).action is Action.RECOVER
    core.offboard_started(14.1)
    core.on_assignment(_assignment(2, ["wp2"]), 14.2)
    assert core.mode is AgentMode.FLYING and core.route.remaining == ("wp2",)


def test_a_release_on_the_ground_is_ready_and_needs_a_new_go(scenario: Scenario) -> None:
    core = _offboard(scenario)
    core.on_flight_order(_order(2, FlightPhase.FLY, release=0), 12.0, NOW_NS)
    _tick(core, 12.05, _tel("LAND"))  # the operator lands it
    assert core.mode is AgentMode.OPERATOR
    _tick(core, 20.0, _tel("LAND", in_air=False, armed=False))
    assert core.mode is AgentMode.OPERATOR
    core.on_flight_order(_order(3, FlightPhase.FLY, release=1), 21.0, NOW_NS)
    _tick(core, 21.0, _tel("LAND", in_air=False, armed=False))
    assert core.mode is AgentMode.READY and "new go" in core.detail
    assert _tick(core, 22.0, _tel("LAND", in_air=False, armed=False)).action is Action.NOTHING
    core.on_flight_order(_order(4, FlightPhase.FLY, release=1), 23.0, NOW_NS)
    assert _tick(core, 23.0, _tel(in_air=False)).action is Action.TAKE_OFF


def test_a_vehicle_taken_off_by_someone_else_is_the_operators(scenario: Scenario) -> None:
    core = _ready(scenario)
    _tick(core, 3.0, _tel("POSCTL"))
    assert core.mode is AgentMode.OPERATOR


# ---- a restarted agent in the air --------------------------------------------------------

def test_a_restarted_agent_takes_over_a_holding_vehicle_on_a_fly_order(
        scenario: Scenario) -> None:
    core = _core(scenario)
    core.bring_up(_tel("HOLD"), 0.0)
    assert _tick(core, 0.1, _tel("HOLD")).action is Action.NOTHING  # no order yet
    core.on_flight_order(_order(7, FlightPhase.FLY), 0.5, NOW_NS)
    assert _tick(core, 0.6, _tel("HOLD")).action is Action.RECOVER
    core.offboard_started(0.7)
    assert core.ctl is Ctl.OFFBOARD


def test_a_restarted_agent_leaves_a_vehicle_in_another_mode_to_the_operator(
        scenario: Scenario) -> None:
    core = _core(scenario)
    core.bring_up(_tel("RETURN_TO_LAUNCH"), 0.0)
    core.on_flight_order(_order(7, FlightPhase.FLY, release=2), 0.5, NOW_NS)
    assert _tick(core, 0.6, _tel("RETURN_TO_LAUNCH")).action is Action.NOTHING
    _tick(core, OFFBOARD_GRACE_S + 0.1, _tel("RETURN_TO_LAUNCH"))
    assert core.mode is AgentMode.OPERATOR and "RETURN_TO_LAUNCH" in core.detail
    core.on_flight_order(_order(8, FlightPhase.FLY, release=2), 5.0, NOW_NS)
    for t in (5.0, 10.0):
        assert _tick(core, t, _tel("HOLD")).action is Action.NOTHING
    core.on_flight_order(_order(9, FlightPhase.FLY, release=3), 11.0, NOW_NS)
    _tick(core, 11.0, _tel("HOLD"))
    assert _tick(core, 11.05, _tel("HOLD")).action is Action.RECOVER


# ---- battery --------------------------------------------------------------------------------

def test_flight_time_left_from_the_autopilot_or_the_endurance(tmp_path: Path) -> None:
    path = tmp_path / "endurance.yaml"
    path.write_text(SCENARIO_YAML.replace("v_max: 4.0, a_max: 2.5}",
                                          "v_max: 4.0, a_max: 2.5, endurance: 600}", 1))
    core = _core(load_scenario(path))
    assert core.endurance_s == 600.0
    cases = [
        (dict(battery=0.5, time_left=123.0), 0.5, 123.0),  # the autopilot's own estimate
        (dict(battery=0.5), 0.5, 300.0),  # charge × endurance
        (dict(battery=1.7), 1.0, 600.0),  # clamped
        (dict(battery=-0.2), 0.0, 0.0),
        (dict(battery=math.nan), None, None),
        (dict(battery=0.5, time_left=math.nan), 0.5, 300.0),
        (dict(battery=0.5, time_left=1e9), 0.5, MAX_FLIGHT_TIME_S),
        (dict(), None, None),
    ]
    for telemetry, remaining, left in cases:
        state = core.state_message(_tel(**telemetry), NOW_NS)  # type: ignore[arg-type]
        assert state is not None
        assert state.battery_remaining == remaining and state.flight_time_left_s == left


def test_no_endurance_no_estimate_but_the_charge(scenario: Scenario) -> None:
    core = _core(scenario)
    assert math.isinf(core.endurance_s)
    state = core.state_message(_tel(battery=0.4), NOW_NS)
    assert state is not None and state.battery_remaining == 0.4
    assert state.flight_time_left_s is None


# ---- routes minus known visits (restarts) ----------------------------------------------------

def test_a_route_leaves_out_every_waypoint_known_visited() -> None:
    route = RouteState("uav1", WAYPOINTS, 1.0)
    decision = route.apply(_assignment(4, ["wp1", "wp2", "wp3"]), {"wp1", "wp3"})
    assert decision.outcome.value == "accepted" and route.remaining == ("wp2",)
    assert route.next_index == 1 and route.visited == ()
    assert route.drop_visited({"wp2"}) == ["wp2"] and route.remaining == ()
    assert not route.flying


def test_a_restarted_agent_never_reflies_a_visited_waypoint(scenario: Scenario) -> None:
    core = _core(scenario)
    # it hears the current epoch first: its own earlier visit and uav2's in known_visits
    out = core.on_assignment(_assignment(
        5, ["wp1", "wp2", "wp3"], known=(("uav1", "wp1"), ("uav2", "wp2"))), 0.0)
    assert out.replan and core.route.epoch == 5 and core.route.remaining == ("wp3",)
    assert core.route.next_id == "wp3"
    # the same epoch again (a re-send) changes nothing, nor re-adds anything
    core.on_assignment(_assignment(5, ["wp1", "wp2", "wp3"]), 1.0)
    assert core.route.remaining == ("wp3",)
    # a peer's word alone (its visit report, its state) never shortens the route: a liar
    # could empty it; the leader checks the visit against the visitor's track first
    other = _core(scenario)
    other.on_assignment(_assignment(5, ["wp1", "wp3"]), 0.0)
    heard = other.on_visit(WaypointVisited(uav_id="uav2", waypoint_id="wp1", mission_epoch=5,
                                           stamp_ns=1, position_enu_m=WAYPOINTS["wp1"]), 0.5)
    assert not heard.replan and other.route.remaining == ("wp1", "wp3")
    assert other.known_visits.visited("wp1")  # kept, for a restarted leader
    # the leader's re-sent epoch, with the visit in its known visits, takes it off
    again = other.on_assignment(_assignment(5, ["wp1", "wp3"], known=(("uav2", "wp1"),)), 1.0)
    assert again.replan and other.route.remaining == ("wp3",)
    assert other.route.visited == ()  # not this UAV's visit


def test_a_link_loss_on_the_ground_comes_back_ready_with_the_same_go_rule(
        scenario: Scenario) -> None:
    core = _ready(scenario, heard=_order(2, FlightPhase.FLY))
    _tick(core, 2.95, _tel(in_air=False))
    _tick(core, 3.0, _tel(in_air=False), link_age_s=1.5)
    assert core.mode is AgentMode.FAILSAFE
    _tick(core, 3.1, _tel(in_air=False))
    _tick(core, 3.11 + LINK_SETTLE_S, _tel(in_air=False))
    assert core.mode is AgentMode.READY
    assert _tick(core, 6.0, _tel(in_air=False)).action is Action.NOTHING  # order 2: no go
    flown = _ready(scenario)
    _tick(flown, 2.95, _tel(in_air=False))
    _tick(flown, 3.0, _tel(in_air=False), link_age_s=1.5)
    _tick(flown, 3.1, _tel("HOLD"))
    _tick(flown, 3.11 + LINK_SETTLE_S, _tel("HOLD"))  # someone took it off meanwhile
    assert flown.mode is AgentMode.OPERATOR


def test_a_restarted_agent_never_lands_a_vehicle_the_operator_flies(
        scenario: Scenario) -> None:
    core = _core(scenario)
    core.bring_up(_tel("POSCTL"), 0.0)
    core.on_flight_order(_order(3, FlightPhase.LAND), 0.2, NOW_NS)
    for t in (0.3, 1.0, OFFBOARD_GRACE_S + 0.1):
        assert _tick(core, t, _tel("POSCTL")).action is Action.NOTHING
    assert core.mode is AgentMode.OPERATOR
    holding = _core(scenario)
    holding.bring_up(_tel("HOLD"), 0.0)
    holding.on_flight_order(_order(3, FlightPhase.RTL), 0.2, NOW_NS)
    assert _tick(holding, 0.3, _tel("HOLD")).action is Action.RTL


def test_the_prescreen_refuses_another_leaders_orders_before_decoding() -> None:
    from agent.trust import EPOCH_LIMIT, Rejection, check_flight_order, prescreen

    doc = {"schema": FlightOrder.SCHEMA_NAME, "leader_id": "rogue", "stamp_ns": NOW_NS}
    assert prescreen(doc, NOW_NS, leader_id="leader") is Rejection.NOT_LEADER
    assert prescreen({**doc, "leader_id": "leader"}, NOW_NS, leader_id="leader") is None
    too_many = _order(1, FlightPhase.FLY, release=EPOCH_LIMIT + 1)
    assert check_flight_order(too_many, leader_id="leader", uav_id="uav1", current_seq=None,
                              now_ns=NOW_NS) is Rejection.ORDER_SEQ_OUT_OF_WINDOW
