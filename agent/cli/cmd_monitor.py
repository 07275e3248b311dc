"""``skein monitor``: watch a running swarm from any host, read-only: the live table, and
with ``--foxglove PORT`` the live 3D scene for the Foxglove app."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

HELP = ("watch a running swarm from any host (read-only): the live table of `skein swarm`, "
        "and with --foxglove the live scene for Foxglove")

DEFAULT_SWARM = "skein"


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {port}")
    return port


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.05 <= value <= 3600:
        raise argparse.ArgumentTypeError(f"must be in 0.05..3600 s, got {text}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    from replay.foxglove_live import DEFAULT_HOST

    p.add_argument("--zenoh", type=Path, metavar="FILE",
                   help="zenoh config file (JSON5, JSON or YAML), authenticated: e.g. "
                        "OUT/config/zenoh-operator.json5 written by `skein swarm`, or "
                        "zenoh-operator.json5 of `skein certs`; default: zenoh's defaults, "
                        "refused without --insecure")
    p.add_argument("--insecure", action="store_true",
                   help="run on a zenoh config that does not authenticate its peers")
    p.add_argument("--swarm", default=DEFAULT_SWARM, metavar="NAME",
                   help=f"swarm name: keys under skein/NAME/ (default {DEFAULT_SWARM}; "
                        "`skein swarm` runs swarm 'local')")
    p.add_argument("--scenario", type=Path, metavar="FILE",
                   help="the mission's scenario: the whole fleet and every waypoint from the "
                        "start, the obstacles, and the geodetic origin for the map; without "
                        "it the fleet, the waypoints and the discovered obstacles are learnt "
                        "from the messages")
    p.add_argument("--foxglove", type=_port, metavar="PORT",
                   help="serve the live scene on PORT through foxglove-sdk's WebSocket "
                        "server (Foxglove: open connection, ws://HOST:PORT; 0: any free port)")
    p.add_argument("--foxglove-host", default=DEFAULT_HOST, metavar="HOST",
                   help=f"address the scene server binds to (default {DEFAULT_HOST}; it has no "
                        "authentication)")
    p.add_argument("--record", type=Path, metavar="FILE.mcap",
                   help="also write the live scene (the same topics and schemas) to FILE.mcap")
    p.add_argument("--tables", action="store_true",
                   help="when the output is not a terminal, print the whole table at every "
                        "refresh (default: a progress line now and then)")
    p.add_argument("--refresh", type=_positive, default=1.0, metavar="S",
                   help="redraw the table every S seconds (default 1)")


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from agent.cli.authenticated import config_name, require_authenticated
    from agent.cli.monitor_display import Display
    from agent.cli.monitor_view import GroundView
    from comms.config import CommsConfigError, as_config
    from comms.keys import KeyExprError, validate_id
    from comms.session import SwarmSession
    from planner.fields import ScenarioError
    from planner.scenario import load_scenario
    from replay.foxglove_live import SceneRecording, SceneServer, SceneServerError, SceneSink
    from replay.recorder import RecorderError

    scenario = load_scenario(args.scenario) if args.scenario is not None else None
    try:
        validate_id(args.swarm, "--swarm")
        config: Any = as_config(args.zenoh if args.zenoh is not None else {})
    except (CommsConfigError, KeyExprError) as exc:
        raise ScenarioError("--zenoh" if isinstance(exc, CommsConfigError) else "--swarm",
                            str(exc)) from None
    problem = require_authenticated(config, config_name(args.zenoh), "--zenoh",
                                    insecure=args.insecure)

    def say(line: str) -> None:
        print(line, flush=True)

    fleet = (f"{len(scenario.vehicles)} UAVs, {len(scenario.waypoints)} waypoints"
             if scenario is not None else "fleet and waypoints learnt from the messages")
    say(f"monitor: swarm {args.swarm}, {fleet}, "
        + ("INSECURE" if problem is not None else "authenticated") + " (read-only); "
        "Ctrl-C stops")
    sinks: list[SceneSink] = []
    try:
        if args.foxglove is not None:
            server = SceneServer(host=args.foxglove_host, port=args.foxglove)
            sinks.append(server)
            say(f"foxglove: live scene on {server.url} (Foxglove: open connection, "
                f"Foxglove WebSocket, ws://localhost:{server.port} on this host; layout "
                "examples/foxglove/skein.json)")
        if args.record is not None:
            recording = SceneRecording(args.record)
            sinks.append(recording)
            say(f"recording the scene to {recording.path}")
        session = SwarmSession.open(config, args.swarm)
    except (SceneServerError, RecorderError, OSError, CommsConfigError) as exc:
        for sink in sinks:
            sink.close()
        raise ScenarioError("--foxglove" if isinstance(exc, SceneServerError) else
                            "--zenoh" if isinstance(exc, CommsConfigError) else "--record",
                            str(exc)) from None

    view = GroundView(session, scenario, sinks=sinks)

    async def main() -> None:
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()
        if task is not None:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, task.cancel)
        view.start(loop)
        display = Display(sys.stdout, 1.0, tables=args.tables)
        try:
            await view.run(display, refresh_s=args.refresh)
        except asyncio.CancelledError:
            return

    try:
        asyncio.run(main())
    finally:
        view.close()
        session.close()
    say(f"monitor stopped: {view.monitor.messages} messages, {view.dropped} dropped")
    return 0
