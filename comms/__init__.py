"""Swarm communication: message types and their strict codec, zenoh keys, sessions.

- `comms.messages`: the frozen message dataclasses (units and frames in field names).
- `comms.codec`: `encode`, `decode_or_raise`, and the counting `Decoder`.
- `comms.schema`: `schema_for(type)` JSON Schema (draft 2020-12); files in `comms/schemas/`.
- `comms.keys`: `SwarmKeys`, `parse_key`.
- `comms.config`, `comms.session`, `comms.liveliness`, `comms.bridge`: zenoh sessions
  from config files or for loopback, publishing, asyncio subscriptions, liveliness.

Importing `comms` itself loads only the pure parts (no zenoh session code).
"""

from comms.codec import (
    MAX_PAYLOAD_BYTES,
    CodecError,
    Decoder,
    DropReason,
    DropStats,
    PayloadError,
    SchemaError,
    SemanticError,
    decode_or_raise,
    encode,
    from_json_obj,
    to_json_obj,
)
from comms.keys import KeyExprError, KeyInfo, KeyKind, SwarmKeys, parse_key, validate_id
from comms.messages import (
    MESSAGE_TYPES,
    AgentMode,
    AgentStatus,
    AssignedWaypoint,
    Assignment,
    BoxGeometry,
    Command,
    HalfSpace,
    HorizonPoint,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    PolytopeGeometry,
    UavState,
    WaypointVisited,
    message_type,
)
from comms.schema import schema_for

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "MESSAGE_TYPES",
    "AgentMode",
    "AgentStatus",
    "AssignedWaypoint",
    "Assignment",
    "BoxGeometry",
    "CodecError",
    "Command",
    "Decoder",
    "DropReason",
    "DropStats",
    "HalfSpace",
    "HorizonPoint",
    "KeyExprError",
    "KeyInfo",
    "KeyKind",
    "Message",
    "ObstacleDiscovered",
    "PayloadError",
    "PlanStatus",
    "PlannedHorizon",
    "PolytopeGeometry",
    "SchemaError",
    "SemanticError",
    "SwarmKeys",
    "UavState",
    "WaypointVisited",
    "decode_or_raise",
    "encode",
    "from_json_obj",
    "message_type",
    "parse_key",
    "schema_for",
    "to_json_obj",
    "validate_id",
]
