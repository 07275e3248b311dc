"""The leader's journal: an append-only file of JSON lines, one per event, to resume a
mission after a restart (`skein leader --journal FILE`).

Events (every line a JSON object with an ``event`` field):

- ``start``: the scenario's ``name`` and ``digest`` (`scenario_digest`: its vehicles and
  waypoints), written once when the file is new; a journal of another scenario is
  refused in one line (`JournalError`);
- ``epoch``: ``epoch``, ``routes`` (UAV → waypoint ids), ``command``, ``reason``;
- ``visit``: ``waypoint_id``, ``uav_id`` (its first visitor), ``epoch``;
- ``obstacle``: ``message``, the leader's ObstacleDiscovered as its wire JSON
  (comms.codec), read back through the codec's validation;
- ``order``: ``seq``, ``reason`` and every UAV's standing order
  (``orders``: UAV → [phase, order_seq, release_seq]);
- ``command``: an operator's command accepted, then its outcome (``operator_id``,
  ``command_id``, ``action``, ``uav_id``, ``result``: accepted / applied / timed_out).
  Refused commands are counted in the summary, not journaled: nobody may fill the
  leader's disk by sending forged commands.

Durability: the leader's runtime appends the events of one tick with one ``os.write``
and one ``fsync``, *before* it publishes that tick's messages (write-ahead). The window
is therefore one tick (0.1 s): a crash can lose only events whose messages were never
published, so no agent ever saw an epoch, an order or an obstacle the journal lacks.
Events are few (a handful a second at most), so an fsync per tick costs nothing.

Reading (`read_journal`) tolerates what a crash leaves: a torn last line (a kill -9 in
the middle of a write) is dropped, as is any line that is not a well-formed event of
this scenario (unknown ids, numbers out of range, an obstacle the codec refuses), each
counted. The file is bounded (`MAX_JOURNAL_BYTES`, lines of at most `MAX_LINE_BYTES`).
A writer opened on a file whose last line is torn first ends that line, so that the
next event starts on a line of its own.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.leader_orders import ResumedMission, StandingOrder
from agent.trust import EPOCH_LIMIT
from comms.codec import MAX_PAYLOAD_BYTES, from_json_obj
from comms.messages import FlightPhase, ObstacleDiscovered
from planner.scenario import Scenario

MAX_LINE_BYTES = MAX_PAYLOAD_BYTES + 4096
"""Longest line read (an obstacle event holds one message of at most the codec's cap)."""
MAX_JOURNAL_BYTES = 64 << 20
"""Largest journal read (a mission of hours writes well under a megabyte)."""
MAX_EPOCHS_KEPT = 4096
"""Epochs whose routes a resumed leader keeps (as many as a running leader does)."""
MAX_OBSTACLES_KEPT = 4096
JOURNAL_MODE = 0o600


class JournalError(ValueError):
    """The journal cannot be resumed from (another scenario, unreadable, too large)."""


def scenario_digest(scenario: Scenario) -> str:
    """A hash of what a journal's events refer to: the scenario's name, dimension,
    vehicles (id, start, speed) and waypoints (id, position)."""
    doc = {
        "name": scenario.name,
        "dim": scenario.dim,
        "vehicles": [[v.id, [float(x) for x in v.start], float(v.v_max)]
                     for v in scenario.vehicles],
        "waypoints": [[w.id, [float(x) for x in w.position]] for w in scenario.waypoints],
    }
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def start_event(scenario: Scenario) -> dict[str, Any]:
    return {"event": "start", "name": scenario.name, "digest": scenario_digest(scenario)}


@dataclass
class JournalRead:
    """What `read_journal` found."""

    mission: ResumedMission = field(default_factory=ResumedMission)
    events: int = 0
    """Events taken (the start included)."""
    dropped: int = 0
    """Lines dropped: malformed, of unknown ids or out of range."""
    torn: bool = False
    """The last line was incomplete (a crash mid-write): dropped, not counted."""

    @property
    def resumable(self) -> bool:
        """Anything beyond the start to resume."""
        m = self.mission
        return bool(m.epochs or m.visits or m.obstacles or m.last_commands or
                    any(o.seq > 0 for o in m.orders.values()))


def _is_int(value: object, low: int = 0, high: int = EPOCH_LIMIT) -> bool:
    return type(value) is int and low <= value <= high


class _Replay:
    """Events folded into what a leader resumes."""

    def __init__(self, scenario: Scenario) -> None:
        self.uavs = {v.id for v in scenario.vehicles}
        self.waypoints = {w.id for w in scenario.waypoints}
        self.epochs: dict[int, dict[str, tuple[str, ...]]] = {}
        self.visits: dict[str, tuple[str, str, int | None]] = {}
        self.obstacles: dict[str, ObstacleDiscovered] = {}
        self.orders: dict[str, StandingOrder] = {}
        self.commands: dict[str, int] = {}

    def apply(self, event: Mapping[str, Any]) -> bool:
        kind = event.get("event")
        handler = {"epoch": self._epoch, "visit": self._visit, "obstacle": self._obstacle,
                   "order": self._order, "command": self._command}.get(str(kind))
        return handler is not None and handler(event)

    def _epoch(self, e: Mapping[str, Any]) -> bool:
        epoch, routes = e.get("epoch"), e.get("routes")
        if not _is_int(epoch, 1) or not isinstance(routes, dict):
            return False
        clean: dict[str, tuple[str, ...]] = {}
        for u, r in routes.items():
            if u not in self.uavs or not isinstance(r, list) or \
                    not all(isinstance(w, str) and w in self.waypoints for w in r):
                return False
            clean[u] = tuple(r)
        assert isinstance(epoch, int)
        self.epochs[epoch] = clean
        if len(self.epochs) > MAX_EPOCHS_KEPT:
            self.epochs.pop(min(self.epochs))
        return True

    def _visit(self, e: Mapping[str, Any]) -> bool:
        w, u, epoch = e.get("waypoint_id"), e.get("uav_id"), e.get("epoch")
        if w not in self.waypoints or u not in self.uavs or \
                not (epoch is None or _is_int(epoch)):
            return False
        assert isinstance(w, str) and isinstance(u, str)
        self.visits.setdefault(w, (w, u, epoch if isinstance(epoch, int) else None))
        return True

    def _obstacle(self, e: Mapping[str, Any]) -> bool:
        try:
            message = from_json_obj(e.get("message"), ObstacleDiscovered)
        except (ValueError, TypeError, KeyError, RecursionError):
            return False
        if not isinstance(message, ObstacleDiscovered) or \
                len(self.obstacles) >= MAX_OBSTACLES_KEPT:
            return False
        self.obstacles.setdefault(message.obstacle_id, message)
        return True

    def _order(self, e: Mapping[str, Any]) -> bool:
        seq, orders = e.get("seq"), e.get("orders")
        if not _is_int(seq, 1) or not isinstance(orders, dict):
            return False
        clean: dict[str, StandingOrder] = {}
        phases = {p.value: p for p in FlightPhase}
        for u, o in orders.items():
            if u not in self.uavs or not isinstance(o, list) or len(o) != 3 or \
                    o[0] not in phases or not _is_int(o[1]) or not _is_int(o[2]):
                return False
            clean[u] = StandingOrder(phases[o[0]], o[1], o[2])
        self.orders.update(clean)
        return True

    def _command(self, e: Mapping[str, Any]) -> bool:
        operator, command_id = e.get("operator_id"), e.get("command_id")
        if not isinstance(operator, str) or not 0 < len(operator) <= 256 or \
                type(command_id) is not int or abs(command_id) > 2**63 - 1:
            return False
        if len(self.commands) < 256 or operator in self.commands:
            self.commands[operator] = max(self.commands.get(operator, command_id), command_id)
        return True

    def mission(self) -> ResumedMission:
        return ResumedMission(
            epochs=tuple(sorted(self.epochs.items())),
            visits=tuple(self.visits.values()),
            obstacles=tuple(self.obstacles.values()),
            orders=dict(self.orders),
            last_commands=dict(self.commands),
        )


def read_journal(path: Path, scenario: Scenario) -> JournalRead:
    """What a leader resumes from `path` (empty if the file does not exist or is empty).
    JournalError for a journal of another scenario, or one that cannot be read."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return JournalRead()
    except OSError as exc:
        raise JournalError(f"journal {path}: {exc.strerror or exc}") from None
    if size > MAX_JOURNAL_BYTES:
        raise JournalError(f"journal {path} is {size} bytes, more than the "
                           f"{MAX_JOURNAL_BYTES} a leader reads")
    try:
        data = path.read_bytes()[:MAX_JOURNAL_BYTES]
    except OSError as exc:
        raise JournalError(f"journal {path}: {exc.strerror or exc}") from None
    read = JournalRead()
    lines = data.split(b"\n")
    if lines and lines[-1] != b"":
        read.torn = True
    lines = lines[:-1]
    replay = _Replay(scenario)
    started = False
    for raw in lines:
        if not raw.strip():
            continue
        event = _parse(raw)
        if event is None:
            read.dropped += 1
            continue
        if not started:
            if event.get("event") != "start":
                read.dropped += 1
                continue
            _check_start(path, event, scenario)
            started = True
            read.events += 1
            continue
        if event.get("event") == "start":
            _check_start(path, event, scenario)
            read.events += 1
        elif replay.apply(event):
            read.events += 1
        else:
            read.dropped += 1
    if not started and read.dropped:
        raise JournalError(f"journal {path} has no start event: not a leader's journal")
    read.mission = replay.mission()
    return read


def _parse(raw: bytes) -> dict[str, Any] | None:
    if len(raw) > MAX_LINE_BYTES:
        return None
    try:
        event = json.loads(raw)
    except (ValueError, RecursionError):
        return None
    return event if isinstance(event, dict) and isinstance(event.get("event"), str) else None


def _check_start(path: Path, event: Mapping[str, Any], scenario: Scenario) -> None:
    digest = scenario_digest(scenario)
    if event.get("digest") != digest:
        raise JournalError(
            f"journal {path} is of scenario {str(event.get('name'))[:80]!r} (digest "
            f"{str(event.get('digest'))[:12]}), not of {scenario.name!r} ({digest[:12]}): "
            "start with another --journal file")


class LeaderJournal:
    """The writer: appends events, each batch with one os.write and one fsync."""

    def __init__(self, path: Path) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT,
                                       JOURNAL_MODE)
        self.written = 0
        """Events written."""
        if os.fstat(self._fd).st_size > 0 and not _ends_with_newline(path):
            os.write(self._fd, b"\n")  # end a torn last line: the next event starts afresh

    def append(self, events: Iterable[Mapping[str, Any]]) -> None:
        """Write `events` (one line each) and fsync them; OSError if the disk refuses."""
        if self._fd is None:
            raise OSError("journal closed")
        lines = [json.dumps(e, separators=(",", ":"), allow_nan=False) + "\n" for e in events]
        if not lines:
            return
        data = "".join(lines).encode()
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
        os.fsync(self._fd)
        self.written += len(lines)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def _ends_with_newline(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(-1, os.SEEK_END)
        return f.read(1) == b"\n"


__all__ = [
    "MAX_JOURNAL_BYTES",
    "MAX_LINE_BYTES",
    "JournalError",
    "JournalRead",
    "LeaderJournal",
    "read_journal",
    "scenario_digest",
    "start_event",
]
