"""What an autopilot reports in STATUSTEXT that the agent acts on.

The simulated vehicle (`replay.sim.commanders`) refuses commands from a system that
is not one of its commanders and says so on its link, as PX4 reports what it refuses;
the agent reads the text back from MAVSDK's status-text telemetry and shows the second
commander in its status. The text fits a STATUSTEXT (50 characters):
``rejected <n> commands from system <id>``.
"""

from __future__ import annotations

import re

_TEXT = "rejected {count} commands from system {system}"
_TEXT_RE = re.compile(r"rejected (\d{1,9}) commands from system (\d{1,3})")


def refusal_text(system_id: int, count: int) -> str:
    """The STATUSTEXT for ``count`` refusals so far from ``system_id``."""
    return _TEXT.format(count=count, system=system_id)


def parse_refusal(text: str) -> tuple[int, int] | None:
    """``(system_id, count)`` from a :func:`refusal_text`; None for any other text."""
    m = _TEXT_RE.fullmatch(text.strip().rstrip("\x00"))
    if m is None:
        return None
    system_id, count = int(m.group(2)), int(m.group(1))
    return (system_id, count) if system_id <= 255 else None


__all__ = ["parse_refusal", "refusal_text"]
