"""The messages that the leader and the agents exchange over zenoh.

Conventions, for every message:

- Frame: positions and velocities are in the scenario's local ENU frame (x east, y north,
  z up), metres and metres per second, with 2 components in a 2D scenario and 3 in 3D.
  Every vector in one message has the same number of components.
- Time: `stamp_ns` is the sender's clock in integer nanoseconds when the message was
  made: Unix time (`time.time_ns()`) in real runs, the simulation clock in lock-step runs.
- Ids (swarm, UAV, leader, waypoint, obstacle): `fields.ID_PATTERN`, at most 64 ASCII
  letters, digits, `_`, `.`, `-`, so they can be zenoh key chunks.
- `None` (JSON `null`) means "unset" where a field allows it, as its description says.
- Numbers are finite: NaN and infinity are refused everywhere, when building a message
  in Python as when decoding one.

Every message is a frozen dataclass built with keyword arguments; construction checks
and normalises every field (lists and numpy arrays become tuples of floats), so a
message that exists is valid. The wire form (`comms.codec`) is a flat JSON object with
the envelope fields `schema` (e.g. "skein.UavState") and `version` first.

Versions: the codec reads exactly the version of each type that it writes, so peers of
one swarm run one protocol version; a peer of another version has its messages dropped
and counted as `bad_version` (never misread). Version 2 of UavState and Assignment adds
`known_visits` (every visit the sender knows of, by visiting UAV), and version 2 of
UavState and AgentStatus adds the mode `stalled`, version 3 of AgentStatus
`rejected_by_reason`, `recording`, `recording_write_errors` and `foreign_commands`.
Version 3 of UavState and version 4 of AgentStatus add the modes `ready`, `paused`,
`operator` and `returning` (the operator's lifecycle), and UavState `order_seq`,
`battery_remaining` and `flight_time_left_s`. The operator's messages (OperatorCommand,
CommandAck, FlightOrder) and the other types are at version 1.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar

from comms.fields import (
    INT64_MAX,
    VELOCITY_LIMIT_M_S,
    Array,
    Choice,
    Float,
    Int,
    Nested,
    Nullable,
    Record,
    SemanticError,
    Str,
    TaggedUnion,
    Vector,
    meta,
    unique,
)

SCHEMA_PREFIX = "skein."

#: Longest list of waypoints in one assignment, of visited ids in one state (and of
#: known visits in one message, all UAVs together).
MAX_WAYPOINTS = 1024
MAX_VISITED = 4096
#: Most UAVs named in one message's known visits.
MAX_VISITORS = 1024
#: Longest planned horizon (points, i.e. N + 1).
MAX_HORIZON_POINTS = 1001
MAX_HALFSPACES = 256
#: Longest time step of a plan and longest solve time that a status reports, seconds.
MAX_DT_S = 60.0
MAX_DURATION_S = 3600.0
#: Longest flight time a battery estimate may report, seconds (a day).
MAX_FLIGHT_TIME_S = 86400.0
UNIT_NORMAL_TOLERANCE = 1e-6


class Command(StrEnum):
    """What the leader tells a UAV to do with its assignment."""

    FLY = "fly"  # fly the waypoints in order
    HOLD = "hold"  # stop and hold position (mission end, or nothing to do)
    LAND = "land"  # land where it is


class AgentMode(StrEnum):
    """What an agent (and its vehicle) is doing."""

    STARTING = "starting"  # connecting to the autopilot and to zenoh, aligning frames
    READY = "ready"  # on the ground, aligned and checked: waiting for the operator's go
    IDLE = "idle"  # on the ground and not flying: refused to (why in the detail), or landed
    TAKING_OFF = "taking_off"
    FLYING = "flying"  # following its assignment in offboard
    HOLDING = "holding"  # holding position (commanded, mission done, or nothing to fly)
    LANDING = "landing"
    LANDED = "landed"
    FAILSAFE = "failsafe"  # lost the autopilot link or the autopilot left offboard
    STALLED = "stalled"  # holding in offboard with waypoints left: planning misses its budget
    PAUSED = "paused"  # holding in offboard on the operator's pause, route kept
    OPERATOR = "operator"  # the operator took over (a mode change the agent did not cause)
    RETURNING = "returning"  # returning to launch (abort, or battery at its reserve)


class ControlAction(StrEnum):
    """What the operator commands (`skein ctl`), to the whole swarm or one UAV."""

    GO = "go"  # start: arm, take off and fly (nothing arms without it)
    PAUSE = "pause"  # hold where they are, routes kept
    RESUME = "resume"  # fly on after a pause (and, for a UAV handed over, take it back)
    ABORT = "abort"  # end the mission: land or return to launch (the scenario's on_abort)
    RELEASE = "release"  # hand a UAV the operator took over back to its agent


class FlightPhase(StrEnum):
    """What the leader's standing order tells one agent to do (FlightOrder.phase)."""

    WAIT = "wait"  # before the operator's go: stay on the ground, never arm
    FLY = "fly"  # fly the assignment (arm and take off first if on the ground)
    PAUSE = "pause"  # hold position, keep the route
    LAND = "land"  # land where it is (abort)
    RTL = "rtl"  # return to launch (abort, or its battery at the reserve)


class AckResult(StrEnum):
    """What the leader says of an operator's command (CommandAck.result)."""

    ACCEPTED = "accepted"  # taken, relayed to the UAVs as orders
    REFUSED = "refused"  # not taken (why in the detail)
    APPLIED = "applied"  # every UAV it concerns reports the order in its state
    TIMED_OUT = "timed_out"  # not every UAV reported it within the leader's wait


class RecordingState(StrEnum):
    """How an agent's flight recording is doing."""

    OFF = "off"  # no recording configured
    OK = "ok"
    DEGRADED = "degraded"  # the disk refuses writes: bytes wait in memory, or messages lost
    FAILED = "failed"  # the recorder stopped (the flight goes on unrecorded)


class PlanStatus(StrEnum):
    """Which resort of the planning fallback chain produced a plan (architecture.md)."""

    OPTIMAL = "optimal"  # MILP solved to optimality within the budget
    INCUMBENT = "incumbent"  # best MILP solution found at the budget
    CORRIDOR = "corridor"  # OSQP on the fixed corridor
    BRAKE = "brake"  # brake and hold


def _position(what: str = "position") -> Any:
    return field(metadata=meta(Vector(), f"{what}, ENU frame, metres"))


def _velocity(what: str = "velocity") -> Any:
    return field(
        metadata=meta(Vector(limit=VELOCITY_LIMIT_M_S), f"{what}, ENU frame, metres per second")
    )


def _stamp() -> Any:
    return field(
        metadata=meta(Int(), "sender's clock when made, nanoseconds (Unix time in real runs)")
    )


def _epoch(what: str) -> Any:
    return field(metadata=meta(Int(), what))


class Message(Record):
    """A top-level message: has a schema name and version in its wire form."""

    __slots__ = ()

    SCHEMA_NAME: ClassVar[str]
    SCHEMA_VERSION: ClassVar[int] = 1


# --- known visits (in states and assignments) ---------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class UavVisits(Record):
    """The waypoints one UAV is known to have visited."""

    uav_id: str = field(metadata=meta(Str(), "UAV that visited them"))
    waypoint_ids: tuple[str, ...] = field(
        metadata=meta(
            Array(Str(), min_items=1, max_items=MAX_VISITED),
            "waypoints it visited, in the order they became known",
        )
    )

    def check_semantics(self) -> None:
        unique(self.waypoint_ids, "waypoint_ids", "waypoint id")


def _known_visits(description: str) -> Any:
    return field(
        default=(),
        metadata=meta(Array(Nested(UavVisits), max_items=MAX_VISITORS), description),
    )


def _check_known_visits(groups: tuple[UavVisits, ...]) -> None:
    unique([g.uav_id for g in groups], "known_visits", "UAV id")
    total = sum(len(g.waypoint_ids) for g in groups)
    if total > MAX_VISITED:
        raise SemanticError(
            "semantic", "known_visits", f"{total} visits in all, more than {MAX_VISITED}"
        )


def group_visits(pairs: Iterable[tuple[str, str]]) -> tuple[UavVisits, ...]:
    """(UAV id, waypoint id) pairs as `known_visits`: one entry per UAV in the order the
    UAVs first appear, each waypoint once per UAV in first-seen order."""
    by_uav: dict[str, dict[str, None]] = {}
    for uav_id, waypoint_id in pairs:
        by_uav.setdefault(uav_id, {})[waypoint_id] = None
    return tuple(UavVisits(uav_id=u, waypoint_ids=tuple(w)) for u, w in by_uav.items())


def visit_pairs(groups: Iterable[UavVisits]) -> Iterator[tuple[str, str]]:
    """The (UAV id, waypoint id) pairs of `known_visits`."""
    for group in groups:
        for waypoint_id in group.waypoint_ids:
            yield group.uav_id, waypoint_id


# --- assignment ---------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class AssignedWaypoint(Record):
    """One waypoint of an assignment."""

    waypoint_id: str = field(metadata=meta(Str(), "waypoint id from the scenario"))
    position_enu_m: tuple[float, ...] = _position("waypoint position")


@dataclass(frozen=True, kw_only=True, slots=True)
class Assignment(Message):
    """The leader's orders for one UAV. An agent ignores any assignment whose
    `mission_epoch` is older than the one it flies."""

    SCHEMA_NAME: ClassVar[str] = "skein.Assignment"
    SCHEMA_VERSION: ClassVar[int] = 2

    mission_epoch: int = _epoch("assignment generation; each reassignment increments it")
    leader_id: str = field(metadata=meta(Str(), "id of the leader that issued it"))
    uav_id: str = field(metadata=meta(Str(), "UAV it is for"))
    command: Command = field(metadata=meta(Choice(Command), "fly the waypoints, hold, or land"))
    waypoints: tuple[AssignedWaypoint, ...] = field(
        metadata=meta(
            Array(Nested(AssignedWaypoint), max_items=MAX_WAYPOINTS),
            "waypoints still to visit, in the order to fly them (empty: none)",
        )
    )
    obstacle_map_version: int = field(
        metadata=meta(Int(), "version of the leader's obstacle map it assumes")
    )
    stamp_ns: int = _stamp()
    known_visits: tuple[UavVisits, ...] = _known_visits(
        "every visit the leader knows of in this mission, by visiting UAV (empty: none), "
        "so that every agent learns them"
    )

    def check_semantics(self) -> None:
        unique([w.waypoint_id for w in self.waypoints], "waypoints", "waypoint id")
        _check_known_visits(self.known_visits)

    @property
    def waypoint_ids(self) -> tuple[str, ...]:
        return tuple(w.waypoint_id for w in self.waypoints)


# --- UAV state ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class UavState(Message):
    """A UAV's estimated state, published by its agent at 5 Hz or more. Also carries
    what a restarted leader needs to rebuild its view (epoch, its own visits, and every
    visit it knows of, even those of UAVs gone since)."""

    SCHEMA_NAME: ClassVar[str] = "skein.UavState"
    SCHEMA_VERSION: ClassVar[int] = 3

    uav_id: str = field(metadata=meta(Str(), "UAV id"))
    stamp_ns: int = _stamp()
    mission_epoch: int = _epoch("epoch of the assignment it flies; 0 before any assignment")
    mode: AgentMode = field(metadata=meta(Choice(AgentMode), "what the agent is doing"))
    position_enu_m: tuple[float, ...] = _position()
    velocity_enu_m_s: tuple[float, ...] = _velocity()
    next_waypoint_index: int = field(
        metadata=meta(
            Int(),
            "index into the assignment's waypoints of the next to visit; = their count when done",
        )
    )
    next_waypoint_id: str | None = field(
        metadata=meta(Nullable(Str()), "id of the next waypoint to visit; null when none is left")
    )
    visited_waypoint_ids: tuple[str, ...] = field(
        metadata=meta(
            Array(Str(), max_items=MAX_VISITED),
            "every waypoint this UAV has visited in this mission, oldest first, all epochs",
        )
    )
    known_visits: tuple[UavVisits, ...] = _known_visits(
        "every visit its agent knows of in this mission, by visiting UAV: its own, those "
        "reported by the others (visit reports, their states) and those in its assignments"
    )
    order_seq: int = field(
        default=0,
        metadata=meta(Int(), "order_seq of the latest FlightOrder it applied; 0 before any"),
    )
    battery_remaining: float | None = field(
        default=None,
        metadata=meta(
            Nullable(Float(minimum=0.0, maximum=1.0)),
            "charge left, fraction of full (the autopilot's BATTERY_STATUS); null: unknown",
        ),
    )
    flight_time_left_s: float | None = field(
        default=None,
        metadata=meta(
            Nullable(Float(minimum=0.0, maximum=MAX_FLIGHT_TIME_S)),
            "the agent's estimate of the flight time its battery has left, seconds; "
            "null: unknown",
        ),
    )

    def check_semantics(self) -> None:
        unique(self.visited_waypoint_ids, "visited_waypoint_ids", "waypoint id")
        _check_known_visits(self.known_visits)


# --- planned horizon ----------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class HorizonPoint(Record):
    """The planned state at one step of a horizon."""

    position_enu_m: tuple[float, ...] = _position("planned position")
    velocity_enu_m_s: tuple[float, ...] = _velocity("planned velocity")


@dataclass(frozen=True, kw_only=True, slots=True)
class PlannedHorizon(Message):
    """The trajectory an agent plans to fly, for the others to deconflict against.
    Point k is the planned state at `stamp_ns + k * dt_s`; point 0 is the initial state."""

    SCHEMA_NAME: ClassVar[str] = "skein.PlannedHorizon"

    uav_id: str = field(metadata=meta(Str(), "UAV id"))
    stamp_ns: int = field(
        metadata=meta(Int(), "time of point 0, nanoseconds (same clock as stamp_ns elsewhere)")
    )
    mission_epoch: int = _epoch("epoch of the assignment it flies")
    plan_step: int = field(
        metadata=meta(Int(), "receding-horizon step counter of this agent, from 0")
    )
    dt_s: float = field(
        metadata=meta(
            Float(minimum=0.0, maximum=MAX_DT_S, exclusive_minimum=True), "time between points, s"
        )
    )
    status: PlanStatus = field(metadata=meta(Choice(PlanStatus), "resort that produced this plan"))
    points: tuple[HorizonPoint, ...] = field(
        metadata=meta(
            Array(Nested(HorizonPoint), min_items=1, max_items=MAX_HORIZON_POINTS),
            "planned states, N + 1 of them",
        )
    )

    @classmethod
    def from_arrays(
        cls,
        *,
        positions_enu_m: Any,
        velocities_enu_m_s: Any,
        **kwargs: Any,
    ) -> PlannedHorizon:
        """Build from two (N + 1) × d arrays (numpy or nested sequences)."""
        positions = _rows(positions_enu_m)
        velocities = _rows(velocities_enu_m_s)
        if len(positions) != len(velocities):
            raise SemanticError(
                "semantic",
                "points",
                f"{len(positions)} positions but {len(velocities)} velocities",
            )
        points = tuple(
            HorizonPoint(position_enu_m=p, velocity_enu_m_s=v)
            for p, v in zip(positions, velocities, strict=True)
        )
        return cls(points=points, **kwargs)

    @property
    def positions_enu_m(self) -> tuple[tuple[float, ...], ...]:
        return tuple(p.position_enu_m for p in self.points)

    @property
    def velocities_enu_m_s(self) -> tuple[tuple[float, ...], ...]:
        return tuple(p.velocity_enu_m_s for p in self.points)

    def point_time_ns(self, k: int) -> int:
        """Time of point k on the sender's clock, nanoseconds."""
        return self.stamp_ns + round(k * self.dt_s * 1e9)


def _rows(array: Any) -> list[Any]:
    tolist = getattr(array, "tolist", None)
    return list(tolist() if tolist is not None else array)


# --- waypoint visited ---------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class WaypointVisited(Message):
    """An agent reached a waypoint of its assignment."""

    SCHEMA_NAME: ClassVar[str] = "skein.WaypointVisited"

    uav_id: str = field(metadata=meta(Str(), "UAV that visited it"))
    waypoint_id: str = field(metadata=meta(Str(), "waypoint visited"))
    mission_epoch: int = _epoch("epoch of the assignment it was flying")
    stamp_ns: int = field(metadata=meta(Int(), "when it was reached, nanoseconds"))
    position_enu_m: tuple[float, ...] = _position("UAV position when it was reached")


# --- obstacle discovered ------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class BoxGeometry(Record):
    """An axis-aligned box, already enlarged by any safety margin the sender applies."""

    KIND: ClassVar[str | None] = "box"

    min_enu_m: tuple[float, ...] = _position("lowest corner")
    max_enu_m: tuple[float, ...] = _position("highest corner")

    def check_semantics(self) -> None:
        for i, (low, high) in enumerate(zip(self.min_enu_m, self.max_enu_m, strict=True)):
            if low > high:
                raise SemanticError(
                    "semantic", f"min_enu_m[{i}]", f"is above max_enu_m[{i}]: {low} > {high}"
                )


@dataclass(frozen=True, kw_only=True, slots=True)
class HalfSpace(Record):
    """The points p (ENU, metres) with normal_enu · p <= offset_m."""

    normal_enu: tuple[float, ...] = field(
        metadata=meta(Vector(limit=1.0 + UNIT_NORMAL_TOLERANCE), "outward unit normal, ENU frame")
    )
    offset_m: float = field(
        metadata=meta(Float(), "signed distance of the face from the origin, metres")
    )

    def check_semantics(self) -> None:
        norm = math.sqrt(sum(x * x for x in self.normal_enu))
        if abs(norm - 1.0) > UNIT_NORMAL_TOLERANCE:
            raise SemanticError("semantic", "normal_enu", f"must have unit length, got {norm}")


@dataclass(frozen=True, kw_only=True, slots=True)
class PolytopeGeometry(Record):
    """A convex polytope, the intersection of half-spaces (A p <= b, rows normalised)."""

    KIND: ClassVar[str | None] = "polytope"

    halfspaces: tuple[HalfSpace, ...] = field(
        metadata=meta(
            Array(Nested(HalfSpace), min_items=3, max_items=MAX_HALFSPACES),
            "faces; at least dimension + 1",
        )
    )

    def check_semantics(self) -> None:
        dim = len(self.halfspaces[0].normal_enu)
        if len(self.halfspaces) < dim + 1:
            raise SemanticError(
                "semantic", "halfspaces", f"a {dim}D polytope needs at least {dim + 1} faces"
            )

    @classmethod
    def from_ab(cls, a: Any, b: Any) -> PolytopeGeometry:
        """From A (m × d) and b (m): each row is scaled to a unit normal."""
        rows, offsets = _rows(a), _rows(b)
        if len(rows) != len(offsets):
            raise SemanticError(
                "semantic", "halfspaces", f"A has {len(rows)} rows, b {len(offsets)}"
            )
        faces = []
        for row, offset in zip(rows, offsets, strict=True):
            norm = math.sqrt(sum(float(x) ** 2 for x in row))
            if not norm > 0.0:
                raise SemanticError("semantic", "halfspaces", "a row of A is zero")
            faces.append(
                HalfSpace(
                    normal_enu=tuple(float(x) / norm for x in row),
                    offset_m=float(offset) / norm,
                )
            )
        return cls(halfspaces=tuple(faces))


Geometry = BoxGeometry | PolytopeGeometry


@dataclass(frozen=True, kw_only=True, slots=True)
class ObstacleDiscovered(Message):
    """An obstacle not in the scenario: reported by a UAV, or re-published by the leader
    into its obstacle map."""

    SCHEMA_NAME: ClassVar[str] = "skein.ObstacleDiscovered"

    reporter_id: str = field(
        metadata=meta(Str(), "UAV that saw it, or the leader when it re-publishes it")
    )
    obstacle_id: str = field(metadata=meta(Str(), "id of the obstacle, unique in the mission"))
    obstacle_map_version: int = field(
        metadata=meta(
            Int(),
            "from a UAV: the map version it held; from the leader: the version adding it",
        )
    )
    stamp_ns: int = _stamp()
    geometry: BoxGeometry | PolytopeGeometry = field(
        metadata=meta(TaggedUnion((BoxGeometry, PolytopeGeometry)), "shape, ENU frame, metres")
    )


# --- agent status -------------------------------------------------------------------

#: Most reasons one status lists its refusals under.
MAX_REASONS = 64


@dataclass(frozen=True, kw_only=True, slots=True)
class RejectionCount(Record):
    """How many messages an agent refused for one reason (agent.trust.Rejection)."""

    reason: str = field(metadata=meta(Str(), "why: a reason of agent.trust, e.g. not_leader"))
    count: int = field(metadata=meta(Int(), "messages refused for it so far"))


@dataclass(frozen=True, kw_only=True, slots=True)
class AgentStatus(Message):
    """An agent's health and counters, published at about 1 Hz."""

    SCHEMA_NAME: ClassVar[str] = "skein.AgentStatus"
    SCHEMA_VERSION: ClassVar[int] = 4

    uav_id: str = field(metadata=meta(Str(), "UAV id"))
    stamp_ns: int = _stamp()
    mode: AgentMode = field(metadata=meta(Choice(AgentMode), "what the agent is doing"))
    mission_epoch: int = _epoch("epoch of the assignment it flies; 0 before any assignment")
    plan_step: int = field(metadata=meta(Int(), "planning steps done so far"))
    last_plan_status: PlanStatus | None = field(
        metadata=meta(
            Nullable(Choice(PlanStatus)), "resort of the latest plan; null before the first"
        )
    )
    last_solve_s: float | None = field(
        metadata=meta(
            Nullable(Float(minimum=0.0, maximum=MAX_DURATION_S)),
            "wall time of the latest solve, seconds; null before the first",
        )
    )
    max_solve_s: float | None = field(
        metadata=meta(
            Nullable(Float(minimum=0.0, maximum=MAX_DURATION_S)),
            "longest solve so far, seconds; null before the first",
        )
    )
    max_setpoint_gap_s: float | None = field(
        metadata=meta(
            Nullable(Float(minimum=0.0, maximum=MAX_DURATION_S)),
            "longest gap between two setpoints sent to the autopilot, seconds; null before two",
        )
    )
    fallback_count: int = field(metadata=meta(Int(), "plans that were not optimal MILP solutions"))
    consecutive_overruns: int = field(
        metadata=meta(Int(), "planning steps in a row that missed their budget")
    )
    dropped_message_count: int = field(
        metadata=meta(Int(), "malformed or wrong-schema messages dropped")
    )
    detail: str = field(
        metadata=meta(
            Str(id_rule=False, max_length=256), "free text on the current mode; empty when none"
        )
    )
    recording: RecordingState = field(
        default=RecordingState.OFF,
        metadata=meta(Choice(RecordingState), "state of the agent's flight recording"),
    )
    recording_write_errors: int = field(
        default=0,
        metadata=meta(Int(), "writes of the recording the disk refused so far (each retried)"),
    )
    foreign_commands: int = field(
        default=0,
        metadata=meta(
            Int(),
            "commands and setpoints the autopilot refused from a system that is not its "
            "ground station or this agent (a second commander on the MAVLink link)",
        ),
    )
    rejected_by_reason: tuple[RejectionCount, ...] = field(
        default=(),
        metadata=meta(
            Array(Nested(RejectionCount), max_items=MAX_REASONS),
            "well-formed messages refused by the trust rules (and handler errors), by reason",
        ),
    )

    def check_semantics(self) -> None:
        unique([r.reason for r in self.rejected_by_reason], "rejected_by_reason", "reason")


# --- the operator's lifecycle ------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class OperatorCommand(Message):
    """An operator's command (`skein ctl`) to the leader, which relays it as FlightOrders.
    Only the operator's (and the leader's) certificate may write its key."""

    SCHEMA_NAME: ClassVar[str] = "skein.OperatorCommand"

    operator_id: str = field(metadata=meta(Str(), "who commands (the operator's id)"))
    command_id: int = field(
        metadata=meta(Int(), "the operator's number for it, increasing; the ack carries it")
    )
    action: ControlAction = field(metadata=meta(Choice(ControlAction), "what to do"))
    uav_id: str | None = field(
        default=None,
        metadata=meta(Nullable(Str()), "the one UAV it is for; null: the whole swarm"),
    )
    stamp_ns: int = _stamp()

    def check_semantics(self) -> None:
        if self.action is ControlAction.RELEASE and self.uav_id is None:
            raise SemanticError("semantic", "uav_id", "release needs the UAV to hand back")


@dataclass(frozen=True, kw_only=True, slots=True)
class CommandAck(Message):
    """The leader's answer to an OperatorCommand: accepted or refused at once, then
    applied (or timed out) once the UAVs it concerns report its orders."""

    SCHEMA_NAME: ClassVar[str] = "skein.CommandAck"

    leader_id: str = field(metadata=meta(Str(), "id of the leader that answers"))
    operator_id: str = field(metadata=meta(Str(), "operator of the command"))
    command_id: int = field(metadata=meta(Int(), "the command's command_id"))
    action: ControlAction = field(metadata=meta(Choice(ControlAction), "the command's action"))
    uav_id: str | None = field(
        default=None, metadata=meta(Nullable(Str()), "the command's UAV; null: the swarm")
    )
    result: AckResult = field(metadata=meta(Choice(AckResult), "what became of it"))
    detail: str = field(
        default="",
        metadata=meta(Str(id_rule=False, max_length=256), "why, for a refusal; else empty"),
    )
    applied_uav_ids: tuple[str, ...] = field(
        default=(),
        metadata=meta(Array(Str(), max_items=MAX_VISITORS),
                      "UAVs that report the command's order in their state so far"),
    )
    stamp_ns: int = _stamp()

    def check_semantics(self) -> None:
        unique(self.applied_uav_ids, "applied_uav_ids", "UAV id")


@dataclass(frozen=True, kw_only=True, slots=True)
class FlightOrder(Message):
    """The leader's standing order to one agent: the lifecycle phase it must be in, re-sent
    at 1 Hz like the assignment. An agent applies an order whose `order_seq` is above the
    last it applied, from its leader only."""

    SCHEMA_NAME: ClassVar[str] = "skein.FlightOrder"

    leader_id: str = field(metadata=meta(Str(), "id of the leader that issued it"))
    uav_id: str = field(metadata=meta(Str(), "UAV it is for"))
    order_seq: int = field(
        metadata=meta(Int(), "increases with every change of any UAV's order; a restarted "
                             "leader continues above the highest it finds")
    )
    phase: FlightPhase = field(metadata=meta(Choice(FlightPhase), "what to do"))
    release_seq: int = field(
        default=0,
        metadata=meta(Int(), "releases of this UAV by the operator so far: one above the "
                             "count at a hand-over gives control back to the agent"),
    )
    stamp_ns: int = _stamp()


#: Every top-level message type by schema name: the codec's and the recorder's registry.
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.SCHEMA_NAME: cls
    for cls in (
        Assignment,
        UavState,
        PlannedHorizon,
        WaypointVisited,
        ObstacleDiscovered,
        AgentStatus,
        OperatorCommand,
        CommandAck,
        FlightOrder,
    )
}


def message_type(schema_name: str) -> type[Message]:
    """The message class for a schema name such as "skein.UavState" (KeyError if none)."""
    return MESSAGE_TYPES[schema_name]


__all__ = [
    "INT64_MAX",
    "MAX_FLIGHT_TIME_S",
    "MAX_VISITED",
    "MAX_VISITORS",
    "MAX_WAYPOINTS",
    "MESSAGE_TYPES",
    "AckResult",
    "AgentMode",
    "AgentStatus",
    "AssignedWaypoint",
    "Assignment",
    "BoxGeometry",
    "Command",
    "CommandAck",
    "ControlAction",
    "FlightOrder",
    "FlightPhase",
    "Geometry",
    "HalfSpace",
    "HorizonPoint",
    "Message",
    "ObstacleDiscovered",
    "OperatorCommand",
    "PlanStatus",
    "PlannedHorizon",
    "PolytopeGeometry",
    "RecordingState",
    "RejectionCount",
    "UavState",
    "UavVisits",
    "WaypointVisited",
    "group_visits",
    "message_type",
    "visit_pairs",
]
