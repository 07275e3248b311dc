"""What `skein swarm` sees of a running mission, from the messages on the swarm's keys.

`SwarmMonitor` is fed decoded messages with the receiver's clock `now` (wall seconds) and
keeps: every UAV's latest state and status, its flown track, every visit (all visitors of
each waypoint, so a repeated visit shows), the leader's assignments by epoch, and when
the mission started (the first UAV flying an assignment) and ended (the last waypoint's
first visit). `render_status` turns it into the live display. No I/O, no clock.

Given no fleet or waypoints (`learn=True`, `skein monitor` without a scenario), it
learns them from the messages: a UAV from its first state, status or token, a waypoint
from the first assignment or visit naming it (at most `MAX_LEARNED` of each; more are
counted in `refused`, never shown).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from comms.messages import (
    AgentMode,
    AgentStatus,
    Assignment,
    Command,
    Message,
    UavState,
    WaypointVisited,
)


@dataclass
class UavTrack:
    """One UAV as seen by the monitor."""

    uav_id: str
    state: UavState | None = None
    status: AgentStatus | None = None
    times: list[float] = field(default_factory=list)
    positions: list[tuple[float, ...]] = field(default_factory=list)
    alive: bool = False


@dataclass(frozen=True)
class SeenVisit:
    uav_id: str
    epoch: int
    at: float


MAX_LEARNED = 256
"""Most UAVs and most waypoints a learning monitor takes from the messages."""


class SwarmMonitor:
    """The mission as seen from the swarm's keys (states, statuses, visits, assignments)."""

    def __init__(self, uav_ids: Sequence[str] = (), waypoint_ids: Sequence[str] = (),
                 *, track_period_s: float = 0.0, learn: bool = False) -> None:
        self.uavs: dict[str, UavTrack] = {u: UavTrack(u) for u in uav_ids}
        self.waypoint_ids = tuple(waypoint_ids)
        self.learn = learn
        self.refused = 0
        """Messages of UAVs or waypoints past `MAX_LEARNED` (learning only)."""
        self.visits: dict[str, list[SeenVisit]] = {}
        self.routes_by_epoch: dict[int, dict[str, tuple[str, ...]]] = {}
        self.commands_by_epoch: dict[int, dict[str, Command]] = {}
        self.flying_since: float | None = None
        self.track_period_s = track_period_s
        self.messages = 0

    # --- input ----------------------------------------------------------------------

    def on_message(self, message: Message, now: float) -> None:
        self.messages += 1
        if isinstance(message, UavState):
            self._on_state(message, now)
        elif isinstance(message, AgentStatus):
            track = self._track(message.uav_id)
            if track is not None:
                track.status = message
        elif isinstance(message, WaypointVisited):
            self._visit(message.waypoint_id, message.uav_id, message.mission_epoch, now)
        elif isinstance(message, Assignment):
            if self.learn:
                self._track(message.uav_id)
                for w in message.waypoint_ids:
                    self._waypoint(w)
            self.routes_by_epoch.setdefault(message.mission_epoch, {})
            if message.command is Command.FLY:
                self.routes_by_epoch[message.mission_epoch][message.uav_id] = \
                    message.waypoint_ids
            self.commands_by_epoch.setdefault(message.mission_epoch, {})[message.uav_id] = \
                message.command

    def on_token(self, uav_id: str, alive: bool) -> None:
        track = self._track(uav_id) if alive else self.uavs.get(uav_id)
        if track is not None:
            track.alive = alive

    def _track(self, uav_id: str) -> UavTrack | None:
        """The UAV's track; a new one for a UAV not seen before when learning."""
        track = self.uavs.get(uav_id)
        if track is None and self.learn:
            if len(self.uavs) >= MAX_LEARNED:
                self.refused += 1
                return None
            track = self.uavs[uav_id] = UavTrack(uav_id)
        return track

    def _waypoint(self, waypoint_id: str) -> bool:
        """Whether the waypoint is one of the mission's (learnt now if learning)."""
        if waypoint_id in self.waypoint_ids:
            return True
        if not self.learn:
            return True  # a scenario's monitor keeps every visit (repeats of strangers too)
        if len(self.waypoint_ids) >= MAX_LEARNED:
            self.refused += 1
            return False
        self.waypoint_ids = (*self.waypoint_ids, waypoint_id)
        return True

    def _on_state(self, state: UavState, now: float) -> None:
        track = self._track(state.uav_id)
        if track is None:
            return
        track.state = state
        if not track.times or now - track.times[-1] >= self.track_period_s:
            track.times.append(now)
            track.positions.append(tuple(state.position_enu_m))
        if self.flying_since is None and state.mode is AgentMode.FLYING \
                and state.mission_epoch > 0:
            self.flying_since = now
        for w in state.visited_waypoint_ids:
            self._visit(w, state.uav_id, state.mission_epoch, now)

    def _visit(self, waypoint_id: str, uav_id: str, epoch: int, now: float) -> None:
        if not self._waypoint(waypoint_id):
            return
        seen = self.visits.setdefault(waypoint_id, [])
        if all(v.uav_id != uav_id for v in seen):
            seen.append(SeenVisit(uav_id, epoch, now))

    # --- queries --------------------------------------------------------------------

    @property
    def visited(self) -> tuple[str, ...]:
        return tuple(w for w in self.waypoint_ids if self.visits.get(w))

    @property
    def complete(self) -> bool:
        return len(self.visited) == len(self.waypoint_ids)

    @property
    def repeated_visits(self) -> dict[str, list[str]]:
        """Waypoint → its visitors, for every waypoint visited by more than one UAV."""
        return {w: [v.uav_id for v in seen] for w, seen in self.visits.items() if len(seen) > 1}

    @property
    def completed_at(self) -> float | None:
        """When the last waypoint was first visited (receiver's clock)."""
        if not self.complete:
            return None
        return max(self.visits[w][0].at for w in self.waypoint_ids)

    @property
    def epoch(self) -> int:
        return max(self.routes_by_epoch, default=0)

    def first_routes(self) -> dict[str, tuple[str, ...]] | None:
        """The routes of the first epoch that gave any UAV waypoints to fly."""
        for epoch in sorted(self.routes_by_epoch):
            routes = self.routes_by_epoch[epoch]
            if any(routes.values()):
                return dict(routes)
        return None

    def visited_by(self, uav_id: str) -> int:
        return sum(1 for seen in self.visits.values() if seen and seen[0].uav_id == uav_id)


def _gap_ms(status: AgentStatus | None) -> str:
    if status is None or status.max_setpoint_gap_s is None:
        return "-"
    return f"{status.max_setpoint_gap_s * 1000:.0f}"


def _resort(status: AgentStatus | None) -> str:
    if status is None or status.last_plan_status is None:
        return "-"
    return status.last_plan_status.value


def _battery(state: UavState) -> str:
    if state.battery_remaining is None:
        return "-"
    return f"{state.battery_remaining * 100:.0f}%"


def render_status(monitor: SwarmMonitor, elapsed_s: float, time_scale: float) -> list[str]:
    """The live display: a header line and one line per UAV (its mode, epoch, next
    waypoint, waypoints it visited first, position, plans that were not optimal, the
    resort of its last plan, its largest setpoint gap, messages it dropped, battery)."""
    visited = len(monitor.visited)
    repeated = len(monitor.repeated_visits)
    header = (f"t {elapsed_s:6.1f} s (sim {elapsed_s * time_scale:6.1f} s)  "
              f"epoch {monitor.epoch}  visited {visited}/{len(monitor.waypoint_ids)}"
              + (f"  REPEATED {repeated}" if repeated else ""))
    lines = [header, f"{'uav':<8} {'mode':<10} {'epoch':>5} {'next':<8} {'done':>4} "
                     f"{'position':>16} {'fallbk':>6} {'resort':<9} {'gap ms':>6} {'drop':>4} "
                     f"{'batt':>4}"]
    for uav_id, track in monitor.uavs.items():
        s, st = track.state, track.status
        if s is None:
            lines.append(f"{uav_id:<8} {'-' if not track.alive else 'starting':<10}")
            continue
        pos = ",".join(f"{x:.0f}" for x in s.position_enu_m)
        mode = s.mode.value if track.alive else "gone"
        lines.append(
            f"{uav_id:<8} {mode:<10} {s.mission_epoch:>5} {s.next_waypoint_id or '-':<8} "
            f"{monitor.visited_by(uav_id):>4} {pos:>16} "
            f"{st.fallback_count if st else '-':>6} {_resort(st):<9} {_gap_ms(st):>6} "
            f"{st.dropped_message_count if st else '-':>4} {_battery(s):>4}")
    return lines


def render_line(monitor: SwarmMonitor, elapsed_s: float, time_scale: float) -> str:
    """One plain-text progress line (when the output is not a terminal)."""
    parts = []
    for uav_id, track in monitor.uavs.items():
        s = track.state
        mode = "-" if s is None else (s.mode.value if track.alive else "gone")
        nxt = "" if s is None or s.next_waypoint_id is None else f">{s.next_waypoint_id}"
        parts.append(f"{uav_id} {mode}{nxt}")
    return (f"[{elapsed_s:6.1f} s] epoch {monitor.epoch}, visited "
            f"{len(monitor.visited)}/{len(monitor.waypoint_ids)}: " + "; ".join(parts))


__all__ = ["MAX_LEARNED", "SeenVisit", "SwarmMonitor", "UavTrack", "render_line", "render_status"]
