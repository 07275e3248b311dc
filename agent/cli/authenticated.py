"""The one rule every command that joins the swarm applies to its zenoh config: it must
authenticate its peers (comms.security), or the user says `--insecure` in so many words."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any


def config_name(path: Path | str | None) -> str:
    """How a command names its zenoh config in its messages."""
    return "zenoh's default config (no --zenoh)" if path is None else f"zenoh config {path}"


def require_authenticated(config: Any, what: str, field: str, *, insecure: bool
                          ) -> str | None:
    """One line naming `field` (a ScenarioError, exit 2) if `config` does not authenticate
    and `insecure` is not given; with `insecure`, a warning on stderr. Returns why it does
    not authenticate (None: it does)."""
    from comms.security import authentication_problem, insecure_text
    from planner.fields import ScenarioError

    problem = authentication_problem(config)
    if problem is None:
        return None
    if not insecure:
        raise ScenarioError(field, insecure_text(what, problem))
    print(f"warning: {what} is not authenticated ({problem}): running insecure",
          file=sys.stderr, flush=True)
    return problem
