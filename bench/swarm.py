"""The whole swarm, measured: `skein swarm`'s processes (leader, agents, vehicles) in real time.

1. The paper mission (examples/paper-2d.yaml, 4 UAVs) at time scale 1: the live mission
   time (first UAV flying → last waypoint's first visit) against the offline plan of the
   same first assignment (`planner.mission.fly_mission`; target: within 10 %), CPU per
   agent process, and of the leader and the vehicle simulator (% of one core).
2. Scaling: generated scenarios of 2, 4, 8 ... UAVs (two waypoints each, an obstacle in
   every other lane) flown at time scale 1 for a bounded time. For each size: did every
   agent keep its planning budget? A missed budget is a step not back within 1.25 × its
   budget (every solve is recorded: `timings.total_s`), or an overrun seen in an
   AgentStatus (`consecutive_overruns` > 0), or a "planning stalled" hold in an agent's
   log. Also: fallbacks (plans that were not proven optimal in time), the largest setpoint
   gaps (agent side, and as the vehicles received them), CPU per agent, load average.
   The answer: the largest fleet flown with no missed budget (target: 16 UAVs on one
   host with no missed budget and a largest setpoint gap at the vehicles under 100 ms, at
   <= 5 % of a core per agent).

CPU per process (% of one core, over the flight): every agent (mean and max), the
simulator (one process for all vehicles), the leader, and this process, which is the
launcher and the swarm's zenoh hub (`skein swarm`'s own).

    .venv/bin/python bench/swarm.py [--counts 8,12,16] [--seconds 60] [--skip-paper]
                                    [--repeat 1] [--wait-load 2.0]
                                    [--swarm-option KEY=VALUE ...] [--hosts netns]
                                    [--json bench/results/swarm.json]

`--swarm-option` passes a field of `agent.cli.swarm.SwarmOptions` through (a YAML value,
e.g. `secure=false`). `--hosts netns` (root) flies every run with each UAV and the ground
station a network namespace of its own, a zenoh router each (`agent.cli.swarm_net`): the
CPU table then has a vehicle process and a router per host, and each run its set-up times.

The machine's 2 cores may be shared with other work: figures are noisy. The load average
at the start of each run is reported with it; `--wait-load L` waits (up to 5 min) for the
1-minute load to fall under L before each run, and `--repeat K` flies each size K times
and reports the medians.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from agent.agent_core import STALL_GRACE as OVERRUN_GRACE  # later than this × budget: overran
from agent.cli.swarm import Child, LocalSwarm, SwarmOptions
from agent.cli.swarm_net import NetnsSwarm
from planner.scenario import scenario_from_dict
from replay.reader import read_messages

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
LANE_M = 25.0


def scaling_scenario(n: int, seed: int = 0) -> dict[str, Any]:
    """n UAVs in lanes 25 m apart, two waypoints ahead in each lane, a box in every other
    lane between them; the paper's vehicles and planning settings."""
    rng = np.random.default_rng(seed)
    vehicles, waypoints, obstacles = [], [], []
    for i in range(n):
        y = LANE_M * i
        vehicles.append({"id": f"uav{i + 1}", "start": [0.0, y], "v_max": 5.0, "a_max": 2.5})
        waypoints.append({"id": f"wp{2 * i + 1}",
                          "position": [round(float(rng.uniform(55, 85)), 1),
                                       round(y + float(rng.uniform(-6, 6)), 1)]})
        waypoints.append({"id": f"wp{2 * i + 2}",
                          "position": [round(float(rng.uniform(130, 160)), 1),
                                       round(y + float(rng.uniform(-6, 6)), 1)]})
        if i % 2 == 0:
            obstacles.append({"id": f"obs{i + 1}", "min": [100.0, y - 4.0],
                              "max": [112.0, y + 4.0]})
    data = {
        "name": f"lanes-{n}", "dimensions": 2, "safety_margin": 1.0, "min_separation": 4.0,
        "planning": {"dt": 1.0, "horizon": 10, "budget": 0.5},
        "weights": {"assignment": 0.1},
        "vehicles": vehicles, "waypoints": waypoints, "obstacles": obstacles,
    }
    scenario_from_dict(data)  # a mistake here is the bench's: fail before starting anything
    return data


def cpu_s(pid: int | None) -> float | None:
    """User + system CPU seconds of a process (all its threads)."""
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def solve_figures(path: Path, budget_s: float) -> dict[str, Any]:
    if not path.is_file():
        return {"steps": 0, "over_budget": 0, "solve_times_s": []}
    times = []
    resorts: dict[str, int] = {}
    for m in read_messages(path, "/skein/solve"):
        total = m.payload["result"]["timings"].get("total_s")
        if isinstance(total, float):
            times.append(total)
        resort = str(m.payload.get("resort"))
        resorts[resort] = resorts.get(resort, 0) + 1
    return {"steps": len(times),
            "over_budget": sum(t > OVERRUN_GRACE * budget_s for t in times),
            "solve_times_s": times, "resorts": resorts}


SWARM_DEFAULTS: dict[str, Any] = {"time_scale": 1.0, "swarm": "bench", "record": True,
                                   "fleet_timeout_s": 180.0}
"""The bench's swarm options (`--swarm-option` overrides or adds to them)."""


def swarm_option_names() -> set[str]:
    return {f.name for f in dataclasses.fields(SwarmOptions)} - {"scenario", "out_dir"}


def parse_swarm_options(items: list[str]) -> dict[str, Any]:
    """KEY=VALUE pairs (YAML values) for SwarmOptions; ValueError for an unknown key."""
    out: dict[str, Any] = {}
    names = swarm_option_names()
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in names:
            raise ValueError(f"--swarm-option {item!r}: expected KEY=VALUE with KEY one of "
                             f"{', '.join(sorted(names))}")
        value = yaml.safe_load(text)
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


def wait_for_load(limit: float | None, timeout_s: float = 300.0) -> None:
    """Wait until the 1-minute load average is under `limit` (at most `timeout_s`)."""
    if limit is None:
        return
    deadline = time.monotonic() + timeout_s
    while os.getloadavg()[0] >= limit and time.monotonic() < deadline:
        time.sleep(5.0)


def measured_pids(swarm: LocalSwarm) -> dict[str, int | None]:
    """The processes whose CPU the bench reads: the agents, the leader, the vehicles (one
    process on one host, one per host across namespaces), the routers (namespaces), and
    this process (the launcher: the zenoh hub or a client, the monitor, this bench)."""
    def pid(child: Child | None) -> int | None:
        return child.pid if child is not None else None

    pids = {u: c.pid for u, c in swarm.agents.items()}
    pids["leader"] = pid(swarm.leader)
    if isinstance(swarm, NetnsSwarm):
        pids.update({f"sim-{u}": c.pid for u, c in swarm.sims.items()})
        pids.update({f"router-{h}": c.pid for h, c in swarm.routers.items()})
    else:
        pids["sim"] = pid(swarm.sim)
    pids["hub"] = os.getpid()
    return pids


async def fly(scenario_path: Path, out: Path, *, seconds: float | None,
              offline: bool, swarm_options: dict[str, Any] | None = None,
              hosts: str = "local") -> dict[str, Any]:
    """Fly one swarm at time scale 1 (`hosts` local or netns); stop at the end of the
    mission or after `seconds` of flight (from the first assignment)."""
    settings = {**SWARM_DEFAULTS, **(swarm_options or {})}
    options = SwarmOptions(scenario=scenario_path, out_dir=out, **settings)
    load = os.getloadavg()[0]
    swarm = NetnsSwarm(options, log=lambda _: None) if hosts == "netns" else \
        LocalSwarm(options, log=lambda _: None)
    async with swarm:
        await swarm.wait_for(lambda m: m.first_routes() is not None, 240, "an assignment")
        t0 = time.monotonic()
        pids = measured_pids(swarm)
        cpu0 = {k: cpu_s(p) for k, p in pids.items()}
        # the latest reading of each process and when: the leader exits before the end
        last = {k: (c, t0) for k, c in cpu0.items()}
        max_overruns = dict.fromkeys(swarm.uav_ids, 0)
        limit = seconds if seconds is not None else 600.0
        leader_exit = None
        while time.monotonic() - t0 < limit:
            for u, track in swarm.monitor.uavs.items():
                if track.status is not None:
                    max_overruns[u] = max(max_overruns[u], track.status.consecutive_overruns)
            now = time.monotonic()
            for k, p in pids.items():
                reading = cpu_s(p)
                if reading is not None:
                    last[k] = (reading, now)
            leader = swarm.leader
            if leader is not None and not leader.running:
                leader_exit = leader.returncode
                break
            swarm.check_children()
            await asyncio.sleep(0.2)
        wall = time.monotonic() - t0
        for k, p in pids.items():
            reading = cpu_s(p)
            if reading is not None:
                last[k] = (reading, time.monotonic())
        report = await swarm.finish(offline=offline, plot=False, leader_exit=leader_exit)
        stalls = {u: c.log_text().count("planning stalled") for u, c in swarm.agents.items()}
        scenario = swarm.scenario
    budget_s = scenario.planning.budget_s  # time scale 1: wall = scenario seconds
    cpu: dict[str, float | None] = {}
    for k in pids:
        start, (end, t_end) = cpu0[k], last[k]
        cpu[k] = None if start is None or end is None or t_end <= t0 else \
            100.0 * (end - start) / (t_end - t0)
    for total, prefix in (("sim", "sim-"), ("routers", "router-")):  # across namespaces
        parts = [v for k, v in cpu.items() if k.startswith(prefix) and v is not None]
        if parts:
            cpu[total] = sum(parts)
    solves = {u: solve_figures(out / f"{u}.mcap", budget_s) for u in swarm.uav_ids}
    times = [t for s in solves.values() for t in s["solve_times_s"]]
    agent_cpu = [c for u, c in cpu.items() if u in swarm.uav_ids and c is not None]
    missed = (sum(s["over_budget"] for s in solves.values())
              + sum(1 for v in max_overruns.values() if v > 0) + sum(stalls.values()))
    gaps = [g for g in report.max_setpoint_gap_s.values() if g is not None]
    vehicle_gaps = [v.max_gap_s for v in report.vehicles.values()]
    return {
        "scenario": scenario.name,
        "uavs": len(swarm.uav_ids),
        "hosts": hosts,
        "setup_s": {k: round(v, 2) for k, v in getattr(swarm, "timings", {}).items()},
        "swarm_options": {k: v if isinstance(v, int | float | str | bool) else str(v)
                          for k, v in (swarm_options or {}).items()},
        "load_average_at_start": round(load, 2),
        "complete": report.complete,
        "repeated_visits": dict(report.repeated_visits),
        "visited": len(report.visits),
        "waypoints": report.waypoints,
        "flight_wall_s": round(wall, 2),
        "mission_time_s": report.mission_time_s,
        "offline_mission_time_s": report.offline_mission_time_s,
        "ratio_to_offline": report.ratio,
        "budget_s": budget_s,
        "steps": len(times),
        "solve_median_ms": statistics.median(times) * 1e3 if times else None,
        "solve_max_ms": max(times) * 1e3 if times else None,
        "over_budget_steps": sum(s["over_budget"] for s in solves.values()),
        "max_consecutive_overruns": max_overruns,
        "stalls": stalls,
        "missed_budgets": missed,
        "fallbacks": dict(report.fallbacks),
        "resorts": {u: s.get("resorts", {}) for u, s in solves.items()},
        "agent_max_setpoint_gap_ms": max(gaps) * 1e3 if gaps else None,
        "vehicle_max_setpoint_gap_ms": max(vehicle_gaps) * 1e3 if vehicle_gaps else None,
        "vehicle_failsafes": sum(v.failsafes for v in report.vehicles.values()),
        "cpu_pct": {k: None if v is None else round(v, 1) for k, v in cpu.items()},
        "cpu_pct_per_agent_mean": round(statistics.mean(agent_cpu), 1) if agent_cpu else None,
        "cpu_pct_per_agent_max": round(max(agent_cpu), 1) if agent_cpu else None,
        "cpu_pct_all": round(sum(c for c in cpu.values() if c is not None), 1),
    }


def _fmt(x: Any, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def print_table(runs: list[dict[str, Any]]) -> None:
    columns = ("run", "hosts", "uavs", "done", "mission s", "offline s", "ratio",
               "cpu/agent %", "sim/ldr/hub %", "steps", "late", "ovr", "stall", "fallbk",
               "solve med/max ms", "gap ms a/v", "load")
    rows = []
    for r in runs:
        done = "yes" if r["complete"] else f"{r['visited']}/{r['waypoints']}"
        overruns = sum(1 for v in r["max_consecutive_overruns"].values() if v > 0)
        cpu = r["cpu_pct"]
        rows.append((
            r["scenario"], r.get("hosts", "local"), str(r["uavs"]), done,
            _fmt(r["mission_time_s"]),
            _fmt(r["offline_mission_time_s"]), _fmt(r["ratio_to_offline"], ".3f"),
            f"{_fmt(r['cpu_pct_per_agent_mean'])}/{_fmt(r['cpu_pct_per_agent_max'])}",
            f"{_fmt(cpu.get('sim'))}/{_fmt(cpu.get('leader'))}/{_fmt(cpu.get('hub'))}",
            str(r["steps"]), str(r["over_budget_steps"]), str(overruns),
            str(sum(r["stalls"].values())), str(sum(r["fallbacks"].values())),
            f"{_fmt(r['solve_median_ms'], '.0f')}/{_fmt(r['solve_max_ms'], '.0f')}",
            f"{_fmt(r['agent_max_setpoint_gap_ms'], '.0f')}/"
            f"{_fmt(r['vehicle_max_setpoint_gap_ms'], '.0f')}",
            f"{r['load_average_at_start']:.2f}"))
    widths = [max(len(c), *(len(row[k]) for row in rows)) for k, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)))
    for row in rows:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)))
    print("late: steps whose recorded solve took over 1.25 x the budget; ovr: agents that "
          "reported an overrun; stall: holds after two overruns in a row; gap a/v: largest "
          "setpoint gap sent by the agents / received by the vehicles; cpu: % of one core "
          "(agents mean/max; simulator, leader, launcher with the zenoh hub)")


MEDIAN_KEYS = ("cpu_pct_per_agent_mean", "cpu_pct_per_agent_max", "over_budget_steps",
               "missed_budgets", "vehicle_max_setpoint_gap_ms", "agent_max_setpoint_gap_ms",
               "load_average_at_start", "cpu_pct_all")


def medians(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (scenario, hosts): the median of each figure over the repeats, with the count
    of stalls, overruns and fallbacks summed per run first."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in runs:
        groups.setdefault((r["scenario"], r.get("hosts", "local")), []).append(r)
    out = []
    for (scenario, hosts), rs in groups.items():
        row: dict[str, Any] = {"scenario": scenario, "hosts": hosts, "uavs": rs[0]["uavs"],
                               "runs": len(rs)}
        derived = {
            "overruns": [sum(1 for v in r["max_consecutive_overruns"].values() if v > 0)
                         for r in rs],
            "stalls": [sum(r["stalls"].values()) for r in rs],
            "fallbacks": [sum(r["fallbacks"].values()) for r in rs],
            "cpu_pct_sim": [r["cpu_pct"].get("sim") for r in rs],
            "cpu_pct_leader": [r["cpu_pct"].get("leader") for r in rs],
            "cpu_pct_hub": [r["cpu_pct"].get("hub") for r in rs],
        }
        derived.update({k: [r.get(k) for r in rs] for k in MEDIAN_KEYS})
        for k, values in derived.items():
            vs = [v for v in values if v is not None]
            row[k] = statistics.median(vs) if vs else None
        out.append(row)
    return out


def print_medians(rows: list[dict[str, Any]]) -> None:
    columns = ("run", "hosts", "uavs", "runs", "cpu/agent %", "sim/ldr/hub %", "late",
               "ovr", "stall", "fallbk", "gap ms a/v", "load")
    table = [(r["scenario"], r["hosts"], str(r["uavs"]), str(r["runs"]),
              f"{_fmt(r['cpu_pct_per_agent_mean'])}/{_fmt(r['cpu_pct_per_agent_max'])}",
              f"{_fmt(r['cpu_pct_sim'])}/{_fmt(r['cpu_pct_leader'])}/{_fmt(r['cpu_pct_hub'])}",
              _fmt(r["over_budget_steps"], "g"), _fmt(r["overruns"], "g"),
              _fmt(r["stalls"], "g"), _fmt(r["fallbacks"], "g"),
              f"{_fmt(r['agent_max_setpoint_gap_ms'], '.0f')}/"
              f"{_fmt(r['vehicle_max_setpoint_gap_ms'], '.0f')}",
              _fmt(r["load_average_at_start"], ".2f")) for r in rows]
    widths = [max(len(c), *(len(row[k]) for row in table)) for k, c in enumerate(columns)]
    print("medians over the repeats:")
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths, strict=True)))
    for row in table:
        print("  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--counts", default="8,12,16",
                        help="fleet sizes of the scaling runs, comma-separated "
                             "(default 8,12,16; 24 when it fits)")
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="longest flight of each scaling run [s wall] (default 60)")
    parser.add_argument("--skip-paper", action="store_true", help="no paper-mission run")
    parser.add_argument("--work", type=Path,
                        help="keep configs, logs and recordings here (default: a temp dir)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="fly each scaling size this many times; medians reported")
    parser.add_argument("--wait-load", type=float, metavar="L",
                        help="before each run, wait (up to 5 min) for the 1-minute load "
                             "average to fall under L")
    parser.add_argument("--swarm-option", action="append", default=[], metavar="KEY=VALUE",
                        help="a SwarmOptions field for every run (YAML value); repeatable")
    parser.add_argument("--hosts", choices=("local", "netns"), default="local",
                        help="every process on this host (default), or each UAV and the "
                             "ground station a network namespace with its own router (root)")
    parser.add_argument("--json", type=Path, default=REPO / "bench" / "results" / "swarm.json")
    args = parser.parse_args(argv)
    counts = [int(c) for c in args.counts.split(",") if c.strip()]
    if args.repeat < 1:
        parser.error("--repeat must be >= 1")
    if args.hosts == "netns":
        from agent.cli.swarm_hosts import netns_problem

        problem = netns_problem()
        if problem is not None:
            parser.error(f"--hosts netns {problem}")
    try:
        swarm_options = parse_swarm_options(args.swarm_option)
    except ValueError as exc:
        parser.error(str(exc))

    async def body(work: Path) -> list[dict[str, Any]]:
        runs = []
        if not args.skip_paper:
            wait_for_load(args.wait_load)
            print(f"paper mission, time scale 1 ({PAPER.name}) ...", flush=True)
            runs.append(await fly(PAPER, work / "paper", seconds=None, offline=True,
                                  swarm_options=swarm_options, hosts=args.hosts))
        for k in range(args.repeat):
            for n in counts:
                path = work / f"lanes-{n}.yaml"
                path.write_text(yaml.safe_dump(scaling_scenario(n)))
                wait_for_load(args.wait_load)
                print(f"{n} UAVs, time scale 1, at most {args.seconds:g} s of flight "
                      f"(load {os.getloadavg()[0]:.2f}) ...", flush=True)
                runs.append(await fly(path, work / f"lanes-{n}-{k + 1}", seconds=args.seconds,
                                      offline=False, swarm_options=swarm_options,
                                      hosts=args.hosts))
        return runs

    if args.work is not None:
        args.work.mkdir(parents=True, exist_ok=True)
        runs = asyncio.run(body(args.work))
    else:
        with tempfile.TemporaryDirectory(prefix="skein-bench-swarm-") as tmp:
            runs = asyncio.run(body(Path(tmp)))
    print()
    print_table(runs)
    summary = medians([r for r in runs if r["scenario"].startswith("lanes-")])
    if args.repeat > 1:
        print()
        print_medians(summary)
    clean = [r["uavs"] for r in summary if r["missed_budgets"] == 0]
    failsafe_free = {r["uavs"] for r in runs if r["scenario"].startswith("lanes-")
                     and r["vehicle_failsafes"] == 0}
    clean = [n for n in clean if n in failsafe_free]
    gap_ok = [r["uavs"] for r in summary if r["missed_budgets"] == 0
              and r["vehicle_max_setpoint_gap_ms"] is not None
              and r["vehicle_max_setpoint_gap_ms"] < 100.0]
    paper = next((r for r in runs if r["scenario"] == "paper-2d"), None)
    verdict = {
        "largest_fleet_without_missed_budget": max(clean, default=0),
        "largest_fleet_without_missed_budget_and_gap_under_100ms": max(gap_ok, default=0),
        "target_fleet": 16,
        "target_cpu_pct_per_agent": 5.0,
        "paper_ratio_to_offline": None if paper is None else paper["ratio_to_offline"],
        "target_ratio": 1.10,
        "cores": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    print()
    if paper is not None and paper["ratio_to_offline"] is not None:
        print(f"paper mission: live {paper['mission_time_s']:.1f} s against the offline "
              f"plan's {paper['offline_mission_time_s']:.1f} s "
              f"({(paper['ratio_to_offline'] - 1) * 100:+.1f} %, target within +10 %)")
    print(f"largest fleet flown in real time without a missed budget (median of the "
          f"repeats): {verdict['largest_fleet_without_missed_budget']} UAVs, with a vehicle "
          f"setpoint gap under 100 ms: "
          f"{verdict['largest_fleet_without_missed_budget_and_gap_under_100ms']} (target 16) "
          f"on {verdict['cores']} cores")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"runs": runs, "medians": summary, "verdict": verdict},
                                    indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
