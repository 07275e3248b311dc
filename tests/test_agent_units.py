"""The agent's pure parts: config, setpoints from a plan, route and epochs, peers, obstacles."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.agent_config import AgentConfigError, config_from_dict, load_agent_config
from agent.peers import PeerTable
from agent.route import AssignmentOutcome, RouteState
from agent.setpoint_stream import (
    GapMeter,
    PlanTrack,
    altitude_hold_vz,
    compose_setpoint,
    sanitise_velocity,
)
from agent.vehicle import SpeedLimits
from comms.messages import (
    AgentMode,
    AssignedWaypoint,
    Assignment,
    BoxGeometry,
    Command,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    PolytopeGeometry,
    UavState,
)
from comms.obstacles import ObstacleMessageError, geometry_of, polytope_of
from planner.geometry import box, polytope
from planner.navigator import VISIT_SLACK_M, resample_plan
from tests.agent_harness import write_scenario

# ---- config ------------------------------------------------------------------------

GOOD = {"uav_id": "uav1", "scenario": "s.yaml", "mavlink_url": "udpin://127.0.0.1:14540",
        "zenoh": "zenoh.json5", "swarm": "demo"}


def test_config_defaults_and_relative_paths(tmp_path) -> None:
    c = config_from_dict(dict(GOOD, recording="rec/u.mcap"), base_dir=tmp_path)
    assert c.scenario == tmp_path / "s.yaml" and c.zenoh == tmp_path / "zenoh.json5"
    assert c.recording == tmp_path / "rec" / "u.mcap"
    assert c.time_scale == 1.0 and c.budget_s is None
    assert c.setpoint_rate_hz >= 10 and c.state_rate_hz >= 5
    inline = config_from_dict(dict(GOOD, zenoh={"mode": "peer"}), base_dir=tmp_path)
    assert inline.zenoh == {"mode": "peer"}


def test_config_overrides_from_the_command_line(tmp_path) -> None:
    data = {k: v for k, v in GOOD.items() if k not in ("uav_id", "mavlink_url")}
    c = config_from_dict(data, uav_id="uav7", mavlink_url="serial:///dev/ttyACM0:921600")
    assert c.uav_id == "uav7" and c.mavlink_url.startswith("serial://")
    with pytest.raises(AgentConfigError, match=r"^uav_id: missing required field"):
        config_from_dict(data)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"speed": 3}, "speed: unknown field"),
        ({"uav_id": "uav 1"}, "uav_id: must be 1-64 letters"),
        ({"uav_id": 3}, "uav_id: must be a string"),
        ({"mavlink_url": "14540"}, "mavlink_url: must be a MAVSDK URL"),
        ({"time_scale": 0}, "time_scale: must be > 0"),
        ({"time_scale": "fast"}, "time_scale: must be a number"),
        ({"takeoff": True}, "takeoff: removed; the agent takes off on the operator's go "
                            "(skein ctl go)"),
        ({"zenoh": 5}, "zenoh: must be a zenoh config file path or a mapping"),
        ({"setpoint_rate_hz": 5}, "setpoint_rate_hz: must be in 10 .. 200"),
        ({"state_rate_hz": 2}, "state_rate_hz: must be in 5 .. 200"),
        ({"budget_s": -1}, "budget_s: must be > 0"),
        ({"swarm": None}, "swarm: must be a string"),
    ],
)
def test_config_errors_name_the_field(change, message) -> None:
    with pytest.raises(AgentConfigError) as info:
        config_from_dict({**GOOD, **change})
    assert str(info.value).startswith(message)
    assert "\n" not in str(info.value)


def test_config_missing_field_and_bad_files(tmp_path) -> None:
    data = dict(GOOD)
    del data["swarm"]
    with pytest.raises(AgentConfigError, match=r"^swarm: missing required field$"):
        config_from_dict(data)
    bad = tmp_path / "a.yaml"
    bad.write_text("uav_id: [\n")
    with pytest.raises(AgentConfigError, match=r"a\.yaml: not valid YAML"):
        load_agent_config(bad)
    js = tmp_path / "a.json"
    js.write_text("{")
    with pytest.raises(AgentConfigError, match=r"a\.json: not valid JSON"):
        load_agent_config(js)
    with pytest.raises(AgentConfigError, match="file not found"):
        load_agent_config(tmp_path / "missing.yaml")
    good = tmp_path / "good.yaml"
    good.write_text("".join(f"{k}: {v}\n" for k, v in GOOD.items()))
    assert load_agent_config(good).scenario == tmp_path / "s.yaml"


def test_agent_checks_its_config_against_the_scenario(tmp_path) -> None:
    from agent.uav_agent import UavAgent
    from planner.scenario import load_scenario

    scenario = load_scenario(write_scenario(tmp_path))
    with pytest.raises(AgentConfigError, match=r"^uav_id: 'uav9' is not a vehicle"):
        UavAgent(config_from_dict(dict(GOOD, uav_id="uav9")), scenario)
    with pytest.raises(AgentConfigError, match=r"^budget_s: must be <= the scenario's dt"):
        UavAgent(config_from_dict(dict(GOOD, budget_s=2.0)), scenario)
    agent = UavAgent(config_from_dict(dict(GOOD, time_scale=4.0)), scenario)
    assert agent.dt_wall_s == pytest.approx(0.25)
    assert agent.budget_s == pytest.approx(0.125)  # the wall budget goes to plan_step


# ---- setpoints ---------------------------------------------------------------------


def test_plan_track_interpolates_and_holds_the_last() -> None:
    v = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]])
    track = PlanTrack(10.0, 0.5, v)
    assert track.velocity_at(9.0) == pytest.approx([0.0, 0.0])  # before t0: the first
    assert track.velocity_at(10.25) == pytest.approx([1.0, 0.0])
    assert track.velocity_at(10.75) == pytest.approx([2.0, 1.0])
    assert track.velocity_at(11.0) == pytest.approx([2.0, 2.0])
    assert track.velocity_at(99.0) == pytest.approx([2.0, 2.0])  # after the end: the last
    assert track.end_s == pytest.approx(11.0)
    with pytest.raises(ValueError):
        PlanTrack(0.0, 0.0, v)


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=0,
                max_size=4))
def test_sanitised_setpoints_are_finite_and_within_limits(values) -> None:
    limits = SpeedLimits(5.0, climb_max_m_s=2.0, descent_max_m_s=1.0)
    out, what = sanitise_velocity(values, limits)
    assert len(out) == 3 and all(math.isfinite(x) for x in out)
    assert math.hypot(*out) <= 5.0 + 1e-9 and -1.0 - 1e-9 <= out[2] <= 2.0 + 1e-9
    ok = len(values) in (2, 3) and all(math.isfinite(x) for x in values)
    assert (what == "zeroed") == (not ok)
    if not ok:
        assert out == (0.0, 0.0, 0.0)


def test_sanitise_clips_and_reports() -> None:
    out, what = sanitise_velocity([6.0, 8.0], SpeedLimits(5.0))
    assert what == "clipped" and out == pytest.approx((3.0, 4.0, 0.0))
    out, what = sanitise_velocity([float("nan"), 1.0, 0.0], SpeedLimits(5.0))
    assert what == "zeroed" and out == (0.0, 0.0, 0.0)
    assert sanitise_velocity([1.0, 2.0], SpeedLimits(5.0)) == ((1.0, 2.0, 0.0), "")


def test_2d_setpoints_hold_the_take_off_altitude() -> None:
    assert altitude_hold_vz(9.0, 10.0) == pytest.approx(1.0)
    assert altitude_hold_vz(10.2, 10.0) == pytest.approx(-0.2)
    assert altitude_hold_vz(0.0, 10.0) == pytest.approx(1.0)  # limited
    assert altitude_hold_vz(None, 10.0) == 0.0 and altitude_hold_vz(3.0, None) == 0.0
    assert compose_setpoint([1.0, 2.0], 2, 9.5, 10.0) == pytest.approx((1.0, 2.0, 0.5))
    assert compose_setpoint(None, 2, 10.0, 10.0) == (0.0, 0.0, 0.0)
    assert compose_setpoint([1.0, 2.0, -0.5], 3, 9.0, 10.0) == (1.0, 2.0, -0.5)


def test_gap_meter_ignores_deliberate_pauses() -> None:
    meter = GapMeter()
    assert meter.mark(1.0) is None
    assert meter.mark(1.05) == pytest.approx(0.05)
    meter.pause()
    assert meter.mark(5.0) is None
    meter.mark(5.2)
    assert meter.max_gap_s == pytest.approx(0.2) and meter.count == 4


# ---- route -------------------------------------------------------------------------


def _assignment(epoch: int, ids, command=Command.FLY, uav="uav1") -> Assignment:
    pos = {"a": (0.0, 0.0), "b": (10.0, 0.0), "c": (20.0, 0.0), "zz": (1.0, 1.0)}
    return Assignment(mission_epoch=epoch, leader_id="L", uav_id=uav, command=command,
                      waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=pos[w])
                                      for w in ids), obstacle_map_version=0, stamp_ns=0)


def _route() -> RouteState:
    return RouteState("uav1", {"a": (0.0, 0.0), "b": (10.0, 0.0), "c": (20.0, 0.0)}, 1.0)


def test_epochs_older_ignored_same_no_op_newer_replaces_skipping_visited() -> None:
    r = _route()
    assert r.next_id is None and not r.flying and r.epoch == 0
    assert r.apply(_assignment(3, ["a", "b"])).outcome is AssignmentOutcome.ACCEPTED
    assert r.remaining == ("a", "b") and r.flying and r.next_index == 0
    assert r.check_visits((0.5, -0.9)) == ["a"]
    assert r.next_index == 1 and r.next_id == "b"
    assert r.apply(_assignment(2, ["c"])).outcome is AssignmentOutcome.OLDER
    assert r.apply(_assignment(3, ["c"])).outcome is AssignmentOutcome.SAME_EPOCH
    assert r.remaining == ("b",) and r.ignored_older == 1
    assert r.apply(_assignment(4, ["a", "c", "b"])).outcome is AssignmentOutcome.ACCEPTED
    assert r.remaining == ("c", "b") and r.next_index == 1  # a was visited already
    assert r.apply(_assignment(5, ["zz"])).outcome is AssignmentOutcome.REFUSED
    assert r.apply(_assignment(6, ["a"], uav="uav2")).outcome is AssignmentOutcome.REFUSED
    assert r.epoch == 4
    assert r.apply(_assignment(7, [], Command.HOLD)).outcome is AssignmentOutcome.ACCEPTED
    assert not r.flying and r.remaining == () and r.visited == ("a",)


def test_visits_use_the_offline_rule_in_route_order() -> None:
    r = _route()
    r.apply(_assignment(1, ["a", "b", "c"]))
    assert r.check_visits((10.0, 0.0)) == []  # b is not next
    edge = 1.0 + VISIT_SLACK_M
    assert r.check_visits((edge * 0.999, -edge * 0.999)) == ["a"]
    assert r.check_visits((10.0 + edge * 1.01, 0.0)) == []
    r.apply(_assignment(2, ["b", "c"], Command.HOLD))
    assert r.check_visits((10.0, 0.0)) == []  # not flying: no visits


# ---- peers -------------------------------------------------------------------------


def _plan(uav: str, t0_s: float, dt_s: float, positions) -> PlannedHorizon:
    positions = np.asarray(positions, dtype=float)
    return PlannedHorizon.from_arrays(
        positions_enu_m=positions, velocities_enu_m_s=np.zeros_like(positions), uav_id=uav,
        stamp_ns=round(t0_s * 1e9), mission_epoch=1, plan_step=0, dt_s=dt_s,
        status=PlanStatus.OPTIMAL)


def _state(uav: str, t_s: float, p, mode: AgentMode = AgentMode.HOLDING) -> UavState:
    return UavState(uav_id=uav, stamp_ns=round(t_s * 1e9), mission_epoch=1,
                    mode=mode, position_enu_m=p, velocity_enu_m_s=(0.0,) * len(p),
                    next_waypoint_index=0, next_waypoint_id=None, visited_waypoint_ids=())


def test_peers_are_resampled_onto_the_own_step_grid() -> None:
    table = PeerTable("uav1", 2, stale_s=3.0)
    line = [(k * 1.0, 0.0) for k in range(6)]
    assert table.add_plan(_plan("uav2", 100.0, 0.5, line), rx_s=100.0)
    assert not table.add_plan(_plan("uav1", 100.0, 0.5, line), rx_s=100.0)  # own
    (other,) = table.other_plans(100.25, 0.5, 4, now_s=100.3)
    assert other.id == "uav2"
    expected = resample_plan(np.array(line), 100.0, 0.5, 100.25, 4)
    assert other.positions == pytest.approx(expected)
    assert other.positions[0] == pytest.approx([0.5, 0.0])
    # an older plan does not replace a newer one
    assert not table.add_plan(_plan("uav2", 99.0, 0.5, line), rx_s=100.4)


def test_a_peer_without_a_current_plan_stays_where_its_state_is() -> None:
    table = PeerTable("uav1", 2, stale_s=3.0)
    table.add_plan(_plan("uav2", 100.0, 0.5, [(0.0, 0.0), (1.0, 0.0)]), rx_s=100.0)
    table.add_state(_state("uav2", 105.0, (7.0, 8.0)), rx_s=105.0)
    (other,) = table.other_plans(105.0, 0.5, 3, now_s=105.0)  # the plan ended long ago
    assert other.positions == pytest.approx(np.array([[7.0, 8.0]] * 4))
    table.add_plan(_plan("uav3", 105.0, 0.25, [(0.0, 0.0)] * 5), rx_s=105.0)  # other dt
    assert [o.id for o in table.other_plans(105.0, 0.5, 3, now_s=105.0)] == ["uav2"]
    assert table.other_plans(105.0, 0.5, 3, now_s=109.0) == []  # all stale now
    assert len(table) == 0
    assert not table.add_state(_state("uav4", 1.0, (0.0, 0.0, 1.0)), rx_s=1.0)  # 3D in 2D


@pytest.mark.parametrize("mode", [AgentMode.STALLED, AgentMode.FAILSAFE, AgentMode.HOLDING])
def test_a_peer_that_stopped_flying_its_plan_stays_where_its_state_is(mode: AgentMode) -> None:
    """Its last plan still covers the grid, but a newer state says it holds: trust the state."""
    table = PeerTable("uav1", 2, stale_s=3.0)
    line = [(k * 4.0, 0.0) for k in range(11)]
    table.add_plan(_plan("uav2", 100.0, 1.0, line), rx_s=100.0)
    table.add_state(_state("uav2", 101.5, (4.0, 0.0), AgentMode.FLYING), rx_s=101.5)
    (flying,) = table.other_plans(102.0, 1.0, 4, now_s=102.0)
    assert flying.positions[0] == pytest.approx([8.0, 0.0])  # on its plan: the plan counts
    table.add_state(_state("uav2", 102.5, (5.0, 0.0), mode), rx_s=102.5)
    (held,) = table.other_plans(103.0, 1.0, 4, now_s=103.0)
    assert held.positions == pytest.approx(np.array([[5.0, 0.0]] * 5))


def test_a_flying_peer_far_off_its_plan_stays_where_its_state_is() -> None:
    table = PeerTable("uav1", 2, stale_s=3.0)
    table.add_plan(_plan("uav2", 100.0, 1.0, [(k * 4.0, 0.0) for k in range(11)]), rx_s=100.0)
    table.add_state(_state("uav2", 102.0, (2.0, 0.0), AgentMode.FLYING), rx_s=102.0)
    (other,) = table.other_plans(102.0, 1.0, 3, now_s=102.0)  # 6 m behind its plan
    assert other.positions == pytest.approx(np.array([[2.0, 0.0]] * 4))


# ---- obstacles ---------------------------------------------------------------------


def test_obstacles_round_trip_through_their_messages() -> None:
    b = box((1.0, 2.0), (3.0, 5.0), id="b1").enlarged(0.5)
    tri = polytope([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]], [0.0, 0.0, 4.0], id="t1")
    for original in (b, tri):
        msg = ObstacleDiscovered(reporter_id="uav2", obstacle_id=original.id,
                                 obstacle_map_version=0, stamp_ns=0,
                                 geometry=geometry_of(original))
        back = polytope_of(msg, 2, 0.5, {})
        assert back.id == original.id
        assert np.allclose(back.A, original.A) and np.allclose(back.b, original.b)
    assert isinstance(geometry_of(b), BoxGeometry)
    assert isinstance(geometry_of(tri), PolytopeGeometry)
    msg = ObstacleDiscovered(reporter_id="uav2", obstacle_id="b1", obstacle_map_version=0,
                             stamp_ns=0, geometry=BoxGeometry(min_enu_m=(0, 0), max_enu_m=(1, 1)))
    assert polytope_of(msg, 2, 0.5, {"b1": b}) is b  # the scenario's own
    flat = ObstacleDiscovered(reporter_id="uav2", obstacle_id="f", obstacle_map_version=0,
                              stamp_ns=0,
                              geometry=BoxGeometry(min_enu_m=(0, 0), max_enu_m=(0, 1)))
    with pytest.raises(ObstacleMessageError, match="f: "):
        polytope_of(flat, 2, 0.5, {})
    with pytest.raises(ObstacleMessageError, match="3D mission"):
        polytope_of(msg, 3, 0.5, {})



def test_recording_path_placeholders(tmp_path) -> None:
    from agent.uav_agent import recording_path

    path = recording_path(tmp_path / "{uav_id}" / "flight-{start}.mcap", "uav3", 0.0)
    assert path == tmp_path / "uav3" / "flight-19700101T000000Z.mcap"
    assert recording_path(tmp_path / "plain.mcap", "uav3", 5.0) == tmp_path / "plain.mcap"


def test_watchdog_health_needs_a_ticking_control_loop_and_a_planner_that_returns(
        tmp_path) -> None:
    import asyncio
    import time

    from agent.planning_worker import PlanningWorker
    from agent.uav_agent import UavAgent
    from planner.scenario import load_scenario

    scenario = load_scenario(write_scenario(tmp_path))
    agent = UavAgent(config_from_dict(GOOD), scenario)
    agent.worker_hang_s = 0.2

    async def body() -> None:
        loop = asyncio.get_running_loop()
        agent.worker = PlanningWorker(scenario, "uav1", 0.1)
        try:
            assert agent.healthy(loop.time())  # bringing up: no ticks expected yet
            agent._bringing_up = False
            assert not agent.healthy(loop.time())  # no control tick yet
            agent._last_control_tick = loop.time()
            assert agent.healthy(loop.time())
            assert not agent.healthy(loop.time() + agent.control_hang_s + 0.1)
            blocked = asyncio.create_task(agent.worker.run(time.sleep, 0.5))
            await asyncio.sleep(0.3)
            agent._last_control_tick = loop.time()
            assert not agent.healthy(loop.time())  # the planner is hung
            await blocked
            assert agent.healthy(loop.time())
        finally:
            agent.worker.close()

    asyncio.run(body())


def test_planning_thread_runs_at_a_lower_priority_than_the_loop() -> None:
    import os
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from agent.planning_worker import PLANNER_NICENESS, lower_thread_priority

    def niceness() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    before = niceness()
    with ThreadPoolExecutor(max_workers=1, initializer=lower_thread_priority) as ex:
        inside = ex.submit(niceness).result()
    assert inside == min(19, before + PLANNER_NICENESS)
    assert niceness() == before  # the calling thread is untouched


def test_a_step_returns_before_its_recording_and_close_still_writes_it() -> None:
    """The recorder runs queued behind the step: the step's result must not wait for it
    (the recorder below blocks until the result has arrived), and close() keeps it."""
    import asyncio
    import threading
    from pathlib import Path

    from agent.planning_worker import PlanJob, PlanningWorker
    from planner.scenario import load_scenario

    scenario = load_scenario(Path(__file__).resolve().parents[1] / "examples" / "paper-2d.yaml")
    released = threading.Event()
    recorded: list[int] = []

    def on_solve(event, stamp_ns: int) -> None:
        assert released.wait(10.0), "the step's result never reached the loop"
        recorded.append(event.step)

    worker = PlanningWorker(scenario, "uav1", 0.5, on_solve=on_solve)
    route = tuple(w.id for w in scenario.waypoints[:2])
    job = PlanJob(step=7, t_s=0.0, position=np.array(scenario.vehicles[0].start, dtype=float),
                  velocity=np.zeros(2), route=route)

    async def main() -> None:
        outcome = await asyncio.wait_for(worker.submit(job), 10.0)
        assert outcome.result.setpoint is not None and recorded == []
        worker.close()
        released.set()
        assert worker.flush_records(10.0)

    asyncio.run(main())
    assert recorded == [7]
