"""Declared settings: unit, range and default beside each field, checked in one place.

A settings dataclass declares each field with :func:`setting`; its ``__post_init__``
calls :func:`check`, which validates every declared field (type, finiteness, range)
and raises a :class:`SettingError` naming the first bad one. :func:`from_mapping`
builds such a dataclass from a mapping and refuses unknown keys. The scenario
loader and the recording reader go through these, so a setting's range is written
once, next to its default.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, TypeVar

__all__ = ["Range", "SettingError", "Spec", "check", "from_mapping", "setting", "spec_of"]

_KEY = "skein.setting"

T = TypeVar("T")


class SettingError(ValueError):
    """A setting out of its range, of the wrong type, or unknown. ``name`` is the
    setting (the dataclass field), ``reason`` the problem without the name."""

    def __init__(self, name: str, reason: str, prefix: str = "") -> None:
        super().__init__(f"{prefix}{name}: {reason}")
        self.name = name
        self.reason = reason


@dataclass(frozen=True)
class Range:
    """``lo <= x <= hi`` (``lo < x`` when ``lo_open``); None: unbounded on that side."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False

    def problem(self, x: float) -> str | None:
        if self.lo is not None:
            if self.lo_open and not x > self.lo:
                return f"must be > {self.lo:g}, got {x:g}"
            if not self.lo_open and not x >= self.lo:
                return f"must be >= {self.lo:g}, got {x:g}"
        if self.hi is not None and not x <= self.hi:
            return f"must be <= {self.hi:g}, got {x:g}"
        return None

    def __str__(self) -> str:
        lo = "" if self.lo is None else f"{'>' if self.lo_open else '>='} {self.lo:g}"
        hi = "" if self.hi is None else f"<= {self.hi:g}"
        return " and ".join(s for s in (lo, hi) if s) or "any"


@dataclass(frozen=True)
class Spec:
    """What :func:`setting` attaches to a field."""

    kind: type
    """float, int or bool."""
    unit: str
    """SI unit ('' for counts and flags)."""
    range: Range
    optional: bool
    """None is allowed (it means 'off' or 'derived'; see the field's docstring)."""

    def problem(self, x: object) -> str | None:
        if x is None:
            return None if self.optional else "must be set"
        if self.kind is bool:
            return None if isinstance(x, bool) else f"must be true or false, got {x!r}"
        if isinstance(x, bool) or not isinstance(x, int | float):
            return f"must be a number, got {x!r}"
        if self.kind is int:
            if not isinstance(x, int):
                return f"must be an integer, got {x!r}"
        elif not math.isfinite(x):
            return f"must be finite, got {x!r}"
        return self.range.problem(x)


def setting(default: Any, *, unit: str = "", lo: float | None = None,
            hi: float | None = None, lo_open: bool = False, kind: type | None = None,
            optional: bool = False) -> Any:
    """A dataclass field with its unit and range (``kind`` defaults to the default's type;
    give it when the default is None)."""
    k = kind if kind is not None else type(default)
    if k not in (float, int, bool):
        raise TypeError(f"setting: kind must be float, int or bool, got {k!r}")
    spec = Spec(k, unit, Range(lo, hi, lo_open), optional or default is None)
    return field(default=default, metadata={_KEY: spec})


def spec_of(cls: type, name: str) -> Spec | None:
    """The declared spec of ``cls.name`` (None for a field not declared with :func:`setting`)."""
    for f in fields(cls):
        if f.name == name:
            spec = f.metadata.get(_KEY)
            return spec if isinstance(spec, Spec) else None
    raise KeyError(name)


def check(obj: Any, error: Callable[[str, str], Exception]) -> None:
    """Validate every declared field of ``obj``; ``error(name, reason)`` makes the exception."""
    for f in fields(obj):
        spec = f.metadata.get(_KEY)
        if isinstance(spec, Spec):
            reason = spec.problem(getattr(obj, f.name))
            if reason is not None:
                raise error(f.name, reason)


def from_mapping(cls: Callable[..., T], d: Mapping[str, Any],
                 error: Callable[[str, str], Exception],
                 decode: Callable[[Spec, Any], Any] | None = None) -> T:
    """``cls(**d)``, refusing keys that are not fields; ``decode(spec, value)`` converts
    each declared value first (e.g. the strings 'inf' / 'nan' of a recording)."""
    names = {f.name: f for f in fields(cls)}  # type: ignore[arg-type]
    kw: dict[str, Any] = {}
    for key, value in d.items():
        f = names.get(key)
        if f is None:
            raise error(str(key), "unknown setting")
        spec = f.metadata.get(_KEY)
        kw[key] = decode(spec, value) if decode is not None and isinstance(spec, Spec) else value
    return cls(**kw)
