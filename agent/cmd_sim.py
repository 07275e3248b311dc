"""``skein sim``: one simulated PX4-like point-mass vehicle per UAV, on numbered UDP ports."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from planner.scenario import Scenario
    from replay.sim_main import VehicleSpec

HELP = "run simulated point-mass MAVLink vehicles, one per UAV of the scenario"

DEFAULT_2D_ALTITUDE_M = 10.0
"""Take-off (and flight) altitude of 2D missions [m above the ground]."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or JSON)")
    p.add_argument("--base-port", type=int, default=14540,
                   help="UDP port of the first UAV; agents connect with udpin://127.0.0.1:PORT "
                        "(default 14540, then 14541, ...)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="physics runs this many times faster than real time (default 1)")
    p.add_argument("--altitude-2d", type=float, default=DEFAULT_2D_ALTITUDE_M,
                   help="take-off altitude for 2D missions [m] (default 10)")


def vehicle_specs(scenario: Scenario, base_port: int, altitude_2d: float) -> list[VehicleSpec]:
    """One :class:`replay.sim_main.VehicleSpec` per UAV, standing on the ground below its start."""
    from planner.frames import enu_to_ned
    from replay.sim_main import VehicleSpec

    specs = []
    for i, v in enumerate(scenario.vehicles):
        x, y = v.start[0], v.start[1]
        t = scenario.terrain
        ground = t.height_at(x, y) if t is not None and t.contains_xy(x, y) else 0.0
        takeoff = altitude_2d if scenario.dim == 2 else max(1.0, v.start[2] - ground)
        north, east, down = enu_to_ned((x, y, ground))
        specs.append(VehicleSpec(v.id, base_port + i, (float(north), float(east), float(down)),
                                 v.v_max, v.a_max, system_id=1 + i,
                                 params={"MIS_TAKEOFF_ALT": float(takeoff)}))
    return specs


def run(args: argparse.Namespace) -> int:
    from planner.scenario import load_scenario
    from replay.sim_main import run_vehicles

    scenario = load_scenario(args.scenario)
    specs = vehicle_specs(scenario, args.base_port, args.altitude_2d)
    for spec in specs:
        print(f"{spec.uav_id}: MAVSDK {spec.mavsdk_url}", flush=True)
    stats = run_vehicles(specs, args.time_scale)
    for uav_id, s in stats.items():
        print(f"{uav_id}: {s.setpoints_received} setpoints, largest offboard gap "
              f"{s.max_offboard_gap_s * 1000:.0f} ms, {s.failsafe_count} failsafes")
    return 0
