"""The agent's view of its orders: the assignment it flies, its route, its visits.

Rules (notes in the live protocol): an assignment older than the epoch flown is
ignored, the same epoch re-sent is a no-op, a newer one replaces the route with
its waypoints minus those this UAV has already visited (in any epoch) and minus every
waypoint the leader knows visited by anyone (the caller's `known`: the assignments'
`known_visits`; a peer's own word never shortens a route, the leader checks it first), so
that an agent restarted mid-mission that hears the current epoch never flies a visited
waypoint again; a visit the leader learns later takes its waypoint off the route too
(`drop_visited`). A visit
is the offline mission's test (:func:`planner.navigator.visit_reached`, which
:meth:`planner.navigator.Navigator.check_visit` uses): the next waypoint within ε
(∞-norm) plus :data:`planner.navigator.VISIT_SLACK_M`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass
from enum import Enum

import numpy as np
from numpy.typing import ArrayLike

from comms.messages import Assignment, Command
from planner.navigator import visit_reached


class AssignmentOutcome(Enum):
    ACCEPTED = "accepted"  # a newer epoch (or the first): the route was replaced
    SAME_EPOCH = "same_epoch"  # re-sent: nothing changes
    OLDER = "older"  # older than the epoch flown: ignored
    REFUSED = "refused"  # not for this UAV, or a waypoint the scenario does not have


@dataclass(frozen=True)
class Decision:
    outcome: AssignmentOutcome
    detail: str = ""


class RouteState:
    """Epoch, command and remaining route of one UAV, and every waypoint it visited."""

    def __init__(self, uav_id: str, waypoints: Mapping[str, ArrayLike],
                 waypoint_tolerance_m: float) -> None:
        self.uav_id = uav_id
        self._positions = {w: np.asarray(p, dtype=np.float64) for w, p in waypoints.items()}
        self.waypoint_tolerance_m = float(waypoint_tolerance_m)
        self.epoch = 0
        self.has_assignment = False
        self.command: Command | None = None
        self.assigned: tuple[str, ...] = ()
        self._remaining: list[str] = []
        self._visited: list[str] = []
        self.ignored_older = 0

    @property
    def remaining(self) -> tuple[str, ...]:
        return tuple(self._remaining)

    @property
    def visited(self) -> tuple[str, ...]:
        """Every waypoint this UAV visited in the mission, oldest first (all epochs)."""
        return tuple(self._visited)

    @property
    def next_id(self) -> str | None:
        return self._remaining[0] if self._remaining else None

    @property
    def next_index(self) -> int:
        """Index of the next waypoint in the assignment's list; its length when none is left."""
        nxt = self.next_id
        return len(self.assigned) if nxt is None else self.assigned.index(nxt)

    @property
    def flying(self) -> bool:
        """There is a route to fly (command fly and waypoints left)."""
        return self.command is Command.FLY and bool(self._remaining)

    def position(self, waypoint_id: str) -> np.ndarray:
        return self._positions[waypoint_id]

    def apply(self, assignment: Assignment, known: Collection[str] = ()) -> Decision:
        """Take an assignment by the epoch rules; say what happened. `known`: waypoints
        known visited by anyone, left out of a new route."""
        if assignment.uav_id != self.uav_id:
            return Decision(AssignmentOutcome.REFUSED, f"for {assignment.uav_id}")
        if self.has_assignment and assignment.mission_epoch < self.epoch:
            self.ignored_older += 1
            return Decision(AssignmentOutcome.OLDER,
                            f"epoch {assignment.mission_epoch} < {self.epoch}")
        if self.has_assignment and assignment.mission_epoch == self.epoch:
            return Decision(AssignmentOutcome.SAME_EPOCH)
        unknown = [w for w in assignment.waypoint_ids if w not in self._positions]
        if unknown:
            return Decision(AssignmentOutcome.REFUSED,
                            f"epoch {assignment.mission_epoch}: unknown waypoints {unknown[:5]}")
        self.has_assignment = True
        self.epoch = assignment.mission_epoch
        self.command = assignment.command
        self.assigned = assignment.waypoint_ids
        done = set(self._visited).union(known)
        self._remaining = [w for w in self.assigned if w not in done]
        return Decision(AssignmentOutcome.ACCEPTED)

    def drop_visited(self, known: Collection[str]) -> list[str]:
        """Take the waypoints in `known` (visited by someone) off the route; the ones
        dropped, in route order."""
        dropped = [w for w in self._remaining if w in known]
        if dropped:
            self._remaining = [w for w in self._remaining if w not in known]
        return dropped

    def check_visits(self, position: ArrayLike) -> list[str]:
        """Pop and return the waypoints reached at `position`, in route order."""
        p = np.asarray(position, dtype=np.float64)
        reached: list[str] = []
        while self._remaining and self.command is Command.FLY:
            w = self._remaining[0]
            if not visit_reached(p, self._positions[w], self.waypoint_tolerance_m):
                break
            self._remaining.pop(0)
            self._visited.append(w)
            reached.append(w)
        return reached


__all__ = ["AssignmentOutcome", "Decision", "RouteState"]
