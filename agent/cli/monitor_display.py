"""The live table of a swarm on a text stream, shared by `skein swarm` and `skein monitor`.

On a terminal the table (agent.cli.swarm_monitor.render_status) is redrawn in place;
otherwise a progress line is printed now and then and whenever the visited count or the
epoch changes, or, with `tables`, the whole table at every update. Leader messages
(`skein swarm` tails the leader's log) scroll above it.
"""

from __future__ import annotations

from typing import TextIO

from agent.cli.swarm_monitor import SwarmMonitor, render_line, render_status

PLAIN_PERIOD_S = 5.0
"""Off a terminal, the longest time between two progress lines."""
_NOISE = ("Running HiGHS", "Includes third-party", "Copyright (c)")


class Display:
    """The live progress: a table redrawn in place on a terminal, else a line now and then
    (and whenever the visited count or the epoch changes), or with `tables` the whole
    table every update. Leader messages scroll above."""

    def __init__(self, stream: TextIO, time_scale: float, *, tty: bool | None = None,
                 tables: bool = False) -> None:
        self.stream = stream
        self.time_scale = time_scale
        self.tty = stream.isatty() if tty is None else tty
        self.tables = tables
        self._drawn = 0
        self._last_plain: tuple[float, int, int] | None = None

    def update(self, monitor: SwarmMonitor, elapsed_s: float, messages: list[str]) -> None:
        messages = [m for m in messages if m and not m.startswith(_NOISE)]
        if self.tty:
            if self._drawn:
                self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            for m in messages:
                self.stream.write(f"leader: {m}\n")
            table = render_status(monitor, elapsed_s, self.time_scale)
            self.stream.write("\n".join(table) + "\n")
            self._drawn = len(table)
        else:
            for m in messages:
                self.stream.write(f"leader: {m}\n")
            if self.tables:
                self.stream.write("\n".join(render_status(monitor, elapsed_s,
                                                          self.time_scale)) + "\n\n")
            else:
                key = (len(monitor.visited), monitor.epoch)
                last = self._last_plain
                if last is None or (last[1], last[2]) != key or \
                        elapsed_s - last[0] >= PLAIN_PERIOD_S:
                    self._last_plain = (elapsed_s, *key)
                    self.stream.write(render_line(monitor, elapsed_s, self.time_scale) + "\n")
        self.stream.flush()


__all__ = ["PLAIN_PERIOD_S", "Display"]
