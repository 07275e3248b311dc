"""The swarm across network namespaces against the swarm on one host: the same mission
(examples/paper-2d.yaml by default), each way, at time scale 1.

For each: how long the swarm takes to start (network, routers, every process until the
leader runs; then until the first assignment), the mission time (the leader's: first
assignment to the last first visit), the wall time of the flight, and CPU per process
(% of one core, from the first assignment to the end): each agent, each vehicle process
(one for the whole fleet on one host; one per UAV across namespaces), each router, the
leader, and this process (the hub on one host; a client of the ground router across
namespaces). Needs root for the namespaces.

    sudo .venv/bin/python bench/netns_swarm.py [--scenario S] [--time-scale 1]
                                               [--json bench/results/netns_swarm.json]

The machine may be shared: the load average at the start of each run is reported with it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from agent.cli.swarm import LocalSwarm, SwarmOptions
from agent.cli.swarm_hosts import netns_problem
from agent.cli.swarm_net import NetnsSwarm, cpu_seconds

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"


def own_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


async def fly(kind: str, scenario: Path, out: Path, time_scale: float) -> dict[str, Any]:
    options = SwarmOptions(scenario=scenario, out_dir=out, time_scale=time_scale,
                           swarm="bench", record=True, fleet_timeout_s=180.0)
    load = os.getloadavg()[0]
    swarm: LocalSwarm = NetnsSwarm(options, log=lambda _: None) if kind == "netns" else \
        LocalSwarm(options, log=lambda _: None)
    t_start = time.monotonic()
    async with swarm:
        started_s = time.monotonic() - t_start
        await swarm.wait_for(lambda m: m.first_routes() is not None, 240, "an assignment")
        assigned_s = time.monotonic() - t_start
        t0 = time.monotonic()
        children = {c.name: c for c in swarm._children()}
        cpu0 = {n: cpu_seconds(c.pid) if c.pid else None for n, c in children.items()}
        own0 = own_cpu_s()
        last = {n: (c, t0) for n, c in cpu0.items()}
        leader_exit = None
        while time.monotonic() - t0 < 600:
            now = time.monotonic()
            for n, c in children.items():
                reading = cpu_seconds(c.pid) if c.pid and c.running else None
                if reading is not None:
                    last[n] = (reading, now)
            leader = swarm.leader
            if leader is not None and not leader.running:
                leader_exit = leader.returncode
                break
            swarm.check_children()
            await asyncio.sleep(0.2)
        wall = time.monotonic() - t0
        own = 100.0 * (own_cpu_s() - own0) / wall
        report = await swarm.finish(offline=False, plot=False, leader_exit=leader_exit)
        timings = dict(getattr(swarm, "timings", {}))
        summary = swarm.leader_summary() or {}
    cpu: dict[str, float] = {}
    for n, start in cpu0.items():
        end, t_end = last[n]
        if start is not None and end is not None and t_end > t0:
            cpu[n] = round(100.0 * (end - start) / (t_end - t0), 1)

    def mean(prefix: str, names: list[str] | None = None) -> float | None:
        values = [v for n, v in cpu.items()
                  if (n in names if names is not None else n.startswith(prefix))]
        return round(statistics.mean(values), 1) if values else None

    uavs = list(swarm.uav_ids)
    return {
        "hosts": kind, "scenario": swarm.scenario.name, "uavs": len(uavs),
        "time_scale": time_scale, "load_average_at_start": round(load, 2),
        "complete": report.complete, "visited": len(report.visits),
        "repeated_visits": dict(report.repeated_visits),
        "start_s": round(started_s, 2), "first_assignment_s": round(assigned_s, 2),
        "setup_s": {k: round(v, 2) for k, v in timings.items()},
        "mission_time_s": summary.get("mission_time_s"), "flight_wall_s": round(wall, 2),
        "cpu_pct": cpu, "cpu_pct_launcher": round(own, 1),
        "cpu_pct_agent_mean": mean("", uavs),
        "cpu_pct_vehicles_mean": mean("sim"),
        "cpu_pct_router_mean": mean("router-"),
        "cpu_pct_leader": cpu.get("leader"),
        "cpu_pct_total": round(sum(cpu.values()) + own, 1),
    }


def _fmt(x: Any) -> str:
    return "-" if x is None else f"{x:.1f}" if isinstance(x, float) else str(x)


def print_table(runs: list[dict[str, Any]]) -> None:
    columns = ("hosts", "load", "done", "start s", "assigned s", "mission s", "agent %",
               "vehicle %", "router %", "leader %", "launcher %", "total %")
    print(" | ".join(columns))
    for r in runs:
        print(" | ".join(_fmt(x) for x in (
            r["hosts"], r["load_average_at_start"], r["complete"], r["start_s"],
            r["first_assignment_s"], r["mission_time_s"], r["cpu_pct_agent_mean"],
            r["cpu_pct_vehicles_mean"], r["cpu_pct_router_mean"], r["cpu_pct_leader"],
            r["cpu_pct_launcher"], r["cpu_pct_total"])))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", type=Path, default=PAPER)
    p.add_argument("--time-scale", type=float, default=1.0)
    p.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "netns_swarm.json")
    args = p.parse_args(argv)
    problem = netns_problem()
    if problem is not None:
        print(f"bench/netns_swarm.py: namespaces {problem}", file=sys.stderr)
        return 2
    runs = []
    with tempfile.TemporaryDirectory(prefix="netns-bench-") as work:
        for kind in ("local", "netns"):
            runs.append(asyncio.run(fly(kind, args.scenario, Path(work) / kind,
                                        args.time_scale)))
    print_table(runs)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"cores": os.cpu_count(), "runs": runs}, indent=1) + "\n")
    print(f"written: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
