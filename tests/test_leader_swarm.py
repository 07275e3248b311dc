"""The leader's lifecycle and journal with the whole swarm as real processes (`skein sim`,
`skein agent` per UAV, `skein leader`, `skein ctl` with the operator's certificate, over
mTLS and the swarm's access control; agent.cli.swarm.LocalSwarm).

- the scripted operator (go at the start, pause, resume, abort): every command accepted
  by the leader and relayed as flight orders (seen on the swarm's keys), the leader
  exits with its abort code, its journal holds the commands;
- (the leader killed mid-mission and resumed from its journal: tests/test_operator_swarm.py,
  with an agent killed too, in either order);
- a UAV with a weak battery (`skein sim --battery`) is sent home at its reserve and its
  waypoints are flown by the others.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TypeVar

import pytest
import yaml

from agent.cli.cmd_leader import EXIT_ABORTED
from agent.cli.swarm import LocalSwarm, SwarmOptions
from comms.messages import AckResult, ControlAction, FlightPhase
from tests.test_leader import SMALL

pytestmark = pytest.mark.integration

T = TypeVar("T")


def run(body: Callable[[], Awaitable[T]], timeout_s: float = 180.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


def lines_with_a_wall(tmp_path: Path, per_row: int = 5) -> Path:
    """Two UAVs, `per_row` waypoints 40 m apart in front of each (about 8 s of flight per
    waypoint), and a wall across the first row between its first and second waypoints
    that no one knows of until a sensor sees it (20 m)."""
    path = tmp_path / "walled.yaml"
    path.write_text(yaml.safe_dump({
        "name": "walled", "dimensions": 2, "safety_margin": 1.0, "sensor_range": 20.0,
        "planning": {"budget": 0.5},
        "vehicles": [{"id": "a", "start": [0, 0], "v_max": 5.0, "a_max": 2.5},
                     {"id": "b", "start": [0, 50], "v_max": 5.0, "a_max": 2.5}],
        "waypoints": [{"id": f"{row}{i}", "position": [40 * i, y]}
                      for row, y in (("a", 0), ("b", 50)) for i in range(1, per_row + 1)],
        "obstacles": [{"id": "wall", "min": [58, -8], "max": [62, 8], "known": False}],
    }))
    return path


def test_the_scripted_operator_goes_pauses_resumes_and_aborts(tmp_path: Path) -> None:
    options = SwarmOptions(scenario=lines_with_a_wall(tmp_path), out_dir=tmp_path / "out",
                           time_scale=4.0, swarm="life", record=False, pause_at_s=1.0,
                           resume_at_s=2.5, abort_at_s=4.0)

    async def body() -> None:
        async with LocalSwarm(options, log=lambda _: None) as swarm:
            code = await swarm.wait_leader(120)
            await swarm.wait_for(lambda _: len(swarm.operator_log) == 4, 40,
                                 "every ctl to end")
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == EXIT_ABORTED, swarm.leader.log_text() if swarm.leader else ""
            actions = sorted(r.action for r in swarm.operator_log)
            assert actions == ["abort", "go", "pause", "resume"], swarm.operator_log
            for r in swarm.operator_log:
                assert any(line.startswith(f"accepted: {r.action}") for line in r.output), r
                # applied once the agents report their orders; timed out with agents that
                # predate the orders: either way an answer, never silence
                assert (r.exit_code == 0 and any(line.startswith("applied") for line in
                                                r.output)) or \
                    (r.exit_code == 1 and any(line.startswith("timed out") for line in
                                             r.output)), r
            accepted = {a.action for a in swarm.acks if a.result is AckResult.ACCEPTED}
            assert accepted == set(ControlAction) - {ControlAction.RELEASE}
            assert all(o is not None and o.phase is FlightPhase.RTL
                       for o in swarm.orders.values()), swarm.orders
            events = [json.loads(x) for x in swarm.journal_path.read_text().splitlines()]
            phases = [e["orders"]["a"][0] for e in events if e["event"] == "order"]
            assert phases == ["fly", "pause", "fly", "rtl"], phases
            summary = json.loads((tmp_path / "out" / "summary.json").read_text())
            assert [r["action"] for r in summary["operator"]] == \
                [r.action for r in swarm.operator_log]
            assert summary["complete"] is False

    run(body)


def test_a_weak_battery_is_sent_home_and_its_waypoints_flown_by_others(
        tmp_path: Path) -> None:
    scenario = tmp_path / "small.yaml"
    scenario.write_text(yaml.safe_dump({**SMALL, "planning": {"budget": 0.5},
                                        "reserve_s": 30.0}))
    options = SwarmOptions(scenario=scenario, out_dir=tmp_path / "out", time_scale=4.0,
                           swarm="bat", record=False, sim_args=("--battery", "u1=0.02"))

    async def body() -> None:
        async with LocalSwarm(options, log=lambda _: None) as swarm:
            code = await swarm.wait_leader(150)
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            summary = swarm.leader_summary()
            assert summary is not None
            assert "u1" in summary["sent_home"], summary
            assert "battery" in summary["sent_home"]["u1"]
            o = swarm.orders["u1"]
            assert o is not None and o.phase is FlightPhase.RTL
            assert code == 0 and swarm.monitor.complete
            assert swarm.monitor.repeated_visits == {}
            assert any(u != "u1" for u in summary["visited"].values())

    run(body)


def test_the_operators_schedule_is_validated_and_ordered(tmp_path: Path) -> None:
    from agent.cli.swarm import SwarmError

    base = {"scenario": tmp_path / "s.yaml", "out_dir": tmp_path}
    options = SwarmOptions(**base, abort_at_s=9.0, pause_at_s=1.0, resume_at_s=4.0)
    assert options.operator_schedule() == [(1.0, ControlAction.PAUSE),
                                           (4.0, ControlAction.RESUME),
                                           (9.0, ControlAction.ABORT)]
    assert SwarmOptions(**base).operator_schedule() == [] and SwarmOptions(**base).go
    for bad in ({"resume_at_s": 2.0}, {"pause_at_s": 3.0, "resume_at_s": 2.0},
                {"abort_at_s": -1.0}, {"pause_at_s": float("nan")}):
        with pytest.raises(SwarmError):
            SwarmOptions(**base, **bad)  # type: ignore[arg-type]
