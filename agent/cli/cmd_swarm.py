"""``skein swarm``: the leader, one agent and one simulated vehicle per UAV, on this machine."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from agent.cli.monitor_display import Display

if TYPE_CHECKING:
    from collections.abc import Callable

    from agent.cli.swarm import LocalSwarm, SwarmOptions

HELP = ("fly the whole swarm on this machine: the leader, one agent and one simulated vehicle "
        "per UAV as separate processes, over zenoh and MAVLink on loopback")

REFRESH_S = 1.0
EXIT_INCOMPLETE = 1
EXIT_ABORTED = 3
"""The operator aborted the mission (--abort-at, or a `skein ctl abort`)."""
EXIT_TERMINATED = 143


def add_arguments(p: argparse.ArgumentParser) -> None:
    from agent.cli.swarm import DEFAULT_SWARM

    p.add_argument("scenario", type=Path, help="scenario file (YAML or JSON)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="run the vehicles and the agents X times faster than real time "
                        "(default 1)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="configs, logs, recordings, summary.json and the plot go here "
                        "(default out/swarm-<scenario>)")
    p.add_argument("--swarm", default=DEFAULT_SWARM, metavar="NAME",
                   help=f"swarm name (zenoh keys under skein/NAME/; default {DEFAULT_SWARM})")
    p.add_argument("--land", action="store_true", help="land at the end (default: hold)")
    p.add_argument("--timeout", type=float, default=600.0, metavar="S",
                   help="give up if the mission is not complete after S seconds (default 600)")
    p.add_argument("--fleet-timeout", type=float, default=60.0, metavar="S",
                   help="the leader waits at most S seconds for every agent (default 60)")
    p.add_argument("--hosts", choices=("local", "netns"), default="local",
                   help="local: every process on this host, this process the zenoh hub "
                        "(default); netns: each UAV and the ground station a network "
                        "namespace with its own zenoh router (root only; "
                        "agent.cli.swarm_net)")
    p.add_argument("--insecure", action="store_true",
                   help="plain TCP without authentication or access control (default: mTLS "
                        "and the swarm's access control, on certificates made for the run)")
    p.add_argument("--no-record", action="store_true", help="agents do not record MCAP files")
    p.add_argument("--no-offline", action="store_true",
                   help="skip the offline plan of the same assignment in the summary")
    p.add_argument("--no-plot", action="store_true", help="do not draw the flown tracks")
    p.add_argument("--gcs-base-port", type=int, default=None, metavar="P",
                   help="give every simulated vehicle a ground-station link, UAV i on udp "
                        "127.0.0.1:P+i (`skein gcs P+i hold`: a pilot's mode change)")
    p.add_argument("--shared-origin", action="store_true",
                   help="the simulated vehicles share the scenario's EKF origin (skein sim "
                        "--shared-origin); default: each at its own home, as PX4's")
    p.add_argument("--home", action="append", default=[], metavar="UAV=LAT,LON,ALT",
                   help="a simulated UAV's home and EKF origin (skein sim --home; repeatable)")
    p.add_argument("--origin", action="append", default=[], metavar="UAV=LAT,LON,ALT",
                   help="a simulated UAV's EKF origin away from its home (skein sim --origin; "
                        "repeatable)")
    p.add_argument("--no-go", action="store_true",
                   help="do not send the operator's go at the start: the swarm waits on the "
                        "ground for `skein ctl --zenoh OUT/config/zenoh-operator.json5 go`")
    p.add_argument("--pause-at", type=float, metavar="T",
                   help="skein ctl pause T wall seconds after the first assignment")
    p.add_argument("--resume-at", type=float, metavar="T",
                   help="skein ctl resume T wall seconds after the first assignment")
    p.add_argument("--abort-at", type=float, metavar="T",
                   help="skein ctl abort T wall seconds after the first assignment (exit 3)")


class LogTail:
    """New complete lines of a growing file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._partial = b""

    def lines(self) -> list[str]:
        try:
            with self.path.open("rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self._offset += len(data)
        data = self._partial + data
        *complete, self._partial = data.split(b"\n")
        return [line.decode(errors="replace").rstrip() for line in complete]


def run(args: argparse.Namespace) -> int:
    import asyncio
    import signal
    import time

    from agent.cli.swarm import LocalSwarm, SwarmError, SwarmOptions
    from planner.fields import ScenarioError

    out_dir = args.out if args.out is not None else Path("out") / f"swarm-{args.scenario.stem}"
    if not args.timeout > 0:
        raise ScenarioError("--timeout", f"must be > 0, got {args.timeout:g}")
    if args.hosts == "netns":
        from agent.cli.swarm_hosts import netns_problem

        problem = netns_problem()
        if problem is not None:
            print(f"error: --hosts netns {problem}", file=sys.stderr)
            return 2
        if args.insecure:
            raise ScenarioError("--hosts netns", "runs on mTLS only (no --insecure)")
    try:
        options = SwarmOptions(
            scenario=args.scenario, out_dir=out_dir, time_scale=args.time_scale,
            swarm=args.swarm, land=args.land, fleet_timeout_s=args.fleet_timeout,
            record=not args.no_record, secure=not args.insecure, go=not args.no_go,
            pause_at_s=args.pause_at, resume_at_s=args.resume_at, abort_at_s=args.abort_at,
            sim_args=(*(["--shared-origin"] if args.shared_origin else []),
                      *(["--gcs-base-port", str(args.gcs_base_port)]
                        if args.gcs_base_port is not None else []),
                      *(x for h in args.home for x in ("--home", h)),
                      *(x for o in args.origin for x in ("--origin", o))))
    except SwarmError as exc:
        raise ScenarioError("options", str(exc)) from None

    def say(line: str) -> None:
        print(line, flush=True)

    terminated = False

    async def main() -> int:
        nonlocal terminated
        task = asyncio.current_task()
        loop = asyncio.get_running_loop()

        def on_sigterm() -> None:
            nonlocal terminated
            terminated = True
            if task is not None:
                task.cancel()

        loop.add_signal_handler(signal.SIGTERM, on_sigterm)
        swarm = LocalSwarm(options, log=say) if args.hosts == "local" else \
            _netns_swarm(options, say)
        display = Display(sys.stdout, options.time_scale)
        say(f"swarm {options.swarm}: {len(swarm.uav_ids)} UAVs, "
            f"{len(swarm.scenario.waypoints)} waypoints, time scale {options.time_scale:g}, "
            + ("mTLS and access control (certificates for this run)" if options.secure
               else "INSECURE: plain TCP, no access control")
            + f"; logs in {out_dir / 'logs'}")
        async with swarm:
            t0 = time.monotonic()
            tails: dict[str, LogTail] = {}

            async def show() -> None:
                while True:
                    leader = swarm.leader
                    if leader is not None and leader.name not in tails:
                        tails[leader.name] = LogTail(leader.log_path)
                    lines = [line for tail in tails.values() for line in tail.lines()]
                    display.update(swarm.monitor, time.monotonic() - t0, lines)
                    await asyncio.sleep(REFRESH_S)

            shower = asyncio.create_task(show())
            try:
                code = await swarm.wait_leader(args.timeout)
            except SwarmError as exc:
                say(f"error: {exc}")
                code = None
            except asyncio.CancelledError:
                say("interrupted: stopping every child")
                raise
            finally:
                shower.cancel()
                await asyncio.gather(shower, return_exceptions=True)
            display.update(swarm.monitor, time.monotonic() - t0,
                           [line for tail in tails.values() for line in tail.lines()])
            say("stopping the agents and the vehicles; "
                + ("comparing with the offline plan" if not args.no_offline else ""))
            report = await swarm.finish(offline=not args.no_offline, plot=not args.no_plot,
                                        leader_exit=code)
        for line in report.lines():
            say(line)
        say(f"summary: {out_dir / 'summary.json'}")
        if code == EXIT_ABORTED:
            return EXIT_ABORTED
        return 0 if code == 0 and report.ok else EXIT_INCOMPLETE

    try:
        return asyncio.run(main())
    except asyncio.CancelledError:
        if terminated:
            say("terminated: every child stopped")
            return EXIT_TERMINATED
        raise


def _netns_swarm(options: SwarmOptions, log: Callable[[str], None]) -> LocalSwarm:
    from agent.cli.swarm_net import NetnsSwarm

    return NetnsSwarm(options, log=log)
