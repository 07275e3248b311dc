"""The leader's asyncio runtime: zenoh in, `LeaderCore` decisions, zenoh out.

Subscriptions (states, visits, obstacle reports, the operator's commands) and the
liveliness watch feed the core on the event loop's thread; `tick` runs every `tick_s`
and right after every event that may need an answer; task assignments are solved in a
worker thread. Each tick's journal events (agent.leader_journal) are written and synced
before its messages (assignments, orders, acks, obstacles) are published.

No message can end the leader: every handler is wrapped (agent.trust.guarded), a tick
or a publication that raises is counted as `handler_error` and logged once per reason,
and the loop goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from agent.leader import AssignRequest, LeaderCore, LeaderSettings, LeaderSummary, Outbox
from agent.leader_routes import solve_request
from agent.trust import Rejection, guarded, make_prescreen
from comms.keys import KeyKind
from comms.messages import (
    Message,
    ObstacleDiscovered,
    OperatorCommand,
    UavState,
    WaypointVisited,
)
from comms.session import CommsError
from planner.scenario import Scenario

if TYPE_CHECKING:
    from agent.leader_journal import LeaderJournal
    from agent.leader_orders import ResumedMission
    from comms.liveliness import LivelinessEvent
    from comms.session import Received, SwarmSession


@dataclass
class LeaderResult:
    """How a leader run ended."""

    summary: LeaderSummary
    dropped_messages: int
    completed: bool
    aborted: bool = False


async def run_leader(
    scenario: Scenario,
    session: SwarmSession,
    settings: LeaderSettings,
    *,
    log: Callable[[str], None] = print,
    tick_s: float = 0.1,
    clock: Callable[[], float] = time.monotonic,
    alone_warning_s: float = 10.0,
    journal: LeaderJournal | None = None,
    resume: ResumedMission | None = None,
) -> LeaderResult:
    """Lead the mission over `session` until it is complete (then return) or cancelled.

    Subscriptions and the liveliness watch feed the core; `tick` runs every `tick_s`
    and right after every solve; solves run in a worker thread. With no zenoh peer or
    router ever, after `alone_warning_s` (zenoh opens a session whose authentication
    fails without an error), it says so, once (a router lost later, a restart, is not a
    set-up error: the liveliness tokens and the link grace handle it). `journal`: where
    events are appended; `resume`: what a journal held (the core takes it up before the
    first tick).
    """
    core = LeaderCore(scenario, settings, clock())
    if resume is not None:
        core.restore(resume, clock())
    keys = session.keys
    wake = asyncio.Event()
    last_dropped = 0

    rejections = core.rejections
    screen = make_prescreen(  # the cheap rules before full decoding
        rejections, time.time_ns, current_epoch=lambda: core.epoch if core.epoch > 0 else None,
        limits=settings.trust)

    def prescreen(key: str, document: Mapping[str, Any]) -> bool:
        # an operator's command goes to the core's rules whole: a refusal is acked
        return document.get("schema") == OperatorCommand.SCHEMA_NAME or screen(key, document)

    session.decoder.prescreen = prescreen

    def on_state(received: Received) -> None:
        if isinstance(received.message, UavState):
            core.on_state(received.message, clock(), time.time_ns())

    def on_visit(received: Received) -> None:
        if isinstance(received.message, WaypointVisited):
            core.on_visit(received.message, clock(), time.time_ns())
            wake.set()

    def on_obstacle(received: Received) -> None:
        if isinstance(received.message, ObstacleDiscovered):
            core.on_obstacle(received.message, clock(), time.time_ns())

    def on_command(received: Received) -> None:
        if isinstance(received.message, OperatorCommand):
            core.on_command(received.message, clock(), time.time_ns())
            wake.set()

    journal_failed = False

    def write_journal(events: list[dict[str, object]]) -> None:
        nonlocal journal_failed
        if journal is None or not events:
            return
        try:
            journal.append(events)
        except (OSError, ValueError) as exc:
            rejections.count(Rejection.HANDLER_ERROR, f"journal: {exc}"[:200])
            if not journal_failed:
                journal_failed = True
                log(f"warning: the journal {journal.path} refuses writes ({exc}): a restart "
                    "would not resume what follows")

    def on_token(event: LivelinessEvent) -> None:
        if event.uav_id is not None:
            core.on_token(event.uav_id, event.alive, clock())
            wake.set()

    async def solve(request: AssignRequest) -> None:
        try:
            routes, error = await asyncio.to_thread(
                solve_request, scenario, request, dict(core.obstacles))
        except Exception as exc:  # the next tick asks again
            rejections.count(Rejection.HANDLER_ERROR, f"solve: {type(exc).__name__}: {exc}")
            routes, error = {}, f"{type(exc).__name__}"
        core.on_routes(request, routes, clock(), error)
        wake.set()

    def publish(message: Message, key: str | None = None) -> None:
        try:
            session.publish(message, key=key)
        except (CommsError, ValueError) as exc:
            rejections.count(Rejection.HANDLER_ERROR, f"publish: {exc}"[:200])

    token = session.announce_leader()
    handles = [
        session.subscribe(keys.all_uavs(KeyKind.UAV_STATE), guarded(on_state, rejections)),
        session.subscribe(keys.all_uavs(KeyKind.UAV_VISIT), guarded(on_visit, rejections)),
        session.subscribe(keys.all_uavs(KeyKind.UAV_OBSTACLE),
                          guarded(on_obstacle, rejections)),
        session.subscribe(keys.operator_command(), guarded(on_command, rejections)),
        session.watch_liveliness(guarded(on_token, rejections), pattern=keys.alive_uavs()),
    ]
    log(f"swarm {session.swarm}, scenario {scenario.name}: {len(scenario.vehicles)} UAVs, "
        f"{len(scenario.waypoints)} waypoints; leader id {settings.leader_id}; "
        "waiting for the fleet")
    started = clock()
    alone_checked = False
    try:
        async with asyncio.TaskGroup() as tasks:
            while True:
                if not alone_checked and (session.peers() or session.routers()):
                    alone_checked = True  # connected once: a later loss is not a set-up error
                elif not alone_checked and clock() - started >= alone_warning_s:
                    alone_checked = True
                    log(f"warning: no zenoh peer or router after {alone_warning_s:g} s: "
                        "check the endpoints, the certificates (or the password)")
                try:
                    out = core.tick(clock(), time.time_ns())
                except Exception as exc:  # a bug a message provoked: count it, go on
                    rejections.count(Rejection.HANDLER_ERROR,
                                     f"tick: {type(exc).__name__}: {exc}"[:200])
                    out = Outbox(log=core.take_log())
                for line in out.log:
                    log(line)
                write_journal(out.journal)  # before anything of this tick is published
                for assignment in out.assignments:
                    publish(assignment)
                for order in out.orders:
                    publish(order)
                for ack in out.acks:
                    publish(ack)
                for obstacle in out.obstacles:
                    publish(obstacle, keys.obstacle_map())
                if out.request is not None:
                    tasks.create_task(solve(out.request))
                dropped = session.decoder.dropped
                if dropped != last_dropped:
                    log(f"dropped {dropped - last_dropped} malformed message(s) "
                        f"({dropped} in all)")
                    last_dropped = dropped
                if out.done:
                    break
                wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(wake.wait(), tick_s)
    finally:
        for handle in handles:
            handle.close()
        token.close()
    return LeaderResult(core.summary(), session.decoder.dropped, core.complete, core.aborted)


__all__ = ["LeaderResult", "run_leader"]
