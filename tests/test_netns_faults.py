"""Network faults in the namespace swarm (agent.cli.swarm_net), real processes throughout:
the ground router killed and restarted, one UAV's link to the ground cut for 10 s, the
swarm split in two for 15 s. Needs root (skipped otherwise, with the reason).

Policy under a cut (what these tests hold the swarm to): a UAV that loses the ground
keeps flying its route; the routers of the UAVs are a mesh of their own, so the UAVs keep
exchanging plans and states (deconfliction) whatever happens to the ground; the leader
does not take a UAV's waypoints away for a silence shorter than its link grace; after the
heal every waypoint is visited and credited once, or, if a partition made the leader and
a UAV fly the same waypoint, the duplicates are counted and reported.

Durations on 2 cores (load average about 3): ~48 s (link cut), ~48 s (partition),
~40 s (router restart). A visit made while the leader did not hear the UAV is credited
when the way by the waypoint fits in the silence (agent.trust.gap_reaches).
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
from tests.test_netns_swarm import PAPER, assert_torn_down, needs_netns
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


def lines(tmp_path: Path, count: int = 3) -> Path:
    """`count` UAVs, each in front of a line of five waypoints 40 m apart, lines 25 m
    apart: ~45 s of flight."""
    path = tmp_path / "lines.yaml"
    ids = [f"uav{i + 1}" for i in range(count)]
    path.write_text(yaml.safe_dump({
        "name": "lines", "dimensions": 2, "min_separation": 4.0, "safety_margin": 1.0,
        "planning": {"budget": 0.5},
        "vehicles": [{"id": u, "start": [0, 25 * i], "v_max": 5.0, "a_max": 2.5}
                     for i, u in enumerate(ids)],
        "waypoints": [{"id": f"{u}-{k}", "position": [40 * k, 25 * i]}
                      for i, u in enumerate(ids) for k in range(1, 6)],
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


def test_the_ground_router_killed_and_restarted_the_mission_completes(tmp_path: Path) -> None:
    """Killed (SIGKILL) after the first visit, restarted 3 s later: the routers of the
    UAVs, the leader and the launcher reconnect and the mission completes, each waypoint
    credited once. The leader loses every liveliness token with its router: inside its
    link grace (`--link-grace`) it keeps the fleet."""
    out = tmp_path / "out"

    async def body() -> None:
        async with NetnsSwarm(options(PAPER, out, 2.0, grace_args()),
                              log=lambda _: None) as swarm:
            await swarm.wait_for(lambda m: len(m.visited) >= 1, 90, "a first visit")
            for host in swarm.hosts:  # the mesh: every router linked to every other
                assert established_peers(swarm, host) == set(swarm.hosts) - {host}, host
            swarm.kill_router("ground")
            await swarm.routers["ground"].wait(10)
            visited_before = len(swarm.monitor.visited)
            await asyncio.sleep(3.0)
            await swarm.start_router("ground")
            code = await swarm.wait_leader(200)
            assert swarm.routers["ground"].running  # the restarted one, to the end
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            summary = swarm.leader_summary()
            assert code == 0, swarm.leader.log_text() if swarm.leader else ""
            assert summary is not None and summary["complete"] is True
            assert sorted(summary["visited"]) == [f"wp{i}" for i in range(1, 9)]
            assert summary["duplicate_visits"] == []
            assert visited_before < 8, "the mission ended before the router was killed"
            print(f"\nground router restart: {len(summary['epochs'])} epochs "
                  f"({[e['reason'] for e in summary['epochs']]})")

    run(body, timeout_s=280.0)
    assert_torn_down(out, timeout_s=2.0)


def test_a_uav_cut_from_the_ground_keeps_flying_and_deconflicting(tmp_path: Path) -> None:
    """uav's link to the ground dropped both ways for 10 s (blackhole routes) mid-route:
    it keeps flying its route; its peers keep receiving its plans through the UAV mesh;
    the leader does not reassign (its link grace); every waypoint is visited and credited
    once, the victim's by the victim."""
    out = tmp_path / "out"

    async def body() -> None:
        async with NetnsSwarm(options(lines(tmp_path), out, 1.5, grace_args()),
                              log=lambda _: None) as swarm:
            victim, route = await longest_route_after_a_visit(swarm)
            track = swarm.monitor.uavs[victim]
            t_cut = time.time_ns()
            swarm.net.cut(victim, "ground")
            seen_before = len(track.positions)
            await asyncio.sleep(10.0)
            seen_during = len(track.positions) - seen_before
            swarm.net.heal(victim, "ground")
            t_heal = time.time_ns()
            code = await swarm.wait_leader(120)
            await swarm.finish(offline=False, plot=False, leader_exit=code)
            leader_log = swarm.leader.log_text() if swarm.leader else ""
            summary = swarm.leader_summary()
            assert code == 0, leader_log
            assert summary is not None and summary["complete"] is True
            assert summary["duplicate_visits"] == []
            assert all(summary["visited"][w] == victim for w in route), summary["visited"]
            reasons = [e["reason"] for e in summary["epochs"]]
            assert reasons == ["fleet ready", "mission complete"], (reasons, leader_log)
            # the victim flew on during the cut (its own recording)
            during = [p for t, p in own_states(out / f"{victim}.mcap") if t_cut <= t <= t_heal]
            assert during and math.dist(during[0], during[-1]) > 15.0
            # and its peers heard its plans all along, through the UAV routers
            margin = 2_000_000_000  # a lease and a re-route after the cut
            for peer in swarm.uav_ids:
                if peer != victim:
                    assert received_plans(out / f"{peer}.mcap", victim, t_cut + margin,
                                          t_heal) > 5, peer
            print(f"\nlink cut: {victim} states seen at the ground during the 10 s cut: "
                  f"{seen_during}")

    run(body)


def test_a_partition_for_15_s_heals_without_collision_or_unvisited_waypoint(
        tmp_path: Path) -> None:
    """{ground, uav1} | {uav2, uav3} for 15 s, then healed: the mission completes, no two
    UAVs come closer than a collision (from the agents' recordings), every waypoint is
    visited; duplicate visits, if the partition caused any, are counted and reported."""
    out = tmp_path / "out"

    async def body() -> None:
        async with NetnsSwarm(options(lines(tmp_path), out, 1.5, grace_args()),
                              log=lambda _: None) as swarm:
            await swarm.wait_for(lambda m: len(m.visited) >= 1, 90, "a first visit")
            swarm.net.partition([["ground", "uav1"], ["uav2", "uav3"]])
            await asyncio.sleep(15.0)
            swarm.net.heal_all()
            code = await swarm.wait_leader(200)
            report = await swarm.finish(offline=False, plot=False, leader_exit=code)
            summary = swarm.leader_summary()
            assert code == 0, swarm.leader.log_text() if swarm.leader else ""
            assert summary is not None and summary["complete"] is True
            waypoints = {f"uav{i}-{k}" for i in (1, 2, 3) for k in range(1, 6)}
            assert set(summary["visited"]) == waypoints
            tracks = {u: own_states(out / f"{u}.mcap") for u in swarm.uav_ids}
            closest = min_separation(tracks)
            assert closest > 2.0, f"UAVs came {closest:.2f} m close"
            duplicates = summary["duplicate_visits"]
            print(f"\npartition: closest approach {closest:.1f} m, {len(duplicates)} "
                  f"duplicate visits {duplicates}, epochs "
                  f"{[e['reason'] for e in summary['epochs']]}; report ok {report.ok}")

    run(body, timeout_s=280.0)
