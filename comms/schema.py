"""JSON Schema (draft 2020-12) of every message, generated from the message types.

The MCAP recorder registers these with `encoding="jsonschema"` and the wire bytes as
`message_encoding="json"`: the wire form is exactly the document these schemas describe.
Copies live in `comms/schemas/<name>.json`; regenerate them with

    python -m comms.gen_schemas --write

and a test checks that they match the code.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from comms.fields import DIMENSIONS, record_dim_schema, record_schema
from comms.messages import MESSAGE_TYPES, Message

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_DIR = Path(__file__).with_name("schemas")


def schema_for(message_type: type[Message]) -> dict[str, Any]:
    """The JSON Schema of one message type's wire form (a fresh dict each call)."""
    body = record_schema(message_type)
    properties = {
        "schema": {
            "description": "message type name",
            "type": "string",
            "const": message_type.SCHEMA_NAME,
        },
        "version": {
            "description": "message schema version",
            "type": "integer",
            "const": message_type.SCHEMA_VERSION,
        },
        **body["properties"],
    }
    schema: dict[str, Any] = {
        "$schema": JSON_SCHEMA_DIALECT,
        "title": message_type.SCHEMA_NAME,
        "description": " ".join((message_type.__doc__ or "").split()),
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }
    variants = [record_dim_schema(message_type, dim) for dim in DIMENSIONS]
    if all(v is not None for v in variants):
        # All the message's vectors have one length: 2 for all or 3 for all.
        schema["anyOf"] = variants
    return schema


def schema_text(message_type: type[Message]) -> str:
    """The schema as stored in comms/schemas: indented JSON, properties in field order."""
    return json.dumps(schema_for(message_type), indent=2) + "\n"


def schema_path(message_type: type[Message], directory: Path = SCHEMA_DIR) -> Path:
    return directory / f"{message_type.SCHEMA_NAME}.json"


def write_schemas(directory: Path = SCHEMA_DIR) -> list[Path]:
    """Write every message's schema file; returns the paths written."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for message_type in MESSAGE_TYPES.values():
        path = schema_path(message_type, directory)
        path.write_text(schema_text(message_type), encoding="utf-8")
        written.append(path)
    return written


def stale_schemas(directory: Path = SCHEMA_DIR) -> list[Path]:
    """Schema files missing or different from what the code generates."""
    stale = []
    for message_type in MESSAGE_TYPES.values():
        path = schema_path(message_type, directory)
        if not path.is_file() or path.read_text(encoding="utf-8") != schema_text(message_type):
            stale.append(path)
    return stale
