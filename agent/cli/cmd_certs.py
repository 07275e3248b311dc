"""``skein certs``: a swarm CA and one mTLS certificate per UAV, the leader, the operator
(`skein ctl`) and the router."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("make the swarm's certificates for mutual TLS: a CA, and one certificate (and key) "
        "per UAV, the leader, the operator and the router, named by their ids")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", type=Path, metavar="DIR",
                   help="directory to write ca.pem, ca.key, <name>.pem and <name>.key to")
    p.add_argument("--scenario", type=Path, metavar="FILE",
                   help="take the UAV ids from this scenario's vehicles")
    p.add_argument("--uav", action="append", default=[], metavar="ID",
                   help="a UAV id (repeat; in addition to the scenario's)")
    p.add_argument("--swarm", default="skein", metavar="NAME",
                   help="swarm name, written in the CA's name (default skein)")
    p.add_argument("--leader-id", default="leader", metavar="ID",
                   help="the leader certificate's name (default leader)")
    p.add_argument("--router-host", action="append", default=[], metavar="HOST",
                   help="a host name or address the router is reached at (repeat; default "
                        "localhost and 127.0.0.1): clients check it against the endpoint")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="router endpoint the clients connect to (repeat; default "
                        "tls/localhost:7447)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint the router listens on (repeat; default tls/0.0.0.0:7447)")
    p.add_argument("--install-dir", type=Path, metavar="DIR",
                   help="where the files will live on the machines (written in the zenoh "
                        "configs; default DIR itself), e.g. /etc/skein/tls")
    p.add_argument("--days", type=int, default=365, metavar="N",
                   help="validity in days (default 365)")
    p.add_argument("--force", action="store_true", help="overwrite existing files")


def run(args: argparse.Namespace) -> int:
    from comms.certs import DEFAULT_HOSTS, CertError, write_swarm_certs, write_swarm_configs
    from comms.config import CommsConfigError, config_from_file
    from comms.keys import KeyExprError
    from comms.security import SECURE_PROTOCOLS, authentication_problem
    from planner.fields import ScenarioError
    from planner.scenario import load_scenario

    uavs = list(dict.fromkeys(
        ([v.id for v in load_scenario(args.scenario).vehicles] if args.scenario else [])
        + args.uav))
    if not uavs:
        raise ScenarioError("--uav", "no UAV ids: give --scenario or --uav")
    for option, endpoints in (("--connect", args.connect), ("--listen", args.listen)):
        plain = [e for e in endpoints if not e.startswith(SECURE_PROTOCOLS)]
        if plain:
            raise ScenarioError(option, f"{plain[0]}: must be a tls/ or quic/ endpoint")
    try:
        certs = write_swarm_certs(args.out, args.swarm, uavs, leader_id=args.leader_id,
                                  router_hosts=tuple(args.router_host) or DEFAULT_HOSTS,
                                  days=args.days, overwrite=args.force)
        configs = write_swarm_configs(
            certs, args.swarm, uavs, leader_id=args.leader_id,
            connect=args.connect or ["tls/localhost:7447"],
            listen=args.listen or ["tls/0.0.0.0:7447"], install_dir=args.install_dir)
    except (CertError, KeyExprError, CommsConfigError) as exc:
        raise ScenarioError("certs", str(exc)) from None
    except OSError as exc:
        raise ScenarioError(str(args.out), f"cannot write: {exc.strerror}") from None
    bad = [c for c in configs if authentication_problem(config_from_file(c)) is not None]
    if bad:  # cannot happen with the endpoints checked above: a last guard
        raise ScenarioError("certs", f"{bad[0]}: not authenticated")
    print(f"CA {certs.ca}; certificates for {', '.join(certs.names)} in {certs.directory} "
          "(keys mode 0600; keep ca.key offline); zenoh configs: zenoh-router.json5 (mTLS "
          "and access control), zenoh-<name>.json5 (clients)")
    return 0
