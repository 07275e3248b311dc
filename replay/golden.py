"""Golden recordings: the example missions planned offline and recorded, replayed by CI.

Regenerate them only on purpose, after a change that is meant to change the
planner's behaviour::

    .venv/bin/python -m replay.golden --write

``tests/test_golden.py`` replays them: a planner change that changes a solve
fails with a message naming the UAV and step that diverged.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GOLDEN_DIR = ROOT / "tests" / "data"
GOLDEN_SCENARIOS = ("paper-2d", "paper-3d-hill")


def golden_path(name: str) -> Path:
    return GOLDEN_DIR / f"{name}.mcap"


def record_mission(scenario_path: Path, out: Path) -> None:
    """Plan the scenario's whole mission offline and record every solve to ``out``
    (replaced if it exists: an explicit output, like ``skein plan --record``)."""
    from planner.mission import fly_mission
    from planner.scenario import load_scenario
    from planner.tasking import assign_mission
    from replay.recorder import IfExists
    from replay.solve_log import SolveRecorder

    scenario = load_scenario(scenario_path)
    ma = assign_mission(scenario)
    with SolveRecorder.open(out, scenario, source="golden",
                            if_exists=IfExists.OVERWRITE) as rec:
        rec.assignment(ma.routes(), makespan_s=ma.result.makespan, mip_gap=ma.result.mip_gap,
                       method=ma.result.method)
        result = fly_mission(scenario, ma.routes(), clock=time.perf_counter, on_solve=rec.solve)
        for uav, f in result.flights.items():
            for w, t in f.visits.items():
                rec.visit(uav, w, t)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true",
                        help="regenerate tests/data/*.mcap (deliberately)")
    args = parser.parse_args(argv)
    if not args.write:
        parser.print_help()
        return 2
    for name in GOLDEN_SCENARIOS:
        out = golden_path(name)
        record_mission(ROOT / "examples" / f"{name}.yaml", out)
        print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
