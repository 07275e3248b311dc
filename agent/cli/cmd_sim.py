"""``skein sim``: one simulated PX4-like point-mass vehicle per UAV, on numbered UDP ports."""

from __future__ import annotations

import argparse
from pathlib import Path

from planner.geo import GeoPoint
from replay.sim.commanders import DEFAULT_COMMANDERS

HELP = "run simulated point-mass MAVLink vehicles, one per UAV of the scenario"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or JSON)")
    p.add_argument("--base-port", type=int, default=14540,
                   help="UDP port of the first UAV; agents connect with udpin://127.0.0.1:PORT "
                        "(default 14540, then 14541, ...)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="physics runs this many times faster than real time (default 1)")
    p.add_argument("--altitude-2d", type=float, default=None,
                   help="take-off altitude for 2D missions [m above the start] (default: the "
                        "scenario's cruise_altitude_m)")
    p.add_argument("--stats", type=Path, default=None, metavar="FILE",
                   help="at exit, also write each vehicle's figures to FILE as JSON "
                        "(replay.sim.stats; skein swarm reads it)")
    p.add_argument("--shared-origin", action="store_true",
                   help="one EKF origin for all vehicles, the scenario's: local positions in "
                        "the scenario frame (as recordings made before per-vehicle origins); "
                        "default: each vehicle's origin at its own home, as PX4's")
    p.add_argument("--home", action="append", default=[], metavar="UAV=LAT,LON,ALT",
                   help="UAV's home and EKF origin [deg, deg, m AMSL] instead of the ground "
                        "below its scenario start (repeatable)")
    p.add_argument("--origin", action="append", default=[], metavar="UAV=LAT,LON,ALT",
                   help="UAV's EKF origin away from its home (an EKF started elsewhere): its "
                        "local position at start is then its home seen from there "
                        "(repeatable)")
    p.add_argument("--no-global-origin", action="append", default=[], metavar="UAV",
                   help="UAV publishes no GPS_GLOBAL_ORIGIN (a vehicle whose EKF has none; "
                        "repeatable)")
    p.add_argument("--commanders", type=int, nargs="+", default=list(DEFAULT_COMMANDERS),
                   metavar="SYSID",
                   help="MAVLink system ids whose commands and setpoints the vehicles obey "
                        "(default: 1, the agent's MAVSDK, and 255, a ground station); others "
                        "are refused, counted and reported in a STATUSTEXT")
    p.add_argument("--battery", action="append", default=[], metavar="UAV=FRACTION",
                   help="UAV's battery charge at start, 0 … 1 (default 1: full; repeatable). "
                        "Capacity: the scenario vehicle's endurance (s of full-speed flight), "
                        "else 1200 s")
    p.add_argument("--operator-events", type=Path, default=None, metavar="FILE",
                   help="the operator's mode changes, scripted: a YAML/JSON list of "
                        "{at_s: SIM_SECONDS, uav: UAV, mode: hold|position|rtl|land}, "
                        "applied as from the RC / ground station")
    p.add_argument("--gcs-base-port", type=int, default=None, metavar="PORT",
                   help="also a ground-station MAVLink link per UAV, as PX4's second "
                        "instance: UAV i sends to udp 127.0.0.1:PORT+i, where the ground "
                        "station listens (replay.sim.gcs); default: none")
    p.add_argument("--only", action="append", default=[], metavar="UAV",
                   help="run only this UAV's vehicle (repeatable; default: every UAV), on "
                        "the same port as in the whole fleet: one vehicle per host")


def parse_home(text: str, flag: str = "--home") -> tuple[str, GeoPoint]:
    """``UAV=LAT,LON,ALT`` as (uav, point); ScenarioError naming `flag` if malformed."""
    from planner.fields import ScenarioError
    from planner.geo import GeoError

    uav, sep, rest = text.partition("=")
    parts = rest.split(",")
    if not sep or not uav or len(parts) != 3:
        raise ScenarioError(flag, f"must be UAV=LAT,LON,ALT, got {text!r}")
    try:
        return uav, GeoPoint(*(float(x) for x in parts))
    except ValueError as exc:  # float() or GeoError
        why = str(exc) if isinstance(exc, GeoError) else f"must be numbers, got {rest!r}"
        raise ScenarioError(f"{flag} {uav}", why) from None


def parse_battery(text: str, uav_ids: set[str]) -> tuple[str, float]:
    """``UAV=FRACTION`` as (uav, charge 0 … 1); ScenarioError naming ``--battery``."""
    import math

    from planner.fields import ScenarioError

    uav, sep, rest = text.partition("=")
    if not sep or not uav:
        raise ScenarioError("--battery", f"must be UAV=FRACTION, got {text!r}")
    if uav not in uav_ids:
        raise ScenarioError("--battery", f"no UAV {uav!r} in the scenario")
    try:
        charge = float(rest)
    except ValueError:
        charge = math.nan
    if not math.isfinite(charge) or not 0.0 <= charge <= 1.0:
        raise ScenarioError(f"--battery {uav}", f"must be a fraction within 0 … 1, got {rest!r}")
    return uav, charge


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from planner.fields import ScenarioError
    from planner.scenario import load_scenario
    from replay.sim.fleet import SimSpecError, run_vehicles, vehicle_specs
    from replay.sim.operator import load_operator_events
    from replay.sim.stats import report_stats

    scenario = load_scenario(args.scenario)
    if not all(1 <= s <= 255 for s in args.commanders):
        raise ScenarioError("--commanders", f"system ids must be in 1..255, got "
                                            f"{args.commanders}")
    homes = dict(parse_home(h) for h in args.home)
    origins = dict(parse_home(o, "--origin") for o in args.origin)
    try:
        built = vehicle_specs(scenario, args.base_port, args.altitude_2d,
                              shared_origin=args.shared_origin, homes=homes, origins=origins,
                              without_origin=args.no_global_origin)
    except SimSpecError as exc:
        flag = "--home" if args.home else "--origin" if args.origin else "--no-global-origin"
        raise ScenarioError(flag, str(exc)) from None
    unknown = sorted(set(args.only) - {s.uav_id for s in built})
    if unknown:
        raise ScenarioError("--only", f"no UAV {unknown[0]!r} in the scenario")
    uav_ids = {s.uav_id for s in built}
    batteries = dict(parse_battery(b, uav_ids) for b in args.battery)
    events = () if args.operator_events is None else load_operator_events(
        args.operator_events, uav_ids)
    gcs = args.gcs_base_port
    mavsdk_ports = {s.port for s in built}
    if gcs is not None:
        gcs_ports = set(range(gcs, gcs + len(built)))
        if gcs < 1 or gcs + len(built) - 1 > 65535:
            raise ScenarioError("--gcs-base-port", f"ports {gcs}..{gcs + len(built) - 1} "
                                                   "must be within 1..65535")
        if gcs_ports & mavsdk_ports:
            raise ScenarioError("--gcs-base-port", f"ports {gcs}..{gcs + len(built) - 1} "
                                                   "overlap the MAVSDK ports (--base-port)")
    specs = [replace(s, commanders=tuple(args.commanders),
                     battery=batteries.get(s.uav_id, 1.0),
                     gcs_port=None if gcs is None else gcs + i)
             for i, s in enumerate(built) if not args.only or s.uav_id in args.only]
    for spec in specs:
        extra = f", ground station udp 127.0.0.1:{spec.gcs_port}" if spec.gcs_port else ""
        print(f"{spec.uav_id}: MAVSDK {spec.mavsdk_url}{extra}", flush=True)
    report_stats(run_vehicles(specs, args.time_scale, operator_events=events), path=args.stats)
    return 0
