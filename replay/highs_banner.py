"""Keep HiGHS's start-up banner off stdout (commands print tables and JSON there)."""

from __future__ import annotations

import os
import sys


def quiet_highs_banner() -> None:
    """HiGHS prints a copyright banner on stdout when the process creates its first solver.

    Create that first solver here with stdout pointed at /dev/null, so that the
    command's own output (tables, JSON on stdout) stays clean.
    """
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            import highspy

            highspy.Highs()  # type: ignore[no-untyped-call]  # highspy: untyped __init__
    finally:
        os.dup2(saved, 1)
        os.close(saved)
