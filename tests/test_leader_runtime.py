"""The leader's runtime over real zenoh on loopback, against scripted agents.

The agents here are scripted peers (straight-line flight, instant visits) so that
these tests are about the leader alone: its waiting, assigning, re-sending,
reassigning on loss, restart, and its command-line process.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import TypeVar

import pytest
import yaml

from agent.leader import LeaderSettings
from agent.leader_runtime import LeaderResult, run_leader
from comms.config import free_local_port, loopback_config, loopback_settings
from comms.keys import KeyKind
from comms.messages import AgentMode, Assignment, Command, UavState, WaypointVisited
from comms.session import Received, SwarmSession
from tests.test_leader import SCENARIO, SMALL

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
SWARM = "lt"
T = TypeVar("T")


def run(body: Callable[[], Awaitable[T]], timeout_s: float = 40.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


class FakeAgent:
    """A scripted agent: follows the epoch rules, flies straight at `speed_m_s`, reports a
    visit within 0.5 m, publishes its state at 10 Hz."""

    def __init__(self, hub_port: int, uav_id: str, start: Sequence[float],
                 speed_m_s: float) -> None:
        self.session = SwarmSession.open(loopback_config(hub_port, hub=False), SWARM)
        self.uav_id = uav_id
        self.position = [float(x) for x in start]
        self.speed = speed_m_s
        self.epoch = 0
        self.command: Command | None = None
        self.route: list[tuple[str, tuple[float, ...]]] = []
        self.visited: list[str] = []
        self.epochs_seen: list[int] = []
        self.alive = True

    def on_assignment(self, received: Received) -> None:
        a = received.message
        if not isinstance(a, Assignment) or a.mission_epoch <= self.epoch:
            return
        self.epoch = a.mission_epoch
        self.epochs_seen.append(a.mission_epoch)
        self.command = a.command
        self.route = [(w.waypoint_id, w.position_enu_m) for w in a.waypoints
                      if w.waypoint_id not in self.visited]

    @property
    def mode(self) -> AgentMode:
        if self.command is None:
            return AgentMode.READY
        if self.command is Command.FLY and self.route:
            return AgentMode.FLYING
        return AgentMode.HOLDING

    def state(self) -> UavState:
        return UavState(
            uav_id=self.uav_id, stamp_ns=time.time_ns(), mission_epoch=self.epoch,
            mode=self.mode, position_enu_m=tuple(self.position), velocity_enu_m_s=(0.0, 0.0),
            next_waypoint_index=0, next_waypoint_id=self.route[0][0] if self.route else None,
            visited_waypoint_ids=tuple(self.visited))

    async def run(self) -> None:
        self.session.announce_uav(self.uav_id)
        self.session.subscribe(self.session.keys.assignment(self.uav_id), self.on_assignment)
        dt = 0.05
        k = 0
        while self.alive:
            if self.mode is AgentMode.FLYING:
                wp, target = self.route[0]
                gap = [t - p for t, p in zip(target, self.position, strict=True)]
                dist = math.hypot(*gap)
                step = min(dist, self.speed * dt)
                if dist > 0:
                    self.position = [p + g * step / dist
                                     for p, g in zip(self.position, gap, strict=True)]
                if dist - step < 0.5:
                    self.visited.append(wp)
                    self.route.pop(0)
                    self.session.publish(WaypointVisited(
                        uav_id=self.uav_id, waypoint_id=wp, mission_epoch=self.epoch,
                        stamp_ns=time.time_ns(), position_enu_m=tuple(self.position)))
            if k % 2 == 0:
                self.session.publish(self.state())
            k += 1
            await asyncio.sleep(dt)

    def kill(self) -> None:
        """Vanish at once: the session closes, the token goes."""
        self.alive = False
        self.session.close()


class Swarm:
    """A hub session (the test's own) and one scripted agent per scenario UAV."""

    def __init__(self, speed_m_s: float = 20.0) -> None:
        self.port = free_local_port()
        self.hub = SwarmSession.open(loopback_config(self.port, hub=True), SWARM)
        self.agents = {v.id: FakeAgent(self.port, v.id, v.start, speed_m_s)
                       for v in SCENARIO.vehicles}
        self.tasks: list[asyncio.Task[None]] = []

    def start(self) -> None:
        self.tasks = [asyncio.create_task(a.run()) for a in self.agents.values()]

    def leader_session(self) -> SwarmSession:
        return SwarmSession.open(loopback_config(self.port, hub=False), SWARM)

    def visits(self) -> dict[str, list[str]]:
        """Waypoint → every UAV that visited it."""
        out: dict[str, list[str]] = {}
        for a in self.agents.values():
            for w in a.visited:
                out.setdefault(w, []).append(a.uav_id)
        return out

    async def close(self) -> None:
        for a in self.agents.values():
            if a.alive:
                a.kill()
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        self.hub.close()


async def lead(swarm: Swarm, settings: LeaderSettings, lines: list[str]) -> LeaderResult:
    session = swarm.leader_session()
    try:
        return await run_leader(SCENARIO, session, settings, log=lines.append)
    finally:
        session.close()


async def until(check: Callable[[], bool], timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.02)


def assert_each_visited_once(visits: dict[str, list[str]]) -> None:
    assert sorted(visits) == sorted(w.id for w in SCENARIO.waypoints), visits
    assert all(len(u) == 1 for u in visits.values()), visits


FAST = LeaderSettings(fleet_timeout_s=10.0, stale_after_s=1.5, rebuild_window_s=1.0,
                      finish_timeout_s=3.0)


def test_mission_completes_and_every_uav_is_told_to_hold() -> None:
    async def body() -> None:
        swarm = Swarm()
        lines: list[str] = []
        try:
            leader = asyncio.create_task(lead(swarm, FAST, lines))
            await asyncio.sleep(0.5)  # the leader waits for a fleet that is not there yet
            assert not leader.done() and not any("epoch" in line for line in lines)
            swarm.start()
            result = await leader
            assert result.completed and result.summary.duplicate_visits == ()
            assert_each_visited_once(swarm.visits())
            final = result.summary.final_epoch
            assert all(a.epoch == final and a.command is Command.HOLD
                       for a in swarm.agents.values())
            assert result.summary.epochs[0].reason == "fleet ready"
            assert any("mission complete" in line for line in lines)
        finally:
            await swarm.close()

    run(body)


def test_a_lost_agent_s_waypoints_are_reassigned_and_visited() -> None:
    async def body() -> None:
        swarm = Swarm(speed_m_s=15.0)
        lines: list[str] = []
        try:
            swarm.start()
            leader = asyncio.create_task(lead(swarm, FAST, lines))
            await until(lambda: all(a.route for a in swarm.agents.values()
                                    if a.epoch == 1 and a.command is Command.FLY)
                        and any(a.epoch for a in swarm.agents.values()))
            victim = max(swarm.agents.values(), key=lambda a: len(a.route))
            orphaned = [w for w, _ in victim.route]
            await until(lambda: len(victim.visited) >= 1)
            victim.kill()
            result = await leader
            assert result.completed
            visits = swarm.visits()
            assert_each_visited_once(visits)
            taken_over = [w for w in orphaned if w not in victim.visited]
            assert taken_over and all(visits[w][0] != victim.uav_id for w in taken_over)
            assert any(f"{victim.uav_id} lost (liveliness token gone)" in line
                       for line in lines)
            assert result.summary.epochs[1].reason.startswith(f"{victim.uav_id} lost")
        finally:
            await swarm.close()

    run(body)


def test_a_restarted_leader_carries_on_without_repeating_a_waypoint() -> None:
    async def body() -> None:
        swarm = Swarm(speed_m_s=12.0)
        lines: list[str] = []
        try:
            swarm.start()
            first = asyncio.create_task(lead(swarm, FAST, lines))
            await until(lambda: sum(len(a.visited) for a in swarm.agents.values()) >= 2)
            first.cancel()
            await asyncio.gather(first, return_exceptions=True)
            old_epoch = max(a.epoch for a in swarm.agents.values())
            second_lines: list[str] = []
            result = await lead(swarm, FAST, second_lines)
            assert result.completed
            assert_each_visited_once(swarm.visits())
            assert result.summary.epochs[0].epoch > old_epoch
            assert "mission in progress" in result.summary.epochs[0].reason \
                or any("every waypoint visited" in line for line in second_lines)
        finally:
            await swarm.close()

    run(body)


def test_malformed_payloads_are_dropped_and_counted_by_the_leader() -> None:
    async def body() -> None:
        swarm = Swarm()
        lines: list[str] = []
        try:
            swarm.start()
            leader = asyncio.create_task(lead(swarm, FAST, lines))
            await until(lambda: any(a.epoch for a in swarm.agents.values()))
            keys = swarm.hub.keys
            garbage = [b"", b"\xff\xfe", b"{", b"[1,2]", b'{"schema":"skein.UavState"}',
                       b'{"schema":"skein.WaypointVisited","version":1}']
            for u in swarm.agents:
                for kind in (KeyKind.UAV_STATE, KeyKind.UAV_VISIT, KeyKind.UAV_OBSTACLE):
                    for payload in garbage:
                        swarm.hub.put_raw(keys.uav(kind, u), payload)
            # a well-formed state of one UAV on another's key is refused too
            swarm.hub.put_raw(keys.uav_state("u1"), _encoded(swarm.agents["u2"].state()))
            result = await leader
            assert result.completed
            assert result.dropped_messages >= 3 * 3 * len(garbage)
            assert_each_visited_once(swarm.visits())
            assert any("malformed" in line for line in lines)
        finally:
            await swarm.close()

    run(body)


def _encoded(message: UavState) -> bytes:
    from comms.codec import encode

    return encode(message)


def test_leader_command_exits_0_and_writes_its_summary(tmp_path: Path) -> None:
    scenario_file = tmp_path / "small.yaml"
    scenario_file.write_text(yaml.safe_dump(SMALL))
    summary_file = tmp_path / "leader.json"

    async def body() -> tuple[int, str]:
        swarm = Swarm()
        zenoh_file = tmp_path / "leader.json5"
        zenoh_file.write_text(json.dumps(loopback_settings(swarm.port, hub=False)))
        try:
            swarm.start()
            proc = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "agent.cli", "leader", str(scenario_file),
                "--zenoh", str(zenoh_file), "--insecure", "--swarm", SWARM, "--land",
                "--fleet-timeout", "20", "--summary", str(summary_file),
                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            out, _ = await asyncio.wait_for(proc.communicate(), 40.0)
            assert all(a.command is Command.LAND for a in swarm.agents.values())
            assert_each_visited_once(swarm.visits())
            return int(proc.returncode or 0), out.decode()
        finally:
            await swarm.close()

    code, text = run(body, 60.0)
    assert code == 0, text
    assert "summary: 6/6 waypoints visited" in text
    summary = json.loads(summary_file.read_text())
    assert summary["complete"] is True and summary["duplicate_visits"] == []
    assert sorted(summary["visited"]) == sorted(w.id for w in SCENARIO.waypoints)
    assert summary["epochs"][-1]["command"] == "land"


def test_leader_command_stops_on_sigterm_while_waiting(tmp_path: Path) -> None:
    scenario_file = tmp_path / "small.yaml"
    scenario_file.write_text(yaml.safe_dump(SMALL))
    zenoh_file = tmp_path / "hub.json5"
    zenoh_file.write_text(json.dumps(loopback_settings(free_local_port(), hub=True)))
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "leader", str(scenario_file), "--zenoh",
         str(zenoh_file), "--insecure", "--swarm", SWARM], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert proc.stdout is not None
        warning = proc.stdout.readline().decode()
        assert "not authenticated" in warning and "running insecure" in warning
        first = proc.stdout.readline().decode()
        assert "waiting for the fleet" in first
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, out.decode()
    assert "leader terminated" in out.decode()
