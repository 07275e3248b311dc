"""The end-of-mission summary of `skein swarm`: the live mission against the offline plan.

Live mission time: from the first UAV flying an assignment to the last waypoint's first
visit, in scenario seconds (wall seconds × time scale). The offline plan
(`planner.mission.fly_mission`) flies the same first assignment from the same starts in
simulated time; its mission time is the last visit from t = 0.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agent.cli.swarm_monitor import SwarmMonitor
from planner.scenario import Scenario
from replay.sim.stats import SimStats, read_stats


@dataclass(frozen=True)
class VehicleFigures:
    """What a simulated vehicle saw: setpoints received, the largest gap between two
    in offboard (wall seconds), and how often its offboard-loss failsafe triggered."""

    setpoints: int
    max_gap_s: float
    failsafes: int

    @classmethod
    def of(cls, stats: SimStats) -> VehicleFigures:
        return cls(stats.setpoints_received, stats.max_offboard_gap_s, stats.failsafe_count)


def read_vehicle_figures(path: Path) -> dict[str, VehicleFigures]:
    """The per-vehicle figures from the stats file of `skein sim --stats` (raises OSError
    or `replay.sim.stats.StatsFileError`)."""
    return {uav: VehicleFigures.of(s) for uav, s in read_stats(path).items()}


def offline_mission_time(scenario: Scenario, routes: Mapping[str, Sequence[str]]) -> float | None:
    """Mission time [s] of the offline closed-loop plan of `routes` (None: incomplete)."""
    from planner.mission import fly_mission

    with _stdout_silenced():  # HiGHS prints a banner on the C-level stdout
        result = fly_mission(scenario, {u: list(r) for u, r in routes.items()})
    return result.mission_time if result.completed else None


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class SwarmReport:
    """The summary of one `skein swarm` run."""

    scenario: str
    time_scale: float
    complete: bool
    waypoints: int
    visits: Mapping[str, str]
    """Waypoint → the UAV that visited it first."""
    repeated_visits: Mapping[str, list[str]]
    mission_time_s: float | None
    """Live, scenario seconds (see the module docstring)."""
    offline_mission_time_s: float | None
    first_routes: Mapping[str, tuple[str, ...]] | None
    epochs: int
    fallbacks: Mapping[str, int]
    max_setpoint_gap_s: Mapping[str, float | None]
    """Largest gap between two setpoints sent, per agent (AgentStatus), wall seconds."""
    max_solve_s: Mapping[str, float | None]
    overruns: Mapping[str, int]
    """Consecutive missed budgets in each agent's last status."""
    dropped_messages: Mapping[str, int]
    """Malformed messages dropped, per agent and by the leader ("leader")."""
    vehicles: Mapping[str, VehicleFigures] = field(default_factory=dict)
    wall_time_s: float | None = None
    rejected_messages: Mapping[str, Mapping[str, int]] = field(default_factory=dict)
    """Well-formed messages refused by the trust rules, by reason, per agent and by
    the leader ("leader")."""
    leader_exit: int | None = None
    plot: str | None = None
    notes: tuple[str, ...] = ()

    @property
    def ratio(self) -> float | None:
        if self.mission_time_s is None or not self.offline_mission_time_s:
            return None
        return self.mission_time_s / self.offline_mission_time_s

    @property
    def ok(self) -> bool:
        return self.complete and not self.repeated_visits

    def to_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "time_scale": self.time_scale,
            "complete": self.complete,
            "waypoints": self.waypoints,
            "visited": len(self.visits),
            "visits": dict(self.visits),
            "repeated_visits": dict(self.repeated_visits),
            "mission_time_s": _round(self.mission_time_s),
            "offline_mission_time_s": _round(self.offline_mission_time_s),
            "ratio_to_offline": _round(self.ratio),
            "first_routes": None if self.first_routes is None
            else {u: list(r) for u, r in self.first_routes.items()},
            "epochs": self.epochs,
            "fallbacks": dict(self.fallbacks),
            "max_setpoint_gap_s": {u: _round(g) for u, g in self.max_setpoint_gap_s.items()},
            "max_solve_s": {u: _round(g) for u, g in self.max_solve_s.items()},
            "consecutive_overruns": dict(self.overruns),
            "dropped_messages": dict(self.dropped_messages),
            "rejected_messages": {u: dict(r) for u, r in self.rejected_messages.items()},
            "vehicles": {u: {"setpoints": v.setpoints, "max_gap_s": v.max_gap_s,
                             "failsafes": v.failsafes} for u, v in self.vehicles.items()},
            "wall_time_s": _round(self.wall_time_s),
            "leader_exit": self.leader_exit,
            "plot": self.plot,
            "notes": list(self.notes),
        }

    def lines(self) -> list[str]:
        """The human summary."""
        out = [f"{self.scenario}: {'complete' if self.complete else 'INCOMPLETE'}, "
               f"{len(self.visits)}/{self.waypoints} waypoints visited"
               + (f", {len(self.repeated_visits)} visited more than once: "
                  f"{dict(self.repeated_visits)}" if self.repeated_visits else
                  ", each exactly once" if self.complete else "")]
        if self.mission_time_s is not None:
            text = f"mission time {self.mission_time_s:.1f} s"
            if self.offline_mission_time_s is not None and self.ratio is not None:
                text += (f" against the offline plan's {self.offline_mission_time_s:.1f} s "
                         f"({(self.ratio - 1) * 100:+.1f} %)")
            out.append(text + f" (time scale {self.time_scale:g})")
        out.append(f"epochs {self.epochs}; fallbacks {sum(self.fallbacks.values())} "
                   f"({_per_uav(self.fallbacks)})")
        gaps = [g for g in self.max_setpoint_gap_s.values() if g is not None]
        if gaps:
            out.append(f"largest setpoint gap {max(gaps) * 1000:.0f} ms sent by the agents"
                       + (f", {max(v.max_gap_s for v in self.vehicles.values()) * 1000:.0f} ms "
                          f"seen by the vehicles" if self.vehicles else ""))
        solves = [s for s in self.max_solve_s.values() if s is not None]
        if solves:
            out.append(f"longest solve {max(solves) * 1000:.0f} ms")
        dropped = sum(self.dropped_messages.values())
        if dropped:
            out.append(f"malformed messages dropped: {dropped} ({_per_uav(self.dropped_messages)})")
        refused = {u: sum(r.values()) for u, r in self.rejected_messages.items() if r}
        if refused:
            out.append(f"messages refused by the trust rules: {sum(refused.values())} "
                       f"({_per_uav(refused)})")
        out.extend(self.notes)
        if self.plot:
            out.append(f"plot: {self.plot}")
        return out


def _per_uav(values: Mapping[str, int]) -> str:
    return ", ".join(f"{u} {v}" for u, v in values.items())


def _round(x: float | None, digits: int = 4) -> float | None:
    return None if x is None or not math.isfinite(x) else round(x, digits)


def build_report(
    monitor: SwarmMonitor,
    scenario: Scenario,
    time_scale: float,
    *,
    offline_mission_time_s: float | None = None,
    leader_summary: Mapping[str, Any] | None = None,
    vehicles: Mapping[str, VehicleFigures] | None = None,
    wall_time_s: float | None = None,
    leader_exit: int | None = None,
    plot: str | None = None,
    notes: Sequence[str] = (),
) -> SwarmReport:
    mission_time = None
    if monitor.flying_since is not None and monitor.completed_at is not None:
        mission_time = (monitor.completed_at - monitor.flying_since) * time_scale
    statuses = {u: t.status for u, t in monitor.uavs.items()}
    dropped = {u: s.dropped_message_count for u, s in statuses.items() if s is not None}
    if leader_summary is not None and "dropped_messages" in leader_summary:
        dropped["leader"] = int(leader_summary["dropped_messages"])
    rejected = {u: {r.reason: r.count for r in s.rejected_by_reason}
                for u, s in statuses.items() if s is not None}
    if leader_summary is not None and isinstance(leader_summary.get("rejected"), dict):
        rejected["leader"] = {str(k): int(v) for k, v in leader_summary["rejected"].items()}
    epochs = len(leader_summary["epochs"]) if leader_summary is not None \
        and "epochs" in leader_summary else len(monitor.routes_by_epoch)
    return SwarmReport(
        scenario=scenario.name,
        time_scale=time_scale,
        complete=monitor.complete,
        waypoints=len(monitor.waypoint_ids),
        visits={w: monitor.visits[w][0].uav_id for w in monitor.visited},
        repeated_visits=monitor.repeated_visits,
        mission_time_s=mission_time,
        offline_mission_time_s=offline_mission_time_s,
        first_routes=monitor.first_routes(),
        epochs=epochs,
        fallbacks={u: s.fallback_count for u, s in statuses.items() if s is not None},
        max_setpoint_gap_s={u: s.max_setpoint_gap_s for u, s in statuses.items()
                            if s is not None},
        max_solve_s={u: s.max_solve_s for u, s in statuses.items() if s is not None},
        overruns={u: s.consecutive_overruns for u, s in statuses.items() if s is not None},
        dropped_messages=dropped,
        rejected_messages=rejected,
        vehicles=dict(vehicles or {}),
        wall_time_s=wall_time_s,
        leader_exit=leader_exit,
        plot=plot,
        notes=tuple(notes),
    )


def plot_tracks(monitor: SwarmMonitor, scenario: Scenario, out: Path, title: str = "") -> None:
    """The flown tracks (from the states received) over the scenario's map."""
    from replay.plots import plot_trajectories

    tracks = {u: np.array(t.positions) for u, t in monitor.uavs.items() if t.positions}
    plot_trajectories(scenario, tracks, out, title=title)


__all__ = [
    "SwarmReport",
    "VehicleFigures",
    "build_report",
    "offline_mission_time",
    "plot_tracks",
    "read_vehicle_figures",
]
