"""The operator's lifecycle with real parts: the agent (its asyncio runtime) on real zenoh,
the test playing the leader's FlightOrders (`tests.agent_harness.OrderSender`), the
simulated vehicle over UDP MAVLink through MAVSDK, and a ground station's mode change
sent as MAVLink from system 255. Vehicles run 5 times faster than real time; each test
takes 10-25 s."""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from comms.messages import AgentMode, FlightPhase, UavState
from replay.sim.autopilot import LandedState, Mode
from tests.agent_harness import eventually, flight, ground_station_mode, run

pytestmark = pytest.mark.integration

TIME_SCALE = 5.0
STOPPED_M_S = 0.1


def test_ready_without_arming_until_the_go_then_pause_and_resume(tmp_path) -> None:
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE, go=False) as f:
            agent = f.agent
            await eventually(lambda: agent.mode is AgentMode.READY, 30.0, "ready")
            # ready on the ground, reported, and nothing arms while no go is given
            await eventually(lambda: any(isinstance(s, UavState) and s.mode is AgentMode.READY
                                         for s in f.messages("state")), 2.0, "ready reported")
            f.orders.set(FlightPhase.WAIT)
            await asyncio.sleep(1.5)
            snap = f.sim.snapshot()
            assert not snap.armed and snap.landed_state is LandedState.ON_GROUND
            assert agent.mode is AgentMode.READY
            assert f.sim.stats.commands.get(400, 0) == 0  # no arm command ever sent
            go = f.orders.set(FlightPhase.FLY)
            await f.wait_holding(20.0)
            assert f.sim.snapshot().armed and f.sim.snapshot().mode is Mode.OFFBOARD
            await eventually(lambda: any(isinstance(s, UavState) and
                                         s.order_seq == go.order_seq
                                         for s in f.messages("state")), 2.0, "order in state")

            await f.send(f.assignment(1, ["wp1", "wp2", "wp3"]))
            await eventually(lambda: f.speed() > 2.5, 20.0, "under way")
            visited = agent.route.visited
            t_order = time.monotonic()
            f.orders.set(FlightPhase.PAUSE)
            took = await eventually(lambda: f.speed() < STOPPED_M_S, 5.0, "stopped on pause")
            print(f"\npause: the vehicle below {STOPPED_M_S} m/s {took * 1e3:.0f} ms after the "
                  f"order (wall; from {4.0:g} m/s at a_max 2.5 m/s², time scale "
                  f"{TIME_SCALE:g})")
            assert agent.mode is AgentMode.PAUSED
            steps = agent.counters().plan_steps
            await asyncio.sleep(1.0)  # paused: holding, no planning, the route kept
            assert f.speed() < STOPPED_M_S and agent.counters().plan_steps == steps
            assert f.sim.snapshot().mode is Mode.OFFBOARD
            assert agent.route.visited == visited and agent.route.remaining
            assert time.monotonic() - t_order < 10.0
            f.orders.set(FlightPhase.FLY)
            await eventually(lambda: f.speed() > 1.0, 5.0, "flying on")
            assert agent.mode is AgentMode.FLYING
            await eventually(lambda: agent.route.visited == ("wp1", "wp2", "wp3")
                             or agent.mode is AgentMode.OPERATOR, 30.0, "route done")
            stats = f.sim.stats  # a hand-over here: the autopilot's own hold (fence, failsafe)
            assert agent.mode is not AgentMode.OPERATOR, \
                f"{agent.detail}; fence breaches {stats.fence_breaches}, failsafes " \
                f"{stats.failsafe_count}, largest setpoint gap {stats.max_offboard_gap_s:.2f} s"
            assert stats.failsafe_count == 0

    run(body, timeout_s=120.0)


def test_a_ground_station_mode_change_is_a_hand_over_until_the_release(tmp_path) -> None:
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE) as f:
            agent = f.agent
            await f.send(f.assignment(1, ["wp1", "wp2", "wp3"]))
            await eventually(lambda: f.speed() > 2.5, 20.0, "under way")
            t_change = time.monotonic()
            ground_station_mode(f.sim, Mode.LOITER)  # the operator's Hold, from system 255
            took = await eventually(lambda: agent.mode is AgentMode.OPERATOR, 5.0,
                                    "hand-over noticed")
            print(f"\nhand-over: operator mode {took * 1e3:.0f} ms after the ground "
                  "station's mode change")
            assert agent.detail == "operator took over: autopilot in HOLD"
            await eventually(lambda: any(s.mode is AgentMode.OPERATOR and "HOLD" in s.detail
                                         for s in f.messages("status")), 2.0,
                             "operator reported")
            # no setpoints any more (MAVSDK stops re-sending once the heartbeat shows the
            # mode), and the operator's mode stays while the standing order says FLY
            await asyncio.sleep(1.5)
            received = f.sim.stats.setpoints_received
            plans = agent.counters().plan_steps
            await asyncio.sleep(3.0)
            snap = f.sim.snapshot()
            assert f.sim.stats.setpoints_received == received, "setpoints after the hand-over"
            assert snap.mode is Mode.LOITER and f.speed() < STOPPED_M_S
            assert agent.mode is AgentMode.OPERATOR and agent.counters().plan_steps == plans
            assert f.orders.phase is FlightPhase.FLY
            assert time.monotonic() - t_change < 12.0
            # the release hands it back: offboard again, flying the rest of its route
            f.orders.release()
            took = await eventually(lambda: f.sim.snapshot().mode is Mode.OFFBOARD, 5.0,
                                    "back in offboard")
            print(f"release: back in offboard {took * 1e3:.0f} ms after the release")
            await eventually(lambda: agent.mode is AgentMode.FLYING, 2.0, "flying again")
            await eventually(lambda: agent.route.visited == ("wp1", "wp2", "wp3"), 30.0,
                             "route done")
            assert agent.counters().recoveries == 0  # a release, not a failsafe recovery

    run(body, timeout_s=120.0)


@pytest.mark.parametrize(("phase", "mode", "autopilot"), [
    (FlightPhase.LAND, AgentMode.LANDING, Mode.LAND),
    (FlightPhase.RTL, AgentMode.RETURNING, Mode.RTL),
])
def test_abort_lands_or_returns_to_launch(tmp_path, phase: FlightPhase, mode: AgentMode,
                                         autopilot: Mode) -> None:
    # uav2 (start (0, 40)) to wp3 (15, 25): its way home crosses no obstacle (an RTL
    # through box1's fence would stop at the fence, as PX4's does: a hand-over)
    async def body() -> None:
        async with flight(tmp_path, time_scale=TIME_SCALE, uav_id="uav2") as f:
            agent = f.agent
            await f.send(f.assignment(1, ["wp3", "wp1"]))
            await eventually(lambda: agent.route.visited == ("wp3",), 20.0, "wp3 visited")
            f.orders.set(phase)
            await eventually(lambda: agent.mode is mode, 2.0, f"{mode.value}")
            await eventually(lambda: f.sim.snapshot().mode is autopilot, 2.0,
                             f"autopilot in {autopilot.name}")
            await eventually(lambda: agent.mode is AgentMode.LANDED, 30.0, "landed")
            snap = f.sim.snapshot()
            assert not snap.armed and snap.landed_state is LandedState.ON_GROUND
            north, east, _ = snap.position_ned_m
            home = math.hypot(north, east)
            if phase is FlightPhase.RTL:
                assert home < 1.0, f"landed {home:.1f} m from its launch point"
            else:  # where it was when told: past wp3 (21 m out)
                assert home > 15.0
            assert agent.route.visited == ("wp3",)
            assert any(s.mode is AgentMode.LANDED for s in f.messages("status")) or \
                await eventually(lambda: any(s.mode is AgentMode.LANDED
                                             for s in f.messages("status")), 2.0,
                                 "landed reported") >= 0

    run(body, timeout_s=120.0)
