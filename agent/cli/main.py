"""The ``skein`` command line: one console script, one module per subcommand.

Each subcommand module defines ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int``. Heavy imports happen inside ``run`` so that
``skein --help`` stays fast. Bad input (a scenario or configuration error) is
printed as one line on stderr with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from planner.fields import ScenarioError

# subcommand name -> module implementing it
COMMANDS: dict[str, str] = {
    "agent": "agent.cli.cmd_agent",
    "assign": "agent.cli.cmd_assign",
    "certs": "agent.cli.cmd_certs",
    "ctl": "agent.cli.cmd_ctl",
    "gcs": "agent.cli.cmd_gcs",
    "leader": "agent.cli.cmd_leader",
    "plan": "agent.cli.cmd_plan",
    "sim": "agent.cli.cmd_sim",
    "replay": "agent.cli.cmd_replay",
    "router": "agent.cli.cmd_router",
    "plot": "agent.cli.cmd_plot",
    "swarm": "agent.cli.cmd_swarm",
    "monitor": "agent.cli.cmd_monitor",
    "import": "agent.cli.cmd_import",
    "export": "agent.cli.cmd_export",
}

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skein",
        description="Skein: task assignment and receding-horizon trajectory planning for UAV "
                    "swarms.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from replay.highs_banner import quiet_highs_banner

    quiet_highs_banner()
    try:
        code: int = args._run(args)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
