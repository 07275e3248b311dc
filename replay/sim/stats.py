"""What the simulated vehicles saw, at the end of a run: printed once, and as a JSON file.

`report_stats` is the one printer of the fleet's stats (`skein sim` and
`python -m replay.sim.fleet`); with a path it also writes them as JSON
(`skein sim --stats FILE`), which `read_stats` reads back (`skein swarm` does, in
place of the printed text).

The file: ``{"format": 1, "vehicles": {UAV id: {"setpoints_received": int,
"setpoints_refused": int, "setpoints_unsupported": int, "max_offboard_gap_s": float,
"failsafe_count": int, "handler_errors": int, "foreign_commands": int,
"setpoints_ignored": int, "operator_mode_changes": int, "battery_remaining": float,
"battery_failsafes": int}}}``
(``foreign_commands``: commands and setpoints refused from systems not allowed to command;
``setpoints_ignored``: valid setpoints received outside offboard, not flown;
``operator_mode_changes``: mode changes by the operator, scripted or from the ground
station's link; ``battery_remaining``: the final charge, fraction of full;
``battery_failsafes``: landings forced by an empty battery).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from replay.sim.mavlink_vehicle import VehicleStats

STATS_FORMAT = 1


class StatsFileError(ValueError):
    """A stats file that is not one `skein sim --stats` wrote."""


@dataclass(frozen=True)
class SimStats:
    """One vehicle's figures at the end of a run (from :class:`VehicleStats`)."""

    setpoints_received: int
    setpoints_refused: int
    setpoints_unsupported: int
    max_offboard_gap_s: float
    """The largest gap between valid setpoints in offboard [s, wall]; 0 if none."""
    failsafe_count: int
    handler_errors: int
    foreign_commands: int
    """Commands and setpoints refused from systems that may not command the vehicle."""
    setpoints_ignored: int
    """Valid setpoints received outside offboard: not flown."""
    operator_mode_changes: int
    """Mode changes by the operator (scripted or on the ground station's link)."""
    battery_remaining: float
    """The battery's final charge, fraction of full."""
    battery_failsafes: int
    """Landings forced by an empty battery."""

    @classmethod
    def of(cls, stats: VehicleStats) -> SimStats:
        return cls(stats.setpoints_received, stats.setpoints_refused,
                   stats.setpoints_unsupported, stats.max_offboard_gap_s,
                   stats.failsafe_count, stats.handler_errors,
                   sum(stats.foreign_commands.values()), stats.setpoints_ignored,
                   stats.operator_mode_changes, stats.battery_remaining,
                   stats.battery_failsafes)

    @classmethod
    def from_json(cls, uav_id: str, doc: Any) -> SimStats:
        if not isinstance(doc, dict):
            raise StatsFileError(f"vehicles.{uav_id}: must be an object")
        values: dict[str, Any] = {}
        for f in fields(cls):
            value = doc.get(f.name)
            wanted = float if f.type == "float" else int
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or (wanted is int and not isinstance(value, int)) \
                    or not math.isfinite(value) or value < 0:
                raise StatsFileError(f"vehicles.{uav_id}.{f.name}: must be a number >= 0, "
                                     f"got {value!r}")
            values[f.name] = wanted(value)
        return cls(**values)

    def line(self, uav_id: str) -> str:
        return (f"{uav_id}: {self.setpoints_received} setpoints, largest offboard gap "
                f"{self.max_offboard_gap_s * 1000:.0f} ms, {self.failsafe_count} failsafes, "
                f"battery {self.battery_remaining * 100:.0f} %"
                + (f", {self.foreign_commands} commands refused from other systems"
                   if self.foreign_commands else "")
                + (f", {self.operator_mode_changes} operator mode changes"
                   if self.operator_mode_changes else "")
                + (f", {self.battery_failsafes} battery failsafes"
                   if self.battery_failsafes else ""))


def report_stats(stats: Mapping[str, VehicleStats], *, path: Path | None = None,
                 out: Callable[[str], None] | None = None) -> dict[str, SimStats]:
    """Print one line per vehicle (`out`, default: stdout, flushed) and, with `path`, write
    the JSON file (whole or not at all: written aside, then renamed)."""
    figures = {uav_id: SimStats.of(s) for uav_id, s in stats.items()}
    say = out if out is not None else (lambda line: print(line, flush=True))
    for uav_id, f in figures.items():
        say(f.line(uav_id))
    if path is not None:
        doc = {"format": STATS_FORMAT,
               "vehicles": {uav_id: asdict(f) for uav_id, f in figures.items()}}
        path.parent.mkdir(parents=True, exist_ok=True)
        part = path.with_name(path.name + ".part")
        part.write_text(json.dumps(doc, indent=1) + "\n")
        os.replace(part, path)
    return figures


def read_stats(path: Path) -> dict[str, SimStats]:
    """The figures of a file `report_stats` wrote. Raises OSError when it cannot be read,
    StatsFileError when it is not such a file."""
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise StatsFileError(f"{path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(doc, dict) or doc.get("format") != STATS_FORMAT:
        raise StatsFileError(f"{path}: format: must be {STATS_FORMAT}")
    vehicles = doc.get("vehicles")
    if not isinstance(vehicles, dict):
        raise StatsFileError(f"{path}: vehicles: must be an object")
    return {str(u): SimStats.from_json(str(u), v) for u, v in vehicles.items()}


__all__ = ["STATS_FORMAT", "SimStats", "StatsFileError", "read_stats", "report_stats"]
