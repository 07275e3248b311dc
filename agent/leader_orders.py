"""The leader's standing orders (FlightOrder) and the trust rules of operator commands.

Pure, no clocks: every `now` is an argument. Used by agent.leader.

- `OrderBook`: one standing order per UAV (its `FlightPhase`, the `order_seq` at which
  it last changed, the count of the operator's releases of that UAV). Every change of
  any UAV's orders takes the next `order_seq` (one number for all the UAVs one command
  changes); a restarted leader continues above the highest it finds (in its journal or
  in the UAVs' states, within the window of agent.trust.rebuild_epoch, so that one UAV
  claiming a huge number cannot push the sequence to its limit).
- `CommandGate`: who may command and what a command may claim (`check`): an operator id
  among the configured ones, a stamp neither in the future (agent.trust.check_stamp) nor
  older than `max_age_s`, a `command_id` above the last one accepted from that operator
  (a replay is refused), a UAV of the scenario.
- `PendingAck`: an accepted command waiting for the UAVs it concerns to report its
  orders (`order_seq` in their states), until its deadline.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from agent.trust import (
    DEFAULT_LIMITS,
    Rejection,
    TrustLimits,
    check_stamp,
    next_epoch,
    rebuild_epoch,
)
from comms.messages import FlightOrder, FlightPhase, ObstacleDiscovered, OperatorCommand

DEFAULT_OPERATOR_IDS = ("operator",)
"""Operator ids a leader takes commands from unless configured otherwise."""

#: Phases that end a UAV's part in the mission (abort, or its battery at its reserve).
HOME_PHASES = frozenset({FlightPhase.LAND, FlightPhase.RTL})


@dataclass(frozen=True)
class StandingOrder:
    """One UAV's order."""

    phase: FlightPhase = FlightPhase.WAIT
    seq: int = 0
    """order_seq at which it last changed (0: the initial WAIT, which no agent applies)."""
    release_seq: int = 0
    """The operator's releases of this UAV so far."""


class OrderBook:
    """Every UAV's standing order and the order sequence (see the module docstring)."""

    def __init__(self, uav_ids: Iterable[str], limits: TrustLimits = DEFAULT_LIMITS) -> None:
        self.orders: dict[str, StandingOrder] = {u: StandingOrder() for u in uav_ids}
        self.seq = 0
        """The highest order_seq this leader issued (or resumed from its journal)."""
        self._limits = limits
        self._seen: dict[str, int] = {}

    def note_seen(self, uav_id: str, order_seq: int) -> None:
        """A UAV's state says it applied `order_seq`."""
        if order_seq > self._seen.get(uav_id, 0):
            self._seen[uav_id] = order_seq

    @property
    def seen_seq(self) -> int:
        """The highest order_seq the UAVs report, within the window of the lowest."""
        return rebuild_epoch(self._seen.values(), self._limits)

    def change(self, changes: Mapping[str, tuple[FlightPhase, int]]) -> int | None:
        """Give each UAV of `changes` its (phase, release_seq) under the next order_seq;
        UAVs whose order would not change keep theirs. The new order_seq, or None when
        nothing changed."""
        differ = {u: c for u, c in changes.items() if u in self.orders and
                  (self.orders[u].phase, self.orders[u].release_seq) != c}
        if not differ:
            return None
        self.seq = next_epoch(self.seq, self.seen_seq)
        for u, (phase, release) in differ.items():
            self.orders[u] = StandingOrder(phase, self.seq, release)
        return self.seq

    def restore(self, uav_id: str, order: StandingOrder) -> None:
        """Take an order back from the journal (or from what a UAV reports)."""
        if uav_id in self.orders:
            self.orders[uav_id] = order
            self.seq = max(self.seq, order.seq)

    def phase(self, uav_id: str) -> FlightPhase:
        return self.orders[uav_id].phase

    def message(self, uav_id: str, leader_id: str, stamp_ns: int) -> FlightOrder:
        o = self.orders[uav_id]
        return FlightOrder(leader_id=leader_id, uav_id=uav_id, order_seq=o.seq, phase=o.phase,
                           release_seq=o.release_seq, stamp_ns=stamp_ns)

    def to_json(self) -> dict[str, list[object]]:
        """Every order as {uav: [phase, seq, release_seq]} (for the journal)."""
        return {u: [o.phase.value, o.seq, o.release_seq] for u, o in self.orders.items()}


@dataclass(frozen=True)
class ResumedMission:
    """What a leader takes up from its journal (agent.leader_journal.read_journal)."""

    epochs: tuple[tuple[int, Mapping[str, tuple[str, ...]]], ...] = ()
    """(epoch, routes) of every epoch issued, in order."""
    visits: tuple[tuple[str, str, int | None], ...] = ()
    """(waypoint, first visitor, epoch of the report) of every visit."""
    obstacles: tuple[ObstacleDiscovered, ...] = ()
    orders: Mapping[str, StandingOrder] = field(default_factory=dict)
    last_commands: Mapping[str, int] = field(default_factory=dict)
    """Operator id → the command_id of its last command accepted."""


class CommandGate:
    """The trust rules of operator commands (see the module docstring)."""

    def __init__(self, operator_ids: Iterable[str], uav_ids: Iterable[str], *,
                 max_age_s: float, limits: TrustLimits = DEFAULT_LIMITS) -> None:
        self.operator_ids = frozenset(operator_ids)
        self.uav_ids = frozenset(uav_ids)
        self.max_age_s = max_age_s
        self.limits = limits
        self.last_accepted: dict[str, int] = {}
        """Operator id → the command_id of the last command accepted from it."""

    def check(self, command: OperatorCommand, now_ns: int | None) -> tuple[Rejection, str] | None:
        """Why `command` is refused (a reason and a line for the ack), or None."""
        if command.operator_id not in self.operator_ids:
            return Rejection.UNKNOWN_OPERATOR, f"operator {command.operator_id!r} is not one " \
                                               "this leader takes commands from"
        if now_ns is not None:
            if check_stamp(command.stamp_ns, now_ns, self.limits) is not None:
                return Rejection.FUTURE_STAMP, "stamped in the future (clock skew?)"
            if command.stamp_ns < now_ns - round(self.max_age_s * 1e9):
                return Rejection.STALE_STAMP, f"stamped more than {self.max_age_s:g} s ago"
        last = self.last_accepted.get(command.operator_id)
        if last is not None and command.command_id <= last:
            return Rejection.COMMAND_REPLAY, f"command_id {command.command_id} is not above " \
                                             f"the last one accepted ({last})"
        if command.uav_id is not None and command.uav_id not in self.uav_ids:
            return Rejection.UNKNOWN_UAV, f"no UAV {command.uav_id!r} in the scenario"
        return None

    def accept(self, command: OperatorCommand) -> None:
        self.last_accepted[command.operator_id] = command.command_id


@dataclass
class PendingAck:
    """An accepted command waiting to be applied."""

    command: OperatorCommand
    targets: dict[str, int]
    """UAV → the order_seq of its order after the command."""
    deadline: float


def action_text(command: OperatorCommand) -> str:
    """'go', 'pause uav2', ... for the log."""
    who = "" if command.uav_id is None else f" {command.uav_id}"
    return f"{command.action.value}{who}"


__all__ = [
    "DEFAULT_OPERATOR_IDS",
    "HOME_PHASES",
    "CommandGate",
    "OrderBook",
    "PendingAck",
    "ResumedMission",
    "StandingOrder",
    "action_text",
]
