"""The live scene of a swarm as Foxglove messages, from the messages on the swarm's keys.

`LiveScene` is fed decoded comms messages (states, statuses, plans, visits, obstacle
reports and the leader's obstacle map, assignments) with the receiver's clock, and
`frame(t_ns)` turns what it knows into `SceneMessage`s (topic, schema name, payload),
built by replay.foxglove, for any sink: foxglove-sdk's WebSocket server
(replay.foxglove_live) or an MCAP file. No I/O, no clock, no threads.

Topics (frame `map`, ENU metres; a vehicle's body frame is `uav/<id>`):

- `/foxglove/tf` (foxglove.FrameTransform): each vehicle's pose, heading along its velocity;
- `/foxglove/vehicles` (foxglove.SceneUpdate): a sphere and a label (id, mode) per vehicle;
- `/foxglove/horizon` (foxglove.SceneUpdate): each UAV's latest planned horizon;
- `/foxglove/fix/<id>` (foxglove.LocationFix): each vehicle's latitude and longitude,
  when the scenario has a geodetic origin;
- in full frames: `/foxglove/trails` (foxglove.SceneUpdate) the flown trails,
  `/foxglove/scene` (foxglove.SceneUpdate) the obstacles (scenario and discovered) and
  the waypoints (grey once visited), `/skein/fleet` (skein.Fleet) the table: mode,
  epoch, next waypoint, resort, gap, battery per UAV.

`/foxglove/tf`, `/foxglove/horizon` and `/foxglove/scene` are the topics of the agents'
recordings (replay.solve_log): one Foxglove layout (examples/foxglove/skein.json)
shows both.

Without a scenario the scene learns what it can: UAVs from their messages, waypoints
from the assignments (which carry their positions), obstacles from the reports; no
LocationFix (no origin). Hostile input: at most `MAX_UAVS` UAVs, `MAX_WAYPOINTS`
learnt waypoints and `MAX_OBSTACLES` discovered obstacles are kept; a message that
cannot be drawn (a degenerate obstacle, a shape of the wrong dimension) is dropped and
counted in `dropped`.
"""

from __future__ import annotations

import json
import math
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from comms.messages import (
    AgentStatus,
    Assignment,
    BoxGeometry,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    UavState,
    WaypointVisited,
)
from comms.obstacles import ObstacleMessageError, polytope_of
from planner.geo import GeoError, GeoPoint, enu_to_geodetic
from planner.geometry import Polytope
from planner.scenario import Scenario
from replay import foxglove

TOPIC_TF = "/foxglove/tf"
TOPIC_VEHICLES = "/foxglove/vehicles"
TOPIC_HORIZON = "/foxglove/horizon"
TOPIC_TRAILS = "/foxglove/trails"
TOPIC_SCENE = "/foxglove/scene"
TOPIC_FIX_PREFIX = "/foxglove/fix/"
TOPIC_FLEET = "/skein/fleet"
FLEET_SCHEMA_NAME = "skein.Fleet"

MAX_UAVS = 256
MAX_WAYPOINTS = 256
MAX_OBSTACLES = 1024
TRAIL_POINTS = 600
"""Most points a trail keeps (the oldest go first)."""
TRAIL_PERIOD_S = 0.5
"""Least time between two points of a trail (receiver's clock)."""
HEADING_MIN_SPEED_M_S = 0.2
"""Below this speed a vehicle keeps its last heading."""

_NUMBER_OR_NULL = {"type": ["number", "null"]}
FLEET_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": FLEET_SCHEMA_NAME,
    "description": "The swarm's table as the ground sees it: one row per UAV.",
    "type": "object",
    "required": ["timestamp", "epoch", "visited", "waypoints", "uavs"],
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                        "nsec": {"type": "integer"}}},
        "epoch": {"type": "integer", "description": "latest assignment epoch seen"},
        "visited": {"type": "integer", "description": "waypoints visited"},
        "waypoints": {"type": "integer", "description": "waypoints known"},
        "uavs": {"type": "array", "items": {
            "type": "object",
            "required": ["uav_id", "mode", "epoch"],
            "properties": {
                "uav_id": {"type": "string"},
                "mode": {"type": "string", "description": "comms.messages.AgentMode"},
                "epoch": {"type": "integer"},
                "next_waypoint": {"type": ["string", "null"]},
                "visited": {"type": "integer", "description": "waypoints it reported"},
                "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"},
                "speed_m_s": {"type": "number"},
                "battery": _NUMBER_OR_NULL,
                "resort": {"type": ["string", "null"],
                           "description": "resort of its last plan (PlanStatus)"},
                "fallbacks": {"type": ["integer", "null"]},
                "gap_ms": _NUMBER_OR_NULL,
                "solve_ms": _NUMBER_OR_NULL,
                "dropped": {"type": ["integer", "null"]},
            }}},
    },
}


def schema_bytes(schema_name: str) -> bytes:
    """The schema (JSON Schema) of a scene topic's `schema_name`."""
    if schema_name == FLEET_SCHEMA_NAME:
        return json.dumps(FLEET_SCHEMA, indent=1).encode()
    return foxglove.schema_bytes(schema_name)


@dataclass(frozen=True)
class SceneMessage:
    """One message for a sink: its topic, its schema's name, the JSON payload."""

    topic: str
    schema_name: str
    payload: dict[str, Any]


@dataclass
class _Uav:
    state: UavState | None = None
    status: AgentStatus | None = None
    horizon: PlannedHorizon | None = None
    trail: deque[tuple[float, ...]] = field(default_factory=lambda: deque(maxlen=TRAIL_POINTS))
    trail_at: float | None = None
    yaw: float = 0.0


def _xyz(p: Sequence[float]) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]) if len(p) > 2 else 0.0)


class LiveScene:
    """What the ground knows of the swarm, as Foxglove messages."""

    def __init__(self, scenario: Scenario | None = None, *,
                 trail_period_s: float = TRAIL_PERIOD_S) -> None:
        self.scenario = scenario
        self.trail_period_s = trail_period_s
        self.uavs: dict[str, _Uav] = {}
        self.waypoints: dict[str, tuple[float, ...]] = {}
        self.visited: set[str] = set()
        self.discovered: dict[str, Polytope] = {}
        self.epoch = 0
        self.dropped = 0
        """Messages or parts of the scene that could not be drawn (dropped, counted)."""
        self._known: dict[str, Polytope] = {}
        self._static: tuple[Polytope, ...] = ()
        if scenario is not None:
            for v in scenario.vehicles:
                self.uavs[v.id] = _Uav()
            self.waypoints = {w.id: tuple(w.position) for w in scenario.waypoints}
            self._static = tuple(o for o in scenario.obstacles if o.known)
            self._known = {o.id: o for o in scenario.obstacles if o.id}

    @property
    def origin(self) -> GeoPoint | None:
        return None if self.scenario is None else self.scenario.origin

    # --- input ----------------------------------------------------------------------

    def on_message(self, message: Message, now_s: float) -> None:
        """Take one decoded message; `now_s` is the receiver's clock (seconds)."""
        if isinstance(message, UavState):
            uav = self._uav(message.uav_id)
            if uav is None:
                return
            uav.state = message
            v = message.velocity_enu_m_s
            if math.hypot(v[0], v[1]) >= HEADING_MIN_SPEED_M_S:
                uav.yaw = math.atan2(v[1], v[0])
            if uav.trail_at is None or now_s - uav.trail_at >= self.trail_period_s:
                uav.trail.append(_xyz(message.position_enu_m))
                uav.trail_at = now_s
            self.visited.update(w for w in message.visited_waypoint_ids if w in self.waypoints)
        elif isinstance(message, AgentStatus):
            uav = self._uav(message.uav_id)
            if uav is not None:
                uav.status = message
        elif isinstance(message, PlannedHorizon):
            uav = self._uav(message.uav_id)
            if uav is not None:
                uav.horizon = message
        elif isinstance(message, WaypointVisited):
            if message.waypoint_id in self.waypoints:
                self.visited.add(message.waypoint_id)
        elif isinstance(message, Assignment):
            self.epoch = max(self.epoch, message.mission_epoch)
            if self.scenario is None:
                for w in message.waypoints:
                    if w.waypoint_id in self.waypoints or len(self.waypoints) < MAX_WAYPOINTS:
                        self.waypoints[w.waypoint_id] = tuple(w.position_enu_m)
        elif isinstance(message, ObstacleDiscovered):
            self._on_obstacle(message)

    def _uav(self, uav_id: str) -> _Uav | None:
        uav = self.uavs.get(uav_id)
        if uav is None and self.scenario is None:
            if len(self.uavs) >= MAX_UAVS:
                self.dropped += 1
                return None
            uav = self.uavs[uav_id] = _Uav()
        return uav

    def _on_obstacle(self, message: ObstacleDiscovered) -> None:
        if message.obstacle_id in self.discovered:
            return
        if len(self.discovered) >= MAX_OBSTACLES:
            self.dropped += 1
            return
        g = message.geometry
        dim = self.scenario.dim if self.scenario is not None else (
            len(g.min_enu_m) if isinstance(g, BoxGeometry) else len(g.halfspaces[0].normal_enu))
        try:
            self.discovered[message.obstacle_id] = polytope_of(message, dim, 0.0, self._known)
        except ObstacleMessageError:
            self.dropped += 1

    # --- output ---------------------------------------------------------------------

    def frame(self, t_ns: int, *, full: bool = True) -> list[SceneMessage]:
        """The scene at `t_ns` (Unix nanoseconds): vehicles, horizons and fixes always;
        with `full`, also the trails, the obstacles and waypoints, and the fleet table
        (they change slowly: a sink sends them less often, and a viewer that joins late
        gets them at the next full frame)."""
        out: list[SceneMessage] = []
        flying = [(u, v) for u, v in self.uavs.items() if v.state is not None]
        for uav_id, v in flying:
            if v.state is None:
                continue
            try:
                tf = foxglove.frame_transform(t_ns, foxglove.vehicle_frame_id(uav_id),
                                              _xyz(v.state.position_enu_m), yaw_rad=v.yaw)
            except foxglove.FoxgloveInputError:
                self.dropped += 1
                continue
            out.append(SceneMessage(TOPIC_TF, foxglove.FRAME_TRANSFORM, tf))
        if flying:
            self._add(out, TOPIC_VEHICLES, foxglove.SCENE_UPDATE, lambda: foxglove.scene_update(
                [foxglove.vehicles_entity(
                    "vehicles", t_ns, [_xyz(v.state.position_enu_m) for _, v in flying
                                       if v.state is not None],
                    [f"{u} {v.state.mode.value}" for u, v in flying if v.state is not None])]))
        horizons = [(u, v.horizon) for u, v in self.uavs.items() if v.horizon is not None]
        if horizons:
            self._add(out, TOPIC_HORIZON, foxglove.SCENE_UPDATE, lambda: foxglove.scene_update(
                [foxglove.horizon_entity(f"horizon/{u}", t_ns, h.positions_enu_m,
                                         metadata={"status": h.status.value})
                 for u, h in horizons if h is not None]))
        if self.origin is not None:
            for uav_id, v in flying:
                self._add_fix(out, t_ns, uav_id, v)
        if full:
            self._full(out, t_ns)
        return out

    def _add_fix(self, out: list[SceneMessage], t_ns: int, uav_id: str, v: _Uav) -> None:
        origin, state, scenario = self.origin, v.state, self.scenario
        if origin is None or state is None or scenario is None:
            return
        e, n, u = _xyz(state.position_enu_m)
        if len(state.position_enu_m) == 2:
            u = scenario.cruise_altitude_m  # 2D: flown at the cruise altitude
        try:
            geo = enu_to_geodetic((e, n, u), origin)
        except GeoError:
            self.dropped += 1
            return
        self._add(out, TOPIC_FIX_PREFIX + uav_id, foxglove.LOCATION_FIX,
                  lambda: foxglove.location_fix(t_ns, foxglove.vehicle_frame_id(uav_id),
                                                geo.latitude_deg, geo.longitude_deg,
                                                geo.altitude_m))

    def _full(self, out: list[SceneMessage], t_ns: int) -> None:
        trails = [(u, list(v.trail)) for u, v in self.uavs.items() if len(v.trail) >= 2]
        if trails:
            self._add(out, TOPIC_TRAILS, foxglove.SCENE_UPDATE, lambda: foxglove.scene_update(
                [foxglove.trail_entity(f"trail/{u}", t_ns, pts) for u, pts in trails]))
        entities: list[dict[str, Any]] = []
        for name, obstacles, color in (
                ("obstacles", self._static, foxglove.COLORS["obstacle"]),
                ("discovered", tuple(self.discovered.values()), foxglove.COLORS["discovered"])):
            self._obstacle_entities(entities, t_ns, name, obstacles, color)
        if self.waypoints:
            ids = list(self.waypoints)
            self._entity(entities, lambda: foxglove.waypoints_entity(
                "waypoints", t_ns, [self.waypoints[w] for w in ids], labels=ids,
                visited=[w in self.visited for w in ids]))
        if entities:
            out.append(SceneMessage(TOPIC_SCENE, foxglove.SCENE_UPDATE,
                                    foxglove.scene_update(entities)))
        out.append(SceneMessage(TOPIC_FLEET, FLEET_SCHEMA_NAME, self.fleet(t_ns)))

    def _obstacle_entities(self, entities: list[dict[str, Any]], t_ns: int, name: str,
                           obstacles: Sequence[Polytope], color: foxglove.Color) -> None:
        boxes = [(p.lo, p.hi) for p in obstacles if p.is_box]
        try:
            if boxes:
                entities.append(foxglove.boxes_entity(name, t_ns, boxes, color=color))
        except foxglove.FoxgloveInputError:
            self.dropped += 1
        for p in obstacles:
            if p.is_box:
                continue
            try:
                entities.append(foxglove.polytope_entity(f"{name}/{p.id}", t_ns, p.vertices,
                                                         color=color))
            except foxglove.FoxgloveInputError:
                self.dropped += 1

    def fleet(self, t_ns: int) -> dict[str, Any]:
        """The `/skein/fleet` table."""
        rows = []
        for uav_id, v in self.uavs.items():
            s, st = v.state, v.status
            row: dict[str, Any] = {"uav_id": uav_id, "mode": "-" if s is None else s.mode.value,
                                   "epoch": 0 if s is None else s.mission_epoch}
            if s is not None:
                x, y, z = _xyz(s.position_enu_m)
                row |= {"next_waypoint": s.next_waypoint_id,
                        "visited": len(s.visited_waypoint_ids), "x": x, "y": y, "z": z,
                        "speed_m_s": math.hypot(*s.velocity_enu_m_s),
                        "battery": s.battery_remaining}
            if st is not None:
                row |= {"resort": None if st.last_plan_status is None
                        else st.last_plan_status.value,
                        "fallbacks": st.fallback_count,
                        "gap_ms": None if st.max_setpoint_gap_s is None
                        else st.max_setpoint_gap_s * 1000.0,
                        "solve_ms": None if st.last_solve_s is None else st.last_solve_s * 1000.0,
                        "dropped": st.dropped_message_count}
            rows.append(row)
        return {"timestamp": foxglove.timestamp(t_ns), "epoch": self.epoch,
                "visited": len(self.visited), "waypoints": len(self.waypoints), "uavs": rows}

    def _add(self, out: list[SceneMessage], topic: str, schema_name: str,
             build: Callable[[], dict[str, Any]]) -> None:
        try:
            out.append(SceneMessage(topic, schema_name, build()))
        except foxglove.FoxgloveInputError:
            self.dropped += 1

    def _entity(self, entities: list[dict[str, Any]],
                build: Callable[[], dict[str, Any]]) -> None:
        try:
            entities.append(build())
        except foxglove.FoxgloveInputError:
            self.dropped += 1


def topics(messages: Sequence[SceneMessage]) -> Mapping[str, str]:
    """Topic → schema name of some scene messages."""
    return {m.topic: m.schema_name for m in messages}


__all__ = [
    "FLEET_SCHEMA",
    "FLEET_SCHEMA_NAME",
    "MAX_OBSTACLES",
    "MAX_UAVS",
    "MAX_WAYPOINTS",
    "TOPIC_FIX_PREFIX",
    "TOPIC_FLEET",
    "TOPIC_HORIZON",
    "TOPIC_SCENE",
    "TOPIC_TF",
    "TOPIC_TRAILS",
    "TOPIC_VEHICLES",
    "LiveScene",
    "SceneMessage",
    "schema_bytes",
    "topics",
]
