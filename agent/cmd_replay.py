"""``skein replay``: re-solve every recorded solve and compare with the recording."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HELP = "re-solve every solve of an MCAP recording from its recorded inputs and compare"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", type=Path, help="an MCAP file written by skein plan or an agent")
    p.add_argument("--quiet", action="store_true", help="no per-solve table, summary only")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="solves re-solved in parallel processes (default: one per core)")


def run(args: argparse.Namespace) -> int:
    from planner.fields import ScenarioError
    from replay.reader import RecordingError
    from replay.replayer import recorded_duration_s, replay_file, speed_up

    if not args.recording.is_file():
        raise ScenarioError(str(args.recording), "file not found")
    tty = sys.stderr.isatty()

    def progress(i: int, v) -> None:  # type: ignore[no-untyped-def]
        if not args.quiet:
            mark = "ok " if v.ok else "DIVERGED"
            print(f"{v.solve.name:<32} {v.solve.result['status']:<10} {mark} {v.kind}"
                  f"{': ' + v.detail if v.detail and not v.ok else ''}")
        elif tty:
            print(f"\rreplayed {i + 1} solves", end="", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    try:
        summary = replay_file(args.recording, jobs=args.jobs, progress=progress)
    except RecordingError as exc:
        raise ScenarioError(str(args.recording), str(exc)) from None
    wall = time.perf_counter() - t0
    if tty and args.quiet:
        print(file=sys.stderr)
    counts = ", ".join(f"{k} {n}" for k, n in sorted(summary.counts().items()))
    print(f"{len(summary.verdicts)} solves: {counts}")
    if not summary.complete_file:
        print("note: the recording has no footer (its writer was killed); "
              "every complete chunk was replayed")
    print(f"covers {recorded_duration_s(summary):.1f} s of flight, replayed "
          f"{speed_up(summary, wall):.1f}x faster than real time ({wall:.1f} s)")
    for v in summary.divergences:
        print(f"DIVERGED at {v.solve.name}: {v.kind}: {v.detail}")
    return 0 if summary.ok else 1
