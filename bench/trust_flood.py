"""Benchmark: how many hostile messages a second one core refuses (decoder + trust rules).

Each case is a stream of well-formed hostile payloads (the attacks of issue 12), already
on the wire as bytes; each is decoded by the counting `Decoder` exactly as a zenoh
callback does (key checked against the message) and handed to the code that judges it:
the leader's core (`LeaderCore.on_state` / `on_visit` / `on_obstacle`, a core flying the
paper mission), the agent's assignment rule (`check_assignment`) or its peer table
(`AgentCore.on_plan`). One thread, no zenoh: this is what the receiving process spends
per message. The decoders have the runtimes' prescreen (agent.trust.make_prescreen):
the stamp, epoch and leader rules on the parsed JSON, before full validation. Target:
>= 20,000 messages/s for well-formed hostile messages. One case is not refused as a
whole: a state whose known visits claim that another UAV visited everything is a state
like any other, only its claims are ignored (a leader not restarted takes no gossip).

    python bench/trust_flood.py [--count 20000] [--json bench/results/trust_flood.json]

Times are CPU seconds of this process (`time.process_time`), the steady figure on a
shared machine; wall seconds are printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from agent.agent_core import AgentCore, CoreSettings
from agent.leader import LeaderCore, LeaderSettings
from agent.leader_routes import solve_request
from agent.trust import RejectionCounter, check_assignment, make_prescreen
from comms.codec import Decoder, encode
from comms.fields import INT64_MAX
from comms.keys import SwarmKeys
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
from planner.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
TARGET_PER_S = 20_000
ACCEPTED = "state: another visited all (leader)"
"""The case that is not refused as a whole (its claims are): not held to the target."""
SWARM = "bench"
HOUR_NS = 3600 * 10**9


def flying_leader() -> LeaderCore:
    """A leader core that has assigned the paper mission (epoch 1) to its four UAVs."""
    scenario = load_scenario(ROOT / "examples" / "paper-2d.yaml")
    core = LeaderCore(scenario, LeaderSettings(), 0.0)
    for v in scenario.vehicles:
        core.on_token(v.id, True, 0.0)
        core.on_state(state(v.id, 0, tuple(v.start)), 0.0)
    out = core.tick(0.1, 1)
    assert out.request is not None
    routes, error = solve_request(scenario, out.request)
    core.on_routes(out.request, routes, 0.1, error)
    core.tick(0.2, 2)
    assert core.epoch == 1
    return core


def state(uav: str, epoch: int, position: tuple[float, ...], stamp_ns: int = 1,
          known: tuple[UavVisits, ...] = ()) -> UavState:
    return UavState(uav_id=uav, stamp_ns=stamp_ns, mission_epoch=epoch, mode=AgentMode.FLYING,
                    position_enu_m=position, velocity_enu_m_s=(0.0, 0.0),
                    next_waypoint_index=0, next_waypoint_id=None, visited_waypoint_ids=(),
                    known_visits=known)


def cases(core: LeaderCore, now_ns: int) -> dict[str, tuple[Message, Callable[[Any], object]]]:
    """Case name -> (one hostile message, the handler that judges it)."""
    held = {u: r for u, r in core.routes.items() if r}
    victim, other = sorted(held)[:2]
    agent = AgentCore(core.scenario, "uav2", CoreSettings(
        dt_wall_s=1.0, budget_s=0.5, time_scale=1.0, setpoint_rate_hz=20.0,
        link_timeout_s=1.5))
    waypoints = tuple(core.unvisited)

    def at_leader_state(m: UavState) -> None:
        core.on_state(m, 1.0, now_ns)

    def at_leader_visit(m: WaypointVisited) -> None:
        core.on_visit(m, 1.0, now_ns)

    def at_leader_obstacle(m: ObstacleDiscovered) -> None:
        core.on_obstacle(m, 1.0, now_ns)

    def at_agent(m: Assignment) -> None:
        check_assignment(m, leader_id="leader", current_epoch=1, now_ns=now_ns)

    def at_peers(m: PlannedHorizon) -> None:
        agent.on_plan(m, 1.0, now_ns)

    def assignment(leader: str, epoch: int) -> Assignment:
        return Assignment(mission_epoch=epoch, leader_id=leader, uav_id="uav1",
                          command=Command.LAND, waypoints=(), obstacle_map_version=0,
                          stamp_ns=now_ns)

    return {
        "assignment from mallory (agent)": (assignment("mallory", 2), at_agent),
        "assignment epoch 2^63-1 (agent)": (assignment("leader", INT64_MAX), at_agent),
        "state epoch 2^63-1 (leader)": (state(victim, INT64_MAX, (0.0, 0.0)), at_leader_state),
        "state stamped +1 h (leader)": (state(victim, 1, (0.0, 0.0), now_ns + HOUR_NS),
                                        at_leader_state),
        ACCEPTED: (
            state(victim, 1, (0.0, 0.0), now_ns, (UavVisits(uav_id=other,
                                                             waypoint_ids=waypoints),)),
            at_leader_state),
        "visit of a waypoint not held (leader)": (
            WaypointVisited(uav_id=victim, waypoint_id=held[other][0], mission_epoch=1,
                            stamp_ns=now_ns, position_enu_m=(0.0, 0.0)), at_leader_visit),
        "plan stamped +1 day (agent peers)": (
            PlannedHorizon(uav_id="uav1", stamp_ns=now_ns + 24 * HOUR_NS, mission_epoch=1,
                           plan_step=0, dt_s=1.0, status=PlanStatus.OPTIMAL,
                           points=(HorizonPoint(position_enu_m=(0.0, 0.0),
                                                velocity_enu_m_s=(0.0, 0.0)),) * 11),
            at_peers),
        "obstacle 2e7 m box flood (leader)": (
            ObstacleDiscovered(reporter_id=victim, obstacle_id="flood", obstacle_map_version=0,
                               stamp_ns=now_ns, geometry=BoxGeometry(
                                   min_enu_m=(-1e7, -1e7), max_enu_m=(1e7, 1e7))),
            at_leader_obstacle),
    }


def measure(decoder: Decoder, key: str, payloads: list[bytes],
            handle: Callable[[Any], object]) -> tuple[float, float]:
    """CPU and wall seconds to decode and judge every payload."""
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for payload in payloads:
        message = decoder.decode(key, payload)
        if message is not None:
            handle(message)
    return time.process_time() - cpu0, time.perf_counter() - wall0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=20_000, help="messages per case")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "trust_flood.json")
    args = ap.parse_args()
    core = flying_leader()
    now_ns = time.time_ns()
    keys = SwarmKeys(SWARM)
    agent_rejections = RejectionCounter(lambda _: None)
    # the decoders of the runtimes: the cheap rules on the parsed JSON first
    at_leader = make_prescreen(core.rejections, lambda: now_ns, current_epoch=lambda: 1)
    at_agent = make_prescreen(agent_rejections, lambda: now_ns, leader_id="leader",
                              current_epoch=lambda: 1)
    rows: list[dict[str, Any]] = []
    print(f"{'case':40s} {'bytes':>6s} {'msg/s (CPU)':>12s} {'us/msg':>8s} {'wall s':>7s}  ok")
    for name, (message, handle) in cases(core, now_ns).items():
        payload = encode(message)
        if isinstance(message, ObstacleDiscovered):  # distinct ids: each one is new
            payloads = [encode(replace(message, obstacle_id=f"flood{i}"))
                        for i in range(args.count)]
        else:
            payloads = [payload] * args.count
        decoder = Decoder(swarm=SWARM, prescreen=at_leader if "(leader)" in name else at_agent)
        cpu, wall = measure(decoder, keys.for_message(message), payloads, handle)
        rate = args.count / cpu if cpu > 0 else float("inf")
        ok = rate >= TARGET_PER_S
        rows.append({"case": name, "payload_bytes": len(payload), "count": args.count,
                     "cpu_s": cpu, "wall_s": wall, "per_s": rate,
                     "target_met": ok if name != ACCEPTED else None})
        verdict = "(accepted: claims ignored)" if name == ACCEPTED else "yes" if ok else "NO"
        print(f"{name:40s} {len(payload):6d} {rate:12,.0f} {1e6 / rate:8.1f} {wall:7.2f}  "
              f"{verdict}")
    garbage = [b'{"schema":"skein.UavState","version":2,"uav_id":' + b"[" * 50] * args.count
    cpu, wall = measure(Decoder(swarm=SWARM), keys.uav_state("uav1"), garbage, lambda _: None)
    print(f"{'(malformed JSON, decoder only)':40s} {len(garbage[0]):6d} "
          f"{args.count / cpu:12,.0f} {1e6 * cpu / args.count:8.1f} {wall:7.2f}")
    rejected = core.rejections.by_reason()
    print(f"leader refusals: {rejected}")
    print(f"agent refusals: {agent_rejections.by_reason()}")
    worst = min(r["per_s"] for r in rows if r["case"] != ACCEPTED)
    print(f"slowest refused case {worst:,.0f} msg/s: target {TARGET_PER_S:,}/s "
          f"{'met' if worst >= TARGET_PER_S else 'NOT met'} (load average "
          f"{os.getloadavg()[0]:.1f})")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({
        "bench": "trust_flood", "target_per_s": TARGET_PER_S, "cases": rows,
        "malformed_per_s": args.count / cpu, "leader_rejections": rejected,
        "agent_rejections": agent_rejections.by_reason(),
        "python": platform.python_version(), "machine": platform.machine(),
        "load_average": os.getloadavg(),
    }, indent=1) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
