"""``skein leader``: split the waypoints between the live UAVs, watch them, reassign on loss."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from agent.leader import LeaderSettings

HELP = ("run the leader: wait for the fleet, assign the waypoints, relay the operator's "
        "commands (skein ctl) as flight orders, reassign when a UAV is lost, command hold "
        "(or land) when every waypoint is visited")

DEFAULT_SWARM = "skein"
EXIT_INCOMPLETE = 1
"""The mission ended without every waypoint visited (or the leader could not start)."""
EXIT_ABORTED = 3
"""The operator aborted the mission (`skein ctl abort`)."""
EXIT_TERMINATED = 143


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path, help="scenario file (YAML or JSON)")
    p.add_argument("--zenoh", type=Path, metavar="FILE",
                   help="zenoh config file (JSON5, JSON or YAML), authenticated (mTLS: see "
                        "`skein certs`); default: zenoh's defaults (peer mode, multicast "
                        "scouting, plain TCP), refused without --insecure")
    p.add_argument("--insecure", action="store_true",
                   help="run on a zenoh config that does not authenticate its peers "
                        "(plain TCP, or TLS without mTLS): anyone on the network may "
                        "publish as any UAV")
    p.add_argument("--leader-id", default="leader", metavar="ID",
                   help="id written in every assignment; agents follow only this id "
                        "(default leader; with mTLS, the leader certificate's name)")
    p.add_argument("--swarm", default=DEFAULT_SWARM, metavar="NAME",
                   help=f"swarm name: keys live under skein/NAME/ (default {DEFAULT_SWARM})")
    p.add_argument("--land", action="store_true",
                   help="land every UAV when the mission is complete (default: hold)")
    p.add_argument("--fleet-timeout", type=float, default=60.0, metavar="S",
                   help="wait at most S seconds for every UAV, then fly with those ready "
                        "(default 60)")
    p.add_argument("--stale-after", type=float, default=3.0, metavar="S",
                   help="a UAV whose state is older than S seconds is lost (default 3)")
    p.add_argument("--failsafe-grace", type=float, default=3.0, metavar="S",
                   help="a UAV in failsafe or stalled for longer than S seconds loses its "
                        "waypoints to the others and is told to hold (default 3)")
    p.add_argument("--stall-grace", type=float, default=15.0, metavar="S",
                   help="the same for a UAV whose planning stalls (default 15)")
    p.add_argument("--rebuild-window", type=float, default=2.0, metavar="S",
                   help="joining a mission in progress, listen S seconds before reassigning "
                        "(default 2)")
    p.add_argument("--link-grace", type=float, default=3.0, metavar="S",
                   help="a UAV whose liveliness token went or whose state went stale is lost "
                        "only once its latest state is S seconds old (default 3; 0: a token "
                        "loss is immediate)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="simulation only: the vehicles fly X times faster than real time "
                        "(the agents' time_scale; default 1)")
    p.add_argument("--operator-id", action="append", default=None, metavar="ID",
                   help="take the operator's commands (skein ctl) from this operator id "
                        "(repeatable; default operator)")
    p.add_argument("--journal", type=Path, metavar="FILE",
                   help="append every epoch, visit, obstacle, order and operator command to "
                        "FILE (JSON lines, synced); started on an existing journal of the "
                        "same scenario, the leader resumes the mission from it")
    p.add_argument("--summary", type=Path, metavar="FILE.json",
                   help="write the leader's summary (visits, epochs, mission time) here")


def settings_from_args(args: argparse.Namespace) -> LeaderSettings:
    from agent.leader import LeaderSettings, LeaderSettingsError
    from agent.leader_orders import DEFAULT_OPERATOR_IDS
    from comms.messages import Command
    from planner.fields import ScenarioError

    try:
        return LeaderSettings(
            leader_id=args.leader_id,
            fleet_timeout_s=args.fleet_timeout,
            stale_after_s=args.stale_after,
            failsafe_grace_s=args.failsafe_grace,
            stall_grace_s=args.stall_grace,
            rebuild_window_s=args.rebuild_window,
            final_command=Command.LAND if args.land else Command.HOLD,
            link_grace_s=args.link_grace,
            time_scale=args.time_scale,
            operator_ids=tuple(args.operator_id) if args.operator_id else DEFAULT_OPERATOR_IDS,
        )
    except LeaderSettingsError as exc:
        raise ScenarioError("leader settings", str(exc)) from None


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from agent.cli.authenticated import config_name, require_authenticated
    from agent.leader_journal import JournalError, LeaderJournal, read_journal, start_event
    from agent.leader_runtime import LeaderResult, run_leader
    from comms.config import CommsConfigError, as_config
    from comms.keys import KeyExprError, validate_id
    from comms.session import SwarmSession
    from planner.fields import ScenarioError
    from planner.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    settings = settings_from_args(args)
    found = None
    if args.journal is not None:
        try:
            found = read_journal(args.journal, scenario)
        except JournalError as exc:
            raise ScenarioError("--journal", str(exc)) from None
    try:
        for operator_id in settings.operator_ids:
            validate_id(operator_id, "--operator-id")
        validate_id(args.swarm, "--swarm")
        validate_id(args.leader_id, "--leader-id")
        config: Any = as_config(args.zenoh if args.zenoh is not None else {})
        require_authenticated(config, config_name(args.zenoh), "--zenoh",
                              insecure=args.insecure)
        session = SwarmSession.open(config, args.swarm)
    except (CommsConfigError, KeyExprError) as exc:
        raise ScenarioError("--zenoh" if isinstance(exc, CommsConfigError) else "ids",
                            str(exc)) from None
    journal: LeaderJournal | None = None
    resume = None
    if args.journal is not None and found is not None:
        try:
            journal = LeaderJournal(args.journal)
            if found.events == 0:
                journal.append([start_event(scenario)])
        except OSError as exc:
            session.close()
            raise ScenarioError("--journal", f"{args.journal}: {exc}") from None
        if found.dropped or found.torn:
            print(f"journal {args.journal}: dropped {found.dropped} unreadable line(s)"
                  + (", and a torn last line" if found.torn else ""), flush=True)
        if found.resumable:
            resume = found.mission

    def log(line: str) -> None:
        print(line, flush=True)

    async def main() -> LeaderResult | None:
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        if task is not None:
            loop.add_signal_handler(signal.SIGTERM, task.cancel)
        try:
            return await run_leader(scenario, session, settings, log=log, journal=journal,
                                    resume=resume)
        except asyncio.CancelledError:
            return None

    try:
        result = asyncio.run(main())
    finally:
        session.close()
        if journal is not None:
            journal.close()
    if result is None:
        log("leader terminated")
        return EXIT_TERMINATED
    summary = result.summary
    if args.summary is not None:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        document = {**summary.to_json(), "dropped_messages": result.dropped_messages}
        args.summary.write_text(json.dumps(document, indent=1) + "\n")
    time_text = "-" if summary.mission_time_s is None else f"{summary.mission_time_s:.1f} s"
    log(f"summary: {len(summary.visited)}/{summary.waypoints} waypoints visited, "
        f"{len(summary.epochs)} epochs, mission time {time_text}, "
        f"{result.dropped_messages} malformed messages dropped, "
        f"{sum(summary.rejected.values())} refused by the trust rules"
        + (f" ({', '.join(f'{k} {v}' for k, v in summary.rejected.items())})"
           if summary.rejected else "")
        + f", {len(summary.duplicate_visits)} duplicate visits"
        + (", ABORTED by the operator" if summary.aborted else ""))
    if result.aborted:
        return EXIT_ABORTED
    return 0 if result.completed else EXIT_INCOMPLETE
