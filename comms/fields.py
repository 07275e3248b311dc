"""Field specifications shared by message validation and JSON Schema generation.

Every message field carries one `Spec`. The same spec object

- normalises and checks a value (`coerce`), both when a message is built in Python and
  when a decoded JSON document is turned into a message, so one rule set guards both;
- renders itself as JSON Schema draft 2020-12 (`schema`), so the schema files and the
  hand validation cannot drift apart (tests check they accept exactly the same documents).

Positions and velocities have 2 or 3 components (the scenario's dimension). All the
vectors of one message must have the same length: `Ctx` carries the first length seen,
and `dim_schema` renders the same rule as an `anyOf` over the two dimensions.

Rules the JSON Schema cannot express (unique ids, box corners in order, unit normals)
are checked by each record's `check_semantics` and raise `SemanticError`.
"""

from __future__ import annotations

import functools
import math
import numbers
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar, cast

# Ids (swarm, UAV, leader, waypoint, obstacle) follow the scenario's rule, so that every
# scenario id is a valid key chunk.
from planner.fields import ID_MAX_LENGTH, ID_PATTERN, is_valid_id

_ID_RE = re.compile(ID_PATTERN)

INT64_MAX = 2**63 - 1
DIMENSIONS = (2, 3)

#: Coordinate bound for positions in the local ENU frame: 10,000 km each way.
POSITION_LIMIT_M = 1.0e7
#: Bound for velocity components.
VELOCITY_LIMIT_M_S = 1.0e3


class CodecError(ValueError):
    """A payload or message value is not acceptable. `reason` names the kind of fault."""

    def __init__(self, reason: str, path: str, detail: str) -> None:
        self.reason = reason
        self.path = path
        self.detail = detail
        super().__init__(f"{path}: {detail}" if path else detail)


class PayloadError(CodecError):
    """The bytes are not one acceptable JSON object (size, UTF-8, syntax, NaN, duplicates)."""


class SchemaError(CodecError):
    """The document breaks the message's JSON Schema (type, range, length, field set, tag)."""


class SemanticError(CodecError):
    """The document fits the schema but breaks a rule across fields (e.g. duplicate ids)."""


@dataclass
class Ctx:
    """Validation context of one document: the vector length (dimension) seen so far,
    and the records built from JSON whose cross-field rules are still to be checked
    (they run once the whole document is structurally valid, so that a document's
    verdict against the schema never depends on the order of its fields)."""

    dim: int | None = None
    pending: list[tuple[str, Record]] = field(default_factory=list)

    def check_pending(self) -> None:
        """Run the deferred `check_semantics` of every record built from JSON."""
        for path, record in self.pending:
            try:
                record.check_semantics()
            except SemanticError as error:
                raise SemanticError(error.reason, _join(path, error.path), error.detail) from None
        self.pending.clear()


def _type_name(value: object) -> str:
    return "null" if value is None else type(value).__name__


def _plain(value: object) -> object:
    """numpy arrays and scalars to Python lists and numbers; anything else unchanged."""
    tolist = getattr(value, "tolist", None)
    if tolist is not None and not isinstance(value, list | tuple | str | bytes):
        return tolist()
    return value


def _is_number(value: object) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


class Spec:
    """One field's rule. Subclasses implement `coerce`, `to_json`, `schema`."""

    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> Any:
        raise NotImplementedError

    def to_json(self, value: Any) -> Any:
        return value

    def schema(self) -> dict[str, Any]:
        raise NotImplementedError

    def dim_schema(self, dim: int) -> dict[str, Any] | None:
        """Schema fixing every vector inside this field to `dim` components, or None."""
        return None

    def _with_description(self, schema: dict[str, Any]) -> dict[str, Any]:
        if self.description:
            return {"description": self.description, **schema}
        return schema


@dataclass(frozen=True)
class Int(Spec):
    """A JSON integer in [minimum, maximum]. An integral float such as 3.0 is accepted
    (JSON Schema counts it as an integer) and becomes the int 3."""

    minimum: int = 0
    maximum: int = INT64_MAX
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> int:
        value = _plain(value)
        if isinstance(value, float) and value.is_integer():
            if not self.minimum <= value <= self.maximum:
                raise SchemaError("out_of_range", path, self._range_text(value))
            value = int(value)
        if not isinstance(value, numbers.Integral) or isinstance(value, bool):
            if isinstance(value, float) and not math.isfinite(value):
                raise SchemaError("non_finite", path, f"must be finite, got {value}")
            raise SchemaError("bad_type", path, f"must be an integer, got {_type_name(value)}")
        result = int(value)
        if not self.minimum <= result <= self.maximum:
            raise SchemaError("out_of_range", path, self._range_text(result))
        return result

    def _range_text(self, value: object) -> str:
        return f"must be in [{self.minimum}, {self.maximum}], got {value}"

    def schema(self) -> dict[str, Any]:
        return self._with_description(
            {"type": "integer", "minimum": self.minimum, "maximum": self.maximum}
        )


@dataclass(frozen=True)
class Const(Spec):
    """A fixed value (the envelope's schema name and version)."""

    value: str | int
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> str | int:
        if isinstance(self.value, int):
            got = Int(minimum=-INT64_MAX, maximum=INT64_MAX).coerce(value, path, ctx)
            if got != self.value:
                raise SchemaError("bad_version", path, f"must be {self.value}, got {got}")
            return got
        if value != self.value or not isinstance(value, str):
            raise SchemaError("wrong_schema", path, f"must be {self.value!r}, got {value!r}")
        return value

    def schema(self) -> dict[str, Any]:
        kind = "integer" if isinstance(self.value, int) else "string"
        return self._with_description({"type": kind, "const": self.value})


@dataclass(frozen=True)
class Float(Spec):
    """A finite JSON number in its range; ints are accepted and become floats."""

    minimum: float = -POSITION_LIMIT_M
    maximum: float = POSITION_LIMIT_M
    exclusive_minimum: bool = False
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> float:
        if type(value) is float and self._inside(value):  # the common case, fast (NaN fails)
            return value
        value = _plain(value)
        if not _is_number(value):
            raise SchemaError("bad_type", path, f"must be a number, got {_type_name(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise SchemaError("non_finite", path, f"must be finite, got {value}")
        number = cast("float | int", value)  # compared exactly: a huge int stays an int
        low_ok = number > self.minimum if self.exclusive_minimum else number >= self.minimum
        if not (low_ok and number <= self.maximum):
            low = "(" if self.exclusive_minimum else "["
            raise SchemaError(
                "out_of_range",
                path,
                f"must be in {low}{self.minimum}, {self.maximum}], got {value}",
            )
        return float(number)

    def _inside(self, value: float) -> bool:
        low_ok = value > self.minimum if self.exclusive_minimum else value >= self.minimum
        return low_ok and value <= self.maximum

    def schema(self) -> dict[str, Any]:
        low_key = "exclusiveMinimum" if self.exclusive_minimum else "minimum"
        return self._with_description(
            {"type": "number", low_key: self.minimum, "maximum": self.maximum}
        )


@dataclass(frozen=True)
class Str(Spec):
    """A string; with `id_rule` it must match `ID_PATTERN`."""

    id_rule: bool = True
    max_length: int = ID_MAX_LENGTH
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> str:
        if not isinstance(value, str):
            raise SchemaError("bad_type", path, f"must be a string, got {_type_name(value)}")
        if len(value) > self.max_length:
            raise SchemaError("bad_length", path, f"must have at most {self.max_length} characters")
        if self.id_rule and _ID_RE.search(value) is None:
            raise SchemaError(
                "bad_value",
                path,
                f"must be an id (letters, digits, '_', '.', '-'; first a letter or digit), "
                f"got {value!r}",
            )
        return value

    def schema(self) -> dict[str, Any]:
        schema: dict[str, Any] = {"type": "string", "maxLength": self.max_length}
        if self.id_rule:
            schema["pattern"] = ID_PATTERN
        return self._with_description(schema)


@dataclass(frozen=True)
class Choice(Spec):
    """One value of a string enum; decodes to the enum member."""

    enum: type[StrEnum]
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> StrEnum:
        if isinstance(value, self.enum):
            return value
        if not isinstance(value, str):
            raise SchemaError(
                "bad_type", path, f"must be one of {self._allowed()}, got {_type_name(value)}"
            )
        try:
            return self.enum(value)
        except ValueError:
            raise SchemaError(
                "bad_value", path, f"must be one of {self._allowed()}, got {value!r}"
            ) from None

    def _allowed(self) -> list[str]:  # only for the error text: not on every value
        return [member.value for member in self.enum]

    def to_json(self, value: Any) -> Any:
        return value.value

    def schema(self) -> dict[str, Any]:
        return self._with_description(
            {"type": "string", "enum": [member.value for member in self.enum]}
        )


@dataclass(frozen=True)
class Vector(Spec):
    """2 or 3 finite components in the ENU frame; all vectors of a record share one length."""

    limit: float = POSITION_LIMIT_M
    description: str = ""

    @functools.cached_property
    def _component(self) -> Float:
        return Float(minimum=-self.limit, maximum=self.limit)

    def coerce(self, value: object, path: str, ctx: Ctx) -> tuple[float, ...]:
        value = _plain(value)
        if not isinstance(value, list | tuple):
            raise SchemaError("bad_type", path, f"must be an array, got {_type_name(value)}")
        if len(value) not in DIMENSIONS:
            raise SchemaError("bad_length", path, f"must have 2 or 3 components, got {len(value)}")
        if ctx.dim is None:
            ctx.dim = len(value)
        elif len(value) != ctx.dim:
            raise SchemaError(
                "bad_length",
                path,
                f"has {len(value)} components but this message's vectors have {ctx.dim}",
            )
        component, limit = self._component, self.limit
        return tuple(
            x
            if type(x) is float and -limit <= x <= limit
            else component.coerce(x, f"{path}[{i}]", ctx)
            for i, x in enumerate(value)
        )

    def to_json(self, value: Any) -> Any:
        return list(value)

    def schema(self) -> dict[str, Any]:
        return self._with_description(
            {
                "type": "array",
                "items": self._component.schema(),
                "minItems": min(DIMENSIONS),
                "maxItems": max(DIMENSIONS),
            }
        )

    def dim_schema(self, dim: int) -> dict[str, Any] | None:
        return {"minItems": dim, "maxItems": dim}


@dataclass(frozen=True)
class Nullable(Spec):
    """`inner` or null (JSON) / None (Python): null means "unset", as each field says."""

    inner: Spec
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> Any:
        return None if value is None else self.inner.coerce(value, path, ctx)

    def to_json(self, value: Any) -> Any:
        return None if value is None else self.inner.to_json(value)

    def schema(self) -> dict[str, Any]:
        return self._with_description({"anyOf": [self.inner.schema(), {"type": "null"}]})

    def dim_schema(self, dim: int) -> dict[str, Any] | None:
        inner = self.inner.dim_schema(dim)
        return None if inner is None else {"anyOf": [inner, {"type": "null"}]}


@dataclass(frozen=True)
class Array(Spec):
    """A JSON array of `items`, kept as a tuple."""

    items: Spec
    min_items: int = 0
    max_items: int = 1024
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> tuple[Any, ...]:
        value = _plain(value)
        if not isinstance(value, list | tuple):
            raise SchemaError("bad_type", path, f"must be an array, got {_type_name(value)}")
        if not self.min_items <= len(value) <= self.max_items:
            raise SchemaError(
                "bad_length",
                path,
                f"must have {self.min_items} to {self.max_items} items, got {len(value)}",
            )
        return tuple(self.items.coerce(x, f"{path}[{i}]", ctx) for i, x in enumerate(value))

    def to_json(self, value: Any) -> Any:
        return [self.items.to_json(x) for x in value]

    def schema(self) -> dict[str, Any]:
        return self._with_description(
            {
                "type": "array",
                "items": self.items.schema(),
                "minItems": self.min_items,
                "maxItems": self.max_items,
            }
        )

    def dim_schema(self, dim: int) -> dict[str, Any] | None:
        inner = self.items.dim_schema(dim)
        return None if inner is None else {"items": inner}


def meta(rule: Spec, description: str = "") -> dict[str, Any]:
    """Metadata of a record's dataclass field: `field(metadata=meta(rule, "... metres"))`.
    The description, with units, goes into the JSON Schema."""
    return {"spec": rule, "description": description}


_SPECS: dict[type, tuple[tuple[str, Spec, str], ...]] = {}  # memo of record_specs
_NAMES: dict[tuple[type, frozenset[str]], frozenset[str]] = {}  # memo: field names + skip


def record_specs(cls: type) -> tuple[tuple[str, Spec, str], ...]:
    """(name, spec, description) of every field of a record class, in order."""
    found = _SPECS.get(cls)
    if found is None:
        found = tuple((f.name, f.metadata["spec"], f.metadata["description"]) for f in fields(cls))
        _SPECS[cls] = found
    return found


class Record:
    """Base of the frozen message dataclasses: validates and normalises on construction.

    Values are normalised in place: lists and numpy arrays become tuples of floats, ints
    in float fields become floats, strings in enum fields become enum members.
    """

    __slots__ = ()

    #: For a member of a tagged union: the value of its `kind` property.
    KIND: ClassVar[str | None] = None

    def __post_init__(self) -> None:
        ctx = Ctx()
        normalise_record(self, "", ctx)
        ctx.check_pending()  # records given as dicts inside this one
        self.check_semantics()

    def check_semantics(self) -> None:
        """Cross-field rules beyond the JSON Schema; raise `SemanticError`."""


def normalise_record(record: Record, path: str, ctx: Ctx) -> None:
    """Coerce every field of an existing record in place (it is frozen: bypass setattr)."""
    for name, rule, _ in record_specs(type(record)):
        value = rule.coerce(getattr(record, name), _join(path, name), ctx)
        object.__setattr__(record, name, value)


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def record_from_mapping(
    cls: type[Record], value: Mapping[str, Any], path: str, ctx: Ctx, skip: frozenset[str]
) -> Record:
    """Build `cls` from a JSON object: the exact field set, every value checked. Its
    cross-field rules are queued in `ctx.pending`: call `ctx.check_pending()` after."""
    specs = record_specs(cls)
    allowed = _NAMES.get((cls, skip))
    if allowed is None:
        allowed = _NAMES[(cls, skip)] = frozenset(name for name, _, _ in specs) | skip
    if not allowed.issuperset(value.keys()):
        unknown = sorted(str(key) for key in set(value) - allowed)
        raise SchemaError(
            "unknown_field", _join(path, unknown[0]), "is not a field of this message"
        )
    missing = [name for name, _, _ in specs if name not in value]
    if missing:
        raise SchemaError("missing_field", _join(path, missing[0]), "is required")
    record = object.__new__(cls)  # fields set below; __post_init__'s checks deferred
    for name, rule, _ in specs:
        object.__setattr__(record, name, rule.coerce(value[name], _join(path, name), ctx))
    ctx.pending.append((path, record))
    return record


def record_to_json(record: Record) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if record.KIND is not None:
        out["kind"] = record.KIND
    for name, rule, _ in record_specs(type(record)):
        out[name] = rule.to_json(getattr(record, name))
    return out


def record_schema(cls: type[Record]) -> dict[str, Any]:
    """The object schema of a record: properties, all required, nothing else allowed."""
    properties: dict[str, Any] = {}
    if cls.KIND is not None:
        properties["kind"] = {"type": "string", "const": cls.KIND}
    for name, rule, description in record_specs(cls):
        schema = rule.schema()
        properties[name] = {"description": description, **schema} if description else schema
    return {
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }


def record_dim_schema(cls: type[Record], dim: int) -> dict[str, Any] | None:
    properties = {}
    for name, rule, _ in record_specs(cls):
        inner = rule.dim_schema(dim)
        if inner is not None:
            properties[name] = inner
    return {"properties": properties} if properties else None


@dataclass(frozen=True)
class Nested(Spec):
    """A nested record: a JSON object in the wire format, a frozen dataclass in Python."""

    cls: type[Record]
    description: str = ""

    def coerce(self, value: object, path: str, ctx: Ctx) -> Record:
        if isinstance(value, self.cls):
            normalise_record(value, path, ctx)  # registers its vectors' dimension
            return value
        if not isinstance(value, Mapping):
            raise SchemaError("bad_type", path, f"must be an object, got {_type_name(value)}")
        return record_from_mapping(self.cls, value, path, ctx, frozenset())

    def to_json(self, value: Any) -> Any:
        return record_to_json(value)

    def schema(self) -> dict[str, Any]:
        return self._with_description(record_schema(self.cls))

    def dim_schema(self, dim: int) -> dict[str, Any] | None:
        return record_dim_schema(self.cls, dim)


@dataclass(frozen=True)
class TaggedUnion(Spec):
    """One of several records, told apart by their `kind` property."""

    members: tuple[type[Record], ...]
    description: str = ""

    def _by_kind(self) -> dict[str, type[Record]]:
        return {str(cls.KIND): cls for cls in self.members}

    def coerce(self, value: object, path: str, ctx: Ctx) -> Record:
        if isinstance(value, self.members):
            normalise_record(value, path, ctx)
            return value
        if not isinstance(value, Mapping):
            raise SchemaError("bad_type", path, f"must be an object, got {_type_name(value)}")
        by_kind = self._by_kind()
        kind = value.get("kind")
        if not isinstance(kind, str) or kind not in by_kind:
            raise SchemaError(
                "bad_value", _join(path, "kind"), f"must be one of {sorted(by_kind)}, got {kind!r}"
            )
        return record_from_mapping(by_kind[kind], value, path, ctx, frozenset({"kind"}))

    def to_json(self, value: Any) -> Any:
        return record_to_json(value)

    def schema(self) -> dict[str, Any]:
        return self._with_description({"oneOf": [record_schema(cls) for cls in self.members]})

    def dim_schema(self, dim: int) -> dict[str, Any] | None:
        properties: dict[str, Any] = {}
        for cls in self.members:
            member = record_dim_schema(cls, dim)
            if member is not None:
                properties.update(member["properties"])
        return {"properties": properties} if properties else None


def unique(values: Sequence[str], path: str, what: str) -> None:
    """Raise SemanticError on the first repeated value."""
    seen: set[str] = set()
    for i, value in enumerate(values):
        if value in seen:
            raise SemanticError("semantic", f"{path}[{i}]", f"repeats {what} {value!r}")
        seen.add(value)


__all__ = [
    "DIMENSIONS",
    "ID_MAX_LENGTH",
    "ID_PATTERN",
    "INT64_MAX",
    "POSITION_LIMIT_M",
    "VELOCITY_LIMIT_M_S",
    "Array",
    "Choice",
    "CodecError",
    "Const",
    "Ctx",
    "Float",
    "Int",
    "Nested",
    "Nullable",
    "PayloadError",
    "Record",
    "SchemaError",
    "SemanticError",
    "Spec",
    "Str",
    "TaggedUnion",
    "Vector",
    "is_valid_id",
    "meta",
    "record_dim_schema",
    "record_from_mapping",
    "record_schema",
    "record_specs",
    "record_to_json",
    "unique",
]
