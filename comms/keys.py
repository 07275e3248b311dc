"""Zenoh key expressions of a swarm, as named builders, patterns and a parser.

Every key lives under `skein/<swarm>/`:

| key                                      | message            | sent by      |
|------------------------------------------|--------------------|--------------|
| `skein/<swarm>/uav/<uav_id>/state`       | UavState           | agent        |
| `skein/<swarm>/uav/<uav_id>/plan`        | PlannedHorizon     | agent        |
| `skein/<swarm>/uav/<uav_id>/visit`       | WaypointVisited    | agent        |
| `skein/<swarm>/uav/<uav_id>/status`      | AgentStatus        | agent        |
| `skein/<swarm>/uav/<uav_id>/obstacle`    | ObstacleDiscovered | agent        |
| `skein/<swarm>/leader/assignment/<uav_id>` | Assignment       | leader       |
| `skein/<swarm>/leader/obstacles`         | ObstacleDiscovered | leader       |
| `skein/<swarm>/leader/order/<uav_id>`    | FlightOrder        | leader       |
| `skein/<swarm>/leader/ack`               | CommandAck         | leader       |
| `skein/<swarm>/operator/command`         | OperatorCommand    | operator (`skein ctl`) |
| `skein/<swarm>/alive/uav/<uav_id>`       | liveliness token   | agent        |
| `skein/<swarm>/alive/leader`             | liveliness token   | leader       |

Ids follow `fields.ID_PATTERN`, so a key never holds `*`, `$`, `?`, `#`, whitespace or
an extra `/`. Keeping each sender under its own id also lets access control give every
UAV's certificate the right to write under its own keys only.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from comms.fields import ID_PATTERN, is_valid_id
from comms.messages import (
    AgentStatus,
    Assignment,
    CommandAck,
    FlightOrder,
    Message,
    ObstacleDiscovered,
    OperatorCommand,
    PlannedHorizon,
    UavState,
    WaypointVisited,
)

ROOT = "skein"


class KeyExprError(ValueError):
    """A key or an id does not fit the swarm's key layout."""


class KeyKind(Enum):
    """What a key of the swarm carries: (message type or None for liveliness, leaf)."""

    UAV_STATE = (UavState, "state")
    UAV_PLAN = (PlannedHorizon, "plan")
    UAV_VISIT = (WaypointVisited, "visit")
    UAV_STATUS = (AgentStatus, "status")
    UAV_OBSTACLE = (ObstacleDiscovered, "obstacle")
    ASSIGNMENT = (Assignment, "assignment")
    OBSTACLE_MAP = (ObstacleDiscovered, "obstacles")
    FLIGHT_ORDER = (FlightOrder, "order")
    COMMAND_ACK = (CommandAck, "ack")
    OPERATOR_COMMAND = (OperatorCommand, "command")
    ALIVE_UAV = (None, "uav")
    ALIVE_LEADER = (None, "leader")

    @property
    def message_type(self) -> type[Message] | None:
        """The message a data key carries; None for a liveliness key."""
        kind: type[Message] | None = self.value[0]
        return kind

    @property
    def leaf(self) -> str:
        leaf: str = self.value[1]
        return leaf


_UAV_TOPICS = {kind.leaf: kind for kind in KeyKind if kind.name.startswith("UAV_")}
# The per-UAV key each agent message goes to by default.
_DEFAULT_KIND: dict[type[Message], KeyKind] = {
    kind.message_type: kind for kind in _UAV_TOPICS.values() if kind.message_type is not None
}


def validate_id(value: object, what: str = "id") -> str:
    """Return `value` if it is a valid id, else raise KeyExprError naming `what`."""
    if not is_valid_id(value):
        raise KeyExprError(
            f"{what} must match {ID_PATTERN} (letters, digits, '_', '.', '-'; "
            f"at most 64; no '*', '$', '/', whitespace), got {value!r}"
        )
    return str(value)


@dataclass(frozen=True)
class KeyInfo:
    """A parsed key: its swarm, kind, and the UAV it belongs to (None for leader keys)."""

    swarm: str
    kind: KeyKind
    uav_id: str | None = None

    @property
    def message_type(self) -> type[Message] | None:
        return self.kind.message_type


def parse_key(key: str) -> KeyInfo:
    """Parse a concrete key of the layout above; raise KeyExprError for anything else."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        raise KeyExprError(f"not a {ROOT}/<swarm>/... key: {key!r}")
    swarm, group, rest = parts[1], parts[2], parts[3:]
    if not is_valid_id(swarm):
        raise KeyExprError(f"bad swarm id in key {key!r}")
    if group == "uav" and len(rest) == 2 and rest[1] in _UAV_TOPICS and is_valid_id(rest[0]):
        return KeyInfo(swarm, _UAV_TOPICS[rest[1]], rest[0])
    if group == "leader":
        if len(rest) == 2 and rest[0] == "assignment" and is_valid_id(rest[1]):
            return KeyInfo(swarm, KeyKind.ASSIGNMENT, rest[1])
        if rest == ["obstacles"]:
            return KeyInfo(swarm, KeyKind.OBSTACLE_MAP)
        if len(rest) == 2 and rest[0] == "order" and is_valid_id(rest[1]):
            return KeyInfo(swarm, KeyKind.FLIGHT_ORDER, rest[1])
        if rest == ["ack"]:
            return KeyInfo(swarm, KeyKind.COMMAND_ACK)
    if group == "operator" and rest == ["command"]:
        return KeyInfo(swarm, KeyKind.OPERATOR_COMMAND)
    if group == "alive":
        if len(rest) == 2 and rest[0] == "uav" and is_valid_id(rest[1]):
            return KeyInfo(swarm, KeyKind.ALIVE_UAV, rest[1])
        if rest == ["leader"]:
            return KeyInfo(swarm, KeyKind.ALIVE_LEADER)
    raise KeyExprError(f"not a key of the swarm layout: {key!r}")


@dataclass(frozen=True)
class SwarmKeys:
    """Key builders and subscription patterns of one swarm."""

    swarm: str

    def __post_init__(self) -> None:
        validate_id(self.swarm, "swarm id")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.swarm}"

    # concrete keys

    def uav(self, kind: KeyKind, uav_id: str) -> str:
        """The key of one of a UAV's own topics (kind UAV_*)."""
        if kind not in _UAV_TOPICS.values():
            raise KeyExprError(f"{kind.name} is not a per-UAV topic")
        return f"{self.prefix}/uav/{validate_id(uav_id, 'uav id')}/{kind.leaf}"

    def uav_state(self, uav_id: str) -> str:
        return self.uav(KeyKind.UAV_STATE, uav_id)

    def uav_plan(self, uav_id: str) -> str:
        return self.uav(KeyKind.UAV_PLAN, uav_id)

    def uav_visit(self, uav_id: str) -> str:
        return self.uav(KeyKind.UAV_VISIT, uav_id)

    def uav_status(self, uav_id: str) -> str:
        return self.uav(KeyKind.UAV_STATUS, uav_id)

    def uav_obstacle(self, uav_id: str) -> str:
        return self.uav(KeyKind.UAV_OBSTACLE, uav_id)

    def assignment(self, uav_id: str) -> str:
        return f"{self.prefix}/leader/assignment/{validate_id(uav_id, 'uav id')}"

    def obstacle_map(self) -> str:
        return f"{self.prefix}/leader/obstacles"

    def flight_order(self, uav_id: str) -> str:
        return f"{self.prefix}/leader/order/{validate_id(uav_id, 'uav id')}"

    def all_flight_orders(self) -> str:
        return f"{self.prefix}/leader/order/*"

    def command_ack(self) -> str:
        return f"{self.prefix}/leader/ack"

    def operator_command(self) -> str:
        return f"{self.prefix}/operator/command"

    def alive_uav(self, uav_id: str) -> str:
        return f"{self.prefix}/alive/uav/{validate_id(uav_id, 'uav id')}"

    def alive_leader(self) -> str:
        return f"{self.prefix}/alive/leader"

    def for_message(self, message: Message) -> str:
        """The default key of a message: its sender's own key. The leader's obstacle map
        (`obstacle_map()`) is the one key not chosen by default."""
        if isinstance(message, Assignment):
            return self.assignment(message.uav_id)
        if isinstance(message, FlightOrder):
            return self.flight_order(message.uav_id)
        if isinstance(message, CommandAck):
            return self.command_ack()
        if isinstance(message, OperatorCommand):
            return self.operator_command()
        kind = _DEFAULT_KIND.get(type(message))
        if kind is None:
            raise KeyExprError(f"no key for {type(message).__name__}")
        return self.uav(kind, sender_id(message))

    # patterns

    def all_uavs(self, kind: KeyKind) -> str:
        """Pattern matching one topic of every UAV, e.g. `skein/s/uav/*/state`."""
        if kind not in _UAV_TOPICS.values():
            raise KeyExprError(f"{kind.name} is not a per-UAV topic")
        return f"{self.prefix}/uav/*/{kind.leaf}"

    def all_of_uav(self, uav_id: str) -> str:
        """Pattern matching every topic of one UAV."""
        return f"{self.prefix}/uav/{validate_id(uav_id, 'uav id')}/*"

    def all_assignments(self) -> str:
        return f"{self.prefix}/leader/assignment/*"

    def alive_all(self) -> str:
        """Liveliness pattern for the leader and every UAV."""
        return f"{self.prefix}/alive/**"

    def alive_uavs(self) -> str:
        return f"{self.prefix}/alive/uav/*"

    def everything(self) -> str:
        """Every key of the swarm (a recorder's subscription)."""
        return f"{self.prefix}/**"


def sender_id(message: Message) -> str:
    """The id that a message's key must carry: `reporter_id` for an obstacle, `leader_id`
    for an ack, `operator_id` for an operator's command, else `uav_id`."""
    if isinstance(message, ObstacleDiscovered):
        return message.reporter_id
    if isinstance(message, CommandAck):
        return message.leader_id
    if isinstance(message, OperatorCommand):
        return message.operator_id
    return str(message.uav_id)  # type: ignore[attr-defined]


__all__ = [
    "ROOT",
    "KeyExprError",
    "KeyInfo",
    "KeyKind",
    "SwarmKeys",
    "parse_key",
    "sender_id",
    "validate_id",
]
