"""The agent flies a real simulated vehicle through MAVSDK over UDP, ordered over real zenoh."""

from __future__ import annotations

import asyncio
import math
import statistics

import numpy as np
import pytest

from comms.codec import encode
from comms.messages import (
    AgentMode,
    AgentStatus,
    BoxGeometry,
    Command,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    UavState,
    WaypointVisited,
)
from replay.reader import read_messages
from replay.sim.autopilot import Mode
from tests.agent_harness import eventually, flight, run

pytestmark = pytest.mark.integration

TIME_SCALE = 5.0
PEER_AT = (21.0, 22.0)  # a hovering uav2, 1.4 m off the straight line wp2 -> wp3


async def _pose_as_peer(f, stop: asyncio.Event) -> None:
    """uav2 hovering at PEER_AT: its state at 5 Hz and a stationary plan, as an agent would."""
    import time

    dt_s = f.scenario.planning.dt / TIME_SCALE
    n = f.scenario.planning.horizon
    step = 0
    while not stop.is_set():
        now = time.time_ns()
        f.leader.publish(UavState(
            uav_id="uav2", stamp_ns=now, mission_epoch=2, mode=AgentMode.HOLDING,
            position_enu_m=PEER_AT, velocity_enu_m_s=(0.0, 0.0), next_waypoint_index=0,
            next_waypoint_id=None, visited_waypoint_ids=()))
        f.leader.publish(PlannedHorizon.from_arrays(
            positions_enu_m=[PEER_AT] * (n + 1), velocities_enu_m_s=[(0.0, 0.0)] * (n + 1),
            uav_id="uav2", stamp_ns=now, mission_epoch=2, plan_step=step, dt_s=dt_s,
            status=PlanStatus.BRAKE))
        step += 1
        await asyncio.sleep(0.2)


def _malformed(f) -> list[tuple[str, bytes]]:
    """Three bad payloads for every key the agent subscribes to."""
    keys = f.leader.keys
    good_state = encode(UavState(
        uav_id="uav2", stamp_ns=1, mission_epoch=1, mode=AgentMode.FLYING,
        position_enu_m=(0.0, 0.0), velocity_enu_m_s=(0.0, 0.0), next_waypoint_index=0,
        next_waypoint_id=None, visited_waypoint_ids=()))
    wrong_type = {keys.uav_state("uav2"): encode(f.assignment(9, ["wp1"]))}
    bad = []
    for key in (keys.assignment("uav1"), keys.obstacle_map(), keys.uav_plan("uav2"),
                keys.uav_state("uav2"), keys.uav_obstacle("uav2")):
        bad += [(key, b"{nope"), (key, b"\xff\xfe"),
                (key, wrong_type.get(key, good_state).replace(b'"stamp_ns":1', b'"stamp_ns":NaN'))]
    return bad


def test_agent_flies_its_assignment_deconflicts_and_holds(tmp_path) -> None:
    recording = tmp_path / "uav1.mcap"

    async def body() -> None:
        loop = asyncio.get_running_loop()
        async with flight(tmp_path, time_scale=TIME_SCALE, recording=recording) as f:
            agent = f.agent
            await eventually(lambda: any(m.mode is AgentMode.HOLDING
                                         for m in f.messages("state")), 5.0, "holding states")
            idle = f.messages("state")[-1]
            assert idle.mission_epoch == 0 and idle.mode is AgentMode.HOLDING
            assert idle.next_waypoint_id is None and idle.visited_waypoint_ids == ()

            stop_peer = asyncio.Event()
            peer = asyncio.create_task(_pose_as_peer(f, stop_peer))
            dropped_before = agent.session.decoder.dropped
            bad = _malformed(f)
            for key, payload in bad:
                f.leader.put_raw(key, payload)
            await eventually(lambda: agent.session.decoder.dropped == dropped_before + len(bad),
                             5.0, "malformed payloads counted")

            await f.send(f.assignment(2, ["wp1", "wp2", "wp3"]))
            t_assigned = loop.time()
            await eventually(lambda: agent.mode is AgentMode.FLYING, 2.0, "flying")
            await f.send(f.assignment(1, ["wp3"]))  # older: ignored
            await f.send(f.assignment(2, ["wp1", "wp2", "wp3"]))  # same epoch: a no-op
            for key, payload in bad:  # again, mid-flight
                f.leader.put_raw(key, payload)
            await eventually(lambda: agent.route.visited == ("wp1", "wp2", "wp3"), 30.0,
                             "every waypoint visited")
            t_done = loop.time()
            await eventually(lambda: f.speed() < 0.05, 5.0, "vehicle stopped at the end")
            await eventually(lambda: any(s.mode is AgentMode.HOLDING
                                         for t, s in f.stamped("status") if t > t_done),
                             2.5, "holding reported")
            assert f.speed() < 0.05, "the vehicle must keep holding"
            assert agent.mode is AgentMode.HOLDING
            assert f.sim.snapshot().mode is Mode.OFFBOARD
            stop_peer.set()
            await peer
            c = agent.counters()
            stats = f.sim.stats
            states = [(t, m) for t, m in f.stamped("state") if t_assigned <= t <= t_done]
            statuses = f.messages("status")
            visits = f.messages("visit")
            plans = f.messages("plan")
            obstacles = f.messages("obstacle")

        # orders: the older epoch ignored, the equal one a no-op, the route flown in order
        assert c.assignments_accepted == 1 and c.assignments_ignored == 1
        assert [v.waypoint_id for v in visits] == ["wp1", "wp2", "wp3"]
        assert all(isinstance(v, WaypointVisited) and v.mission_epoch == 2 for v in visits)
        final = f.messages("state")[-1]
        assert final.visited_waypoint_ids == ("wp1", "wp2", "wp3")
        assert final.next_waypoint_id is None and final.next_waypoint_index == 3
        # states at >= 5 Hz while flying, with no long silence
        times = [t for t, _ in states]
        rate = (len(times) - 1) / (times[-1] - times[0])
        assert rate >= 5.0, f"state rate {rate:.1f} Hz"
        assert max(np.diff(times)) < 0.5
        assert {m.mission_epoch for _, m in states} == {2}
        # plans: one per step, the whole horizon, wall-clock step
        assert len(plans) >= 10
        n = f.scenario.planning.horizon
        assert all(isinstance(p, PlannedHorizon) and len(p.points) == n + 1 for p in plans)
        assert [p.dt_s for p in plans] == pytest.approx(
            [f.scenario.planning.dt / TIME_SCALE] * len(plans))
        steps = [p.plan_step for p in plans]
        assert steps == sorted(steps)
        # the unknown obstacle, seen within sensor range and reported as the planner uses it
        assert [o.obstacle_id for o in obstacles] == ["hidden"]
        report = obstacles[0]
        assert isinstance(report, ObstacleDiscovered) and isinstance(report.geometry, BoxGeometry)
        assert report.geometry.min_enu_m == pytest.approx((23.5, 5.5))
        assert report.geometry.max_enu_m == pytest.approx((27.5, 10.5))
        assert c.obstacles_reported == ("hidden",)
        # malformed payloads (twice on every subscribed key) dropped and counted, and reported
        assert c.dropped_messages == 2 * 15
        assert isinstance(statuses[-1], AgentStatus)
        assert statuses[-1].dropped_message_count == 2 * 15
        assert statuses[-1].mode is AgentMode.HOLDING
        # deconfliction: the flight kept its distance from the hovering uav2
        flown = np.array([m.position_enu_m for _, m in states])
        gap = np.max(np.abs(flown - np.array(PEER_AT)), axis=1).min()
        assert gap >= f.scenario.min_separation - 0.75, f"came within {gap:.2f} m of uav2"
        # the setpoint stream while solves ran, as the vehicle saw it (MAVSDK re-sends too)
        assert stats.failsafe_count == 0
        print(f"\nvehicle-measured largest setpoint gap {stats.max_offboard_gap_s * 1e3:.0f} ms; "
              f"agent-side {c.max_setpoint_gap_s * 1e3:.0f} ms; solves median "
              f"{statistics.median(c.solve_times_s) * 1e3:.0f} ms, max "
              f"{max(c.solve_times_s) * 1e3:.0f} ms (budget {agent.budget_s * 1e3:.0f} ms); "
              f"mission {(t_done - t_assigned) * TIME_SCALE:.1f} s scenario time; "
              f"{c.fallbacks}/{c.plan_steps} fallbacks")
        # Loose bounds, half PX4's offboard-loss timeout: the 150 ms target is measured on a
        # quiet machine by bench/agent_live.py; a shared machine's scheduling noise is not ours.
        assert stats.max_offboard_gap_s < 0.5
        assert c.max_setpoint_gap_s is not None and c.max_setpoint_gap_s < 0.5
        assert c.setpoints_zeroed == 0
        # the recording: every solve, with uav2 among the others it deconflicted against
        solves = [m.payload for m in read_messages(recording, "/skein/solve")]
        assert len(solves) >= c.plan_steps
        assert any(o["id"] == "uav2" for s in solves for o in s["input"]["others"])
        assert all(s["uav_id"] == "uav1" for s in solves)
        # time_scale 5: each solve was given the wall budget, budget / 5
        assert max(s["input"]["options"]["budget_s"] for s in solves) <= agent.budget_s + 1e-12
        assert agent.budget_s == pytest.approx(f.scenario.planning.budget_s / TIME_SCALE)
        assert [m.payload["waypoint_id"] for m in read_messages(recording, "/skein/visit")] \
            == ["wp1", "wp2", "wp3"]

    run(body)


def test_hold_and_land_commands(tmp_path) -> None:
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE) as f:
            agent = f.agent
            await f.send(f.assignment(1, ["wp2", "wp3"]))
            await eventually(lambda: f.speed() > 2.0, 10.0, "under way")
            await f.send(f.assignment(2, [], Command.HOLD))
            await eventually(lambda: agent.mode is AgentMode.HOLDING, 1.0, "holding")
            await eventually(lambda: f.speed() < 0.05, 5.0, "stopped on hold")
            assert agent.route.visited == ()
            assert agent.detail == "commanded to hold"
            # a newer epoch flies again, skipping nothing (nothing was visited)
            await f.send(f.assignment(3, ["wp1"]))
            await eventually(lambda: agent.route.visited == ("wp1",), 20.0, "wp1 visited")
            await f.send(f.assignment(4, [], Command.LAND))
            await eventually(lambda: agent.mode is AgentMode.LANDED, 20.0, "landed")
            snap = f.sim.snapshot()
            assert snap.mode is Mode.LAND or not snap.armed
            assert math.isclose(snap.position_ned_m[2], 0.0, abs_tol=0.1)

    run(body)
