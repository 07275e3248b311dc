"""The agent's time rules on an injected clock: the stall rule and the link timeout.

The agent schedules on its event loop's clock (``loop.time()``) and passes ``now``
to its control tick. Here the loop is a :class:`VirtualClockLoop`, whose time only
moves when the loop would otherwise sleep, jumping to its next timer: a step that
takes 0.7 s takes exactly 0.7 s, however loaded the machine, and the tests run in
milliseconds. The planning worker and the vehicle are stand-ins (units isolated).
The simulator's own offboard-loss failsafe (``COM_OF_LOSS_T``) runs on link time
given as an argument: its boundary is checked on the same footing.
"""

from __future__ import annotations

import asyncio
import selectors
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from agent.agent_config import config_from_dict
from agent.agent_core import STALL_GRACE, STALL_STEPS
from agent.planning_worker import PlanJob, PlanOutcome
from agent.uav_agent import UavAgent
from comms.messages import AgentMode, AssignedWaypoint, Assignment, Command
from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    StepInput,
    StepOptions,
    StepResult,
    plan_step,
)
from planner.horizon import VehicleLimits as PlanLimits
from planner.scenario import load_scenario
from replay.sim.autopilot import CommandResult, Mode, PointMassAutopilot
from replay.sim.autopilot import VehicleLimits as SimLimits
from tests.agent_harness import write_scenario

T = TypeVar("T")

CONFIG = {"uav_id": "uav1", "scenario": "s.yaml", "mavlink_url": "udpin://127.0.0.1:14540",
          "zenoh": "zenoh.json5", "swarm": "demo"}


class VirtualClockLoop(asyncio.SelectorEventLoop):
    """An event loop on virtual time: still while there is work, jumping to the next
    timer when it would sleep (never blocking on the real clock)."""

    def __init__(self, start_s: float = 1000.0) -> None:
        super().__init__(selectors.DefaultSelector())
        self._now = start_s
        select = self._selector.select  # type: ignore[attr-defined]

        def jump(timeout: float | None = None) -> list[Any]:
            events = select(0)
            if not events:
                if timeout is None:
                    raise RuntimeError("nothing scheduled: the test would wait for ever")
                self._now += max(timeout, 0.0)
            return events

        self._selector.select = jump  # type: ignore[attr-defined]

    def time(self) -> float:
        return self._now


def run_virtual(body: Callable[[], Awaitable[T]]) -> T:
    loop = VirtualClockLoop()
    try:
        return loop.run_until_complete(body())
    finally:
        loop.close()


def _result() -> StepResult:
    goal = np.array([20.0, 2.0])
    return plan_step(StepInput(np.zeros(2), np.zeros(2), PlanLimits(4.0, 2.5),
                               (GoalSpec(goal, CostMapData.goal_only(goal, digest="wp1")),),
                               ObstacleSet(()), final=True, options=StepOptions(budget_s=30.0)))


@dataclass
class ScriptedWorker:
    """Each submitted step takes the next of ``durations`` [s, loop time]."""

    durations: list[float]
    result: StepResult
    submitted: list[PlanJob] = field(default_factory=list)

    def submit(self, job: PlanJob) -> asyncio.Future[PlanOutcome]:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[PlanOutcome] = loop.create_future()
        took = self.durations.pop(0)
        self.submitted.append(job)
        outcome = PlanOutcome(job, None, self.result, took, 0)  # type: ignore[arg-type]
        loop.call_later(took, future.set_result, outcome)
        return future


@dataclass
class Telemetry:
    position_enu_m: tuple[float, float, float] | None = (0.0, 0.0, 3.0)
    velocity_enu_m_s: tuple[float, float, float] | None = (1.0, 0.0, 0.0)
    flight_mode: str = "OFFBOARD"
    in_air: bool = True
    armed: bool = True
    landed_state: str = "IN_AIR"
    foreign_commands: dict[int, int] = field(default_factory=dict)


@dataclass
class FakeVehicle:
    """Telemetry last heard at ``heard_s`` (loop time); records the setpoints sent."""

    heard_s: float
    telemetry: Telemetry = field(default_factory=Telemetry)
    sent: list[tuple[float, float, float]] = field(default_factory=list)

    def link_age_s(self, now: float) -> float:
        return now - self.heard_s

    async def set_velocity_enu(self, setpoint: tuple[float, float, float]) -> None:
        self.sent.append(tuple(setpoint))  # type: ignore[arg-type]


def _flying_agent(tmp_path: Path, loop: asyncio.AbstractEventLoop, durations: list[float],
                  **config: Any) -> tuple[UavAgent, ScriptedWorker, FakeVehicle]:
    scenario = load_scenario(write_scenario(tmp_path))
    agent = UavAgent(config_from_dict({**CONFIG, **config}), scenario)
    pos = {w.id: w.position for w in scenario.waypoints}
    agent.route.apply(Assignment(
        mission_epoch=1, leader_id="L", uav_id="uav1", command=Command.FLY,
        waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=pos[w])
                        for w in ("wp1", "wp2")), obstacle_map_version=0, stamp_ns=0))
    worker = ScriptedWorker(durations, _result())
    vehicle = FakeVehicle(heard_s=loop.time())
    agent.worker = worker  # type: ignore[assignment]
    agent.vehicle = vehicle  # type: ignore[assignment]
    core = agent.core
    core.start(loop.time())
    core.offboard_started(loop.time())  # in offboard, flying the route
    core._unknown = []  # no obstacle to discover: the stand-in worker has no world
    assert core.mode is AgentMode.FLYING
    return agent, worker, vehicle


# ----------------------------------------------------------------------------- stall rule


@pytest.mark.parametrize("time_scale", [1.0, 4.0])
def test_the_stall_rule_on_an_injected_clock(tmp_path: Path, time_scale: float) -> None:
    """A step is late past min(Δt, budget × STALL_GRACE); two late in a row hold, one
    on time flies again; the deadline is met to the tick of the clock."""

    async def body() -> None:
        loop = asyncio.get_running_loop()
        probe = UavAgent(config_from_dict({**CONFIG, "time_scale": time_scale}),
                         load_scenario(write_scenario(tmp_path)))
        deadline = min(probe.dt_wall_s, probe.budget_s * STALL_GRACE)
        dt = probe.dt_wall_s
        agent, worker, _ = _flying_agent(
            tmp_path, loop, [0.95 * deadline, 1.05 * deadline, 1.05 * deadline,
                             0.95 * deadline, 1.05 * deadline, 0.5 * deadline],
            time_scale=time_scale)
        assert STALL_STEPS == 2

        async def step() -> float:
            t0 = loop.time()
            await agent._plan_once(t0)
            took = loop.time() - t0
            await asyncio.sleep(dt - took)  # the next step starts a Δt after this one
            return took

        assert await step() == pytest.approx(0.95 * deadline, abs=1e-9)
        assert agent.mode is AgentMode.FLYING and agent.core.track is not None
        assert agent.counters().plan_steps == 1 and agent.counters().overruns == 0
        # Late once: the step is given up exactly at its deadline, not when it ends.
        assert await step() == pytest.approx(deadline, abs=1e-9)
        assert agent.counters().overruns == 1 and agent.mode is AgentMode.FLYING
        assert agent.counters().late_results == 1  # it came back before the next step
        # Late twice in a row: hold.
        await step()
        assert agent.counters().overruns == 2
        assert agent.mode is AgentMode.STALLED and agent.core.track is None
        assert agent.detail == "planning stalled: holding"
        # One step on time: flying again, the count of overruns in a row starts afresh.
        await step()
        assert agent.mode is AgentMode.FLYING and agent.core.counters.consecutive_overruns == 0
        await step()  # late, but not twice in a row
        assert agent.mode is AgentMode.FLYING and agent.counters().overruns == 3
        await step()
        assert agent.mode is AgentMode.FLYING and agent.counters().plan_steps == 3
        assert len(worker.submitted) == 6

    run_virtual(body)


def test_a_step_still_running_at_the_next_counts_as_late_without_queueing(
        tmp_path: Path) -> None:
    async def body() -> None:
        loop = asyncio.get_running_loop()
        agent, worker, _ = _flying_agent(tmp_path, loop, [2.5, 0.1])
        dt = agent.dt_wall_s
        t0 = loop.time()
        await agent._plan_once(t0)  # given up at its deadline, still running
        await asyncio.sleep(t0 + dt - loop.time())
        await agent._plan_once(loop.time())  # the previous one is still running
        assert agent.mode is AgentMode.STALLED and len(worker.submitted) == 1
        await asyncio.sleep(t0 + 3 * dt - loop.time())  # it came back at 2.5 s
        assert agent.counters().late_results == 1
        await agent._plan_once(loop.time())
        assert agent.mode is AgentMode.FLYING and len(worker.submitted) == 2

    run_virtual(body)


# ----------------------------------------------------------------------------- link timeout


def test_the_link_timeout_on_an_injected_clock(tmp_path: Path) -> None:
    """No telemetry for more than link_timeout_s: failsafe, and a zero setpoint goes out
    at once (MAVSDK keeps re-sending the last one). Not a tick earlier."""

    async def body() -> None:
        loop = asyncio.get_running_loop()
        agent, _, vehicle = _flying_agent(tmp_path, loop, [])
        timeout = agent.config.link_timeout_s
        period = 0.05
        t0 = vehicle.heard_s
        k = 1
        while period * k <= timeout:  # age up to the timeout itself: still linked
            await agent._control_tick(t0 + period * k)
            assert agent.mode is not AgentMode.FAILSAFE, f"failsafe at age {period * k:.2f} s"
            k += 1
        sent = len(vehicle.sent)
        await agent._control_tick(t0 + period * k)
        assert agent.mode is AgentMode.FAILSAFE
        assert "MAVLink link lost" in agent.detail
        assert agent.counters().link_losses == 1
        assert len(vehicle.sent) == sent + 1 and vehicle.sent[-1] == (0.0, 0.0, 0.0)
        # Still no link on the next tick: one loss, and zero again.
        await agent._control_tick(t0 + period * (k + 1))
        assert agent.counters().link_losses == 1 and vehicle.sent[-1] == (0.0, 0.0, 0.0)

    run_virtual(body)


def test_a_late_tick_looks_at_the_link_again_before_declaring_it_lost(tmp_path: Path) -> None:
    """A tick that comes more than link_timeout_s / 2 after the previous one (this
    process was starved) has not read the telemetry queued meanwhile: the check waits
    one tick."""

    async def body() -> None:
        loop = asyncio.get_running_loop()
        agent, _, vehicle = _flying_agent(tmp_path, loop, [])
        timeout = agent.config.link_timeout_s
        t0 = vehicle.heard_s
        await agent._control_tick(t0 + 0.05)
        await agent._control_tick(t0 + 0.05 + 0.6 * timeout + 1.0)  # late, link age > timeout
        assert agent.mode is not AgentMode.FAILSAFE
        vehicle.heard_s = t0 + 0.05 + 0.6 * timeout + 1.0  # the queued telemetry arrived
        await agent._control_tick(vehicle.heard_s + 0.05)
        assert agent.mode is not AgentMode.FAILSAFE
        # Starved again, and this time the link really is gone: lost on the next tick.
        late = vehicle.heard_s + 0.05 + 0.6 * timeout + 1.0
        await agent._control_tick(late)
        assert agent.mode is not AgentMode.FAILSAFE
        await agent._control_tick(late + 0.05)
        assert agent.mode is AgentMode.FAILSAFE and agent.counters().link_losses == 1

    run_virtual(body)


# ----------------------------------------------------------------------------- simulator


@pytest.mark.parametrize("loss_s", [0.5, 1.0, 2.0])
def test_the_simulated_offboard_failsafe_fires_just_after_com_of_loss_t(loss_s: float) -> None:
    model = PointMassAutopilot((0.0, 0.0, 0.0), SimLimits(8.0, 2.0), {"COM_OF_LOSS_T": loss_s})
    assert model.arm() is CommandResult.ACCEPTED
    assert model.takeoff() is CommandResult.ACCEPTED
    model.advance_to(10.0)
    assert model.offboard_velocity((1.0, 0.0, 0.0), None, link_s=100.0)
    assert model.set_mode(Mode.OFFBOARD, link_s=100.0) is CommandResult.ACCEPTED
    assert model.offboard_velocity((1.0, 0.0, 0.0), None, link_s=100.2)
    assert not model.check_offboard_loss(100.2 + loss_s)  # exactly the timeout: fresh
    # A refused (non-finite) setpoint is no setpoint: it does not restart the timer.
    assert not model.offboard_velocity((float("nan"), 0.0, 0.0), None, link_s=100.2 + loss_s)
    assert model.check_offboard_loss(100.2 + loss_s + 1e-6)
    assert model.mode is Mode.LOITER and model.failsafe_count == 1
    assert not model.check_offboard_loss(200.0)  # once: it is holding now
