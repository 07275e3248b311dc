"""What an agent records of its flight (an MCAP file), or nothing: one interface, two kinds.

:class:`NullRecorder` records nothing (no ``recording`` in the agent's configuration);
:class:`GuardedRecorder` writes to a :class:`replay.solve_log.SolveRecorder` and, at the
first error, logs it and records nothing more (the flight goes on). The agent calls the
same methods either way, without asking whether it records.

Solves are recorded in the planning worker's thread (queued behind each step); the
worker counts and logs their errors itself, so :meth:`AgentRecorder.solve` lets them
through.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Protocol

from comms.messages import Message, RecordingState
from planner.mission import SolveEvent
from planner.scenario import Scenario

_log = logging.getLogger(__name__)

RECORDING_ERRORS = (OSError, RuntimeError, ValueError, TypeError)
"""What a failed write raises (a full disk, a closed file, a value MCAP refuses)."""


class AgentRecorder(Protocol):
    """The records an agent writes (times are Unix nanoseconds)."""

    @property
    def enabled(self) -> bool: ...

    @property
    def path(self) -> Path | None:
        """The file being written (None: no recording)."""
        ...

    def health(self) -> tuple[RecordingState, int]:
        """The recording's state and how many writes the disk refused."""
        ...

    def solve(self, event: SolveEvent, stamp_ns: int) -> None: ...

    def state(self, uav_id: str, t_ns: int, position: Sequence[float],
              velocity: Sequence[float]) -> None: ...

    def setpoint(self, uav_id: str, t_ns: int, velocity: Sequence[float],
                 status: str) -> None: ...

    def visit(self, uav_id: str, waypoint_id: str, t_s: float, t_ns: int) -> None: ...

    def assignment(self, routes: Mapping[str, Sequence[str]], t_ns: int,
                   method: str) -> None: ...

    def received(self, key: str, message: Message, t_ns: int) -> None: ...

    def close(self) -> None: ...


class NullRecorder:
    """Records nothing."""

    enabled = False
    path: Path | None = None

    def health(self) -> tuple[RecordingState, int]:
        return RecordingState.OFF, 0

    def solve(self, event: SolveEvent, stamp_ns: int) -> None:
        pass

    def state(self, uav_id: str, t_ns: int, position: Sequence[float],
              velocity: Sequence[float]) -> None:
        pass

    def setpoint(self, uav_id: str, t_ns: int, velocity: Sequence[float],
                 status: str) -> None:
        pass

    def visit(self, uav_id: str, waypoint_id: str, t_s: float, t_ns: int) -> None:
        pass

    def assignment(self, routes: Mapping[str, Sequence[str]], t_ns: int,
                   method: str) -> None:
        pass

    def received(self, key: str, message: Message, t_ns: int) -> None:
        pass

    def close(self) -> None:
        pass


class GuardedRecorder:
    """A solve log that stops recording (and says so once) at its first failed write."""

    def __init__(self, path: Path, scenario: Scenario, uav_id: str,
                 max_file_bytes: int | None = None) -> None:
        from replay.solve_log import SolveRecorder

        self._rec: SolveRecorder | None = SolveRecorder.open(
            path, scenario, source="skein agent", uav_id=uav_id,
            max_file_bytes=max_file_bytes)
        self.path: Path | None = self._rec.path  # beside an older file, never over it

    def health(self) -> tuple[RecordingState, int]:
        rec = self._rec
        if rec is None:
            return RecordingState.FAILED, 0
        h = rec.health
        return (RecordingState.DEGRADED if h.degraded else RecordingState.OK), h.write_errors

    @property
    def enabled(self) -> bool:
        return self._rec is not None

    def _guarded(self, write: Callable[[], None]) -> None:
        if self._rec is None:
            return
        try:
            write()
        except RECORDING_ERRORS as exc:
            _log.error("recording failed (flight goes on): %r", exc)
            self._rec = None

    def solve(self, event: SolveEvent, stamp_ns: int) -> None:
        rec = self._rec
        if rec is not None:  # in the worker's thread, which handles the errors
            rec.solve(event, t_ns=stamp_ns)

    def state(self, uav_id: str, t_ns: int, position: Sequence[float],
              velocity: Sequence[float]) -> None:
        rec = self._rec
        if rec is not None:
            self._guarded(lambda: rec.state(uav_id, t_ns, position, velocity))

    def setpoint(self, uav_id: str, t_ns: int, velocity: Sequence[float],
                 status: str) -> None:
        rec = self._rec
        if rec is not None:
            self._guarded(lambda: rec.setpoint(uav_id, t_ns, velocity, status))

    def visit(self, uav_id: str, waypoint_id: str, t_s: float, t_ns: int) -> None:
        rec = self._rec
        if rec is not None:
            self._guarded(lambda: rec.visit(uav_id, waypoint_id, t_s, t_ns=t_ns))

    def assignment(self, routes: Mapping[str, Sequence[str]], t_ns: int,
                   method: str) -> None:
        rec = self._rec
        if rec is not None:
            self._guarded(lambda: rec.assignment(routes, t_ns=t_ns, method=method))

    def received(self, key: str, message: Message, t_ns: int) -> None:
        rec = self._rec
        if rec is not None:
            self._guarded(lambda: rec.received(key, message, t_ns))

    def close(self) -> None:
        rec = self._rec
        if rec is not None:
            self._guarded(rec.close)
            self._rec = None


def open_recorder(path: Path | None, scenario: Scenario, uav_id: str,
                  max_file_bytes: int | None = None) -> AgentRecorder:
    """A recorder writing to ``path`` (its folder made; rotated at ``max_file_bytes``),
    or the null recorder for None."""
    if path is None:
        return NullRecorder()
    path.parent.mkdir(parents=True, exist_ok=True)
    return GuardedRecorder(path, scenario, uav_id, max_file_bytes)


__all__ = ["AgentRecorder", "GuardedRecorder", "NullRecorder", "open_recorder"]
