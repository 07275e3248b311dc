"""``skein router``: a zenoh router as a process of its own (the zenoh library in router
mode; no separate zenohd binary needed).

The config file is passed to zenoh whole (comms.config), with its mode forced to
"router". Like `skein leader`, an unauthenticated config (plain TCP, TLS without mTLS;
comms.security) is refused unless `--insecure` is given. It runs until SIGINT or SIGTERM;
under systemd (`Type=notify`, `$NOTIFY_SOCKET`) it says READY=1 once the session is open
and STOPPING=1 when it closes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("run a zenoh router (router mode of the zenoh library) on a config file, until "
        "SIGINT or SIGTERM")

EXIT_TERMINATED = 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, required=True, metavar="FILE",
                   help="zenoh config file (JSON5, JSON or YAML); mode is set to router. "
                        "Authenticated (mTLS: see `skein certs`) unless --insecure")
    p.add_argument("--insecure", action="store_true",
                   help="run on a config that does not authenticate its peers (plain TCP, "
                        "or TLS without mTLS)")


def run(args: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh

    from agent.cli.authenticated import config_name, require_authenticated
    from agent.sdnotify import SdNotifier
    from comms.config import CommsConfigError, apply_overrides, config_from_file, zenoh_error_text
    from planner.fields import ScenarioError

    try:
        config = apply_overrides(config_from_file(args.config), {"mode": "router"})
    except CommsConfigError as exc:
        raise ScenarioError("--config", str(exc)) from None
    require_authenticated(config, config_name(args.config), "--config",
                          insecure=args.insecure)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, on_signal)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        raise ScenarioError("--config", f"{args.config}: zenoh could not open the router: "
                                        f"{zenoh_error_text(exc)}") from None
    notifier = SdNotifier.from_environ()
    try:
        zid = str(session.info.zid())
        print(f"router {zid} up ({args.config})", flush=True)
        notifier.ready(f"router {zid}")
        while not stop.wait(0.5):
            pass
        notifier.stopping("closing the router")
        print("router stopping", flush=True)
    finally:
        session.close()  # type: ignore[no-untyped-call]  # zenoh: untyped
        notifier.close()
    return EXIT_TERMINATED
