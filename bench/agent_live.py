"""The live agents, measured: one `skein agent` process per UAV flying a simulated vehicle.

This script plays the leader (assignment from `planner.tasking.assign_mission`,
published over zenoh and re-sent at 1 Hz), starts one simulated vehicle per UAV
in this process and one agent *process* per UAV (`python -m agent.cli agent
--config ...`), and flies the mission to its last visit. Reported:

- the largest gap between setpoints as each vehicle received them while in
  OFFBOARD (MAVSDK also re-sends the last setpoint at 20 Hz by itself), and the
  agent's own largest gap between the setpoints it sent (from its status);
- per-step solve time in the live agents (from their recordings: each solve's
  `timings.total_s`), median / p95 / max, against the wall budget, and the
  resorts used;
- CPU per agent process over the flight (user + system, % of one core);
- the live mission time against the offline plan's (`--offline`).

    .venv/bin/python bench/agent_live.py --offline --json out/agent_live.json
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from comms.config import free_local_port, loopback_settings
from comms.keys import KeyKind
from comms.messages import (
    AgentMode,
    AgentStatus,
    AssignedWaypoint,
    Assignment,
    Command,
    FlightOrder,
    FlightPhase,
    WaypointVisited,
)
from comms.session import SwarmSession
from planner.scenario import load_scenario
from planner.tasking import assign_mission
from replay.reader import read_messages
from replay.sim.fleet import start_vehicles, vehicle_specs

REPO = Path(__file__).resolve().parents[1]
SWARM = "bench"


def _udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


async def _fly(args: argparse.Namespace, work: Path) -> dict:
    scenario = load_scenario(args.scenario)
    routes = assign_mission(scenario).routes()
    hub = free_local_port()
    specs = [replace(s, port=_udp_port())
             for s in vehicle_specs(scenario, 14540, args.altitude_2d)]
    by_wp = {w.id: w for w in scenario.waypoints}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    loop = asyncio.get_running_loop()
    visits: dict[str, float] = {}
    statuses: dict[str, AgentStatus] = {}
    with start_vehicles(specs, time_scale=args.time_scale) as running, \
            SwarmSession.open(loopback_settings(hub, hub=True), SWARM) as leader:
        def on_visit(rx: object) -> None:
            msg = rx.message  # type: ignore[attr-defined]
            if isinstance(msg, WaypointVisited):
                visits.setdefault(msg.waypoint_id, loop.time())

        def on_status(rx: object) -> None:
            msg = rx.message  # type: ignore[attr-defined]
            if isinstance(msg, AgentStatus):
                statuses[msg.uav_id] = msg

        leader.subscribe(leader.keys.all_uavs(KeyKind.UAV_VISIT), on_visit)
        leader.subscribe(leader.keys.all_uavs(KeyKind.UAV_STATUS), on_status)
        for spec in specs:
            config = work / f"{spec.uav_id}.json"
            config.write_text(json.dumps({
                "uav_id": spec.uav_id, "scenario": str(Path(args.scenario).resolve()),
                "mavlink_url": spec.mavsdk_url, "zenoh": loopback_settings(hub, hub=False),
                "swarm": SWARM, "leader_id": "bench",
                "recording": str(work / f"{spec.uav_id}.mcap"),
                "time_scale": args.time_scale}))
            log = (work / f"{spec.uav_id}.log").open("w")
            procs[spec.uav_id] = subprocess.Popen(
                [sys.executable, "-m", "agent.cli", "agent", "--config", str(config)],
                cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        try:
            def go() -> None:  # the operator's go, as a leader relays it (re-sent at 1 Hz)
                for spec in specs:
                    leader.publish(FlightOrder(leader_id="bench", uav_id=spec.uav_id,
                                               order_seq=1, phase=FlightPhase.FLY,
                                               stamp_ns=time.time_ns()))

            async def all_in(mode: AgentMode, send: bool) -> None:
                deadline = time.monotonic() + 60
                while len([s for s in statuses.values() if s.mode is mode]) < len(specs):
                    if time.monotonic() > deadline or any(p.poll() is not None
                                                          for p in procs.values()):
                        raise RuntimeError(f"agents not {mode.value}; see the logs in {work}")
                    if send:
                        go()
                    await asyncio.sleep(1.0 if send else 0.1)

            await all_in(AgentMode.READY, send=False)
            await all_in(AgentMode.HOLDING, send=True)  # armed, took off, holding
            assignments = [Assignment(
                mission_epoch=1, leader_id="bench", uav_id=u, command=Command.FLY,
                waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=by_wp[w].position)
                                for w in route), obstacle_map_version=0, stamp_ns=time.time_ns())
                for u, route in routes.items()]
            cpu0 = {u: _cpu_s(p.pid) for u, p in procs.items()}
            t0 = loop.time()
            wanted = {w for r in routes.values() for w in r}
            last_send = -1.0
            while not wanted <= set(visits):
                if loop.time() - last_send >= 1.0:  # a leader re-sends at 1 Hz
                    for a in assignments:
                        leader.publish(a)
                    go()
                    last_send = loop.time()
                if loop.time() - t0 > args.timeout:
                    raise RuntimeError(f"mission incomplete after {args.timeout:g} s: "
                                       f"{sorted(wanted - set(visits))} left")
                await asyncio.sleep(0.05)
            t1 = loop.time()
            cpu1 = {u: _cpu_s(p.pid) for u, p in procs.items()}
            await asyncio.sleep(1.5)  # a last status from everyone
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for p in procs.values():
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    p.kill()
        stats = running.stop()
    wall = t1 - t0
    per_uav = {}
    all_solves: list[float] = []
    for spec in specs:
        u = spec.uav_id
        solves = [m.payload for m in read_messages(work / f"{u}.mcap", "/skein/solve")]
        times = [s["result"]["timings"]["total_s"] for s in solves
                 if isinstance(s["result"]["timings"].get("total_s"), float)]
        all_solves += times
        resorts: dict[str, int] = {}
        for s in solves:
            resorts[s["resort"]] = resorts.get(s["resort"], 0) + 1
        st = statuses.get(u)
        per_uav[u] = {
            "vehicle_max_setpoint_gap_ms": stats[u].max_offboard_gap_s * 1e3,
            "agent_max_setpoint_gap_ms": None if st is None or st.max_setpoint_gap_s is None
            else st.max_setpoint_gap_s * 1e3,
            "failsafes": stats[u].failsafe_count,
            "solves": len(times),
            "solve_median_ms": statistics.median(times) * 1e3 if times else None,
            "solve_p95_ms": _pct(times, 0.95) * 1e3 if times else None,
            "solve_max_ms": max(times) * 1e3 if times else None,
            "resorts": resorts,
            "cpu_pct": 100.0 * (cpu1[u] - cpu0[u]) / wall,
        }
    budget_s = scenario.planning.budget_s / args.time_scale
    return {
        "scenario": scenario.name, "uavs": len(specs), "time_scale": args.time_scale,
        "budget_wall_ms": budget_s * 1e3,
        "mission_time_s": wall * args.time_scale,
        "solve_median_ms": statistics.median(all_solves) * 1e3,
        "solve_p95_ms": _pct(all_solves, 0.95) * 1e3,
        "solve_max_ms": max(all_solves) * 1e3,
        "over_budget_steps": sum(t > budget_s * 1.25 for t in all_solves),
        "steps": len(all_solves),
        "per_uav": per_uav,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default=str(REPO / "examples" / "paper-2d.yaml"))
    parser.add_argument("--time-scale", type=float, default=1.0)
    parser.add_argument("--altitude-2d", type=float, default=None,
                        help="2D take-off altitude [m] (default: the scenario's cruise_altitude_m)")
    parser.add_argument("--timeout", type=float, default=300.0, help="wall seconds")
    parser.add_argument("--offline", action="store_true",
                        help="also fly the offline mission and compare mission times")
    parser.add_argument("--json", type=Path, help="write the figures here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="skein-bench-") as tmp:
        result = asyncio.run(_fly(args, Path(tmp)))
    if args.offline:
        from planner.mission import fly_mission

        scenario = load_scenario(args.scenario)
        offline = fly_mission(scenario, assign_mission(scenario).routes())
        result["offline_mission_time_s"] = offline.mission_time
    print(f"{result['scenario']}: {result['uavs']} agent processes, time scale "
          f"{result['time_scale']:g}, budget {result['budget_wall_ms']:.0f} ms wall")
    print(f"{'uav':6} {'veh gap':>8} {'agent gap':>9} {'median':>7} {'p95':>6} {'max':>6} "
          f"{'cpu %':>6}  resorts")
    for u, r in result["per_uav"].items():
        agent_gap = r["agent_max_setpoint_gap_ms"]
        print(f"{u:6} {r['vehicle_max_setpoint_gap_ms']:6.0f}ms "
              f"{agent_gap if agent_gap is not None else float('nan'):7.0f}ms "
              f"{r['solve_median_ms']:5.0f}ms {r['solve_p95_ms']:4.0f}ms "
              f"{r['solve_max_ms']:4.0f}ms {r['cpu_pct']:6.1f}  {r['resorts']}")
    print(f"all steps: median {result['solve_median_ms']:.0f} ms, p95 "
          f"{result['solve_p95_ms']:.0f} ms, max {result['solve_max_ms']:.0f} ms; "
          f"{result['over_budget_steps']} of {result['steps']} over 1.25 x budget")
    line = f"mission time {result['mission_time_s']:.1f} s (scenario time)"
    if "offline_mission_time_s" in result:
        line += f", offline plan {result['offline_mission_time_s']:.1f} s"
    print(line)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        raise SystemExit(main())
