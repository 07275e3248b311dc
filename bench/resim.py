"""How fast ``skein replay`` re-solves and ``skein replay --sim`` re-flies a recording.

Re-solves every step of the golden paper-2d recording (4 UAVs, 41 s of flight,
152 solves) with its verdicts, and re-flies it on each vehicle model,
``--repeat`` times each, and reports the best and median wall time and the
speed-up over real time (flight seconds per wall second); target: 20x with 2
jobs. Re-solves run ``--jobs`` at a time; the re-flight is single-threaded per
UAV and ``--jobs`` flies UAVs in parallel processes. With one job the CPU time
of the process is reported too (less sensitive than wall time to other load on
the core); for the re-solve, the CPU time of the process and its workers, and the
speed-up it gives spread over the jobs ("x (cpu)": flight / (CPU / jobs)).
Pin it to one core for comparable figures::

    taskset -c 0 .venv/bin/python bench/resim.py [--repeat 3] [--jobs 1]

Prints a table and writes bench/results/resim.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from replay.golden import golden_path
from replay.highs_banner import quiet_highs_banner
from replay.replayer import recorded_duration_s, replay_file
from replay.resim import Dynamics, refly_file

ROOT = Path(__file__).resolve().parent.parent


def measure(recording: Path, dynamics: Dynamics, repeat: int, jobs: int) -> dict[str, Any]:
    walls: list[float] = []
    cpus: list[float] = []
    report = None
    for _ in range(repeat):
        c0 = time.process_time()
        report = refly_file(recording, dynamics=dynamics, jobs=jobs)
        cpus.append(time.process_time() - c0)
        walls.append(report.wall_s)
    assert report is not None
    best = min(walls)
    return {
        "recording": recording.name,
        "dynamics": dynamics.value,
        "jobs": jobs,
        "uavs": len(report.uavs),
        "solves": sum(u.flown.steps for u in report.uavs),
        "flight_s": report.flown_s,
        "wall_best_s": best,
        "wall_median_s": statistics.median(walls),
        "speed_up_best": report.flown_s / best,
        "speed_up_median": report.flown_s / statistics.median(walls),
        "ms_per_solve_best": 1e3 * best / max(1, sum(u.flown.steps for u in report.uavs)),
        "cpu_best_s": min(cpus) if jobs <= 1 else None,
        "speed_up_cpu": report.flown_s / min(cpus) if jobs <= 1 else None,
        "ok": report.ok,
        "max_deviation_m": max(u.max_deviation_m for u in report.uavs),
        "tolerance_m": report.tolerance_m,
    }


def measure_resolve(recording: Path, repeat: int, jobs: int) -> dict[str, Any]:
    walls: list[float] = []
    cpus: list[float] = []
    summary = None
    for _ in range(repeat):
        c0 = _cpu_with_children()
        t0 = time.perf_counter()
        summary = replay_file(recording, jobs=jobs)
        walls.append(time.perf_counter() - t0)
        cpus.append(_cpu_with_children() - c0)
    assert summary is not None
    flight = recorded_duration_s(summary)
    best = min(walls)
    return {
        "recording": recording.name, "jobs": jobs, "solves": len(summary.verdicts),
        "flight_s": flight, "wall_best_s": best, "wall_median_s": statistics.median(walls),
        "speed_up_best": flight / best, "speed_up_median": flight / statistics.median(walls),
        "ms_per_solve_best": 1e3 * best / max(1, len(summary.verdicts)),
        "cpu_best_s": min(cpus),
        "speed_up_cpu": flight / (min(cpus) / jobs),
        "verdicts": summary.counts(), "ok": summary.ok,
    }


def _cpu_with_children() -> float:
    """CPU seconds of this process and its reaped children (the re-solve workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _opt(x: float | None, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "resim.json")
    args = parser.parse_args()
    quiet_highs_banner()
    recording = golden_path("paper-2d")
    resolve = measure_resolve(recording, args.repeat, args.jobs)
    print(f"{'re-solve':<14} {'jobs':>4} {'solves':>6} {'flight [s]':>10} {'wall best [s]':>13} "
          f"{'median':>7} {'x real time':>11} {'cpu [s]':>7} {'x (cpu)':>7} {'ms/solve':>8}  "
          "verdicts")
    r = resolve
    print(f"{r['recording']:<14} {r['jobs']:>4} {r['solves']:>6} {r['flight_s']:>10.1f} "
          f"{r['wall_best_s']:>13.2f} {r['wall_median_s']:>7.2f} {r['speed_up_best']:>11.1f} "
          f"{r['cpu_best_s']:>7.2f} {r['speed_up_cpu']:>7.1f} {r['ms_per_solve_best']:>8.1f}  "
          f"{', '.join(f'{k} {n}' for k, n in r['verdicts'].items())}")
    print()
    rows = [measure(recording, d, args.repeat, args.jobs) for d in Dynamics]
    print(f"{'recording':<14} {'model':<10} {'jobs':>4} {'solves':>6} {'flight [s]':>10} "
          f"{'wall best [s]':>13} {'median':>7} {'x real time':>11} {'cpu [s]':>7} "
          f"{'x (cpu)':>7} {'ms/solve':>8} {'max dev [m]':>11}  verdict")
    for r in rows:
        print(f"{r['recording']:<14} {r['dynamics']:<10} {r['jobs']:>4} {r['solves']:>6} "
              f"{r['flight_s']:>10.1f} {r['wall_best_s']:>13.2f} {r['wall_median_s']:>7.2f} "
              f"{r['speed_up_best']:>11.1f} {_opt(r['cpu_best_s'], 2):>7} "
              f"{_opt(r['speed_up_cpu'], 1):>7} {r['ms_per_solve_best']:>8.1f} "
              f"{r['max_deviation_m']:>11.3g}  {'ok' if r['ok'] else 'DIVERGED'}")
    out = {
        "machine": platform.platform(),
        "python": platform.python_version(),
        "cpus_allowed": len(os.sched_getaffinity(0)),
        "load_average": list(os.getloadavg()),
        "repeat": args.repeat,
        "resolve": resolve,
        "results": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
