"""Caps on what a scenario file may ask for, so that no file can hang or exhaust a tool.

Every cap is checked before the work it bounds (before a list is converted, before a
DEM is read), and a file over a cap is one :class:`~planner.fields.ScenarioError`
naming the field. The README's scenario section lists the same numbers.
"""

from __future__ import annotations

from collections.abc import Sized

from planner.fields import ScenarioError

MAX_FILE_BYTES = 512 << 10
"""A scenario file (YAML or JSON) is at most 512 KiB."""
MAX_SCALARS = 30_000
"""Values (keys included) in a scenario file."""
MAX_SCALAR_CHARS = 1024
"""Characters of one value (a name, an id, a file name)."""
MAX_DEPTH = 16
"""Nesting of mappings and lists (a scenario needs 5)."""
MAX_NUMBER_CHARS = 32
"""Characters of one number literal; longer ones are refused before conversion."""
MAX_VEHICLES = 64
MAX_WAYPOINTS = 500
MAX_OBSTACLES = 1000
MAX_POLYTOPE_ROWS = 64
"""Rows of one polytope obstacle's ``A``."""
MAX_TERRAIN_CELLS = 20_000
"""Cells of a terrain grid (e.g. 200 × 100), inline or from a DEM file (an inline grid is
also bounded by :data:`MAX_SCALARS`)."""
MAX_TERRAIN_BOXES = 5_000
"""Terrain boxes after merging equal cells (the 120 × 100-cell example makes 1,591);
counted before any box is built."""
MAX_DEM_BYTES = 4 << 20
"""A DEM file is at most 4 MiB."""
MAX_POLYGON_SIDES = 64
"""``planning.speed_sides``, ``accel_sides`` and ``line_of_sight_tests``."""
MAX_HORIZON = 200
"""Planning horizon N [steps]."""
MIN_DT = 0.01
MAX_DT = 60.0
"""Step Δt bounds [s]."""
MAX_MISSION_STEPS = 100_000
"""``planning.max_steps``."""


def check_count(items: Sized, cap: int, path: str) -> None:
    """``items`` has at most ``cap`` entries (checked before converting any of them)."""
    if len(items) > cap:
        raise ScenarioError(path, f"at most {cap} entries allowed, got {len(items)}")


def _number(x: float) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def check_at_most(value: float, cap: float, path: str) -> None:
    if value > cap:
        raise ScenarioError(path, f"must be <= {_number(cap)}, got {_number(value)}")


def check_at_least(value: float, floor: float, path: str) -> None:
    if value < floor:
        raise ScenarioError(path, f"must be >= {_number(floor)}, got {_number(value)}")
