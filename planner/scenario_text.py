"""Reading a scenario file's text into plain data, with limits, before any field is checked.

YAML goes through two passes of libyaml (PyYAML's C parser when it is built, the pure
Python one otherwise). The first walks the parse events only, tracking the field path,
and refuses what no scenario needs and what could hang or exhaust the loader: aliases
(so a "billion laughs" document never expands), explicit tags (``!!python/…``,
``!!binary``, ``!!int x``), nesting deeper than :data:`~planner.limits.MAX_DEPTH`, more
than :data:`~planner.limits.MAX_SCALARS` values, over-long scalars and number literals
longer than :data:`~planner.limits.MAX_NUMBER_CHARS` (before Python converts them). Only
then does the second pass build the data. JSON is parsed by the standard library with
the same number-literal check and then walked for the same depth and count limits.

Every refusal is a :class:`~planner.fields.ScenarioError` of one line that names the
field (or the file and line when no field is known yet).
"""

from __future__ import annotations

import json
import os
import re
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from planner.fields import ScenarioError, join
from planner.limits import (
    MAX_DEPTH,
    MAX_FILE_BYTES,
    MAX_NUMBER_CHARS,
    MAX_OBSTACLES,
    MAX_SCALAR_CHARS,
    MAX_SCALARS,
    MAX_VEHICLES,
    MAX_WAYPOINTS,
)

__all__ = ["parse_json", "parse_yaml", "read_document", "read_text"]

_BaseLoader: Any = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _Loader(_BaseLoader):  # type: ignore[misc]  # PyYAML stubs: the C loader is Any
    """The safe loader, with timestamps left as strings (a bad date is not a ValueError)
    and YAML 1.2 exponent floats (``1e-6``; YAML 1.1 makes it a string)."""


class _Resolver(yaml.resolver.Resolver):
    """The loader's implicit types, for the first pass."""


_EXPONENT_FLOAT = re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$")
for _cls in (_Loader, _Resolver):
    _cls.add_implicit_resolver("tag:yaml.org,2002:float", _EXPONENT_FLOAT,
                               list("-+0123456789"))
_Loader.add_constructor(
    "tag:yaml.org,2002:timestamp", lambda loader, node: loader.construct_scalar(node)
)

_RESOLVER = _Resolver()
_NUMBER_TAGS = ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float")
_LIST_CAPS = {"vehicles": MAX_VEHICLES, "waypoints": MAX_WAYPOINTS, "obstacles": MAX_OBSTACLES}


class _Frame:
    """A mapping or list being walked: where it is and which child comes next."""

    __slots__ = ("expect_key", "index", "is_map", "key", "path")

    def __init__(self, path: str, is_map: bool) -> None:
        self.path = path
        self.is_map = is_map
        self.expect_key = True
        self.key = "?"
        self.index = 0

    def child_path(self) -> str:
        if not self.is_map:
            return join(self.path, self.index)
        return (self.path or "scenario") if self.expect_key else join(self.path, self.key)

    def finished_child(self, scalar_key: str | None) -> None:
        if not self.is_map:
            self.index += 1
        elif self.expect_key:
            self.key = scalar_key if scalar_key is not None else "?"
            self.expect_key = False
        else:
            self.expect_key = True


def _where(source: str, event: Any) -> str:
    mark = getattr(event, "start_mark", None)
    return f"{source} line {mark.line + 1}" if mark is not None else source


def check_yaml_events(text: str, source: str) -> None:
    """The first pass: refuse aliases, tags, deep nesting and oversized values."""
    stack: list[_Frame] = []
    scalars = 0
    for event in yaml.parse(text, Loader=_BaseLoader):
        if isinstance(event, yaml.MappingEndEvent | yaml.SequenceEndEvent):
            stack.pop()
            if stack:
                stack[-1].finished_child(None)
            continue
        if not isinstance(event, yaml.NodeEvent):
            continue
        path = stack[-1].child_path() if stack else "scenario"
        if len(stack) == 2 and not stack[-1].is_map:
            cap = _LIST_CAPS.get(stack[-1].path)
            if cap is not None and stack[-1].index >= cap:
                raise ScenarioError(stack[-1].path, f"at most {cap} entries allowed")
        if isinstance(event, yaml.AliasEvent):
            raise ScenarioError(path, f"aliases (*{event.anchor}) are not allowed "
                                      f"({_where(source, event)})")
        tag = getattr(event, "tag", None)
        if tag is not None and tag != "!":
            raise ScenarioError(path, f"tags ({tag}) are not allowed ({_where(source, event)})")
        if isinstance(event, yaml.ScalarEvent):
            scalars += 1
            if scalars > MAX_SCALARS:
                raise ScenarioError(path, f"the file holds more than {MAX_SCALARS} values")
            _check_scalar(event, path)
            if stack:
                stack[-1].finished_child(event.value)
            continue
        # A mapping or a sequence starts.
        if len(stack) >= MAX_DEPTH:
            raise ScenarioError(path, f"nested more than {MAX_DEPTH} levels deep "
                                      f"({_where(source, event)})")
        stack.append(_Frame("" if not stack else path,
                            isinstance(event, yaml.MappingStartEvent)))


def _check_scalar(event: Any, path: str) -> None:
    value: str = event.value
    if event.implicit[0] and len(value) > MAX_NUMBER_CHARS:
        tag = _RESOLVER.resolve(yaml.ScalarNode, value, (True, False))  # type: ignore[no-untyped-call]  # PyYAML stubs
        if tag in _NUMBER_TAGS:
            raise ScenarioError(path, f"a number of more than {MAX_NUMBER_CHARS} characters")
    if len(value) > MAX_SCALAR_CHARS:
        raise ScenarioError(path, f"a value longer than {MAX_SCALAR_CHARS} characters")


def parse_yaml(text: str, source: str) -> Any:
    """YAML text to plain data, within the limits (raises :class:`ScenarioError`)."""
    try:
        check_yaml_events(text, source)
        return yaml.load(text, Loader=_Loader)  # a safe loader
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or "syntax error"
        raise ScenarioError(source, f"not valid YAML ({where}{problem})") from None
    except (ValueError, TypeError, OverflowError) as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(source, "not valid YAML (a value that cannot be read)") from None


def _number(text: str, convert: type[int] | type[float]) -> int | float:
    if len(text) > MAX_NUMBER_CHARS:
        raise _TooLong
    return convert(text)


class _TooLong(Exception):
    pass


def parse_json(text: str, source: str) -> Any:
    """JSON text to plain data, within the limits (raises :class:`ScenarioError`)."""
    try:
        data = json.loads(text, parse_int=lambda s: _number(s, int),
                          parse_float=lambda s: _number(s, float))
    except json.JSONDecodeError as exc:
        raise ScenarioError(source, f"not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except _TooLong:
        raise ScenarioError(source, f"not valid JSON (a number of more than "
                                    f"{MAX_NUMBER_CHARS} characters)") from None
    except RecursionError:
        raise ScenarioError(source, f"nested more than {MAX_DEPTH} levels deep") from None
    _check_tree(data)
    return data


def _walk(data: Any) -> Iterator[tuple[str, int, Any]]:
    """(path, depth, value) of every node, without recursion."""
    todo: list[tuple[str, int, Any]] = [("scenario", 0, data)]
    while todo:
        path, depth, value = todo.pop()
        yield path, depth, value
        base = "" if depth == 0 else path
        if isinstance(value, dict):
            todo.extend((join(base, str(k)), depth + 1, v) for k, v in value.items())
        elif isinstance(value, list):
            todo.extend((join(base, i), depth + 1, v) for i, v in enumerate(value))


def _check_tree(data: Any) -> None:
    if isinstance(data, dict):
        for key, cap in _LIST_CAPS.items():
            items = data.get(key)
            if isinstance(items, list) and len(items) > cap:
                raise ScenarioError(key, f"at most {cap} entries allowed")
    scalars = 0
    for path, depth, value in _walk(data):
        if isinstance(value, dict | list):
            if depth >= MAX_DEPTH:
                raise ScenarioError(path, f"nested more than {MAX_DEPTH} levels deep")
            if isinstance(value, dict):
                scalars += len(value)
            continue
        scalars += 1
        if scalars > MAX_SCALARS:
            raise ScenarioError(path, f"the file holds more than {MAX_SCALARS} values")
        if isinstance(value, str) and len(value) > MAX_SCALAR_CHARS:
            raise ScenarioError(path, f"a value longer than {MAX_SCALAR_CHARS} characters")


def read_document(path: str | Path, error: type[ScenarioError] = ScenarioError) -> Any:
    """A YAML (or, by its ``.json`` suffix, JSON) file as plain data, within the limits.

    The file must be a regular file of at most :data:`~planner.limits.MAX_FILE_BYTES`;
    every problem is an ``error`` (a :class:`ScenarioError` or a subclass) of one line.
    """
    p = Path(path)
    try:
        return _read_document(p)
    except ScenarioError as exc:
        if type(exc) is error:
            raise
        raise error(exc.path, exc.problem) from None


def read_text(p: Path, max_bytes: int) -> str:
    """A regular file's UTF-8 text, read no further than ``max_bytes`` (one-line
    :class:`ScenarioError` naming the file otherwise)."""
    try:
        with p.open("rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise ScenarioError(str(p), "not a regular file")
            raw = f.read(max_bytes + 1)
    except FileNotFoundError:
        raise ScenarioError(str(p), "file not found") from None
    except OSError as exc:
        raise ScenarioError(str(p), f"cannot read: {exc.strerror}") from None
    if len(raw) > max_bytes:
        raise ScenarioError(str(p), f"larger than {max_bytes} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(str(p), f"cannot read: not UTF-8 (byte {exc.start})") from None


def _read_document(p: Path) -> Any:
    text = read_text(p, MAX_FILE_BYTES)
    parse = parse_json if p.suffix.lower() == ".json" else parse_yaml
    return parse(text, str(p))
