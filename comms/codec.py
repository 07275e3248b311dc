"""The one wire codec: messages to compact JSON bytes and back, strictly.

Wire form: one UTF-8 (in fact ASCII) JSON object, no whitespace, keys in field order,
the envelope first: `{"schema":"skein.UavState","version":1,"uav_id":...}`.

Decoding refuses, with a `CodecError` whose `reason` is one of `DropReason`:
payloads over `MAX_PAYLOAD_BYTES`, bytes that are not UTF-8, text that is not exactly one
JSON value, duplicate object keys, `NaN`/`Infinity` tokens and numbers that overflow to
infinity, a non-object, an unknown or unexpected schema name, another version, missing
or unknown fields, wrong types, lengths or ranges, vectors of mixed dimension, and the
cross-field rules of each message (`SemanticError`).

In a running system use `Decoder`: it never raises, returns None for a refused payload
and counts it per key, per expected type and per reason.
"""

from __future__ import annotations

import json
import math
import threading
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, TypeVar

from comms.fields import (
    CodecError,
    Const,
    Ctx,
    PayloadError,
    SchemaError,
    SemanticError,
    record_from_mapping,
    record_to_json,
)
from comms.keys import KeyExprError, parse_key, sender_id
from comms.messages import MESSAGE_TYPES, Message

#: Largest payload decoded, bytes. The largest valid message (a UavState at every limit,
#: known visits included) is about 0.65 MB.
MAX_PAYLOAD_BYTES = 1 << 20

_ENVELOPE = frozenset({"schema", "version"})

M = TypeVar("M", bound=Message)


class DropReason(StrEnum):
    """Why a payload was dropped (the `reason` of a CodecError, plus the key checks)."""

    TOO_LARGE = "too_large"
    NOT_UTF8 = "not_utf8"
    BAD_JSON = "bad_json"
    NON_FINITE = "non_finite"
    NOT_OBJECT = "not_object"
    WRONG_SCHEMA = "wrong_schema"
    BAD_VERSION = "bad_version"
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    BAD_TYPE = "bad_type"
    BAD_LENGTH = "bad_length"
    OUT_OF_RANGE = "out_of_range"
    BAD_VALUE = "bad_value"
    SEMANTIC = "semantic"
    UNKNOWN_KEY = "unknown_key"  # the key is not a data key of the swarm layout
    KEY_MISMATCH = "key_mismatch"  # the message's uav_id / reporter_id is not the key's


# --- encoding -----------------------------------------------------------------------


def to_json_obj(message: Message) -> dict[str, Any]:
    """The wire document of a message as Python objects (dict, list, str, int, float, None)."""
    return {
        "schema": message.SCHEMA_NAME,
        "version": message.SCHEMA_VERSION,
        **record_to_json(message),
    }


def encode(message: Message) -> bytes:
    """Compact JSON bytes of a message. Deterministic: equal messages give equal bytes."""
    if not isinstance(message, Message):
        raise TypeError(f"not a message: {type(message).__name__}")
    text = json.dumps(
        to_json_obj(message), separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return text.encode("ascii")


# --- decoding -----------------------------------------------------------------------


def _reject_constant(token: str) -> float:
    raise PayloadError(DropReason.NON_FINITE, "", f"{token} is not a finite number")


def _parse_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise PayloadError(DropReason.NON_FINITE, "", f"{text} overflows to infinity")
    return value


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj: dict[str, Any] = {}
    for key, value in pairs:
        if key in obj:
            raise PayloadError(DropReason.BAD_JSON, key, "appears twice in one object")
        obj[key] = value
    return obj


def parse_json(payload: bytes | bytearray | memoryview, max_bytes: int = MAX_PAYLOAD_BYTES) -> Any:
    """Strictly parse one JSON value from UTF-8 bytes; raise PayloadError otherwise."""
    if len(payload) > max_bytes:
        raise PayloadError(
            DropReason.TOO_LARGE, "", f"payload of {len(payload)} bytes exceeds {max_bytes}"
        )
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError as error:
        raise PayloadError(DropReason.NOT_UTF8, "", f"not UTF-8: {error.reason}") from None
    try:
        return json.loads(
            text,
            parse_constant=_reject_constant,
            parse_float=_parse_float,
            object_pairs_hook=_no_duplicates,
        )
    except CodecError:
        raise
    except RecursionError:
        raise PayloadError(DropReason.BAD_JSON, "", "nested too deeply") from None
    except ValueError as error:  # JSONDecodeError, and ints of more than 4300 digits
        raise PayloadError(DropReason.BAD_JSON, "", f"not JSON: {error}") from None


def from_json_obj(document: object, expected: type[M] | None = None) -> M | Message:
    """Validate a parsed wire document and build its message; raise CodecError.

    With `expected`, the document's schema name must be that type's.
    """
    if not isinstance(document, Mapping):
        raise PayloadError(
            DropReason.NOT_OBJECT, "", f"must be a JSON object, got {type(document).__name__}"
        )
    name = document.get("schema")
    if not isinstance(name, str) or name not in MESSAGE_TYPES:
        raise SchemaError(DropReason.WRONG_SCHEMA, "schema", f"unknown message type {name!r}")
    cls = MESSAGE_TYPES[name]
    if expected is not None and cls is not expected:
        raise SchemaError(
            DropReason.WRONG_SCHEMA, "schema", f"expected {expected.SCHEMA_NAME}, got {name}"
        )
    ctx = Ctx()
    if "version" not in document:
        raise SchemaError(DropReason.MISSING_FIELD, "version", "is required")
    Const(cls.SCHEMA_VERSION).coerce(document["version"], "version", ctx)
    message = record_from_mapping(cls, document, "", ctx, _ENVELOPE)
    ctx.check_pending()
    return message  # type: ignore[return-value]


def decode_or_raise(
    payload: bytes | bytearray | memoryview,
    expected: type[M] | None = None,
    *,
    max_payload_bytes: int = MAX_PAYLOAD_BYTES,
) -> Message:
    """Decode one payload or raise CodecError (a ValueError) saying why. For tests and
    tools; a running loop uses `Decoder`, which never raises."""
    return from_json_obj(parse_json(payload, max_payload_bytes), expected)


# --- the counting decoder -----------------------------------------------------------


@dataclass(frozen=True)
class DropStats:
    """A snapshot of a Decoder's counters."""

    decoded: int
    dropped: int
    by_key: Mapping[str, int] = field(default_factory=dict)
    by_type: Mapping[str, int] = field(default_factory=dict)
    by_reason: Mapping[str, int] = field(default_factory=dict)
    last_error: str | None = None


class Decoder:
    """Decodes payloads received on swarm keys; never raises on bad input.

    A refused payload returns None and is counted (per key, per expected type, per
    reason). Thread-safe: zenoh calls subscribers from its own threads.

    `prescreen(key, document)`, if given, sees each parsed JSON object before it is
    validated and built: False drops it (cheaply; the prescreen counts it itself, e.g.
    by the trust rules of agent.trust).
    """

    def __init__(self, *, swarm: str | None = None, max_payload_bytes: int = MAX_PAYLOAD_BYTES,
                 prescreen: Callable[[str, Mapping[str, Any]], bool] | None = None):
        self.swarm = swarm
        self.max_payload_bytes = max_payload_bytes
        self.prescreen = prescreen
        self.prescreened = 0
        self._lock = threading.Lock()
        self._decoded = 0
        self._by_key: Counter[str] = Counter()
        self._by_type: Counter[str] = Counter()
        self._by_reason: Counter[str] = Counter()
        self._last_error: str | None = None

    def decode(self, key: str, payload: bytes | bytearray | memoryview) -> Message | None:
        """The message on `key`, or None (counted) if the key or the payload is refused.

        The key decides the expected type (e.g. `.../uav/u1/state` → UavState) and the
        message's `uav_id` (`reporter_id` for an obstacle report) must be the key's.
        """
        key = str(key)
        try:
            info = parse_key(key)
        except KeyExprError as error:
            self.count_drop(key, "unknown", DropReason.UNKNOWN_KEY, str(error))
            return None
        expected = info.message_type
        if expected is None or (self.swarm is not None and info.swarm != self.swarm):
            self.count_drop(key, "unknown", DropReason.UNKNOWN_KEY, f"not a data key: {key}")
            return None
        try:
            document = parse_json(payload, self.max_payload_bytes)
            if self.prescreen is not None and isinstance(document, Mapping) and \
                    not self.prescreen(key, document):
                with self._lock:
                    self.prescreened += 1
                return None
            message = from_json_obj(document, expected)
            if info.uav_id is not None and sender_id(message) != info.uav_id:
                raise SchemaError(
                    DropReason.KEY_MISMATCH,
                    "",
                    f"message from {sender_id(message)!r} on the key of {info.uav_id!r}",
                )
        except CodecError as error:
            self.count_drop(key, expected.SCHEMA_NAME, error.reason, str(error))
            return None
        self._count_decoded()
        return message

    def decode_as(
        self, expected: type[M], payload: bytes | bytearray | memoryview, *, key: str = ""
    ) -> M | None:
        """Decode a payload that must be of type `expected`; None (counted) if refused."""
        try:
            message = self._parse(expected, payload)
        except CodecError as error:
            self.count_drop(key, expected.SCHEMA_NAME, error.reason, str(error))
            return None
        self._count_decoded()
        return message  # type: ignore[return-value]

    def _parse(self, expected: type[Message], payload: bytes | bytearray | memoryview) -> Message:
        return from_json_obj(parse_json(payload, self.max_payload_bytes), expected)

    def _count_decoded(self) -> None:
        with self._lock:
            self._decoded += 1

    def count_drop(self, key: str, type_name: str, reason: str, detail: str = "") -> None:
        """Count one dropped payload (also used for samples refused before decoding)."""
        with self._lock:
            self._by_key[key] += 1
            self._by_type[type_name] += 1
            self._by_reason[str(reason)] += 1
            self._last_error = f"{key}: {reason}: {detail}" if detail else f"{key}: {reason}"

    @property
    def dropped(self) -> int:
        with self._lock:
            return sum(self._by_key.values())

    @property
    def decoded(self) -> int:
        with self._lock:
            return self._decoded

    @property
    def dropped_by_key(self) -> dict[str, int]:
        with self._lock:
            return dict(self._by_key)

    @property
    def dropped_by_type(self) -> dict[str, int]:
        with self._lock:
            return dict(self._by_type)

    @property
    def dropped_by_reason(self) -> dict[str, int]:
        with self._lock:
            return dict(self._by_reason)

    def stats(self) -> DropStats:
        with self._lock:
            return DropStats(
                decoded=self._decoded,
                dropped=sum(self._by_key.values()),
                by_key=dict(self._by_key),
                by_type=dict(self._by_type),
                by_reason=dict(self._by_reason),
                last_error=self._last_error,
            )


__all__ = [
    "MAX_PAYLOAD_BYTES",
    "CodecError",
    "Decoder",
    "DropReason",
    "DropStats",
    "PayloadError",
    "SchemaError",
    "SemanticError",
    "decode_or_raise",
    "encode",
    "from_json_obj",
    "parse_json",
    "to_json_obj",
]
