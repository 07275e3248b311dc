"""One recorded UAV flown again in lock-step on a vehicle model (:mod:`replay.resim`)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import numpy as np

from planner.frames import enu_to_ned, ned_to_enu
from planner.geometry import FloatArray
from planner.horizon import StepResult, plan_step
from planner.navigator import Navigator, NavigatorSettings
from planner.pointmass import double_integrator_step
from replay.replayer import UNLIMITED_BUDGET_S, RecordedSolve
from replay.resim_recording import (
    TIME_EPS_S,
    RecordedMaps,
    RecordedUav,
    ResimError,
    WorldSpec,
)
from replay.resim_world import RecordedWorld, others_at
from replay.sim.autopilot import CommandResult, Mode, PointMassAutopilot
from replay.sim.autopilot import VehicleLimits as AutopilotLimits
from replay.sim.clock import LockStepClock

SETPOINT_RATE_HZ = 20.0
"""Velocity setpoints per second in the autopilot model (the agent's default rate)."""
PHYSICS_DT_S = 0.01
"""Physics step of the autopilot model (the MAVLink simulator's)."""
ALTITUDE_2D_M = 10.0
"""Height the autopilot model flies a 2D mission at (the planner controls x, y only)."""
OVERTIME_STEPS = 10
"""A UAV whose recording completed its route is re-flown up to this many steps (or half the
recorded flight, if longer) past the recorded end before it counts as not arriving."""


class Dynamics(StrEnum):
    """The vehicle model the re-flight flies (see :mod:`replay.resim`)."""

    INTEGRATOR = "integrator"
    AUTOPILOT = "autopilot"


@dataclass(frozen=True)
class ResimEvent:
    """Progress of a re-flight: a step flown, a waypoint reached, or a UAV done."""

    uav_id: str
    kind: str
    """'step', 'visit' or 'done'."""
    t_s: float
    end_s: float
    """Where this UAV's re-flight is expected to end (its recorded end) [s]."""
    waypoint: str = ""
    recorded_s: float | None = None
    """For a visit: when the recording made it (None: it did not)."""
    detail: str = ""


@dataclass
class FlownUav:
    """One UAV's re-flight: its trajectory, visits and solves."""

    uav_id: str
    dynamics: Dynamics
    t: list[float] = field(default_factory=list)
    position: list[FloatArray] = field(default_factory=list)
    velocity: list[FloatArray] = field(default_factory=list)
    visits: dict[str, float] = field(default_factory=dict)
    statuses: dict[str, int] = field(default_factory=dict)
    obstacle_changes_s: list[float] = field(default_factory=list)
    """Times at which the re-flight's obstacle set changed (a discovery, as recorded)."""
    ended: str = ""
    """'route done', 'end of the recording', 'time limit', or the planner error."""
    planner_error: bool = False
    wall_s: float = 0.0
    events: list[ResimEvent] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return sum(self.statuses.values())

    @property
    def end_s(self) -> float:
        return self.t[-1]

    @property
    def done(self) -> bool:
        return self.ended == "route done"


def _initial_route(uav: RecordedUav, spec: WorldSpec) -> tuple[str, ...]:
    """The route at the first solve, starting at the goal that solve flew to."""
    first = uav.solves[0]
    route = uav.route_at(first.t_s)
    goal = first.inp.goals[0].position
    if not route:  # no assignment recorded: the waypoints the solves aimed at, in order
        route = _route_of_goals(uav, spec)
    for i, w in enumerate(route):
        if w in spec.waypoints and np.array_equal(np.asarray(spec.waypoints[w]), goal):
            return route[i:]
    return route


def _route_of_goals(uav: RecordedUav, spec: WorldSpec) -> tuple[str, ...]:
    by_position = {np.asarray(p, dtype=np.float64).tobytes(): w for w, p in spec.waypoints.items()}
    route: list[str] = []
    for s in uav.solves:
        for g in s.inp.goals:
            w = by_position.get(g.position.tobytes())
            if w is not None and w not in route:
                route.append(w)
    return tuple(route)


def _solve_times(uav: RecordedUav) -> list[float]:
    """The recorded solve times, increasing (an agent solves every Δt, and again at once
    after a new obstacle or assignment; two solves at one instant count once)."""
    out: list[float] = []
    for s in uav.solves:
        if not out or s.t_s > out[-1] + TIME_EPS_S:
            out.append(s.t_s)
    return out


def _plan_velocity(velocities: FloatArray, dt: float, since_s: float) -> FloatArray:
    """A plan's velocity ``since_s`` after its start: linear between its points (constant
    acceleration per step, eq. 9), its first before the start and its last after the end."""
    u = since_s / dt
    last = velocities.shape[0] - 1
    if u <= 0.0:
        return np.asarray(velocities[0])
    if u >= last:
        return np.asarray(velocities[last])
    k = math.floor(u)
    w = u - k
    return np.asarray((1.0 - w) * velocities[k] + w * velocities[k + 1])


class _Flier:
    """One UAV flown again, one Δt at a time."""

    def __init__(self, uav: RecordedUav, spec: WorldSpec, maps: RecordedMaps,
                 dynamics: Dynamics, setpoint_rate_hz: float, latency: bool,
                 progress: Callable[[ResimEvent], None] | None) -> None:
        first = uav.solves[0]
        inp = first.inp
        self.uav = uav
        self.spec = spec
        self.maps = maps
        self.progress = progress
        self.dt = inp.options.dt
        self.t0 = first.t_s
        self.schedule = _solve_times(uav)
        self.k = 0
        """Steps flown; step k starts at :meth:`step_time` (k)."""
        self.dim = inp.dim
        self.limits = inp.limits
        settings = NavigatorSettings(inp.limits,
                                     replace(inp.options, budget_s=UNLIMITED_BUDGET_S),
                                     inp.d_sep, inp.floor_z, inp.keep_in)
        self.world = RecordedWorld(spec, inp.obstacles, maps, 0)
        self.nav = Navigator(settings, self.world, _initial_route(uav, spec))
        self.applied_routes = sum(1 for t, _ in uav.routes if t <= self.t0 + TIME_EPS_S)
        self.p = np.array(inp.position, dtype=np.float64)
        self.v = np.array(inp.velocity, dtype=np.float64)
        self.out = FlownUav(uav.uav_id, dynamics)
        self._sample(self.t0)
        if uav.completed:
            rec_end = max(uav.end_s, self.t0)
            self.t_limit = rec_end + max(OVERTIME_STEPS * self.dt, 0.5 * (rec_end - self.t0))
            self.limit_reason = "time limit"
        else:
            self.t_limit = uav.end_s
            self.limit_reason = "end of the recording"
        self.rate = setpoint_rate_hz
        self.latency = latency
        self.track: tuple[float, FloatArray] | None = None
        """The plan the autopilot stream follows: (its start time, its velocities)."""
        self.clock = LockStepClock(0.0)
        """The autopilot's time base (sim and link time), from the first solve."""
        self.autopilot = self._autopilot() if dynamics is Dynamics.AUTOPILOT else None

    def _autopilot(self) -> PointMassAutopilot:
        lim = self.limits
        three_d = self.dim == 3
        limits = AutopilotLimits(
            v_max_m_s=lim.v_max, a_max_m_s2=lim.a_max,
            vz_up_max_m_s=lim.climb if three_d else None,
            vz_down_max_m_s=lim.descent if three_d else None)
        p = self.p if three_d else np.array([self.p[0], self.p[1], ALTITUDE_2D_M])
        ned = enu_to_ned(p)
        # The ground far below: the planner keeps the vehicle above the terrain itself.
        ground = ned[2] + (1e6 if three_d else ALTITUDE_2D_M)
        ap = PointMassAutopilot([ned[0], ned[1], ground], limits, physics_dt_s=PHYSICS_DT_S)
        ap.position = np.array(ned, dtype=np.float64)
        ap.velocity = np.array(enu_to_ned(self.v), dtype=np.float64)
        ap.arm(force=True)
        ap.offboard_velocity(enu_to_ned(self.v), None, self.clock.link_s())
        if ap.set_mode(Mode.OFFBOARD, self.clock.link_s()) is not CommandResult.ACCEPTED:
            raise ResimError("the simulated autopilot refused OFFBOARD")
        return ap

    def _enu(self, ned: FloatArray) -> FloatArray:
        """The autopilot's NED vector in the planner's frame (2D: east, north; it flies level)."""
        return np.array(ned_to_enu(ned)[:self.dim], dtype=np.float64)

    @property
    def now(self) -> float:
        return self.out.t[-1]

    def step_time(self, k: int) -> float:
        """When step ``k`` solves: the recorded solve times, then every Δt."""
        n = len(self.schedule)
        return self.schedule[k] if k < n else self.schedule[-1] + (k - n + 1) * self.dt

    @property
    def active(self) -> bool:
        return not self.out.ended

    def _sample(self, t: float) -> None:
        self.out.t.append(t)
        self.out.position.append(self.p.copy())
        self.out.velocity.append(self.v.copy())

    def _event(self, kind: str, t: float, **kw: Any) -> None:
        event = ResimEvent(self.uav.uav_id, kind, t, self.uav.end_s, **kw)
        if kind != "step":
            self.out.events.append(event)
        if self.progress is not None:
            self.progress(event)

    def _visit(self, t: float) -> None:
        while (w := self.nav.check_visit(self.p)) is not None:
            self.out.visits[w] = t
            self._event("visit", t, waypoint=w, recorded_s=self.uav.visits.get(w))

    def _follow_recording(self, t: float) -> RecordedSolve:
        base = self.uav.base(t)
        if base.inp.obstacles.digest != self.world.obstacle_set.digest:
            self.world = RecordedWorld(self.spec, base.inp.obstacles, self.maps,
                                       self.world.version + 1)
            self.nav.world = self.world
            self.out.obstacle_changes_s.append(t)
        routes = self.uav.routes
        while (self.applied_routes < len(routes)
               and routes[self.applied_routes][0] <= t + TIME_EPS_S):
            route = routes[self.applied_routes][1]
            self.nav.set_route([w for w in route if w not in self.out.visits])
            self.applied_routes += 1
        return base

    def step(self) -> None:
        """Solve at the step's time and fly to the next step's (or end the re-flight)."""
        t = self.step_time(self.k)
        if t > self.t_limit + TIME_EPS_S:
            self._end(self.limit_reason)
            return
        base = self._follow_recording(t)
        if self.nav.done:
            self._end("route done")
            return
        try:
            inp = self.nav.step_input(self.p, self.v, others_at(base, t))
            res = plan_step(inp)
        except (ValueError, ArithmeticError) as exc:
            self.out.planner_error = True
            self._end(f"planner error at t = {t:g} s: {exc}")
            return
        self.nav.accept(inp, res)
        self.out.statuses[res.status.value] = self.out.statuses.get(res.status.value, 0) + 1
        if self.autopilot is None:
            self._fly_integrator(res)
        else:
            delay = min(self.uav.latency_s(base), self.dt) if self.latency else 0.0
            self._fly_autopilot(res, self.autopilot, delay)
        self._event("step", self.now)
        if self.nav.done:
            self._end("route done")

    def _fly_integrator(self, res: StepResult) -> None:
        """What fly_mission does: the step's first acceleration for Δt (eq. 9); a longer
        step flies the plan's next accelerations on, as the planned velocity ramp does."""
        t0, t1 = self.step_time(self.k), self.step_time(self.k + 1)
        left = t1 - t0
        if abs(left - self.dt) <= TIME_EPS_S:
            left = self.dt
        acc = [res.setpoint.acceleration, *res.accelerations[1:]]
        for j in range(len(acc) + 1):
            if left <= TIME_EPS_S:
                break
            h = min(left, self.dt) if j < len(acc) else left
            a = acc[j] if j < len(acc) else np.zeros(self.dim)
            nxt = double_integrator_step(self.p, self.v, a, h)
            self.p, self.v = nxt.position, nxt.velocity
            left -= h
        self.k += 1
        self._sample(t1)
        self._visit(t1)

    def _fly_autopilot(self, res: StepResult, ap: PointMassAutopilot, delay_s: float) -> None:
        """What a live agent does: stream the latest plan's velocity at each setpoint tick
        (linear between plan points). The new plan takes over ``delay_s`` into the step,
        when the recorded solve was back; until then the previous one is flown on (or
        zero, before the first). It holds (the re-flight ends) at its last waypoint."""
        t_start, t_end = self.step_time(self.k), self.step_time(self.k + 1)
        n = max(1, round((t_end - t_start) * self.rate))
        h = (t_end - t_start) / n
        previous = self.track
        self.track = (t_start, res.velocities)
        for i in range(n):
            tau = i * h
            if tau >= delay_s:
                command = _plan_velocity(res.velocities, self.dt, tau)
            elif previous is not None:
                command = _plan_velocity(previous[1], self.dt, t_start + tau - previous[0])
            else:
                command = np.zeros(self.dim)
            ap.offboard_velocity(enu_to_ned(command), None, self.clock.link_s())
            self.clock.advance(h)
            ap.advance_to(self.clock.sim_s())
            if ap.check_offboard_loss(self.clock.link_s()):
                raise ResimError("the simulated autopilot lost its setpoint stream")
            self.p = self._enu(ap.position)
            self.v = self._enu(ap.velocity)
            t = t_start + (i + 1) * h if i + 1 < n else t_end
            self._sample(t)
            self._visit(t)
            if self.nav.done:
                return
        self.k += 1

    def _end(self, why: str) -> None:
        self.out.ended = why
        self._event("done", self.now, detail=why)


def fly_uav(uav: RecordedUav, spec: WorldSpec, maps: RecordedMaps, dynamics: Dynamics, *,
            setpoint_rate_hz: float = SETPOINT_RATE_HZ, latency: bool = False,
            progress: Callable[[ResimEvent], None] | None = None) -> FlownUav:
    """Re-fly one UAV in lock-step: simulated time moves only once each solve is done.

    ``latency`` (autopilot model only): each new plan takes over as late into its step
    as the recorded solve at that time took, as in the live flight.
    """
    t_wall = time.perf_counter()
    flier = _Flier(uav, spec, maps, dynamics, setpoint_rate_hz, latency, progress)
    while flier.active:
        flier.step()
    flier.out.wall_s = time.perf_counter() - t_wall
    return flier.out
