"""``skein plot``: a PNG of a mission from its result file or its MCAP recording."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "draw a mission (map, altitude profile, solve times, step statuses) as a PNG"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("source", type=Path, help="a result .json (skein plan) or a recording .mcap")
    p.add_argument("--out", type=Path, help="PNG to write (default: beside the source)")


def run(args: argparse.Namespace) -> int:
    from replay.mission_plot import load_trace, plot_mission

    trace = load_trace(args.source)
    out = args.out or args.source.with_suffix(".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_mission(trace, out)
    print(f"wrote {out}")
    return 0
