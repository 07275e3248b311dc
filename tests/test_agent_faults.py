"""Faults in flight: planning that stalls, and a MAVLink link that is cut and comes back."""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace

import pytest

from comms.messages import (
    AgentMode,
    AgentStatus,
    UavState,
    WaypointVisited,
    group_visits,
    visit_pairs,
)
from replay.sim.autopilot import Mode
from tests.agent_harness import eventually, flight, run

pytestmark = pytest.mark.integration

TIME_SCALE = 5.0


def test_a_stalled_planner_commands_hold_then_flight_resumes(tmp_path) -> None:
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE) as f:
            agent = f.agent
            await f.send(f.assignment(1, ["wp1", "wp2"]))
            await eventually(lambda: f.speed() > 2.5, 20.0, "under way")
            assert agent.route.visited == ()
            # Block the planner's single worker thread: every step now queues behind it.
            blocked = asyncio.create_task(agent.worker.run(time.sleep, 3.0))
            took = await eventually(lambda: agent.mode is AgentMode.STALLED, 1.5,
                                    "hold commanded")
            assert agent.detail == "planning stalled: holding"
            assert agent.counters().overruns >= 2
            print(f"\nhold commanded {took * 1e3:.0f} ms after the planner stalled "
                  f"(steps of {agent.dt_wall_s * 1e3:.0f} ms)")
            await eventually(lambda: f.speed() < 0.05, 2.0, "vehicle stopped")
            assert not blocked.done(), "the vehicle must stop while planning is still stalled"
            snap = f.sim.snapshot()
            assert snap.mode is Mode.OFFBOARD and snap.failsafe_count == 0  # our hold, not PX4's
            await eventually(
                lambda: any(isinstance(s, AgentStatus) and s.consecutive_overruns >= 2
                            and s.mode is AgentMode.STALLED for s in f.messages("status")),
                1.5, "stall reported")
            # ... and in its state, which the leader watches (a fault mode: after a grace
            # the leader gives the waypoints left to others)
            stalled = [s for s in f.messages("state")
                       if isinstance(s, UavState) and s.mode is AgentMode.STALLED]
            assert stalled and stalled[-1].next_waypoint_id == "wp1"
            await blocked
            await eventually(lambda: agent.mode is AgentMode.FLYING, 1.0, "flying again")
            await eventually(lambda: agent.route.visited == ("wp1", "wp2"), 20.0, "route done")
            assert f.sim.stats.failsafe_count == 0

    run(body)


def test_a_cut_mavlink_link_is_noticed_the_vehicle_holds_and_the_agent_takes_over_again(
        tmp_path) -> None:
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE, relay=True) as f:
            agent = f.agent
            await f.send(f.assignment(1, ["wp1", "wp2"]))
            await eventually(lambda: f.speed() > 2.5, 20.0, "under way")
            f.relay.cut()
            t_cut = time.monotonic()
            took = await eventually(lambda: agent.mode is AgentMode.FAILSAFE, 3.0,
                                    "link loss noticed")
            assert 0.8 <= took <= 3.0  # link_timeout_s is 1 s
            assert "link lost" in agent.detail
            await eventually(
                lambda: any(m.mode is AgentMode.FAILSAFE and "link lost" in m.detail
                            for m in f.messages("status")), 1.0, "failsafe published")
            # The vehicle's own failsafe (no setpoint for COM_OF_LOSS_T) holds it.
            await eventually(lambda: f.sim.snapshot().mode is Mode.LOITER, 2.0, "PX4 failsafe")
            await eventually(lambda: f.speed() < 0.05, 3.0, "vehicle holding")
            assert f.sim.snapshot().failsafe_count == 1
            steps_cut = agent.counters().plan_steps
            await asyncio.sleep(0.5)
            assert agent.counters().plan_steps == steps_cut, "no planning without a link"
            assert time.monotonic() - t_cut < 10.0
            f.relay.restore()
            await eventually(lambda: agent.mode is AgentMode.FLYING, 5.0, "took over again")
            assert f.sim.snapshot().mode is Mode.OFFBOARD
            assert agent.counters().link_losses == 1 and agent.counters().recoveries == 1
            await eventually(lambda: agent.route.visited == ("wp1", "wp2"), 20.0, "route done")

    run(body)


def test_a_restarted_agent_takes_over_the_vehicle_in_the_air(tmp_path) -> None:
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE) as f:
            await f.send(f.assignment(1, ["wp1", "wp2", "wp3"]))
            await eventually(lambda: f.agent.route.visited == ("wp1",), 15.0, "wp1 visited")
            # SIGTERM (systemd's stop or restart): the agent leaves the vehicle holding
            await f.stop_agent()
            snap = f.sim.snapshot()
            assert snap.mode is Mode.LOITER and snap.armed and snap.failsafe_count == 0
            agent = await f.restart_agent()
            await f.wait_holding(15.0)
            assert f.sim.snapshot().mode is Mode.OFFBOARD
            assert agent.counters().plan_steps == 0 and agent.route.epoch == 0
            assert len(agent.known_visits) == 0  # a new process: it remembers nothing
            # the leader re-sends the current epoch (the whole route) with the visits it
            # knows of: wp1 is not flown again; another UAV reports one of its own
            await f.send(replace(f.assignment(1, ["wp1", "wp2", "wp3"]),
                                 known_visits=group_visits([("uav1", "wp1")])))
            await eventually(lambda: agent.route.epoch == 1, 2.0, "epoch 1 heard")
            assert agent.route.remaining == ("wp2", "wp3")
            await f.send(WaypointVisited(uav_id="uav2", waypoint_id="wp3", mission_epoch=1,
                                         stamp_ns=time.time_ns(), position_enu_m=(15.0, 25.0)))
            # the leader, having checked uav2's visit against its track, re-sends the epoch
            # with it: wp3, visited by uav2 meanwhile, is not flown again (uav2's own word
            # would not have been enough)
            await f.send(replace(f.assignment(1, ["wp1", "wp2", "wp3"]), known_visits=group_visits(
                [("uav1", "wp1"), ("uav2", "wp3")])))
            await eventually(lambda: agent.route.visited == ("wp2",) and
                             not agent.route.remaining, 20.0, "route done")
            assert f.sim.stats.failsafe_count == 0
            # its state carries every visit it knows of, for a leader restarted later
            await eventually(lambda: any(
                isinstance(s, UavState) and set(visit_pairs(s.known_visits)) ==
                {("uav1", "wp1"), ("uav2", "wp3"), ("uav1", "wp2")}
                for s in f.messages("state")), 2.0, "known visits published")
            assert agent.route.visited == ("wp2",)

    run(body)
