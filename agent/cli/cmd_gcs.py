"""``skein gcs``: the simulator's ground station, as a pilot's mode switch.

Switches one simulated vehicle's flight mode from its ground-station link (`skein sim
--gcs-base-port P`, or `skein swarm --gcs-base-port P`: UAV *i* on port P + i), as
QGroundControl or an RC switch would: a MAVLink COMMAND_LONG DO_SET_MODE from system 255
(`replay.sim.gcs`). The agent flying it sees a mode change it did not cause: a hand-over
to the operator, until `skein ctl release UAV`.
"""

from __future__ import annotations

import argparse
import sys

HELP = ("switch a simulated vehicle's flight mode from its ground-station link, as a pilot "
        "would (hold, position, rtl, land)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("port", type=int, help="the vehicle's ground-station port (P + i)")
    p.add_argument("mode", choices=("hold", "position", "rtl", "land"), help="the mode")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="how long to wait for the vehicle's heartbeat and answer (default 5)")


def run(args: argparse.Namespace) -> int:
    from planner.fields import ScenarioError
    from replay.sim.autopilot import CommandResult
    from replay.sim.gcs import GroundStation, GroundStationError
    from replay.sim.operator import OperatorMode

    if not 1 <= args.port <= 65535:
        raise ScenarioError("port", f"must be in 1..65535, got {args.port}")
    if not 0 < args.timeout <= 60:
        raise ScenarioError("--timeout", f"must be in (0, 60], got {args.timeout:g}")
    try:
        with GroundStation(args.port) as gcs:
            gcs.wait_heartbeat(args.timeout)
            result = gcs.set_mode(OperatorMode(args.mode), timeout_s=args.timeout)
    except (GroundStationError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 1
    print(f"{args.mode}: {result.name.lower()}", flush=True)
    return 0 if result is CommandResult.ACCEPTED else 1
