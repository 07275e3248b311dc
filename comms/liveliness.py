"""Liveliness of the agents and the leader.

Each agent holds a zenoh liveliness token on `skein/<swarm>/alive/uav/<uav_id>` and the
leader one on `skein/<swarm>/alive/leader` for as long as its session lives. A watcher
(with history) sees a PUT for every token present or appearing and a DELETE when one
goes: at once when the holder's process dies (its socket closes), after the lease
(`transport/link/tx/lease`) when the network goes silent.
"""

from __future__ import annotations

from dataclasses import dataclass

import zenoh

from comms.keys import KeyExprError, KeyKind, parse_key


@dataclass(frozen=True)
class LivelinessEvent:
    """A token appeared (`alive`) or went. `uav_id` is None for the leader."""

    key: str
    alive: bool
    kind: KeyKind  # ALIVE_UAV or ALIVE_LEADER
    uav_id: str | None

    @property
    def is_leader(self) -> bool:
        return self.kind is KeyKind.ALIVE_LEADER


def event_from_key(key: str, alive: bool) -> LivelinessEvent:
    """The event for a token key; KeyExprError if it is not a liveliness key."""
    info = parse_key(key)
    if info.kind not in (KeyKind.ALIVE_UAV, KeyKind.ALIVE_LEADER):
        raise KeyExprError(f"not a liveliness key: {key!r}")
    return LivelinessEvent(key=str(key), alive=alive, kind=info.kind, uav_id=info.uav_id)


def event_from_sample(sample: zenoh.Sample) -> LivelinessEvent:
    """The event for a liveliness sample (PUT: appeared, DELETE: gone)."""
    return event_from_key(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)


__all__ = ["LivelinessEvent", "event_from_key", "event_from_sample"]
