"""A recording read for the re-flight (:mod:`replay.resim`), on each UAV's mission time.

Per UAV: its solves, states, visits and assignments; for the whole file: every
cost map and route distance the recording used, and what the re-flight needs of
the scenario (its waypoints, how graphs are built).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planner.fields import ScenarioError
from planner.geometry import FloatArray
from planner.horizon import CostMapData, PlanStatus
from planner.scenario import Scenario, load_scenario, scenario_from_dict
from planner.scenario_text import parse_yaml
from replay.reader import Recording
from replay.replayer import RecordedSolve, recorded_solves
from replay.solve_log import TOPIC_ASSIGNMENT, TOPIC_STATE, TOPIC_VISIT

TIME_EPS_S = 1e-6
"""Two times this close are the same instant (recorded times are rounded to ns)."""


class ResimError(ValueError):
    """The recording cannot be re-flown (no solve in it, no scenario)."""



@dataclass(frozen=True)
class WorldSpec:
    """What the re-flight needs of the scenario: the waypoints, and how graphs are built."""

    waypoints: Mapping[str, tuple[float, ...]]
    floor_z: float | None = None
    node_spacing: float | None = None

    @classmethod
    def of_scenario(cls, scenario: Scenario) -> WorldSpec:
        return cls({w.id: tuple(float(x) for x in w.position) for w in scenario.waypoints},
                   scenario.floor_z, scenario.graph_node_spacing)


@dataclass
class RecordedMaps:
    """Every cost map and route distance the recording used, by obstacle set and goal."""

    cost_maps: dict[tuple[str, bytes], CostMapData] = field(default_factory=dict)
    distances: dict[tuple[str, bytes, bytes], float] = field(default_factory=dict)

    def learn(self, solve: RecordedSolve) -> None:
        inp = solve.inp
        digest = inp.obstacles.digest
        for g in inp.goals:
            self.cost_maps.setdefault((digest, g.position.tobytes()), g.cost_map)
        if len(inp.goals) == 2:
            key = (digest, inp.goals[0].position.tobytes(), inp.goals[1].position.tobytes())
            self.distances.setdefault(key, inp.route_distance)


@dataclass
class RecordedUav:
    """One UAV's part of a recording; times are mission seconds (the solves' ``t_s``)."""

    uav_id: str
    solves: list[RecordedSolve]
    """In time order; never empty."""
    states: list[tuple[float, FloatArray]] = field(default_factory=list)
    """(t, position) of every recorded state, in time order."""
    visits: dict[str, float] = field(default_factory=dict)
    routes: list[tuple[float, tuple[str, ...]]] = field(default_factory=list)
    """(t, route) of every recorded assignment for this UAV, in time order."""
    time_scale: float = 1.0
    """Mission seconds per logged second (a live agent's ``time_scale``)."""

    def __post_init__(self) -> None:
        self._times = [s.t_s for s in self.solves]

    @property
    def t0_s(self) -> float:
        return self.solves[0].t_s

    @property
    def end_s(self) -> float:
        """The last time the recording knows anything of this UAV."""
        ends = [self.solves[-1].t_s, *(t for t, _ in self.states[-1:]),
                *self.visits.values()]
        return max(ends)

    @property
    def cut_short(self) -> int:
        """Recorded solves cut short by their wall-clock budget (not reproducible)."""
        return sum(1 for s in self.solves if s.result["status"] == PlanStatus.INCUMBENT.value
                   or "time limit" in str(s.result.get("mip_status", "")).lower())

    @property
    def fallbacks(self) -> int:
        """Recorded solves that fell back to the corridor QP or braking."""
        return sum(1 for s in self.solves if s.result["status"] in (
            PlanStatus.CORRIDOR.value, PlanStatus.BRAKE.value))

    def base(self, t: float) -> RecordedSolve:
        """The latest recorded solve at or before ``t`` (the first one before it)."""
        i = bisect.bisect_right(self._times, t + TIME_EPS_S) - 1
        return self.solves[max(i, 0)]

    def latency_s(self, solve: RecordedSolve) -> float:
        """How long the recorded solve took, in mission seconds (0 when not recorded)."""
        total = solve.result.get("timings", {}).get("total_s")
        if not isinstance(total, int | float) or not math.isfinite(total):
            return 0.0
        return max(0.0, float(total) * self.time_scale)

    def route_at(self, t: float) -> tuple[str, ...]:
        """The route of the latest assignment at or before ``t`` (the first one before it)."""
        if not self.routes:
            return ()
        chosen = self.routes[0][1]
        for t_a, route in self.routes:
            if t_a <= t + TIME_EPS_S:
                chosen = route
        return chosen

    @property
    def final_route(self) -> tuple[str, ...]:
        return self.routes[-1][1] if self.routes else ()

    @property
    def completed(self) -> bool:
        """The recording shows the whole final route visited."""
        route = self.final_route
        return bool(route) and all(w in self.visits for w in route)


@dataclass
class RecordedMission:
    path: Path
    complete_file: bool
    source: str
    world: WorldSpec
    maps: RecordedMaps
    uavs: dict[str, RecordedUav]
    skipped: dict[str, str]
    """UAVs that appear in the recording but cannot be re-flown, with the reason."""


class _TimeMap:
    """Log time [ns] to mission time [s] for one UAV, from its solves (log time, t_s).

    Exact at a solve's own log time; elsewhere the least-squares line through all
    pairs (live agents log Unix time, and mission time runs ``time_scale`` faster).
    """

    def __init__(self, solves: Sequence[RecordedSolve]) -> None:
        self._exact = {s.log_time_ns: s.t_s for s in solves}
        self._ns0 = solves[0].log_time_ns
        x = np.array([(s.log_time_ns - self._ns0) * 1e-9 for s in solves])
        y = np.array([s.t_s for s in solves])
        if len(solves) >= 2 and np.ptp(x) > 0:
            self._slope, self._offset = (float(c) for c in np.polyfit(x, y, 1))
        else:
            self._slope, self._offset = 1.0, float(y[0])

    @property
    def scale(self) -> float:
        """Mission seconds per logged second (an agent's ``time_scale``; 1 offline)."""
        return self._slope

    def __call__(self, log_time_ns: int) -> float:
        exact = self._exact.get(log_time_ns)
        if exact is not None:
            return exact
        return self._offset + self._slope * (log_time_ns - self._ns0) * 1e-9


def recorded_scenario(rec: Recording) -> Scenario:
    """The scenario the recording was flown with: its attachment, else the file it names."""
    meta = rec.metadata().get("skein.solves", {})
    source = meta.get("scenario_file", "")
    attached = next((a for a in rec.attachments() if a.name == "scenario"), None)
    problems = []
    if attached is not None:
        base = Path(source).parent if source else rec.path.parent
        try:
            data = parse_yaml(attached.data.decode("utf-8"), "attached scenario")
            return scenario_from_dict(data, base_dir=base, name=meta.get("scenario", "scenario"),
                                      source=source)
        except (UnicodeDecodeError, ScenarioError) as exc:
            problems.append(f"attached scenario: {exc}")
    if source and Path(source).is_file():
        try:
            return load_scenario(source)
        except ScenarioError as exc:
            problems.append(str(exc))
    why = "; ".join(problems) or "no scenario attached and no scenario file named"
    raise ResimError(f"{rec.path}: cannot rebuild the scenario ({why})")


def read_mission(path: str | Path) -> RecordedMission:
    """Everything the re-flight needs from a recording (finished or cut short)."""
    rec = Recording(path)
    by_uav: dict[str, list[RecordedSolve]] = {}
    maps = RecordedMaps()
    for s in recorded_solves(path):
        by_uav.setdefault(s.uav_id, []).append(s)
        maps.learn(s)
    mentioned: set[str] = set()
    raw_states: dict[str, list[tuple[int, FloatArray]]] = {}
    raw_routes: dict[str, list[tuple[int, tuple[str, ...]]]] = {}
    visits: dict[str, dict[str, float]] = {}
    for m in rec.messages([TOPIC_STATE, TOPIC_VISIT, TOPIC_ASSIGNMENT]):
        p = m.payload
        if m.topic == TOPIC_STATE:
            pos = np.array(p["position_enu_m"], dtype=np.float64)
            raw_states.setdefault(p["uav_id"], []).append((m.log_time_ns, pos))
            mentioned.add(p["uav_id"])
        elif m.topic == TOPIC_VISIT:
            visits.setdefault(p["uav_id"], {}).setdefault(p["waypoint_id"], float(p["t_s"]))
        else:
            for uav, route in p["routes"].items():
                raw_routes.setdefault(uav, []).append((m.log_time_ns, tuple(route)))
                mentioned.add(uav)
    if not by_uav:
        raise ResimError(f"{path}: no solve in the recording, nothing to re-fly")
    uavs: dict[str, RecordedUav] = {}
    for uav, solves in by_uav.items():
        solves.sort(key=lambda s: (s.t_s, s.step))
        to_s = _TimeMap(solves)
        dim = solves[0].inp.dim
        states = sorted(((to_s(ns), p[:dim]) for ns, p in raw_states.get(uav, [])),
                        key=lambda x: x[0])
        routes = sorted(((to_s(ns), r) for ns, r in raw_routes.get(uav, [])),
                        key=lambda x: x[0])
        uavs[uav] = RecordedUav(uav, solves, states, visits.get(uav, {}), routes, to_s.scale)
    skipped = {u: "no solve recorded (nothing to re-fly)" for u in sorted(mentioned - set(uavs))}
    source = rec.metadata().get("skein.solves", {}).get("source", "")
    return RecordedMission(Path(path), rec.complete, source,
                           WorldSpec.of_scenario(recorded_scenario(rec)), maps, uavs, skipped)
