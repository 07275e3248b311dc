"""The operator in command, and a mission that survives restarts, with the whole swarm as
real processes (`skein sim`, `skein agent` per UAV, `skein leader`, `skein ctl` on the
operator's certificate, over mTLS and the swarm's access control; agent.cli.swarm).

- a pilot's mode change from the ground station (`skein gcs`: the simulator's second
  MAVLink link, a COMMAND_LONG DO_SET_MODE from system 255) is a hand-over: the agent
  stops and reports `operator`, never re-enters offboard by itself, and the leader
  reassigns the UAV's remaining waypoints; `skein ctl release` hands it back; every waypoint once;
- the leader and one agent each killed (SIGKILL) mid-mission and started again, in both
  orders: the leader resumes from its journal (the obstacle an agent reported once still
  known), the restarted agent takes its vehicle back from PX4's hold without re-flying a
  waypoint, and the mission completes with every waypoint visited exactly once.

Each test prints the timings the closing note quotes.
"""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TypeVar

import pytest
import yaml

from agent.cli.swarm import LocalSwarm, SwarmOptions, free_udp_ports
from agent.cli.swarm_monitor import SwarmMonitor
from comms.messages import AgentMode, Command
from tests.test_leader_swarm import lines_with_a_wall

pytestmark = pytest.mark.integration

T = TypeVar("T")


def run(body: Callable[[], Awaitable[T]], timeout_s: float = 200.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


def three_rows(tmp_path: Path) -> Path:
    """Three UAVs, four waypoints 40 m apart in front of each."""
    path = tmp_path / "rows.yaml"
    path.write_text(yaml.safe_dump({
        "name": "rows", "dimensions": 2, "planning": {"budget": 0.5},
        "vehicles": [{"id": u, "start": [0, y], "v_max": 5.0, "a_max": 2.5}
                     for u, y in (("a", 0), ("b", 40), ("c", 80))],
        "waypoints": [{"id": f"{u}{i}", "position": [40 * i, y]}
                      for u, y in (("a", 0), ("b", 40), ("c", 80)) for i in range(1, 5)],
    }))
    return path


def mode_of(monitor: SwarmMonitor, uav_id: str) -> AgentMode | None:
    state = monitor.uavs[uav_id].state
    return None if state is None else state.mode


def flies(monitor: SwarmMonitor, epoch: int, uav_id: str) -> bool:
    return monitor.commands_by_epoch.get(epoch, {}).get(uav_id) is Command.FLY and \
        bool(monitor.routes_by_epoch.get(epoch, {}).get(uav_id))


def test_a_pilots_mode_change_is_a_hand_over_and_release_hands_back(tmp_path: Path) -> None:
    gcs_base = free_udp_ports(3)
    options = SwarmOptions(scenario=three_rows(tmp_path), out_dir=tmp_path / "out",
                           time_scale=4.0, swarm="ho", record=False,
                           sim_args=("--gcs-base-port", str(gcs_base)))

    async def body() -> None:
        async with LocalSwarm(options, log=lambda _: None) as swarm:
            m = swarm.monitor
            await swarm.wait_for(lambda m: m.visited_by("b") >= 1
                                 and mode_of(m, "b") is AgentMode.FLYING, 90,
                                 "b's first visit")
            epoch_before = m.epoch
            assert flies(m, epoch_before, "b")
            t0 = time.monotonic()
            # the pilot's switch: `skein gcs` on b's ground-station link (b is the second)
            pilot = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "agent.cli", "gcs", str(gcs_base + 1), "hold",
                stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
            said, _ = await asyncio.wait_for(pilot.communicate(), 30)
            assert pilot.returncode == 0 and said.decode().strip() == "hold: accepted", said
            await swarm.wait_for(lambda m: mode_of(m, "b") is AgentMode.OPERATOR, 20,
                                 "b reported operator")
            t_operator = time.monotonic()
            # an epoch is one assignment per UAV: read its routes once the others' have come
            await swarm.wait_for(lambda m: m.epoch > epoch_before and
                                 not flies(m, m.epoch, "b") and
                                 {"a", "c"} <= set(m.commands_by_epoch.get(m.epoch, {})), 30,
                                 "b's waypoints reassigned")
            t_reassigned = time.monotonic()
            left = [w for w in ("b2", "b3", "b4") if w not in m.visited]
            routes = m.routes_by_epoch[m.epoch]
            assert all(any(w in r for u, r in routes.items() if u != "b") for w in left), \
                (left, routes)
            # Never overridden: the agent stays out of offboard while the pilot has it.
            await asyncio.sleep(2.0)
            assert mode_of(m, "b") is AgentMode.OPERATOR
            status = m.uavs["b"].status
            assert status is not None and "HOLD" in status.detail, status
            t1 = time.monotonic()
            release = await swarm.ctl("release", "b")
            assert release.exit_code == 0, release
            await swarm.wait_for(lambda m: mode_of(m, "b") in (AgentMode.FLYING,
                                                               AgentMode.HOLDING), 20,
                                 "b back in offboard")
            t_back = time.monotonic()
            code = await swarm.wait_leader(120)
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == 0, swarm.leader.log_text() if swarm.leader else ""
            assert m.complete and m.repeated_visits == {}, m.visits
            summary = swarm.leader_summary()
            assert summary is not None and summary["duplicate_visits"] == []
            reasons = [e["reason"] for e in summary["epochs"]]
            assert any("b lost" in r and "operator" in r for r in reasons), reasons
            print(f"mode change to operator {t_operator - t0:.2f} s, to reassignment "
                  f"{t_reassigned - t0:.2f} s; release to offboard {t_back - t1:.2f} s "
                  f"(time scale {options.time_scale:g})")

    run(body)


def test_the_leader_and_an_agent_killed_mid_mission_in_both_orders(tmp_path: Path) -> None:
    """One mission, three SIGKILLs in turn: the leader, then an agent (the agent restarted
    under a resumed leader), then the leader again (the leader resumed with an agent that
    restarted before)."""
    options = SwarmOptions(scenario=lines_with_a_wall(tmp_path, per_row=7),
                           out_dir=tmp_path / "out", time_scale=3.0, swarm="rs", record=False)

    async def body() -> None:
        async with LocalSwarm(options, log=lambda _: None) as swarm:
            m = swarm.monitor
            leader = swarm.leader
            assert leader is not None
            await swarm.wait_for(lambda _: "obstacle wall reported" in leader.log_text(), 90,
                                 "the wall's report")
            await swarm.wait_for(lambda m: m.visited_by("a") >= 1, 60, "a's first visit")
            visited_by_a = set(m.uavs["a"].state.visited_waypoint_ids  # type: ignore[union-attr]
                               if m.uavs["a"].state else ())
            timings: list[tuple[str, float]] = []

            async def restart_leader() -> None:
                epoch = m.epoch
                killed = swarm.leader
                assert killed is not None
                swarm.kill_leader(signal.SIGKILL)
                t0 = time.monotonic()
                assert await killed.wait(10) == -signal.SIGKILL
                await swarm.start_leader()
                await swarm.wait_for(lambda m: m.epoch > epoch, 60, "the resumed epoch")
                timings.append(("leader restart to its first epoch", time.monotonic() - t0))

            async def restart_agent() -> None:
                t0 = time.monotonic()
                await swarm.restart_agent("a", signal.SIGKILL)
                started_ns = time.time_ns()  # the killed agent's states are older

                def back(m: SwarmMonitor) -> bool:
                    state = m.uavs["a"].state
                    return state is not None and state.stamp_ns > started_ns and \
                        state.mode in (AgentMode.FLYING, AgentMode.HOLDING)

                await swarm.wait_for(back, 60, "a back in offboard")
                timings.append(("agent restart to offboard", time.monotonic() - t0))

            for step in (restart_leader, restart_agent, restart_leader):
                await step()
            assert not m.complete, "the mission ended before the last restart"
            code = await swarm.wait_leader(150)
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            second = swarm.leader
            text = second.log_text() if second else ""
            assert code == 0, text
            assert "resumed from the journal" in text and "1 obstacles" in text, text
            assert m.complete and m.repeated_visits == {}, m.visits
            summary = swarm.leader_summary()
            assert summary is not None and summary["duplicate_visits"] == []
            assert summary["obstacle_map_version"] >= 1, "the wall is still known"
            state = m.uavs["a"].state
            assert state is not None
            # The restarted agent knows its earlier visits (from the assignments' known
            # visits) and flew none of them again: the monitor would have seen a repeat.
            assert visited_by_a <= {w for g in state.known_visits for w in g.waypoint_ids}
            print("\nrestarts: " + ", ".join(f"{k} {v:.1f} s" for k, v in timings)
                  + f" (time scale {options.time_scale:g})")

    run(body)
