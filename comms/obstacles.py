"""Obstacles between the planner's polytopes and the ObstacleDiscovered messages.

What goes on the wire is the obstacle as the planner uses it: already grown by the
scenario's safety margin (a box by its corners, anything else by its faces). What
comes in is taken as such; an id the scenario knows (an obstacle marked unknown
in the file, seen by another UAV) maps back to the scenario's own enlarged
polytope, so every agent plans against exactly the same faces.
"""

from __future__ import annotations

from collections.abc import Mapping

from comms.messages import BoxGeometry, ObstacleDiscovered, PolytopeGeometry
from planner.geometry import GeometryError, Polytope, box, polytope


class ObstacleMessageError(ValueError):
    """An obstacle message that does not fit the scenario (dimension, empty shape)."""


def geometry_of(obstacle: Polytope) -> BoxGeometry | PolytopeGeometry:
    """The wire shape of a (enlarged) planner polytope."""
    if obstacle.is_box:
        return BoxGeometry(min_enu_m=tuple(obstacle.lo), max_enu_m=tuple(obstacle.hi))
    return PolytopeGeometry.from_ab(obstacle.A, obstacle.b)


def polytope_of(message: ObstacleDiscovered, dim: int, margin_m: float,
                known: Mapping[str, Polytope]) -> Polytope:
    """The planner polytope of a report: the scenario's own when it has that id."""
    if message.obstacle_id in known:
        return known[message.obstacle_id]
    g = message.geometry
    try:
        if isinstance(g, BoxGeometry):
            if len(g.min_enu_m) != dim:
                raise ObstacleMessageError(f"{message.obstacle_id}: a {len(g.min_enu_m)}D box "
                                           f"in a {dim}D mission")
            return box(g.min_enu_m, g.max_enu_m, id=message.obstacle_id, margin=margin_m)
        if len(g.halfspaces[0].normal_enu) != dim:
            raise ObstacleMessageError(f"{message.obstacle_id}: a polytope of the wrong "
                                       f"dimension in a {dim}D mission")
        return polytope([h.normal_enu for h in g.halfspaces], [h.offset_m for h in g.halfspaces],
                        id=message.obstacle_id, margin=margin_m)
    except GeometryError as exc:
        raise ObstacleMessageError(f"{message.obstacle_id}: {exc}") from None


__all__ = ["ObstacleMessageError", "geometry_of", "polytope_of"]
