"""Every visit one agent knows of, by any UAV: what its state publishes as `known_visits`.

Sources: the agent's own visits, the others' visit reports (WaypointVisited) and states
(their own and their known visits), and the known visits in its assignments. Knowledge
only grows (a visit once known stays known), so that a leader restarted after a UAV died
still learns that UAV's visits from any live agent (live protocol, notes).
"""

from __future__ import annotations

from collections.abc import Iterable

from comms.messages import (
    MAX_VISITED,
    Assignment,
    UavState,
    UavVisits,
    WaypointVisited,
    group_visits,
    visit_pairs,
)


class VisitBook:
    """The (UAV id, waypoint id) pairs known visited. Only the scenario's UAVs and
    waypoints are kept (others are counted in `ignored`), at most `MAX_VISITED` pairs."""

    def __init__(self, uav_ids: Iterable[str], waypoint_ids: Iterable[str]) -> None:
        self._uavs = frozenset(uav_ids)
        self._waypoints = frozenset(waypoint_ids)
        self._pairs: dict[tuple[str, str], None] = {}
        self._visited: set[str] = set()
        self._groups: tuple[UavVisits, ...] = ()
        self._grouped = 0
        self.ignored = 0

    def __len__(self) -> int:
        return len(self._pairs)

    @property
    def waypoints(self) -> frozenset[str]:
        """Every waypoint known visited, by any UAV."""
        return frozenset(self._visited)

    def visited(self, waypoint_id: str) -> bool:
        return waypoint_id in self._visited

    def note(self, uav_id: str, waypoint_id: str) -> bool:
        """Learn one visit; True if it was new."""
        pair = (uav_id, waypoint_id)
        if pair in self._pairs:
            return False
        if uav_id not in self._uavs or waypoint_id not in self._waypoints \
                or len(self._pairs) >= MAX_VISITED:
            self.ignored += 1
            return False
        self._pairs[pair] = None
        self._visited.add(waypoint_id)
        return True

    def note_all(self, pairs: Iterable[tuple[str, str]]) -> int:
        """Learn (UAV id, waypoint id) pairs; how many were new."""
        return sum(self.note(u, w) for u, w in pairs)

    def note_report(self, report: WaypointVisited) -> int:
        return int(self.note(report.uav_id, report.waypoint_id))

    def note_state(self, state: UavState) -> int:
        """A UAV's own visits and everything it knows of."""
        own = self.note_all((state.uav_id, w) for w in state.visited_waypoint_ids)
        return own + self.note_all(visit_pairs(state.known_visits))

    def note_assignment(self, assignment: Assignment) -> int:
        return self.note_all(visit_pairs(assignment.known_visits))

    def groups(self) -> tuple[UavVisits, ...]:
        """The known visits as a message field (rebuilt only when something was learned)."""
        if self._grouped != len(self._pairs):
            self._groups = group_visits(self._pairs)
            self._grouped = len(self._pairs)
        return self._groups


__all__ = ["VisitBook"]
