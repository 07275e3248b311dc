"""Network faults in the namespace swarm (agent.cli.swarm_net), real processes throughout,
in one mission (one set-up for the three): one UAV's link to the ground cut for 10 s, the
swarm split in two for 15 s, the ground router killed and restarted. Needs root (skipped
otherwise, with the reason).

Policy under a cut (what the test holds the swarm to): a UAV that loses the ground keeps
flying its route; the routers of the UAVs are a mesh of their own, so the UAVs keep
exchanging plans and states (deconfliction) whatever happens to the ground; the leader
does not take a UAV's waypoints away for a silence shorter than its link grace; after the
heal every waypoint is visited and credited once, or, if a partition made the leader and
a UAV fly the same waypoint, the duplicates are counted and reported.

A visit made while the leader did not hear the UAV, or heard its states late and in a
burst (a partition silenced even the UAV on the leader's side for ~10 s, then delivered
its queued states at once), is credited when the way by the waypoint fits in the time
between two of its states (agent.leader.LeaderCore._note_passes). Duration on 2 cores:
~65 s.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import subprocess
import time
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import TypeVar

import pytest
import yaml

from agent.cli.swarm import SwarmOptions
from agent.cli.swarm_net import NetnsSwarm
from replay.reader import read_messages
from tests.test_netns_swarm import assert_torn_down, needs_netns
from tests.test_swarm import longest_route_after_a_visit

pytestmark = [pytest.mark.integration, pytest.mark.slow, needs_netns]
T = TypeVar("T")
GRACE_S = 25.0
"""The leader's link grace in these tests: longer than any cut they make."""


def run(body: Callable[[], Awaitable[T]], timeout_s: float = 240.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


def grace_args() -> tuple[str, ...]:
    """The leader's link grace (`--link-grace`): longer than any silence these tests make."""
    return ("--link-grace", f"{GRACE_S:g}")


def lines(tmp_path: Path, count: int = 3, per_line: int = 5) -> Path:
    """`count` UAVs, each in front of a line of `per_line` waypoints 40 m apart, lines
    25 m apart: ~8 s of flight per waypoint at 5 m/s."""
    path = tmp_path / "lines.yaml"
    ids = [f"uav{i + 1}" for i in range(count)]
    path.write_text(yaml.safe_dump({
        "name": "lines", "dimensions": 2, "min_separation": 4.0, "safety_margin": 1.0,
        "planning": {"budget": 0.5},
        "vehicles": [{"id": u, "start": [0, 25 * i], "v_max": 5.0, "a_max": 2.5}
                     for i, u in enumerate(ids)],
        "waypoints": [{"id": f"{u}-{k}", "position": [40 * k, 25 * i]}
                      for i, u in enumerate(ids) for k in range(1, per_line + 1)],
    }))
    return path


def options(scenario: Path, out: Path, time_scale: float,
            leader_args: Sequence[str] = ()) -> SwarmOptions:
    return SwarmOptions(scenario=scenario, out_dir=out, time_scale=time_scale,
                        swarm="net", record=True, fleet_timeout_s=90.0,
                        leader_args=tuple(leader_args))


def established_peers(swarm: NetnsSwarm, host: str) -> set[str]:
    """Addresses of the other hosts a host's router has TCP connections with."""
    done = subprocess.run([*swarm.net[host].exec_prefix(), "ss", "-tnH", "state",
                           "established"], capture_output=True, text=True, check=True)
    addresses = {h.address: name for name, h in swarm.net.hosts.items()}
    peers = set()
    for line in done.stdout.splitlines():
        fields = line.split()
        if len(fields) >= 4:
            local, remote = fields[-2].rsplit(":", 1), fields[-1].rsplit(":", 1)
            if "7447" in (local[1], remote[1]) and remote[0] in addresses:
                peers.add(addresses[remote[0]])
    return peers


def received_plans(recording: Path, of: str, since_ns: int, until_ns: int) -> int:
    """Plans of UAV `of` an agent's recording received between the two times."""
    return sum(1 for m in read_messages(recording, "/zenoh/skein.PlannedHorizon")
               if m.payload["key"].endswith(f"/uav/{of}/plan")
               and since_ns <= m.log_time_ns <= until_ns)


def own_states(recording: Path) -> list[tuple[int, tuple[float, ...]]]:
    return [(m.log_time_ns, tuple(m.payload["position_enu_m"]))
            for m in read_messages(recording, "/skein/state")]


def min_separation(tracks: dict[str, list[tuple[int, tuple[float, ...]]]],
                   window_ns: int = 100_000_000) -> float:
    """The smallest distance between two UAVs at (nearly) the same time, from each agent's
    recorded states (paired within `window_ns`)."""
    best = math.inf
    for a, b in itertools.combinations(sorted(tracks), 2):
        other = tracks[b]
        j = 0
        for t, p in tracks[a]:
            while j + 1 < len(other) and other[j + 1][0] <= t:
                j += 1
            for k in (j, j + 1):
                if k < len(other) and abs(other[k][0] - t) <= window_ns:
                    best = min(best, math.dist(p, other[k][1]))
    return best


def test_a_link_cut_a_partition_and_a_ground_router_restart_in_one_mission(
        tmp_path: Path) -> None:
    """One mission, the three faults in turn (one set-up instead of three):

    1. the link of the UAV with the longest route to the ground dropped both ways for
       10 s (blackhole routes): it flies on; its peers keep receiving its plans through
       the UAV mesh;
    2. {ground, uav1} | {uav2, uav3} for 15 s, then healed;
    3. the ground router killed (SIGKILL) and restarted 3 s later: the UAV routers, the
       leader and the launcher reconnect.

    The leader reassigns nothing (every silence is inside its link grace); the mission
    completes, every waypoint visited, the victim's route by the victim; no two UAVs
    come closer than a collision (from the agents' recordings); duplicate visits, if the
    partition caused any, are counted and reported."""
    out = tmp_path / "out"
    per_line = 9  # ~48 s of flight: the three faults end before the last waypoint

    async def body() -> None:
        async with NetnsSwarm(options(lines(tmp_path, per_line=per_line), out, 1.5,
                                      grace_args()), log=lambda _: None) as swarm:
            victim, route = await longest_route_after_a_visit(swarm)
            for host in swarm.hosts:  # the mesh: every router linked to every other
                assert established_peers(swarm, host) == set(swarm.hosts) - {host}, host
            track = swarm.monitor.uavs[victim]
            # 1. the victim's link to the ground cut for 10 s
            t_cut = time.time_ns()
            swarm.net.cut(victim, "ground")
            seen_before = len(track.positions)
            await asyncio.sleep(10.0)
            seen_during = len(track.positions) - seen_before
            swarm.net.heal(victim, "ground")
            t_heal = time.time_ns()
            await asyncio.sleep(2.0)
            # 2. a partition for 15 s
            swarm.net.partition([["ground", "uav1"], ["uav2", "uav3"]])
            await asyncio.sleep(15.0)
            swarm.net.heal_all()
            await asyncio.sleep(2.0)
            # 3. the ground router killed and restarted 3 s later
            visited_before = len(swarm.monitor.visited)
            swarm.kill_router("ground")
            await swarm.routers["ground"].wait(10)
            await asyncio.sleep(3.0)
            await swarm.start_router("ground")
            code = await swarm.wait_leader(150)
            assert swarm.routers["ground"].running  # the restarted one, to the end
            report = await swarm.finish(offline=False, plot=False, leader_exit=code)
            leader_log = swarm.leader.log_text() if swarm.leader else ""
            summary = swarm.leader_summary()
            assert code == 0, leader_log
            assert "no zenoh peer" not in leader_log  # a router restart is no set-up error
            assert summary is not None and summary["complete"] is True
            waypoints = {f"uav{i}-{k}" for i in (1, 2, 3) for k in range(1, per_line + 1)}
            assert set(summary["visited"]) == waypoints
            assert visited_before < len(waypoints), "the mission ended before the last fault"
            assert all(summary["visited"][w] == victim for w in route), summary["visited"]
            reasons = [e["reason"] for e in summary["epochs"]]
            assert reasons == ["fleet ready", "mission complete"], (reasons, leader_log)
            # the victim flew on during the cut (its own recording) ...
            during = [p for t, p in own_states(out / f"{victim}.mcap") if t_cut <= t <= t_heal]
            assert during and math.dist(during[0], during[-1]) > 15.0
            # ... and its peers heard its plans all along, through the UAV routers
            margin = 2_000_000_000  # a lease and a re-route after the cut
            for peer in swarm.uav_ids:
                if peer != victim:
                    assert received_plans(out / f"{peer}.mcap", victim, t_cut + margin,
                                          t_heal) > 5, peer
            tracks = {u: own_states(out / f"{u}.mcap") for u in swarm.uav_ids}
            closest = min_separation(tracks)
            assert closest > 2.0, f"UAVs came {closest:.2f} m close"
            duplicates = summary["duplicate_visits"]
            print(f"\nnetwork faults: {victim} states seen at the ground during its 10 s cut: "
                  f"{seen_during}; closest approach {closest:.1f} m; {len(duplicates)} "
                  f"duplicate visits {duplicates}; epochs {reasons}; report ok {report.ok}")

    run(body, timeout_s=280.0)
    assert_torn_down(out, timeout_s=2.0)
