"""Who may command the simulated vehicle: its ground station and its companion computer.

Like PX4's per-link MAVLink settings (``MAV_1_*``), the vehicle knows which systems
command it: by default the agent, :data:`DEFAULT_COMPANION_SYSTEM_ID` (MAVSDK's
companion-computer default), one ground station, :data:`DEFAULT_GCS_SYSTEM_ID`, and
its own system id (a component of the same system). Commands, setpoints,
mode and parameter changes from any other system are refused and counted, and the
vehicle says so on its link in a STATUSTEXT, as PX4 reports what it refuses:
``rejected <n> commands from system <id>`` (`comms.autopilot_reports`, which the
agent reads back). Reading (heartbeats, parameter reads, time sync) stays open.

Unsigned MAVLink carries no proof of its sender: a system id can be forged. This
keeps a second, honest ground station (or a stray tool on the network) from being
mixed into the flight; only MAVLink 2 message signing keeps out a forger.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Mapping

from comms.autopilot_reports import refusal_text

DEFAULT_COMPANION_SYSTEM_ID = 1
"""The agent's: MAVSDK's default system id for a companion computer."""
DEFAULT_GCS_SYSTEM_ID = 255
"""QGroundControl's and MAVProxy's system id."""
DEFAULT_COMMANDERS = (DEFAULT_COMPANION_SYSTEM_ID, DEFAULT_GCS_SYSTEM_ID)

COMMAND_MESSAGES = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_POSITION_TARGET_LOCAL_NED",
    "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET", "SET_MODE", "PARAM_SET",
    "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "SET_ACTUATOR_CONTROL_TARGET",
    "MISSION_COUNT", "MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_SET_CURRENT",
    "MISSION_CLEAR_ALL", "SET_HOME_POSITION", "SET_GPS_GLOBAL_ORIGIN",
})
"""Messages that change what the vehicle does; only commanders may send them."""

ANNOUNCE_PERIOD_S = 1.0
"""Least time between two STATUSTEXT reports of refusals from one system [s, link]."""

class CommanderFilter:
    """Which messages to obey, by their sender's system id; counts the others."""

    def __init__(self, commanders: Collection[int]) -> None:
        ids = frozenset(int(s) for s in commanders)
        if not ids or not all(1 <= s <= 255 for s in ids):
            raise ValueError(f"commanders must be system ids in 1..255, got {sorted(ids)}")
        self.commanders = ids
        self._refused: Counter[int] = Counter()
        self._announced_at: dict[int, float] = {}
        self._announced_count: dict[int, int] = {}

    def allows(self, kind: str, system_id: int) -> bool:
        """Whether to obey message type ``kind`` from ``system_id``; a refusal is counted."""
        if kind not in COMMAND_MESSAGES or system_id in self.commanders:
            return True
        self._refused[system_id] += 1
        return False

    @property
    def refused(self) -> Mapping[int, int]:
        """Refused messages so far, by sender system id."""
        return dict(self._refused)

    def due_announcements(self, link_now: float) -> list[str]:
        """STATUSTEXT lines to send now: each system with new refusals, at most once per
        :data:`ANNOUNCE_PERIOD_S`."""
        out = []
        for system_id, count in self._refused.items():
            if count == self._announced_count.get(system_id, 0):
                continue
            if link_now - self._announced_at.get(system_id, -1e18) < ANNOUNCE_PERIOD_S:
                continue
            self._announced_at[system_id] = link_now
            self._announced_count[system_id] = count
            out.append(refusal_text(system_id, count))
        return out
