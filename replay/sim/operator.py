"""The operator's mode changes, scripted: what a pilot's RC switch or a ground station does.

``skein sim SCENARIO --operator-events FILE`` reads a YAML (or, by its ``.json`` suffix,
JSON) list of events, each ``{at_s: <sim seconds since the simulator started>, uav: <id>,
mode: hold|position|rtl|land}``::

    - {at_s: 40, uav: uav0, mode: hold}
    - {at_s: 55, uav: uav0, mode: rtl}

Validated at start (`load_operator_events`: a wrong field is one `ScenarioError` naming
it), then applied by the fleet's runner when the vehicle's sim time reaches ``at_s``
(within one turn of its loop, at most 50 ms of wall time) through
`MavlinkVehicle.operator_set_mode`: a mode change from the RC / ground station, not from
the companion computer's MAVLink system; counted (``operator_mode_changes``) and
reported. The PX4 modes an operator picks: Hold (AUTO/LOITER), Position (POSCTL; held
like Hold, the simulator has no sticks), Return (AUTO/RTL), Land (AUTO/LAND).
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from planner.fields import Fields, ScenarioError, as_float, as_list, as_str, join
from planner.scenario_text import read_document
from replay.sim.autopilot import Mode


class OperatorMode(Enum):
    """A mode the operator can pick, by its name in the script."""

    HOLD = "hold"
    POSITION = "position"
    RTL = "rtl"
    LAND = "land"

    @property
    def autopilot_mode(self) -> Mode:
        return _AUTOPILOT_MODES[self]


_AUTOPILOT_MODES = {OperatorMode.HOLD: Mode.LOITER, OperatorMode.POSITION: Mode.POSCTL,
                    OperatorMode.RTL: Mode.RTL, OperatorMode.LAND: Mode.LAND}


@dataclass(frozen=True)
class OperatorEvent:
    """At sim time `at_s` [s], the operator switches `uav` to `mode`."""

    at_s: float
    uav: str
    mode: OperatorMode


def parse_operator_events(data: object, uav_ids: Collection[str],
                          source: str = "--operator-events") -> tuple[OperatorEvent, ...]:
    """The events of a parsed script, in time order (stable for equal times)."""
    events = []
    for i, item in enumerate(as_list(data, source)):
        f = Fields(item, join(source, i))
        at_s = f.get("at_s", as_float)
        if at_s < 0.0:
            raise ScenarioError(f.at("at_s"), f"must be >= 0, got {at_s:g}")
        uav = f.get("uav", as_str)
        if uav not in uav_ids:
            raise ScenarioError(f.at("uav"), f"no UAV {uav!r} in the scenario")
        name = f.get("mode", as_str)
        try:
            mode = OperatorMode(name)
        except ValueError:
            choices = "|".join(m.value for m in OperatorMode)
            raise ScenarioError(f.at("mode"), f"must be one of {choices}, got {name!r}") \
                from None
        f.done()
        events.append(OperatorEvent(at_s, uav, mode))
    return tuple(sorted(events, key=lambda e: e.at_s))


def load_operator_events(path: Path, uav_ids: Collection[str]) -> tuple[OperatorEvent, ...]:
    """Read and validate a script file; ScenarioError (one line naming the field) if wrong."""
    return parse_operator_events(read_document(path), uav_ids, source=str(path))


class OperatorScript:
    """The events not yet applied; `due` hands out those whose time has come."""

    def __init__(self, events: Sequence[OperatorEvent]) -> None:
        self._pending = sorted(events, key=lambda e: e.at_s)

    def due(self, sim_s: float) -> list[OperatorEvent]:
        """The events at or before `sim_s`, in order; each is handed out once."""
        count = 0
        while count < len(self._pending) and self._pending[count].at_s <= sim_s:
            count += 1
        out, self._pending = self._pending[:count], self._pending[count:]
        return out

    def __len__(self) -> int:
        return len(self._pending)
