"""``skein agent --config FILE``: the onboard agent of one UAV (see agent.uav_agent).

The agent's event loop is uvloop's (libuv): the same asyncio API, at a fraction of the
cost per wake-up; an agent wakes some hundred times a second (telemetry, setpoints,
its peers' messages handed over from zenoh's threads)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

HELP = "run one UAV's onboard agent: assignment over zenoh, planning, MAVSDK setpoints"

EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, metavar="FILE",
                   help="agent config file (YAML or JSON): uav_id, scenario, mavlink_url, "
                        "zenoh, swarm, and optionally recording, time_scale; the agent "
                        "arms only on the operator's go (skein ctl go)")
    p.add_argument("--uav-id", metavar="ID",
                   help="this UAV's id, overriding the file's uav_id (systemd: the instance)")
    p.add_argument("--mavlink-url", metavar="URL",
                   help="MAVSDK URL of the autopilot, overriding the file's mavlink_url")
    p.add_argument("--insecure", action="store_true",
                   help="run on a zenoh config that does not authenticate its peers "
                        "(plain TCP, or TLS without mTLS): anyone on the network may "
                        "publish as the leader")
    p.add_argument("--log-level", default="info",
                   choices=("debug", "info", "warning", "error"),
                   help="log level (default info); logs go to stderr")


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal
    import time

    import uvloop

    from agent.agent_config import check_recording_dir, load_agent_config
    from agent.sdnotify import SdNotifier
    from agent.uav_agent import UavAgent, recording_path
    from agent.vehicle import VehicleConnectionError
    from comms.config import CommsConfigError
    from planner.scenario import load_scenario

    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from agent.cli.authenticated import require_authenticated
    from comms.config import as_config
    from planner.fields import ScenarioError

    config = load_agent_config(args.config, uav_id=args.uav_id, mavlink_url=args.mavlink_url)
    scenario = load_scenario(config.scenario)
    try:
        zenoh_config = as_config(config.zenoh)
    except CommsConfigError as exc:
        raise ScenarioError("zenoh", str(exc)) from None
    what = f"zenoh config {config.zenoh}" if not isinstance(config.zenoh, dict) else \
        "the inline zenoh config"
    require_authenticated(zenoh_config, what, "zenoh", insecure=args.insecure)
    agent = UavAgent(config, scenario, notifier=SdNotifier.from_environ())
    if config.recording is not None:
        check_recording_dir(recording_path(config.recording, config.uav_id, time.time()).parent)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, stop.set)
        await agent.run(stop)

    try:
        uvloop.run(main())
    except CommsConfigError as exc:
        print(f"error: zenoh: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except VehicleConnectionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except ExceptionGroup as group:  # a task of the agent failed: say which, exit for a restart
        for failure in group.exceptions:
            logging.getLogger("agent").error("agent failed: %r", failure, exc_info=failure)
            print(f"error: agent failed: {type(failure).__name__}: {failure}", file=sys.stderr)
        return EXIT_FAILED
    return 0
