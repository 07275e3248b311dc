"""Strict reading of nested dicts from YAML or JSON, with field paths in every error.

The scenario loader (and configuration loaders elsewhere) use :class:`Fields`
to take each expected key exactly once and reject the rest, so that a typo in
a key is an error naming it, never a silently ignored option.
"""

from __future__ import annotations

import math
import re
import reprlib
from collections.abc import Callable, Mapping
from typing import Any, TypeVar, cast

T = TypeVar("T")

# An id (swarm, UAV, leader, waypoint, obstacle) is an ASCII word that is safe as one
# zenoh key chunk: no `*`, `$`, `?`, `#`, `/`, no whitespace. `(?![\s\S])` anchors at the
# true end of the string in both Python's `re` and ECMA-262 (Python's `$` would also
# match before a trailing newline), so the same pattern serves the JSON schemas.
ID_MAX_LENGTH = 64
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}(?![\s\S])"
_ID_RE = re.compile(ID_PATTERN)


def is_valid_id(value: object) -> bool:
    return isinstance(value, str) and _ID_RE.search(value) is not None


class ScenarioError(ValueError):
    """A scenario (or configuration) field that is missing, unknown or wrong.

    ``str(error)`` is one line: ``path: what was wrong``.
    """

    def __init__(self, path: str, problem: str) -> None:
        self.path = path
        self.problem = problem
        text = f"{path}: {problem}" if path else problem
        super().__init__(text if text.isprintable() else _printable(text))


class _Required:
    def __repr__(self) -> str:
        return "REQUIRED"


REQUIRED: Any = _Required()


def _printable(text: str) -> str:
    """``text`` with every unprintable character (a newline, a control) escaped."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_<][A-Za-z0-9_.<-]{0,63}(?![\s\S])")


def join(path: str, key: str | int) -> str:
    """The path of ``key`` under ``path``; an odd key (spaces, newlines, long) is quoted."""
    if isinstance(key, int):
        return f"{path}[{key}]"
    if _PLAIN_KEY.match(key) is None:
        return f"{path}[{describe(key)}]"
    return f"{path}.{key}" if path else key


# A bad value is rendered by a bounded repr: a huge nested value (a YAML alias bomb, a
# 10,000-entry list) costs no more to describe than a small one.
_REPR = reprlib.Repr()
_REPR.maxlevel = 2
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 4
_REPR.maxstring = _REPR.maxother = 40
_REPR.maxlong = 24

NUMBER_LIMIT = 1e9
"""Largest magnitude of any number in a scenario or configuration (checked before an
integer is converted to a float, so a 400-digit integer is an error, not an overflow)."""


def describe(value: object) -> str:
    """A short rendering of a bad value for an error message (bounded work and length)."""
    text = _REPR.repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _in_range(value: int | float, path: str) -> None:
    if not -NUMBER_LIMIT <= value <= NUMBER_LIMIT:
        raise ScenarioError(path, f"must be within ±{NUMBER_LIMIT:g}, got {describe(value)}")


def type_name(value: object) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, Mapping):
        return "a mapping"
    return type(value).__name__


def as_float(value: object, path: str) -> float:
    """A finite real number (ints accepted, booleans not)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(path, f"must be a number, got {type_name(value)}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ScenarioError(path, f"must be finite, got {describe(value)}")
    _in_range(value, path)
    return float(value)


def as_int(value: object, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and math.isfinite(value) and value.is_integer():
            _in_range(value, path)
            return int(value)
        raise ScenarioError(path, f"must be an integer, got {describe(value)}")
    _in_range(value, path)
    return value


def as_bool(value: object, path: str) -> bool:
    if not isinstance(value, bool):
        raise ScenarioError(path, f"must be true or false, got {describe(value)}")
    return value


def as_str(value: object, path: str) -> str:
    if not isinstance(value, str):
        raise ScenarioError(path, f"must be a string, got {type_name(value)}")
    return value


def as_list(value: object, path: str) -> list[Any]:
    if not isinstance(value, list):
        raise ScenarioError(path, f"must be a list, got {type_name(value)}")
    return value


def as_vector(value: object, path: str, length: int | None = None) -> tuple[float, ...]:
    """A list of finite numbers, of exactly ``length`` entries when given."""
    items = as_list(value, path)
    if length is not None and len(items) != length:
        raise ScenarioError(path, f"must have {length} components, got {len(items)}")
    return tuple(as_float(x, join(path, i)) for i, x in enumerate(items))


def positive(x: float, path: str) -> float:
    if not x > 0.0:
        raise ScenarioError(path, f"must be > 0, got {x:g}")
    return x


def non_negative(x: float, path: str) -> float:
    if not x >= 0.0:
        raise ScenarioError(path, f"must be >= 0, got {x:g}")
    return x


def int_at_least(x: int, low: int, path: str) -> int:
    if x < low:
        raise ScenarioError(path, f"must be >= {low}, got {x}")
    return x


class Fields:
    """One mapping read strictly: each key taken at most once, the rest rejected by :meth:`done`."""

    def __init__(self, value: object, path: str) -> None:
        if not isinstance(value, Mapping):
            raise ScenarioError(path or "scenario", f"must be a mapping, got {type_name(value)}")
        for key in value:
            if not isinstance(key, str):
                raise ScenarioError(path or "scenario",
                                    f"keys must be strings, got {describe(key)}")
        self._data: Mapping[str, Any] = value
        self._path = path
        self._taken: set[str] = set()

    @property
    def path(self) -> str:
        return self._path

    def has(self, key: str) -> bool:
        return key in self._data

    def at(self, key: str) -> str:
        return join(self._path, key)

    def raw(self, key: str, default: Any = REQUIRED) -> Any:
        self._taken.add(key)
        if key in self._data:
            return self._data[key]
        if default is REQUIRED:
            raise ScenarioError(self.at(key), "missing required field")
        return default

    def get(self, key: str, convert: Callable[[Any, str], T], default: Any = REQUIRED) -> T:
        """Take ``key`` and convert it; ``default`` (returned as is) when absent and optional."""
        self._taken.add(key)
        if key not in self._data:
            if default is REQUIRED:
                raise ScenarioError(self.at(key), "missing required field")
            return cast(T, default)  # an optional field's default stands for its value
        return convert(self._data[key], self.at(key))

    def sub(self, key: str, *, optional: bool = True) -> Fields:
        """The nested mapping under ``key`` (an empty one when absent and optional)."""
        self._taken.add(key)
        if key not in self._data:
            if not optional:
                raise ScenarioError(self.at(key), "missing required field")
            return Fields({}, self.at(key))
        return Fields(self._data[key], self.at(key))

    def done(self) -> None:
        """Reject every key that was not taken."""
        for key in self._data:
            if key not in self._taken:
                raise ScenarioError(self.at(key), "unknown field")
