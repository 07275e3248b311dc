"""The whole swarm with real processes: `skein sim`, one `skein agent` per UAV and
`skein leader`, over zenoh on loopback and UDP MAVLink through MAVSDK (agent.cli.swarm).

Time scale 4: the vehicles and the agents run four times faster than real time.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import TypeVar

import pytest
import yaml

from agent.cli.swarm import LocalSwarm, SwarmOptions
from agent.cli.swarm_monitor import SwarmMonitor
from comms.keys import KeyKind
from comms.messages import AgentMode, Command
from tests.agent_harness import RelayedSwarm
from tests.test_leader import SMALL

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
TIME_SCALE = 4.0
T = TypeVar("T")


def run(body: Callable[[], Awaitable[T]], timeout_s: float = 150.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


def small_scenario(tmp_path: Path) -> Path:
    path = tmp_path / "small.yaml"
    path.write_text(yaml.safe_dump({**SMALL, "planning": {"budget": 0.5}}))
    return path


def two_lines(tmp_path: Path) -> Path:
    """Two UAVs, five waypoints 40 m apart in front of each: long enough (42 s) for a
    leader to be killed, restarted, and still find waypoints left to assign."""
    path = tmp_path / "lines.yaml"
    path.write_text(yaml.safe_dump({
        "name": "lines", "dimensions": 2,
        "vehicles": [{"id": "a", "start": [0, 0], "v_max": 5.0, "a_max": 2.5},
                     {"id": "b", "start": [0, 50], "v_max": 5.0, "a_max": 2.5}],
        "waypoints": [{"id": f"{row}{i}", "position": [40 * i, y]}
                      for row, y in (("a", 0), ("b", 50)) for i in range(1, 6)],
    }))
    return path


def options(scenario: Path, out: Path, time_scale: float = TIME_SCALE) -> SwarmOptions:
    return SwarmOptions(scenario=scenario, out_dir=out, time_scale=time_scale,
                        swarm="sw", record=False, fleet_timeout_s=60.0)


def assert_each_visited_once(monitor: SwarmMonitor) -> None:
    assert monitor.complete, monitor.visits
    assert monitor.repeated_visits == {}


def first_visits(monitor: SwarmMonitor) -> int:
    return len(monitor.visited)


def test_paper_mission_with_the_command(tmp_path: Path) -> None:
    """`skein swarm examples/paper-2d.yaml`: 4 UAVs, 8 waypoints, each visited once; the
    summary compares with the offline plan, and the flown tracks are drawn."""
    out = tmp_path / "paper"
    proc = subprocess.run(
        [sys.executable, "-m", "agent.cli", "swarm", str(PAPER), "--time-scale",
         f"{TIME_SCALE:g}", "--out", str(out), "--swarm", "paper"],
        cwd=tmp_path, capture_output=True, text=True, timeout=180,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["visited"] == 8
    assert summary["repeated_visits"] == {}
    assert sorted(summary["visits"]) == [f"wp{i}" for i in range(1, 9)]
    assert summary["offline_mission_time_s"] > 0 and summary["mission_time_s"] > 0
    assert summary["ratio_to_offline"] == pytest.approx(
        summary["mission_time_s"] / summary["offline_mission_time_s"], rel=1e-3)
    assert set(summary["max_setpoint_gap_s"]) == {"uav1", "uav2", "uav3", "uav4"}
    assert set(summary["vehicles"]) == {"uav1", "uav2", "uav3", "uav4"}
    assert summary["plot"] is not None and Path(summary["plot"]).stat().st_size > 10_000
    assert "each exactly once" in proc.stdout and "against the offline plan" in proc.stdout
    assert "visited 8/8" in proc.stdout  # the progress display
    for name in ("sim", "leader", "uav1", "uav2", "uav3", "uav4"):
        assert (out / "logs" / f"{name}.log").is_file()
    for uav in ("uav1", "uav2", "uav3", "uav4"):
        config = yaml.safe_load((out / "config" / f"{uav}.yaml").read_text())
        assert config["uav_id"] == uav and config["time_scale"] == TIME_SCALE
        assert config["mavlink_url"].startswith("udpin://127.0.0.1:")
    # The agents' recordings of this very run replay: every solve checked against its inputs.
    rep = subprocess.run([sys.executable, "-m", "agent.cli", "replay", str(out / "uav1.mcap"),
                          "--quiet", "--jobs", "2"], capture_output=True, text=True, timeout=300)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "solves:" in rep.stdout and "DIVERGED" not in rep.stdout


def test_an_agent_killed_mid_mission_has_its_waypoints_flown_by_others(tmp_path: Path) -> None:
    async def body() -> None:
        async with LocalSwarm(options(small_scenario(tmp_path), tmp_path / "out"),
                              log=lambda _: None) as swarm:
            m = swarm.monitor
            victim, route = await longest_route_after_a_visit(swarm)
            swarm.kill_agent(victim, signal.SIGKILL)
            code = await swarm.wait_leader(90)
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == 0
            assert_each_visited_once(m)
            orphans = [w for w in route if m.visits[w][0].uav_id != victim]
            assert orphans, "the victim visited its whole route before it was killed"
            assert all(m.visits[w][0].epoch >= 2 for w in orphans)
            assert swarm.agents[victim].returncode == -signal.SIGKILL
            leader_log = swarm.leader.log_text() if swarm.leader else ""
            assert f"{victim} lost" in leader_log

    run(body)


# The leader killed and restarted mid-mission (on its journal, with an agent killed too,
# in either order): tests/test_operator_swarm.py.


async def longest_route_after_a_visit(swarm: LocalSwarm) -> tuple[str, tuple[str, ...]]:
    """The UAV with the longest first route (two waypoints or more) and that route, once
    it has visited one of them."""
    await swarm.wait_for(lambda m: m.first_routes() is not None, 60, "an assignment")
    routes = swarm.monitor.first_routes()
    assert routes is not None
    victim = max(routes, key=lambda u: len(routes[u]))
    assert len(routes[victim]) >= 2, routes
    await swarm.wait_for(lambda m: any(v[0].uav_id == victim for v in m.visits.values()),
                         60, f"a visit by {victim}")
    return victim, routes[victim]


def test_a_vehicle_whose_link_is_cut_holds_and_its_waypoints_are_flown_by_others(
        tmp_path: Path) -> None:
    """The victim's agent stays alive (and keeps publishing, in failsafe) while its
    vehicle holds: beyond the leader's grace it is lost for tasking. Its link restored,
    it takes over again but stands by: nobody's waypoints are given back to it."""
    async def body() -> None:
        async with RelayedSwarm(options(small_scenario(tmp_path), tmp_path / "out"),
                                log=lambda _: None) as swarm:
            m = swarm.monitor
            victim, route = await longest_route_after_a_visit(swarm)
            swarm.relays[victim].cut()
            t_cut = time.monotonic()
            track = m.uavs[victim]
            await swarm.wait_for(lambda m: track.state is not None
                                 and track.state.mode is AgentMode.FAILSAFE, 10,
                                 "the failsafe reported")
            epoch_cut = m.epoch
            await swarm.wait_for(
                lambda m: any(e > epoch_cut and c.get(victim) is Command.HOLD
                              for e, c in m.commands_by_epoch.items()), 15,
                f"{victim} told to hold")
            took = time.monotonic() - t_cut
            hold_epoch = min(e for e, c in m.commands_by_epoch.items()
                             if e > epoch_cut and c.get(victim) is Command.HOLD)
            orphans = [w for w in route if w not in m.visits]
            assert orphans, f"{victim} flew its whole route before the cut"
            given = {w for r in m.routes_by_epoch[hold_epoch].values() for w in r}
            assert set(orphans) <= given and victim not in m.routes_by_epoch[hold_epoch]
            assert track.alive, "the agent itself is alive all along"
            swarm.relays[victim].restore()
            await swarm.wait_for(lambda m: track.state is not None
                                 and track.state.mode is AgentMode.HOLDING
                                 and track.state.mission_epoch >= hold_epoch, 15,
                                 f"{victim} taken over again, holding")
            code = await swarm.wait_leader(90)
            report = await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == 0
            assert_each_visited_once(m)
            assert all(m.visits[w][0].uav_id != victim and m.visits[w][0].epoch >= hold_epoch
                       for w in orphans)
            # standby: no later epoch gave the victim anything to fly
            assert all(victim not in r or not r[victim]
                       for e, r in m.routes_by_epoch.items() if e >= hold_epoch)
            assert report.vehicles[victim].failsafes == 1  # the vehicle's own hold
            leader_log = swarm.leader.log_text() if swarm.leader else ""
            assert f"{victim} lost (failsafe for" in leader_log
            print(f"\n{victim}: told to hold {took:.1f} s (wall) after its link was cut")

    run(body)


def test_a_restarted_leader_learns_the_visits_of_an_agent_killed_before(
        tmp_path: Path) -> None:
    """The visit of a UAV that died is known to the restarted leader only through the
    other agents (their states carry every visit they know of): it is not flown again."""
    async def body() -> None:
        async with LocalSwarm(options(small_scenario(tmp_path), tmp_path / "out"),
                              log=lambda _: None) as swarm:
            m = swarm.monitor
            victim, _ = await longest_route_after_a_visit(swarm)
            swarm.kill_agent(victim, signal.SIGKILL)
            first = swarm.leader
            assert first is not None
            swarm.kill_leader(signal.SIGKILL)
            assert await first.wait(10) == -signal.SIGKILL
            assert await swarm.agents[victim].wait(10) == -signal.SIGKILL
            by_victim = [w for w, seen in m.visits.items() if seen[0].uav_id == victim]
            assert by_victim
            second = await swarm.start_leader()
            code = await swarm.wait_leader(90)
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == 0, second.log_text()
            assert_each_visited_once(m)
            summary = swarm.leader_summary()
            assert summary is not None and summary["duplicate_visits"] == []
            assert all(summary["visited"][w] == victim for w in by_victim)
            assert "joined a mission in progress" in second.log_text()
            # no epoch of the restarted leader gave any of the victim's visits to fly
            later = [r for h in summary["epochs"] for r in h["routes"].values()]
            assert not {w for r in later for w in r} & set(by_victim), summary["epochs"]

    run(body)


GARBAGE = (b"", b"\x00\xff", b"{", b"[]", b'{"schema":"skein.UavState","version":1}',
           b'{"schema":"skein.Assignment","version":99}', b"x" * 1_100_000)


def test_malformed_payloads_on_every_key_are_dropped_and_counted(tmp_path: Path) -> None:
    async def body() -> None:
        async with LocalSwarm(options(small_scenario(tmp_path), tmp_path / "out"),
                              log=lambda _: None) as swarm:
            hub = swarm.hub
            assert hub is not None
            keys = hub.keys
            await swarm.wait_for(lambda m: m.first_routes() is not None, 60, "an assignment")
            before = {u: (t.status.dropped_message_count if t.status else 0)
                      for u, t in swarm.monitor.uavs.items()}
            targets = [keys.obstacle_map()]
            for u in swarm.uav_ids:
                targets.append(keys.assignment(u))
                targets += [keys.uav(kind, u) for kind in (
                    KeyKind.UAV_STATE, KeyKind.UAV_PLAN, KeyKind.UAV_VISIT,
                    KeyKind.UAV_STATUS, KeyKind.UAV_OBSTACLE)]
            for key in targets:
                for payload in GARBAGE:
                    hub.put_raw(key, payload)
            t_sent = time.monotonic()
            await swarm.wait_for(
                lambda m: all(t.status is not None and t.status.dropped_message_count
                              > before[u] for u, t in m.uavs.items()), 30,
                "every agent counting drops")
            code = await swarm.wait_leader(90)
            report = await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == 0
            assert_each_visited_once(swarm.monitor)
            # every agent subscribes to its assignment, the leader's map, every plan and
            # every obstacle report: at least those payloads were refused by each
            small = len(GARBAGE) - 1  # the oversized one may be shed by zenoh on the way
            per_agent = small * (2 + 2 * len(swarm.uav_ids))
            for u in swarm.uav_ids:
                assert report.dropped_messages[u] - before[u] >= per_agent, report
            # the leader listens to states, visits and obstacle reports of every UAV
            assert report.dropped_messages["leader"] >= small * 3 * len(swarm.uav_ids)
            assert hub.decoder.dropped >= small * 4 * len(swarm.uav_ids)
            assert time.monotonic() - t_sent < 120

    run(body)


def processes_mentioning(text: str) -> list[int]:
    """Live processes (not zombies) whose command line contains `text`."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        if text.encode() in cmdline:
            pids.append(int(entry.name))
    return pids


def read_until_assigned(proc: subprocess.Popen[str], timeout_s: float) -> None:
    """Read `skein swarm`'s output until the leader's first epoch (AssertionError with
    what it said, if it ends or `timeout_s` passes first)."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if "leader: epoch 1" in line:
            return
        assert time.monotonic() < deadline, "".join(seen)
    raise AssertionError("".join(seen))


def start_command_until_assigned(tmp_path: Path) -> subprocess.Popen[str]:
    """`skein swarm` on the small scenario, returned once the leader has assigned."""
    scenario = small_scenario(tmp_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "swarm", str(scenario), "--out",
         str(tmp_path / "out"), "--time-scale", "2", "--swarm", "stop", "--no-record"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    read_until_assigned(proc, 60)
    # the command, the reaper's children: sim, leader, 3 agents
    assert len(processes_mentioning(str(tmp_path))) >= 6
    return proc


def wait_until_gone(text: str, timeout_s: float) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := processes_mentioning(text)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def test_ctrl_c_stops_every_child(tmp_path: Path) -> None:
    with start_command_until_assigned(tmp_path) as proc:
        try:
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=60)
            assert proc.returncode == 130, out
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    assert wait_until_gone(str(tmp_path), 2.0) == []


def test_children_do_not_outlive_a_killed_command(tmp_path: Path) -> None:
    with start_command_until_assigned(tmp_path) as proc:
        children = [p for p in processes_mentioning(str(tmp_path)) if p != proc.pid]
        proc.kill()  # no chance to clean up: the reaper does it
        proc.communicate()
    assert children and wait_until_gone(str(tmp_path), 15.0) == []
