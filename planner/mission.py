"""The whole mission offline: every UAV flies its route in closed loop in simulated time (§5).

At every step ``t_k = k Δt`` each UAV that still has waypoints plans with the
receding-horizon step from its state, deconflicting against the other UAVs'
plans of the step before (what a live agent would have received), and flies
the step's first input for ``Δt`` on the point-mass model (the double integrator
of eq. 9, :func:`planner.pointmass.double_integrator_step`: what the planner
assumed; the live agent gets the same by streaming the planned velocity ramp at
10 Hz or more). A UAV that has visited its last
waypoint brakes and holds. An unknown obstacle becomes known when a UAV comes
within the scenario's ``sensor_range``; from then on every plan includes it and
the cost maps are rebuilt.

Pure and deterministic: with ``clock=None`` and a budget no solve reaches, the
same scenario gives the same flights.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from planner.geometry import FloatArray, Polytope, segment_is_free
from planner.horizon import OtherPlan, PlanStatus, StepInput, StepResult, plan_step
from planner.navigator import Navigator, NavigatorSettings, WorldMap, newly_seen, resample_plan
from planner.pointmass import double_integrator_step, track_velocity
from planner.scenario import Scenario

Clock = Callable[[], float]

OFFLINE_BUDGET_S = 30.0
"""Budget of each solve offline: a safety stop no solve should reach. Offline missions run in
simulated time, so no solve should be cut short by the wall clock (that would make the
result depend on the machine)."""


@dataclass(frozen=True)
class SolveEvent:
    """One solve as it happened, for recorders: who, when (simulated), input and result."""

    uav_id: str
    step: int
    t: float
    inp: StepInput
    result: StepResult
    obstacle_map_version: int


@dataclass
class StepStats:
    """Per-step solver statistics of one UAV."""

    step: int
    t: float
    status: PlanStatus
    objective: float | None
    mip_gap: float | None
    nodes: int
    variables: int
    binaries: int
    rows: int
    variables_unpruned: int
    binaries_unpruned: int
    rows_unpruned: int
    solve_time_s: float | None
    note: str


@dataclass
class Flight:
    """One UAV's flown trajectory: one row per step, ``t[0] = 0`` the start."""

    uav_id: str
    route: tuple[str, ...]
    t: list[float] = field(default_factory=list)
    position: list[FloatArray] = field(default_factory=list)
    velocity: list[FloatArray] = field(default_factory=list)
    visits: dict[str, float] = field(default_factory=dict)
    steps: list[StepStats] = field(default_factory=list)

    @property
    def completed(self) -> bool:
        return len(self.visits) == len(self.route)

    def positions(self) -> FloatArray:
        return np.array(self.position)

    def velocities(self) -> FloatArray:
        return np.array(self.velocity)


@dataclass
class MissionResult:
    scenario: str
    flights: dict[str, Flight]
    discoveries: list[tuple[float, str, str]]
    """(t, UAV that saw it, obstacle id)."""
    dt: float
    steps: int

    @property
    def completed(self) -> bool:
        return all(f.completed for f in self.flights.values())

    @property
    def mission_time(self) -> float:
        """Time of the last waypoint visit [s] (inf when the mission did not complete)."""
        if not self.completed:
            return float("inf")
        times = [t for f in self.flights.values() for t in f.visits.values()]
        return max(times, default=0.0)

    def statuses(self) -> dict[str, int]:
        counts = {s.value: 0 for s in PlanStatus}
        for f in self.flights.values():
            for s in f.steps:
                counts[s.status.value] += 1
        return counts


def fly_mission(
    scenario: Scenario,
    routes: Mapping[str, Sequence[str]],
    *,
    budget_s: float | None = None,
    clock: Clock | None = None,
    on_solve: Callable[[SolveEvent], None] | None = None,
    max_steps: int | None = None,
    **option_overrides: Any,
) -> MissionResult:
    """Fly every UAV of ``scenario`` along ``routes`` (UAV id → waypoint ids) in closed loop.

    ``budget_s`` [s] is each solve's wall-clock budget (default: a safety stop of
    :data:`OFFLINE_BUDGET_S`, so that results do not depend on the machine);
    ``clock`` only measures solve times; ``on_solve`` sees every solve.
    """
    dt = scenario.planning.dt
    n_max = scenario.planning.max_steps if max_steps is None else max_steps
    world = WorldMap.of_scenario(scenario)
    unknown = [o for o in scenario.enlarged_obstacles() if not o.known]

    navs: dict[str, Navigator] = {}
    flights: dict[str, Flight] = {}
    state: dict[str, tuple[FloatArray, FloatArray]] = {}
    plans: dict[str, FloatArray] = {}
    for vehicle in scenario.vehicles:
        route = tuple(routes.get(vehicle.id, ()))
        settings = NavigatorSettings.of_scenario(
            scenario, vehicle.id,
            budget_s=OFFLINE_BUDGET_S if budget_s is None else budget_s, **option_overrides)
        navs[vehicle.id] = Navigator(settings, world, route)
        p0 = np.array(vehicle.start, dtype=np.float64)
        v0 = np.zeros(scenario.dim)
        state[vehicle.id] = (p0, v0)
        flights[vehicle.id] = Flight(vehicle.id, route, [0.0], [p0.copy()], [v0.copy()])
        plans[vehicle.id] = np.repeat(p0[None, :], scenario.planning.horizon + 1, axis=0)
    discoveries: list[tuple[float, str, str]] = []
    horizon = scenario.planning.horizon

    k = 0
    while k < n_max and not all(n.done for n in navs.values()):
        t = k * dt
        for uav in navs:
            seen = newly_seen(unknown, state[uav][0], scenario.sensor_range, world)
            if seen and world.add_obstacles(seen):
                discoveries.extend((t, uav, o.id) for o in seen)
        previous = dict(plans)
        results: dict[str, StepResult] = {}
        for uav, nav in navs.items():
            if nav.done:
                continue
            others = [OtherPlan(o, resample_plan(previous[o], t - dt if k else t, dt, t,
                                                 horizon))
                      for o in navs if o != uav]
            p, v = state[uav]
            inp = nav.step_input(p, v, others)
            res = plan_step(inp, clock)
            nav.accept(inp, res)
            results[uav] = res
            flights[uav].steps.append(_stats(k, t, res))
            if on_solve is not None:
                on_solve(SolveEvent(uav, k, t, inp, res, world.version))
        for uav, nav in navs.items():
            p, v = state[uav]
            a_max = nav.settings.limits.a_max
            if uav in results:
                nxt = double_integrator_step(p, v, results[uav].setpoint.acceleration, dt)
                plans[uav] = results[uav].positions
            else:  # holding: brake to a stop and stay
                nxt = track_velocity(p, v, np.zeros_like(v), a_max, dt)
                plans[uav] = np.repeat(p[None, :], horizon + 1, axis=0)
            state[uav] = (nxt.position, nxt.velocity)
        k += 1
        for uav, nav in navs.items():
            p, v = state[uav]
            fl = flights[uav]
            fl.t.append(k * dt)
            fl.position.append(p.copy())
            fl.velocity.append(v.copy())
            while (w := nav.check_visit(p)) is not None:
                fl.visits[w] = k * dt
    return MissionResult(scenario.name, flights, discoveries, dt, k)


def _stats(k: int, t: float, r: StepResult) -> StepStats:
    return StepStats(
        step=k, t=t, status=r.status, objective=r.objective, mip_gap=r.mip_gap,
        nodes=r.nodes, variables=r.size.variables, binaries=r.size.binaries, rows=r.size.rows,
        variables_unpruned=r.size_unpruned.variables,
        binaries_unpruned=r.size_unpruned.binaries, rows_unpruned=r.size_unpruned.rows,
        solve_time_s=r.timings.total_s if r.timings.total_s is not None else r.timings.milp_s,
        note=r.note,
    )


# ----------------------------------------------------------------------------- checks


def flight_violations(
    scenario: Scenario, flight: Flight, *, obstacles: Sequence[Polytope] | None = None,
    speed_tol: float = 1e-6, accel_tol: float = 1e-6, depth_tol: float = 1e-6,
) -> list[str]:
    """What is wrong with a flown trajectory: segments through obstacles, limits exceeded.

    Segments (not only samples) are checked against every obstacle, unknown
    ones included, enlarged by the safety margin, and the terrain.
    """
    vehicle = scenario.vehicles[scenario.vehicle_index(flight.uav_id)]
    obs = tuple(obstacles) if obstacles is not None else scenario.planning_obstacles(
        known_only=False)
    pos = flight.positions()
    vel = flight.velocities()
    dt = scenario.planning.dt
    out: list[str] = []
    for i in range(len(pos) - 1):
        if not segment_is_free(obs, pos[i], pos[i + 1], tol=depth_tol):
            out.append(f"t={flight.t[i]:g}: segment enters an obstacle")
    speed = np.linalg.norm(vel, axis=1)
    for j in np.nonzero(speed > vehicle.v_max * (1 + speed_tol) + speed_tol)[0]:
        out.append(f"t={flight.t[j]:g}: speed {speed[j]:.4f} > v_max {vehicle.v_max:g}")
    acc = np.linalg.norm(np.diff(vel, axis=0), axis=1) / dt
    for j in np.nonzero(acc > vehicle.a_max * (1 + accel_tol) + accel_tol)[0]:
        out.append(f"t={flight.t[j]:g}: acceleration {acc[j]:.4f} > a_max {vehicle.a_max:g}")
    if scenario.floor_z is not None:
        for j in np.nonzero(pos[:, 2] < scenario.floor_z - depth_tol)[0]:
            out.append(f"t={flight.t[j]:g}: altitude {pos[j, 2]:.3f} below the floor")
    if not np.all(np.isfinite(pos)) or not np.all(np.isfinite(vel)):
        out.append("non-finite state")
    return out


def path_length(flight: Flight) -> float:
    pos = flight.positions()
    return float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))


# ----------------------------------------------------------------------------- report


def mission_report(result: MissionResult, *, timings: bool = False) -> dict[str, Any]:
    """The flight part of the result file (README, "Result format").

    Without ``timings`` the report is a pure function of the scenario (solve
    times are the only wall-clock figures).
    """
    flights: dict[str, Any] = {}
    for uav, f in result.flights.items():
        steps = []
        for s in f.steps:
            row = {"step": s.step, "t_s": s.t, "status": s.status.value, "objective": s.objective,
                   "mip_gap": s.mip_gap, "nodes": s.nodes,
                   "milp": [s.variables, s.binaries, s.rows],
                   "milp_unpruned": [s.variables_unpruned, s.binaries_unpruned,
                                     s.rows_unpruned]}
            if timings:
                row["solve_time_s"] = s.solve_time_s
            if s.note:
                row["note"] = s.note
            steps.append(row)
        flights[uav] = {
            "route": list(f.route),
            "completed": f.completed,
            "visits_s": f.visits,
            "path_length_m": path_length(f),
            "t": f.t,
            "position": f.positions().tolist(),
            "velocity": f.velocities().tolist(),
            "steps": steps,
        }
    return {
        "dt_s": result.dt,
        "steps": result.steps,
        "completed": result.completed,
        "mission_time_s": result.mission_time if result.completed else None,
        "statuses": result.statuses(),
        "discoveries": [{"t_s": t, "uav": u, "obstacle": o} for t, u, o in result.discoveries],
        "flights": flights,
    }
