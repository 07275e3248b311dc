"""``skein replay``: re-solve every recorded solve and judge it against the recording.

Each step is identical, equivalent or diverged (:mod:`replay.replayer`); the
environment the recording was made in is compared with this one
(:mod:`replay.environment`).

With ``--sim``, re-fly the mission instead (:mod:`replay.resim`): every UAV flown
again in lock-step on the point-mass simulator from its recorded initial
conditions, its trajectory compared with the recorded one.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HELP = ("re-solve every solve of an MCAP recording from its recorded inputs and compare; with "
        "--sim, re-fly the mission on the point-mass simulator and compare the trajectories")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="an MCAP file written by skein plan or an agent")
    p.add_argument("--quiet", action="store_true", help="no per-solve table, summary only")
    p.add_argument("--exact", action="store_true",
                   help="demand that every step be identical bit for bit (on the machine and "
                        "software that recorded); by default equivalent steps pass too")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="solves (with --sim: UAVs) in parallel processes (default: one per core)")
    sim = p.add_argument_group("re-flying the mission (--sim)")
    sim.add_argument("--sim", action="store_true",
                     help="re-fly the mission in lock-step on the point-mass simulator from the "
                          "recorded initial conditions and compare the trajectories")
    sim.add_argument("--tolerance", type=float, metavar="M",
                     help="largest position deviation from the recording [m] (default: 1e-6 for "
                          "a reproducible skein plan recording, 8 for a live one)")
    sim.add_argument("--time-tolerance", type=float, metavar="S",
                     help="largest waypoint arrival time difference [s] (default: 1e-6, or 5 "
                          "for a live recording)")
    sim.add_argument("--dynamics", choices=("auto", "integrator", "autopilot"), default="auto",
                     help="vehicle model: the planner's double integrator (as skein plan flies) "
                          "or the MAVLink simulator's autopilot fed the setpoint stream (as a "
                          "live agent flies); auto: by the recording's source")


def run(args: argparse.Namespace) -> int:
    if args.sim:
        return run_sim(args)
    from planner.fields import ScenarioError
    from replay.environment import METADATA_NAME, differences, environment
    from replay.reader import Recording, RecordingError
    from replay.replayer import Outcome, recorded_duration_s, replay_file, speed_up

    if not args.recording.is_file():
        raise ScenarioError(str(args.recording), "file not found")
    tty = sys.stderr.isatty()

    def progress(i: int, v) -> None:  # type: ignore[no-untyped-def]
        if not args.quiet:
            fails = not v.ok or (args.exact and v.outcome is not Outcome.IDENTICAL)
            mark = "DIVERGED" if fails else "ok"
            shown = v.detail if v.outcome is not Outcome.IDENTICAL else ""
            print(f"{v.solve.name:<32} {v.solve.result['status']:<10} {mark:<8} {v.kind}"
                  f"{': ' + shown if shown else ''}")
        elif tty:
            print(f"\rreplayed {i + 1} solves", end="", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        recorded_env = Recording(args.recording).metadata().get(METADATA_NAME)
        summary = replay_file(args.recording, jobs=args.jobs, progress=progress,
                              exact=args.exact)
    except RecordingError as exc:
        raise ScenarioError(str(args.recording), str(exc)) from None
    wall = time.perf_counter() - t0
    if tty and args.quiet:
        print(file=sys.stderr)
    counts = ", ".join(f"{k} {n}" for k, n in summary.counts().items())
    alt = len(summary.alternative_optima)
    print(f"{len(summary.verdicts)} solves: {counts}"
          f"{f' ({alt} equivalent as alternative optima)' if alt else ''}")
    env_lines = differences(recorded_env, environment())
    if recorded_env is None:
        print("environment of the recording: not recorded")
    elif env_lines:
        print("environment differs from the recording's:")
        for line in env_lines:
            print(f"  {line}")
    else:
        print("environment: the same as the recording's")
    if not summary.complete_file:
        print("note: the recording has no footer (its writer was killed); "
              "every complete chunk was replayed")
    print(f"covers {recorded_duration_s(summary):.1f} s of flight, replayed "
          f"{speed_up(summary, wall):.1f}x faster than real time ({wall:.1f} s)")
    for v in summary.divergences:
        if v.outcome is Outcome.DIVERGED:
            print(f"DIVERGED at {v.solve.name}: {v.detail}")
        else:
            print(f"NOT IDENTICAL at {v.solve.name} (--exact): {v.kind}: {v.detail}")
    return 0 if summary.ok else 1


def run_sim(args: argparse.Namespace) -> int:
    """``--sim``: re-fly the recording, print the per-UAV table and the divergences."""
    from planner.fields import ScenarioError
    from replay.reader import RecordingError
    from replay.resim import ResimError, ResimEvent, refly_file, report_lines

    if not args.recording.is_file():
        raise ScenarioError(str(args.recording), "file not found")
    for name, value in (("--tolerance", args.tolerance),
                        ("--time-tolerance", args.time_tolerance)):
        if value is not None and not value >= 0:
            raise ScenarioError(name, f"must be >= 0, got {value:g}")
    tty = sys.stderr.isatty()

    def progress(e: ResimEvent) -> None:
        if tty:  # one status line on stderr, overwritten (UAVs in parallel: as each ends)
            verb = "re-flown" if e.kind == "done" else "re-flying"
            print(f"\r\033[K{verb} {e.uav_id}: t = {e.t_s:.0f} s (recorded to {e.end_s:.0f} s)",
                  end="", file=sys.stderr, flush=True)
        if e.kind == "step" or args.quiet:
            return
        if tty:
            print("\r\033[K", end="", file=sys.stderr, flush=True)
        if e.kind == "visit":
            rec = "not in the recording" if e.recorded_s is None else \
                f"recorded at t = {e.recorded_s:g} s"
            print(f"{e.uav_id}: {e.waypoint} reached at t = {e.t_s:g} s ({rec})")
        else:
            print(f"{e.uav_id}: re-flown to t = {e.t_s:g} s ({e.detail})")

    dynamics = None if args.dynamics == "auto" else args.dynamics
    try:
        report = refly_file(args.recording, dynamics=dynamics, tolerance_m=args.tolerance,
                            time_tolerance_s=args.time_tolerance, jobs=args.jobs,
                            progress=progress)
    except (RecordingError, ResimError) as exc:
        raise ScenarioError(str(args.recording), str(exc)) from None
    if tty:
        print("\r\033[K", end="", file=sys.stderr, flush=True)
    for line in report_lines(report):
        print(line)
    return 0 if report.ok else 1
