"""Real zenoh sessions on loopback: messages decoded into asyncio, malformed payloads
counted and dropped, liveliness tokens appearing and vanishing (also for a SIGKILLed
process), and the loopback mesh."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, TypeVar

import pytest

from comms.bridge import Subscription, SubscriptionClosed
from comms.codec import DropReason, encode
from comms.config import free_local_port, loopback_config
from comms.keys import KeyExprError, KeyKind
from comms.liveliness import LivelinessEvent
from comms.messages import (
    AgentMode,
    AgentStatus,
    Assignment,
    BoxGeometry,
    Command,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    WaypointVisited,
)
from comms.session import CommsError, Received, SwarmSession
from tests.test_comms_codec import state

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
SWARM = "t"
T = TypeVar("T")


def run(body: Callable[[], Awaitable[T]], timeout_s: float = 20.0) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


@asynccontextmanager
async def swarm(count: int = 2) -> AsyncIterator[list[SwarmSession]]:
    """A hub and count - 1 peers on a free loopback port, connected."""
    port = free_local_port()
    sessions = [SwarmSession.open(loopback_config(port, hub=True), SWARM)]
    try:
        for _ in range(count - 1):
            sessions.append(SwarmSession.open(loopback_config(port, hub=False), SWARM))
        for session in sessions:
            assert await session.wait_for_peers(count - 1), "peers did not connect"
        yield sessions
    finally:
        for session in sessions:
            session.close()


async def next_item(subscription: Subscription[T], timeout_s: float = 5.0) -> T:
    return await asyncio.wait_for(subscription.get(), timeout_s)


async def eventually(check: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.01)


def samples(uav_id: str = "uav1") -> list[Message]:
    """One good message for every data key an agent or the leader writes."""
    return [
        state(uav_id),
        PlannedHorizon.from_arrays(
            positions_enu_m=[[0, 0, 10], [1, 0, 10]],
            velocities_enu_m_s=[[1, 0, 0], [1, 0, 0]],
            uav_id=uav_id,
            stamp_ns=5,
            mission_epoch=3,
            plan_step=1,
            dt_s=0.5,
            status=PlanStatus.OPTIMAL,
        ),
        WaypointVisited(
            uav_id=uav_id, waypoint_id="wp1", mission_epoch=3, stamp_ns=6, position_enu_m=(1, 2, 3)
        ),
        AgentStatus(
            uav_id=uav_id,
            stamp_ns=7,
            mode=AgentMode.FLYING,
            mission_epoch=3,
            plan_step=4,
            last_plan_status=PlanStatus.CORRIDOR,
            last_solve_s=0.05,
            max_solve_s=0.09,
            max_setpoint_gap_s=0.11,
            fallback_count=1,
            consecutive_overruns=0,
            dropped_message_count=2,
            detail="ok",
        ),
        ObstacleDiscovered(
            reporter_id=uav_id,
            obstacle_id="tree",
            obstacle_map_version=1,
            stamp_ns=8,
            geometry=BoxGeometry(min_enu_m=(0, 0, 0), max_enu_m=(1, 1, 20)),
        ),
        Assignment(
            mission_epoch=3,
            leader_id="leader",
            uav_id=uav_id,
            command=Command.HOLD,
            waypoints=(),
            obstacle_map_version=1,
            stamp_ns=9,
        ),
    ]


def test_published_messages_arrive_decoded_on_the_event_loop() -> None:
    async def body() -> None:
        async with swarm() as (leader, agent):
            loop_thread = threading.get_ident()
            plans = leader.subscription(leader.keys.all_uavs(KeyKind.UAV_PLAN))
            seen_threads: list[int] = []
            leader.subscribe(
                leader.keys.all_uavs(KeyKind.UAV_STATE),
                lambda r: seen_threads.append(threading.get_ident()),
            )
            states = leader.subscription(leader.keys.all_uavs(KeyKind.UAV_STATE))
            key = agent.keys.uav_state("uav1")
            assert await agent.wait_for_subscribers(key)
            sent = [state(stamp_ns=i) for i in range(20)]
            for message in sent:
                assert agent.publish(message) == key
            got = [await next_item(states) for _ in sent]
            assert [r.message for r in got] == sent  # all, in order, equal
            assert all(r.key == key and r.payload == encode(r.message) for r in got)
            assert isinstance(got[0], Received)
            await eventually(lambda: len(seen_threads) == len(sent))
            assert set(seen_threads) == {loop_thread}  # callbacks run on the loop thread
            assert plans.qsize() == 0  # nothing on the other pattern
            assert leader.decoder.dropped == 0 and leader.decoder.decoded >= 2 * len(sent)

    run(body)


def test_malformed_payloads_on_every_key_are_counted_and_dropped() -> None:
    async def body() -> None:
        async with swarm() as (leader, agent):
            everything = leader.subscription(leader.keys.everything())
            good = samples()
            keys = [agent.keys.for_message(m) for m in good] + [agent.keys.obstacle_map()]
            messages = [*good, good[4]]
            for key in keys:
                assert await agent.wait_for_subscribers(key)
            for key, message in zip(keys, messages, strict=True):
                other_type = good[2] if isinstance(message, type(good[0])) else good[0]
                agent.put_raw(key, b"{nope")
                agent.put_raw(key, b"\xff")
                agent.put_raw(key, encode(message).replace(b'"stamp_ns":', b'"stamp_ns":NaN,"x":'))
                agent.put_raw(key, encode(other_type))
                agent.publish(message, key=key)
            received = [await next_item(everything) for _ in keys]
            # keys have different priorities: arrival order across keys may differ
            assert {r.key: r.message for r in received} == dict(zip(keys, messages, strict=True))
            await eventually(lambda: leader.decoder.dropped == 4 * len(keys))
            stats = leader.decoder.stats()
            assert stats.by_key == dict.fromkeys(keys, 4)
            assert stats.by_reason == dict.fromkeys(
                [
                    DropReason.BAD_JSON,
                    DropReason.NOT_UTF8,
                    DropReason.NON_FINITE,
                    DropReason.WRONG_SCHEMA,
                ],
                len(keys),
            )
            assert stats.by_type["skein.ObstacleDiscovered"] == 8  # two keys carry it
            assert stats.decoded == len(keys)
            assert everything.qsize() == 0  # nothing bad reached the loop

    run(body)


def test_publish_checks_the_key_and_the_session() -> None:
    async def body() -> None:
        async with swarm() as (_leader, agent):
            with pytest.raises(KeyExprError):
                agent.publish(state("uav1"), key=agent.keys.uav_plan("uav1"))
            with pytest.raises(KeyExprError):
                agent.publish(state("uav1"), key="skein/other/uav/uav1/state")
            with pytest.raises(TypeError):
                agent.subscribe(agent.keys.everything(), _async_callback)
            agent.close()
            with pytest.raises(CommsError):
                agent.publish(state("uav1"))
            with pytest.raises(CommsError):
                agent.subscription(agent.keys.everything())
            agent.close()  # twice is fine

    run(body)


async def _async_callback(received: Received) -> None:
    raise AssertionError("never called")


def test_subscription_keeps_the_newest_when_full_and_ends_when_closed() -> None:
    async def body() -> None:
        async with swarm() as (leader, agent):
            states = leader.subscription(leader.keys.all_uavs(KeyKind.UAV_STATE), maxsize=3)
            key = agent.keys.uav_state("uav1")
            assert await agent.wait_for_subscribers(key)
            for i in range(10):
                agent.publish(state(stamp_ns=i))
            await eventually(lambda: states.delivered_count == 10)
            assert states.overflow_count == 7
            assert [(await states.get()).message.stamp_ns for _ in range(3)] == [7, 8, 9]
            states.close()
            with pytest.raises(SubscriptionClosed):
                await states.get()
            assert [r async for r in states] == []
            agent.publish(state(stamp_ns=99))  # no longer delivered
            await asyncio.sleep(0.1)
            assert states.qsize() == 1  # only the end marker

    run(body)


def test_three_peers_form_a_mesh_that_outlives_the_hub() -> None:
    """Agents joined through the hub exchange plans directly, even once it is gone."""

    async def body() -> None:
        async with swarm(3) as (hub, a, b):
            plans = b.subscription(b.keys.all_uavs(KeyKind.UAV_PLAN))
            key = a.keys.uav_plan("uav1")
            assert await a.wait_for_subscribers(key)
            plan = samples()[1]
            a.publish(plan)
            assert (await next_item(plans)).message == plan
            hub.close()
            await eventually(lambda: len(a.peers()) == 1 and len(b.peers()) == 1)
            a.publish(plan)
            assert (await next_item(plans)).message == plan

    run(body)


def test_liveliness_tokens_appear_and_vanish() -> None:
    async def body() -> None:
        async with swarm(3) as (leader, agent, other):
            early = agent.announce_uav("uav1")  # before anyone watches: seen via history
            leader_token = leader.announce_leader()
            await asyncio.sleep(0.1)
            events = leader.liveliness_events()
            got = {(e.key, e.alive) for e in [await next_item(events) for _ in range(2)]}
            assert got == {
                (leader.keys.alive_uav("uav1"), True),
                (leader.keys.alive_leader(), True),
            }
            late = other.announce_uav("uav2")
            event = await next_item(events)
            assert event == LivelinessEvent(
                leader.keys.alive_uav("uav2"), True, KeyKind.ALIVE_UAV, "uav2"
            )
            late.close()
            assert await next_item(events) == LivelinessEvent(
                leader.keys.alive_uav("uav2"), False, KeyKind.ALIVE_UAV, "uav2"
            )
            uav_watch: list[LivelinessEvent] = []
            agent.watch_liveliness(uav_watch.append, pattern=agent.keys.alive_leader())
            await eventually(lambda: [e.alive for e in uav_watch] == [True])
            assert uav_watch[0].is_leader
            leader_token.close()
            await eventually(lambda: [e.alive for e in uav_watch] == [True, False])
            assert await next_item(events) == LivelinessEvent(
                leader.keys.alive_leader(), False, KeyKind.ALIVE_LEADER, None
            )
            other.declare_token("skein/t/alive/other/thing")  # not a layout key: counted
            await eventually(lambda: leader.decoder.dropped_by_type.get("liveliness") == 1)
            agent.close()  # closing the session withdraws its tokens
            event = await next_item(events)
            assert (event.uav_id, event.alive) == ("uav1", False)
            assert early.closed

    run(body)


TOKEN_HOLDER = textwrap.dedent(
    """
    import sys, time
    from comms.config import loopback_config
    from comms.session import SwarmSession
    session = SwarmSession.open(loopback_config(int(sys.argv[1]), hub=False), sys.argv[2])
    session.announce_uav("victim")
    print("ready", flush=True)
    time.sleep(120)
    """
)


def test_token_of_a_sigkilled_process_vanishes() -> None:
    async def body() -> float:
        port = free_local_port()
        with SwarmSession.open(loopback_config(port, hub=True), SWARM) as leader:
            events = leader.liveliness_events(pattern=leader.keys.alive_uavs())
            env = dict(os.environ, PYTHONPATH=str(REPO))
            process = subprocess.Popen(
                [sys.executable, "-c", TOKEN_HOLDER, str(port), SWARM],
                stdout=subprocess.PIPE,
                cwd=REPO,
                env=env,
            )
            try:
                appeared = await next_item(events, timeout_s=15.0)
                assert (appeared.uav_id, appeared.alive) == ("victim", True)
                killed_at = time.monotonic()
                process.kill()  # SIGKILL: no chance to undeclare anything
                gone = await next_item(events, timeout_s=5.0)
                detected_s = time.monotonic() - killed_at
                assert (gone.uav_id, gone.alive) == ("victim", False)
            finally:
                process.kill()
                process.wait()
                assert process.stdout is not None
                process.stdout.close()
            assert process.returncode == -9
            return detected_s

    detected_s = run(body, timeout_s=30.0)
    print(f"token of a SIGKILLed process gone after {detected_s * 1000:.1f} ms")


def test_subscription_needs_an_event_loop() -> None:
    port = free_local_port()
    with SwarmSession.open(loopback_config(port, hub=True), SWARM) as session:
        with pytest.raises(RuntimeError, match="event loop"):
            session.subscription(session.keys.everything())
        received: list[Any] = []
        handle = session.subscribe_in_thread(session.keys.everything(), received.append)
        session.publish(state("uav1"))  # local subscribers see local publications
        deadline = time.monotonic() + 5
        while not received and time.monotonic() < deadline:
            time.sleep(0.01)
        assert received and received[0].message == state("uav1")
        handle.close()
        assert handle.closed
