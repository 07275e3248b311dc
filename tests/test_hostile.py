"""A hostile campaign over real zenoh: while the leader and the agents (real processes)
fly the paper mission, a peer sends every attack of issue 12 and a few hundred
valid-but-absurd messages (hypothesis-generated). The swarm runs `--insecure` here, so
that the attacker may write any key (with mTLS and the access control it could write
none of these): what is tested is the second line, the trust rules and the handlers
that never die. The processes stay up, the mission completes, every waypoint is
visited exactly once (by the agents' own logs), and the refusals are counted by reason.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from agent.cli.swarm import LocalSwarm, SwarmOptions
from agent.trust import EPOCH_LIMIT
from comms.config import loopback_settings
from comms.fields import INT64_MAX
from comms.messages import (
    AgentMode,
    Assignment,
    BoxGeometry,
    Command,
    HorizonPoint,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    UavState,
    UavVisits,
    WaypointVisited,
)
from comms.session import SwarmSession

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
TIME_SCALE = 5.0
UAVS = ("uav1", "uav2", "uav3", "uav4")
WAYPOINTS = tuple(f"wp{i}" for i in range(1, 9))
HOUR_NS = 3600 * 10**9


def now_ns() -> int:
    return time.time_ns()


def fixed_attacks(swarm: LocalSwarm) -> list[Message]:
    """The attacks of the issue, against the mission as it is now."""
    m = swarm.monitor
    routes = m.first_routes() or {}
    epoch = max((e for e in m.routes_by_epoch if e < 10**6), default=1)  # not the forged
    t = now_ns()
    out: list[Message] = []
    for u in UAVS:
        for forged_epoch in (INT64_MAX, epoch + 1):  # the issue's, and a plausible one
            out.append(Assignment(mission_epoch=forged_epoch, leader_id="mallory", uav_id=u,
                                  command=Command.LAND, waypoints=(), obstacle_map_version=0,
                                  stamp_ns=t))
        out.append(Assignment(mission_epoch=INT64_MAX, leader_id="leader", uav_id=u,
                              command=Command.LAND, waypoints=(), obstacle_map_version=0,
                              stamp_ns=t))
    real = m.uavs["uav1"].state
    if real is not None:
        out.append(replace(real, mission_epoch=INT64_MAX, stamp_ns=t))  # kills no leader
        # "uav2 visited everything": gossip never ends the mission for the others
        out.append(replace(real, stamp_ns=t, known_visits=(
            UavVisits(uav_id="uav2", waypoint_ids=WAYPOINTS),)))
    out.append(WaypointVisited(uav_id="uav1", waypoint_id="wp1", mission_epoch=INT64_MAX,
                               stamp_ns=t, position_enu_m=(85.0, 25.0)))
    theirs = [w for u, r in routes.items() if u != "uav1" for w in r]
    for w in theirs:  # waypoints uav1 was never given, far from where it is
        out.append(WaypointVisited(uav_id="uav1", waypoint_id=w, mission_epoch=epoch,
                                   stamp_ns=t, position_enu_m=(0.0, 0.0)))
    out.append(PlannedHorizon(
        uav_id="uav1", stamp_ns=t + 24 * HOUR_NS, mission_epoch=epoch, plan_step=0, dt_s=0.2,
        status=PlanStatus.OPTIMAL, points=(HorizonPoint(position_enu_m=(500.0, 500.0),
                                                        velocity_enu_m_s=(0.0, 0.0)),) * 11))
    return out


def obstacle_flood(count: int) -> list[Message]:
    t = now_ns()
    return [ObstacleDiscovered(reporter_id=UAVS[i % 4], obstacle_id=f"flood{i}",
                               obstacle_map_version=0, stamp_ns=t,
                               geometry=BoxGeometry(min_enu_m=(-1e7, -1e7),
                                                    max_enu_m=(1e7, 1e7)))
            for i in range(count)]


# --- valid but absurd: every message has at least one absurd field ---------------------

coord = st.floats(-1e7, 1e7, allow_nan=False)
vec = st.tuples(coord, coord)
vel = st.tuples(st.floats(-999, 999), st.floats(-999, 999))
huge_epoch = st.integers(EPOCH_LIMIT + 1, INT64_MAX)
future = st.integers(0, 10**6).map(lambda d: now_ns() + HOUR_NS + d)
uav = st.sampled_from(UAVS)
waypoint = st.sampled_from(WAYPOINTS)


def _epoch_or_stamp(draw: st.DrawFn) -> tuple[int, int]:
    if draw(st.booleans()):
        return draw(huge_epoch), draw(st.integers(0, INT64_MAX))
    return draw(st.integers(0, 50)), draw(future)


@st.composite
def absurd_state(draw: st.DrawFn) -> UavState:
    epoch, stamp = _epoch_or_stamp(draw)
    return UavState(
        uav_id=draw(uav), stamp_ns=stamp, mission_epoch=epoch,
        mode=draw(st.sampled_from(AgentMode)), position_enu_m=draw(vec),
        velocity_enu_m_s=draw(vel), next_waypoint_index=draw(st.integers(0, INT64_MAX)),
        next_waypoint_id=draw(st.none() | waypoint),
        visited_waypoint_ids=tuple(draw(st.lists(waypoint, unique=True, max_size=8))),
        known_visits=tuple(UavVisits(uav_id=u, waypoint_ids=tuple(ws)) for u, ws in draw(
            st.dictionaries(uav, st.lists(waypoint, unique=True, min_size=1), max_size=4)
        ).items()))


@st.composite
def absurd_visit(draw: st.DrawFn) -> WaypointVisited:
    epoch, stamp = _epoch_or_stamp(draw)
    return WaypointVisited(uav_id=draw(uav), waypoint_id=draw(waypoint), mission_epoch=epoch,
                           stamp_ns=stamp, position_enu_m=draw(vec))


@st.composite
def absurd_assignment(draw: st.DrawFn) -> Assignment:
    leader = draw(st.sampled_from(("mallory", "leader2", "Leader")))
    epoch = draw(st.integers(0, INT64_MAX))
    if draw(st.booleans()):
        leader, epoch = "leader", draw(huge_epoch)
    return Assignment(mission_epoch=epoch, leader_id=leader, uav_id=draw(uav),
                      command=draw(st.sampled_from(Command)), waypoints=(),
                      obstacle_map_version=draw(st.integers(0, INT64_MAX)),
                      stamp_ns=draw(st.integers(0, INT64_MAX)))


@st.composite
def absurd_plan(draw: st.DrawFn) -> PlannedHorizon:
    n = draw(st.integers(1, 12))
    return PlannedHorizon(
        uav_id=draw(uav), stamp_ns=draw(future), mission_epoch=draw(st.integers(0, INT64_MAX)),
        plan_step=draw(st.integers(0, INT64_MAX)), dt_s=draw(st.floats(1e-6, 60.0)),
        status=draw(st.sampled_from(PlanStatus)),
        points=tuple(HorizonPoint(position_enu_m=draw(vec), velocity_enu_m_s=draw(vel))
                     for _ in range(n)))


@st.composite
def absurd_obstacle(draw: st.DrawFn) -> ObstacleDiscovered:
    lo = draw(st.tuples(st.floats(-1e7, 0.0), st.floats(-1e7, 0.0)))
    size = draw(st.floats(300.0, 1e7))
    return ObstacleDiscovered(
        reporter_id=draw(uav), obstacle_id=f"h{draw(st.integers(0, 10**9))}",
        obstacle_map_version=draw(st.integers(0, INT64_MAX)),
        stamp_ns=draw(st.integers(0, INT64_MAX)),
        geometry=BoxGeometry(min_enu_m=lo, max_enu_m=(lo[0] + size, lo[1] + size)))


absurd = st.one_of(absurd_state(), absurd_visit(), absurd_assignment(), absurd_plan(),
                   absurd_obstacle())


def blast(attacker: SwarmSession, examples: int) -> int:
    sent: list[int] = []

    @settings(max_examples=examples, database=None, deadline=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(absurd)
    def send(message: Message) -> None:
        attacker.publish(message)
        sent.append(1)
        time.sleep(0.002)

    send()
    return len(sent)


def agent_visits(swarm: LocalSwarm) -> Counter[str]:
    """Every waypoint visit the agents logged (their own detection, not any message)."""
    seen: Counter[str] = Counter()
    for child in swarm.agents.values():
        seen.update(re.findall(r": visited (\w+)", child.log_text()))
    return seen


def test_hostile_campaign_during_the_paper_mission(tmp_path: Path) -> None:
    async def body() -> None:
        options = SwarmOptions(scenario=PAPER, out_dir=tmp_path / "out", time_scale=TIME_SCALE,
                               swarm="hostile", record=False, secure=False,
                               fleet_timeout_s=60.0)
        async with LocalSwarm(options, log=lambda _: None) as swarm:
            await swarm.wait_for(lambda m: m.first_routes() is not None, 60, "an assignment")
            attacker = SwarmSession.open(loopback_settings(swarm.hub_port, hub=False),
                                         options.swarm)
            try:
                assert await attacker.wait_for_peers(1)
                await asyncio.sleep(0.5)
                for message in fixed_attacks(swarm) + obstacle_flood(2000):
                    attacker.publish(message)
                sent = await asyncio.to_thread(blast, attacker, 300)
                assert sent == 300
                leader_task = asyncio.create_task(swarm.wait_leader(120))
                while not leader_task.done():  # the attacks again, as the epochs change
                    for message in fixed_attacks(swarm):
                        attacker.publish(message)
                    await asyncio.wait([leader_task], timeout=1.0)
                code = leader_task.result()
                running = {u: c.running for u, c in swarm.agents.items()}
                statuses = {u: t.status for u, t in swarm.monitor.uavs.items()}
            finally:
                attacker.close()
            leader_log = swarm.leader.log_text() if swarm.leader else ""
            report = await swarm.finish(offline=False, plot=False, leader_exit=code)
            assert code == 0, leader_log[-3000:]
            assert set(report.rejected_messages) == {*UAVS, "leader"}  # in summary.json
            assert any("refused by the trust rules" in line for line in report.lines())
            assert running == dict.fromkeys(UAVS, True)
            summary = swarm.leader_summary()
            assert summary is not None and summary["complete"] is True
            assert summary["duplicate_visits"] == []
            assert sorted(summary["visited"]) == sorted(WAYPOINTS)
            assert agent_visits(swarm) == Counter(WAYPOINTS)  # each exactly once
            rejected = summary["rejected"]
            for reason in ("epoch_out_of_window", "visit_not_held", "future_stamp",
                           "obstacle_too_large"):
                assert rejected.get(reason, 0) > 0, rejected
            assert "handler_error" not in rejected, leader_log[-3000:]
            for u, status in statuses.items():
                assert status is not None
                reasons = {r.reason: r.count for r in status.rejected_by_reason}
                assert reasons.get("not_leader", 0) > 0 and \
                    reasons.get("epoch_out_of_window", 0) > 0, (u, reasons)
                assert "handler_error" not in reasons, (u, reasons)

    asyncio.run(asyncio.wait_for(body(), 170.0))
