"""The onboard agent's decisions, without I/O: `AgentCore` (the runtime is `agent.uav_agent`).

Like the leader's `LeaderCore`, the core holds every decision of one UAV's agent and
touches no socket, clock, thread or vehicle: time comes in as `now` (seconds of the
runtime's monotonic clock, the event loop's) and, where a message is stamped, `unix_ns`;
what to publish, log and record goes back as an :class:`Outbox`; what to do to the
vehicle as a :class:`Control`. The runtime does it and reports back what happened
(`offboard_started`, `setpoint_sent`, `land_refused`, ...).

Every message received goes through one method, ``on_<message>(msg, now)``
(`on_assignment`, `on_obstacle`, `on_plan`, `on_state`, `on_visit`): the one place where
a rule on who may send what, or on what is plausible, is applied before the message
changes anything.

Modes (:class:`comms.AgentMode`): STARTING → TAKING_OFF (or IDLE while waiting for
someone else to take off) → FLYING / HOLDING in offboard (STALLED: holding with
waypoints left because planning missed its budget `STALL_STEPS` times in a row); LANDING
→ LANDED on a land command; FAILSAFE when the link is lost or the autopilot leaves
offboard. From FAILSAFE the agent takes over again when the link is back and the vehicle
is in the air holding (PX4's own failsafe); any other mode (a pilot's) it leaves alone.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from agent.peers import PeerTable
from agent.planning_worker import PlanJob, PlanOutcome
from agent.route import AssignmentOutcome, RouteState
from agent.setpoint_stream import GapMeter, PlanTrack, compose_setpoint, sanitise_velocity
from agent.trust import (
    ObstacleGate,
    RejectionCounter,
    check_assignment,
    check_obstacle,
    check_stamp,
)
from agent.vehicle import SpeedLimits, VehicleTelemetry
from agent.visit_book import VisitBook
from comms.messages import (
    AgentMode,
    AgentStatus,
    Assignment,
    Command,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    RecordingState,
    RejectionCount,
    UavState,
    WaypointVisited,
)
from comms.obstacles import ObstacleMessageError, geometry_of, polytope_of
from planner.frames import Vector3
from planner.geometry import FloatArray, Polytope
from planner.horizon import PlanStatus as StepStatus
from planner.navigator import WorldMap, newly_seen
from planner.scenario import Scenario

STALL_GRACE = 1.25
"""A step is an overrun when it is not back within this × its wall budget (capped at Δt):
HiGHS stops at the budget, the fallbacks and the decoding need a little more."""
STALL_STEPS = 2
"""Overruns in a row that command hold."""
OFFBOARD_GRACE_S = 2.0
"""After entering offboard, how long [s, wall] the flight mode may still read otherwise."""
RECOVERY_RETRY_S = 1.0
"""Between two attempts to take over again after a failsafe [s, wall]."""
SOLVE_TIMES_KEPT = 100_000
STATUS_DETAIL_MAX = 256
STATUS_FIGURE_CAP_S = 3600.0
"""Times in a status message are capped to this [s] (the schema's range)."""


# ---- what the core hands back ------------------------------------------------------------

@dataclass(frozen=True)
class VisitRecord:
    """A waypoint this UAV reached, for the recording."""

    waypoint_id: str
    mission_s: float
    """Scenario seconds since the agent started."""


@dataclass(frozen=True)
class AssignmentRecord:
    """An assignment taken, for the recording."""

    route: tuple[str, ...]
    method: str


@dataclass
class Outbox:
    """What one event asks the runtime to do."""

    publish: list[Message] = field(default_factory=list)
    log: list[tuple[int, str]] = field(default_factory=list)
    """(logging level, line)."""
    records: list[VisitRecord | AssignmentRecord] = field(default_factory=list)
    record_received: bool = False
    """Record the message that came in (what a solve may have used of it)."""
    dropped: str | None = None
    """The message that came in is refused as malformed: why (counted as a drop)."""
    replan: bool = False
    """Plan now rather than at the next step."""
    status_now: bool = False
    """Publish the status now (a failsafe)."""

    def say(self, level: int, line: str) -> None:
        self.log.append((level, line))


class Action(Enum):
    """What the control tick asks the runtime to do to the vehicle."""

    NOTHING = "nothing"
    SEND = "send"  # send `Control.setpoint`
    RECOVER = "recover"  # start offboard again (then `offboard_started` or `recovery_failed`)
    LAND = "land"  # command landing (then `landing` or `land_refused`)


@dataclass
class Control:
    """One control tick's decision."""

    action: Action = Action.NOTHING
    setpoint: Vector3 = (0.0, 0.0, 0.0)
    pause_gap: bool = False
    """After sending, do not count the time to the next setpoint as a gap (link lost)."""
    out: Outbox = field(default_factory=Outbox)


class BringUp(Enum):
    """How the agent brings its vehicle up (`AgentCore.bring_up`)."""

    TAKE_OVER = "take_over"  # already in the air: start offboard
    TAKE_OFF = "take_off"  # arm, take off, then offboard
    WAIT = "wait"  # on the ground: wait for someone else to take off


# ---- counters ------------------------------------------------------------------------------

@dataclass
class Counters:
    """What the agent did so far (kept by the core; `AgentCounters` is a snapshot)."""

    plan_steps: int = 0
    fallbacks: int = 0
    overruns: int = 0
    consecutive_overruns: int = 0
    late_results: int = 0
    failed_steps: int = 0
    setpoints_sent: int = 0
    setpoints_zeroed: int = 0
    setpoints_clipped: int = 0
    states_published: int = 0
    assignments_accepted: int = 0
    link_losses: int = 0
    recoveries: int = 0
    solve_times_s: deque[float] = field(
        default_factory=lambda: deque(maxlen=SOLVE_TIMES_KEPT))
    max_solve_s: float | None = None

    def note_solve(self, solve_s: float) -> None:
        self.solve_times_s.append(solve_s)
        self.max_solve_s = solve_s if self.max_solve_s is None \
            else max(self.max_solve_s, solve_s)


@dataclass(frozen=True)
class AgentCounters:
    """What an agent did so far (for tests, benches and the status message)."""

    plan_steps: int
    fallbacks: int
    overruns: int
    late_results: int
    failed_steps: int
    solve_times_s: tuple[float, ...]
    setpoints_sent: int
    setpoints_zeroed: int
    setpoints_clipped: int
    max_setpoint_gap_s: float | None
    states_published: int
    visits: tuple[str, ...]
    obstacles_reported: tuple[str, ...]
    assignments_accepted: int
    assignments_ignored: int
    dropped_messages: int
    link_losses: int
    recoveries: int


# ---- the core ------------------------------------------------------------------------------

@dataclass(frozen=True)
class CoreSettings:
    """The agent's timing, in wall seconds (Δt and budget divided by the time scale);
    the last three are :class:`agent.agent_config.AgentConfig`'s."""

    dt_wall_s: float
    budget_s: float
    time_scale: float
    setpoint_rate_hz: float
    link_timeout_s: float
    leader_id: str = "leader"
    """Assignments are followed only from this leader (:func:`agent.trust.check_assignment`)."""


class AgentCore:
    """One UAV's agent without I/O: its mode, route, visits, peers, obstacles and counters."""

    def __init__(self, scenario: Scenario, uav_id: str, settings: CoreSettings) -> None:
        vehicle = scenario.vehicles[scenario.vehicle_index(uav_id)]  # KeyError: not ours
        self.scenario = scenario
        self.uav_id = uav_id
        self.settings = settings
        self.dim = scenario.dim
        self.horizon = scenario.planning.horizon
        self.limits = SpeedLimits(vehicle.v_max, vehicle.climb_max if self.dim == 3 else None,
                                  vehicle.descent_max if self.dim == 3 else None)
        self.route = RouteState(uav_id, {w.id: w.position for w in scenario.waypoints},
                                scenario.planning.step.waypoint_tolerance)
        self.peers = PeerTable(uav_id, self.dim, stale_s=max(3.0, 3 * settings.dt_wall_s))
        self.rejections = RejectionCounter()
        """Well-formed messages the trust rules refused (:mod:`agent.trust`), by reason."""
        self._obstacle_gate = ObstacleGate()
        self.known_visits = VisitBook((v.id for v in scenario.vehicles),
                                      (w.id for w in scenario.waypoints))
        enlarged = scenario.enlarged_obstacles()
        self._scenario_obstacles = {o.id: o for o in enlarged if o.id}
        self._unknown = [o for o in enlarged if not o.known]
        self._known_ids = {o.id for o in enlarged if o.known}
        self.world = WorldMap.of_scenario(scenario)
        """The obstacles known on the loop (the worker's map learns them with each step;
        nothing derived is built here)."""
        self._pending_obstacles: list[Polytope] = []
        self._reported: list[str] = []
        self.counters = Counters()
        self.gap = GapMeter()

        self._base_mode = AgentMode.STARTING
        self._detail = ""
        self.stalled = False
        self.refused = False
        """Refused to fly at bring-up (`refuse`): it never will in this run."""
        self.link_lost = False
        self.in_offboard = False
        self._offboard_since = -math.inf
        self._next_recovery = -math.inf
        self._pending_land = False
        self._reset_warm = False
        self.hold_up_m: float | None = None
        self.track: PlanTrack | None = None
        self.last_status: PlanStatus | None = None
        self._t_start = 0.0
        self._prev_tick: float | None = None
        self._skipped_check = False
        self._step = 0

    # ---- what others see -------------------------------------------------------------

    @property
    def mode(self) -> AgentMode:
        if self._base_mode is AgentMode.FLYING:
            if self.stalled:
                return AgentMode.STALLED
            return AgentMode.FLYING if self.route.flying else AgentMode.HOLDING
        return self._base_mode

    @property
    def detail(self) -> str:
        if self._base_mode is AgentMode.FLYING:
            if self.stalled:
                return "planning stalled: holding"
            if self.route.command is Command.HOLD:
                return "commanded to hold"
            if not self.route.has_assignment:
                return "no assignment: holding"
            if not self.route.remaining:
                return "route done: holding"
        return self._detail

    @property
    def setpoint_status(self) -> str:
        """What the setpoints follow, for the recording: the plan's status, or "hold"."""
        if self.mode is AgentMode.FLYING and self.last_status is not None:
            return self.last_status.value
        return "hold"

    def snapshot(self, dropped_messages: int) -> AgentCounters:
        c = self.counters
        return AgentCounters(
            plan_steps=c.plan_steps, fallbacks=c.fallbacks, overruns=c.overruns,
            late_results=c.late_results, failed_steps=c.failed_steps,
            solve_times_s=tuple(c.solve_times_s), setpoints_sent=c.setpoints_sent,
            setpoints_zeroed=c.setpoints_zeroed, setpoints_clipped=c.setpoints_clipped,
            max_setpoint_gap_s=self.gap.max_gap_s, states_published=c.states_published,
            visits=self.route.visited, obstacles_reported=tuple(self._reported),
            assignments_accepted=c.assignments_accepted,
            assignments_ignored=self.route.ignored_older,
            dropped_messages=dropped_messages, link_losses=c.link_losses,
            recoveries=c.recoveries,
        )

    def mission_s(self, now: float) -> float:
        """Scenario seconds since the agent started (wall time × time scale)."""
        return (now - self._t_start) * self.settings.time_scale

    def start(self, now: float) -> None:
        """The agent starts now (mission time 0)."""
        self._t_start = now

    # ---- messages in -----------------------------------------------------------------

    def _refused_stamp(self, stamp_ns: int, unix_ns: int | None, what: str) -> bool:
        """Count and refuse a message stamped in the future (beyond the clock skew); a
        far-future plan or state would hide every later real one."""
        if unix_ns is None or (refused := check_stamp(stamp_ns, unix_ns)) is None:
            return False
        self.rejections.count(refused, what)
        return True

    def on_assignment(self, msg: Assignment, now: float, unix_ns: int | None = None
                      ) -> Outbox:
        """`unix_ns`: the receiver's Unix clock, for the stamp rule (None: not checked)."""
        out = Outbox(record_received=True)
        refused = check_assignment(
            msg, leader_id=self.settings.leader_id,
            current_epoch=self.route.epoch if self.route.has_assignment else None,
            now_ns=msg.stamp_ns if unix_ns is None else unix_ns)
        if refused is not None:
            self.rejections.count(refused, f"assignment epoch {msg.mission_epoch} "
                                           f"from {msg.leader_id}")
            return out
        if msg.uav_id == self.uav_id:
            self.known_visits.note_assignment(msg)  # whatever its epoch: visits are facts
        decision = self.route.apply(msg)
        if decision.outcome is not AssignmentOutcome.ACCEPTED:
            if decision.outcome is not AssignmentOutcome.SAME_EPOCH:
                out.say(logging.INFO, f"{self.uav_id}: assignment {decision.outcome.value} "
                                      f"({decision.detail})")
            return out
        self.counters.assignments_accepted += 1
        out.records.append(AssignmentRecord(
            self.route.remaining, f"epoch {msg.mission_epoch} {msg.command.value}"))
        out.say(logging.INFO, f"{self.uav_id}: epoch {msg.mission_epoch}, {msg.command.value} "
                              f"{' '.join(self.route.remaining) or '-'}")
        if msg.command is Command.LAND:
            self._pending_land = True
        if not self.route.flying:
            self.track = None
        out.replan = True
        return out

    def on_obstacle(self, msg: ObstacleDiscovered, now: float) -> Outbox:
        out = Outbox()
        if msg.reporter_id == self.uav_id:
            return out
        out.record_received = True
        if msg.obstacle_id in self._known_ids:
            return out
        if msg.reporter_id != self.settings.leader_id:
            refused = (self._obstacle_gate.admit(msg.reporter_id, msg.obstacle_id, now)
                       or check_obstacle(msg, self.dim, self.peers.position_of(msg.reporter_id),
                                         self.scenario.sensor_range))
            if refused is not None:
                self.rejections.count(refused,
                                      f"obstacle {msg.obstacle_id} from {msg.reporter_id}")
                return out
            self._obstacle_gate.accept(msg.reporter_id, msg.obstacle_id)
        try:
            obstacle = polytope_of(msg, self.dim, self.scenario.safety_margin,
                                   self._scenario_obstacles)
        except ObstacleMessageError as exc:
            out.dropped = str(exc)
            return out
        self._learn(obstacle, out)
        return out

    def on_plan(self, msg: PlannedHorizon, now: float, unix_ns: int | None = None) -> Outbox:
        if msg.uav_id == self.uav_id or self._refused_stamp(msg.stamp_ns, unix_ns,
                                                            f"plan of {msg.uav_id}"):
            return Outbox()
        self.peers.add_plan(msg, now)
        return Outbox(record_received=True)

    def on_state(self, msg: UavState, now: float, unix_ns: int | None = None) -> Outbox:
        # Not recorded: the peers' states are in their own recordings, and what a solve
        # used of them is in its record (the others' positions).
        if msg.uav_id != self.uav_id and not self._refused_stamp(msg.stamp_ns, unix_ns,
                                                                 f"state of {msg.uav_id}"):
            self.peers.add_state(msg, now)
            # first hand only: a peer's known visits are not relayed (agent.trust)
            self.known_visits.note_all((msg.uav_id, w) for w in msg.visited_waypoint_ids)
        return Outbox()

    def on_visit(self, msg: WaypointVisited, now: float) -> Outbox:
        # Not recorded either: a visit report changes no solve, only what this agent's
        # state tells a restarted leader.
        if msg.uav_id != self.uav_id:
            self.known_visits.note_report(msg)
        return Outbox()

    def _learn(self, obstacle: Polytope, out: Outbox) -> None:
        self._known_ids.add(obstacle.id)
        self.world.add_obstacles([obstacle])
        self._pending_obstacles.append(obstacle)
        out.replan = True

    # ---- bringing the vehicle up -----------------------------------------------------

    def bring_up(self, tel: VehicleTelemetry, takeoff: bool) -> BringUp:
        """What to do with the vehicle at the first telemetry."""
        if tel.in_air:
            self._detail = "took over a vehicle in the air"
            return BringUp.TAKE_OVER
        if takeoff:
            self._base_mode = AgentMode.TAKING_OFF
            return BringUp.TAKE_OFF
        self._base_mode = AgentMode.IDLE
        self._detail = "on the ground: waiting for take-off"
        return BringUp.WAIT

    def refuse(self, why: str) -> Outbox:
        """The vehicle may not fly (no global origin, away from its start, no fence): the
        agent stays idle on the ground, `why` in its log and its status."""
        self._base_mode = AgentMode.IDLE
        self._detail = why
        self.refused = True
        out = Outbox(status_now=True)
        out.say(logging.ERROR, f"{self.uav_id}: {why}")
        return out

    def hold_setpoint(self, tel: VehicleTelemetry) -> Vector3:
        """Zero velocity (in 2D: the vertical speed that keeps the hold altitude)."""
        up = tel.position_enu_m[2] if tel.position_enu_m is not None else None
        return sanitise_velocity(compose_setpoint(None, self.dim, up, self.hold_up_m),
                                 self.limits)[0]

    def offboard_started(self, now: float) -> Outbox:
        """The vehicle is in offboard now (brought up, or taken over after a failsafe)."""
        recovered = self._base_mode is AgentMode.FAILSAFE
        self.in_offboard = True
        self._offboard_since = now
        self.gap.pause()
        self._base_mode = AgentMode.FLYING
        self._detail = ""
        self._reset_warm = True
        self.stalled = False
        self.counters.consecutive_overruns = 0
        out = Outbox(replan=True)
        if recovered:
            self.counters.recoveries += 1
            out.say(logging.WARNING, f"{self.uav_id}: back in offboard after a failsafe")
        return out

    def recovery_failed(self, why: str) -> None:
        self._base_mode = AgentMode.FAILSAFE
        self._detail = f"taking over again failed: {why}"

    # ---- the control tick ------------------------------------------------------------

    def control_tick(self, now: float, unix_ns: int, link_age_s: float,
                     tel: VehicleTelemetry) -> Control:
        """One setpoint tick: link and flight-mode watch, visits, obstacles, the setpoint."""
        s = self.settings
        # After a tick that came late (this process starved), the telemetry queued meanwhile
        # has not been read yet: look at the link again on the next tick, not now.
        late = self._prev_tick is not None and \
            now - self._prev_tick > s.link_timeout_s / 2 and not self._skipped_check
        self._prev_tick = now
        self._skipped_check = late
        if not late and link_age_s > s.link_timeout_s:
            return self._link_down(link_age_s)
        control = Control()
        out = control.out
        if self.link_lost:
            self.link_lost = False
            out.say(logging.WARNING, f"{self.uav_id}: MAVLink link back")
        if self._base_mode is AgentMode.FAILSAFE:
            if self._may_recover(tel, now):
                control.action = Action.RECOVER
            return control
        if self._pending_land:
            self._pending_land = False
            self.track = None
            self.in_offboard = False
            self.gap.pause()
            control.action = Action.LAND
            return control
        if self._base_mode is AgentMode.LANDING:
            if tel.landed_state == "ON_GROUND":
                self._base_mode = AgentMode.LANDED
                self._detail = "landed"
            return control
        if not self.in_offboard:
            return control
        if tel.flight_mode != "OFFBOARD" and now - self._offboard_since > OFFBOARD_GRACE_S:
            self._failsafe(f"autopilot left offboard (mode {tel.flight_mode})", out)
            self.in_offboard = False
            return control
        position = tel.position_enu_m
        if position is None:
            return control
        here = np.asarray(position[: self.dim], dtype=np.float64)
        self._check_visits(here, now, unix_ns, out)
        self._detect_obstacles(here, unix_ns, out)
        planned = None
        if self.mode is AgentMode.FLYING and self.track is not None:
            planned = self.track.velocity_at(now + 1.0 / s.setpoint_rate_hz)
        setpoint, what = sanitise_velocity(
            compose_setpoint(planned, self.dim, position[2], self.hold_up_m), self.limits)
        self.counters.setpoints_zeroed += what == "zeroed"
        self.counters.setpoints_clipped += what == "clipped"
        control.action = Action.SEND
        control.setpoint = setpoint
        return control

    def setpoint_sent(self, now: float) -> None:
        self.counters.setpoints_sent += 1
        self.gap.mark(now)

    def _link_down(self, link_age_s: float) -> Control:
        control = Control()
        if not self.link_lost:
            self.link_lost = True
            self.counters.link_losses += 1
            self._failsafe(f"MAVLink link lost (no telemetry for {link_age_s:.1f} s)",
                           control.out)
            control.out.say(logging.WARNING, f"{self.uav_id}: {self._detail}")
        if self.in_offboard:
            # Whatever MAVSDK keeps re-sending must be zero, not the last planned velocity.
            control.action = Action.SEND
            control.pause_gap = True
        return control

    def _failsafe(self, why: str, out: Outbox) -> None:
        if self._base_mode in (AgentMode.LANDING, AgentMode.LANDED):
            return
        self._base_mode = AgentMode.FAILSAFE
        self._detail = why
        self.track = None
        out.status_now = True

    def failsafe(self, why: str) -> Outbox:
        """Something the runtime saw puts the agent in failsafe."""
        out = Outbox()
        self._failsafe(why, out)
        return out

    def _may_recover(self, tel: VehicleTelemetry, now: float) -> bool:
        if now < self._next_recovery:
            return False
        self._next_recovery = now + RECOVERY_RETRY_S
        if not (tel.in_air and tel.armed):
            self._detail = "vehicle not in the air: not taking over"
            return False
        if tel.flight_mode not in ("HOLD", "OFFBOARD"):
            self._detail = f"autopilot in {tel.flight_mode}: not taking over"
            return False
        return True

    def landing(self) -> None:
        """The autopilot took the land command."""
        self._base_mode = AgentMode.LANDING
        self._detail = "landing"

    def land_refused(self, why: str) -> Outbox:
        return self.failsafe(f"land refused: {why}")

    def _check_visits(self, here: FloatArray, now: float, unix_ns: int, out: Outbox) -> None:
        for waypoint in self.route.check_visits(here):
            out.say(logging.INFO, f"{self.uav_id}: visited {waypoint}")
            self.known_visits.note(self.uav_id, waypoint)
            out.records.append(VisitRecord(waypoint, self.mission_s(now)))
            out.publish.append(WaypointVisited(
                uav_id=self.uav_id, waypoint_id=waypoint, mission_epoch=self.route.epoch,
                stamp_ns=unix_ns, position_enu_m=tuple(float(x) for x in here)))
        if not self.route.flying:
            self.track = None

    def _detect_obstacles(self, here: FloatArray, unix_ns: int, out: Outbox) -> None:
        candidates = [o for o in self._unknown if o.id not in self._known_ids]
        if not candidates:
            return
        for obstacle in newly_seen(candidates, here, self.scenario.sensor_range, self.world):
            out.say(logging.INFO, f"{self.uav_id}: discovered {obstacle.id}")
            self._reported.append(obstacle.id)
            self._learn(obstacle, out)
            out.publish.append(ObstacleDiscovered(
                reporter_id=self.uav_id, obstacle_id=obstacle.id,
                obstacle_map_version=self.world.version, stamp_ns=unix_ns,
                geometry=geometry_of(obstacle)))

    # ---- planning ----------------------------------------------------------------------

    def can_plan(self) -> bool:
        return self._base_mode is AgentMode.FLYING and self.route.flying \
            and not self.link_lost

    def plan_job(self, now: float, unix_s: float, tel: VehicleTelemetry, *,
                 busy: bool, submitted_s: float) -> tuple[PlanJob | None, Outbox]:
        """The next planning step's job (None: no step now). `busy`: the previous step is
        still running; `submitted_s`: the worker's clock (`time.perf_counter()`) now, from
        which the step's budget counts."""
        out = Outbox()
        if not self.can_plan():
            self.counters.consecutive_overruns = 0
            self.stalled = False
            return None, out
        if busy:
            self.overrun("the previous step is still running", out)
            return None, out
        if tel.position_enu_m is None or tel.velocity_enu_m_s is None:
            return None, out
        dt = self.settings.dt_wall_s
        job = PlanJob(
            step=self._step,
            t_s=self.mission_s(now),
            position=np.asarray(tel.position_enu_m[: self.dim], dtype=np.float64),
            velocity=np.asarray(tel.velocity_enu_m_s[: self.dim], dtype=np.float64),
            route=self.route.remaining,
            others=tuple(self.peers.other_plans(unix_s, dt, self.horizon, now)),
            new_obstacles=tuple(self._pending_obstacles),
            reset_warm=self._reset_warm,
            submitted_s=submitted_s,
            stamp_ns=round(unix_s * 1e9),
        )
        self._pending_obstacles = []
        self._reset_warm = False
        self._step += 1
        return job, out

    @property
    def step_timeout_s(self) -> float:
        """How long a step may take before it is an overrun [s, wall]."""
        s = self.settings
        return min(s.dt_wall_s, s.budget_s * STALL_GRACE)

    def overrun(self, why: str, out: Outbox | None = None) -> Outbox:
        """A step did not keep time (late, or failed)."""
        out = out if out is not None else Outbox()
        c = self.counters
        c.overruns += 1
        c.consecutive_overruns += 1
        if c.consecutive_overruns >= STALL_STEPS and not self.stalled:
            self.stalled = True
            self.track = None
            out.say(logging.WARNING, f"{self.uav_id}: planning stalled ({why}): holding")
        return out

    def step_failed(self, step: int, error: BaseException) -> Outbox:
        self.counters.failed_steps += 1
        out = Outbox()
        out.say(logging.ERROR, f"{self.uav_id}: planning step {step} failed: {error!r}")
        return self.overrun(f"step {step} failed: {type(error).__name__}", out)

    def late_result(self, outcome: PlanOutcome | None, error: BaseException | None
                    ) -> Outbox:
        """A step that overran came back after all (with an outcome, or an error)."""
        out = Outbox()
        if error is not None:
            self.counters.failed_steps += 1
            out.say(logging.ERROR, f"{self.uav_id}: a late planning step failed: {error!r}")
        elif outcome is not None:
            self.counters.late_results += 1
            self.counters.note_solve(outcome.solve_s)
        return out

    def on_outcome(self, outcome: PlanOutcome, t0: float) -> Outbox:
        """A step back in time, planned from `t0` (the loop's clock when it started)."""
        out = Outbox()
        result = outcome.result
        c = self.counters
        c.consecutive_overruns = 0
        if self.stalled:
            self.stalled = False
            out.say(logging.WARNING, f"{self.uav_id}: planning keeps time again")
        c.plan_steps += 1
        c.note_solve(outcome.solve_s)
        status = PlanStatus(result.status.value)
        self.last_status = status
        c.fallbacks += result.status is not StepStatus.OPTIMAL
        if self.mode is not AgentMode.FLYING:
            return out
        dt = self.settings.dt_wall_s
        if outcome.job.route[:1] != self.route.remaining[:1]:
            # A waypoint was reached during the solve: plan again for the new one now.
            out.replan = True
        else:
            self.track = PlanTrack(t0, dt, result.velocities)
        try:
            plan = PlannedHorizon.from_arrays(
                positions_enu_m=result.positions, velocities_enu_m_s=result.velocities,
                uav_id=self.uav_id, stamp_ns=outcome.job.stamp_ns,
                mission_epoch=self.route.epoch, plan_step=outcome.job.step, dt_s=dt,
                status=status)
        except ValueError as exc:
            out.say(logging.ERROR, f"{self.uav_id}: plan not published: {exc}")
            return out
        out.publish.append(plan)
        return out

    # ---- publications ------------------------------------------------------------------

    def state_message(self, tel: VehicleTelemetry, unix_ns: int) -> UavState | None:
        """This UAV's state now (None: no telemetry yet, or not a valid state)."""
        if tel.position_enu_m is None or tel.velocity_enu_m_s is None:
            return None
        try:
            state = UavState(
                uav_id=self.uav_id, stamp_ns=unix_ns, mission_epoch=self.route.epoch,
                mode=self.mode, position_enu_m=tuple(tel.position_enu_m[: self.dim]),
                velocity_enu_m_s=tuple(tel.velocity_enu_m_s[: self.dim]),
                next_waypoint_index=self.route.next_index, next_waypoint_id=self.route.next_id,
                visited_waypoint_ids=self.route.visited,
                known_visits=self.known_visits.groups())
        except ValueError:  # e.g. NaN telemetry before the estimator converged
            return None
        self.counters.states_published += 1
        return state

    def status_message(self, unix_ns: int, dropped_messages: int, *,
                       recording: RecordingState = RecordingState.OFF,
                       recording_write_errors: int = 0,
                       foreign_commands: int = 0) -> AgentStatus:
        """The status to publish; the last three are the runtime's (the recorder's health
        and the commands the vehicle refused from other systems)."""
        def capped(x: float | None) -> float | None:
            return None if x is None else min(x, STATUS_FIGURE_CAP_S)

        c = self.counters
        return AgentStatus(
            uav_id=self.uav_id, stamp_ns=unix_ns, mode=self.mode,
            mission_epoch=self.route.epoch, plan_step=c.plan_steps,
            last_plan_status=self.last_status,
            last_solve_s=capped(c.solve_times_s[-1] if c.solve_times_s else None),
            max_solve_s=capped(c.max_solve_s), max_setpoint_gap_s=capped(self.gap.max_gap_s),
            fallback_count=c.fallbacks, consecutive_overruns=c.consecutive_overruns,
            dropped_message_count=dropped_messages, detail=self.detail[:STATUS_DETAIL_MAX],
            rejected_by_reason=tuple(RejectionCount(reason=r, count=n)
                                     for r, n in self.rejections.by_reason().items()),
            recording=recording, recording_write_errors=recording_write_errors,
            foreign_commands=foreign_commands)

    def status_line(self) -> str:
        """One line for systemd's status."""
        detail = self.detail[:STATUS_DETAIL_MAX]
        return f"{self.mode.value}, epoch {self.route.epoch}, " \
               f"{len(self.route.remaining)} waypoints left" + (f": {detail}" if detail else "")

    def stopped(self, in_air: bool | None) -> None:
        """The agent stops (the vehicle was told to hold if it was in offboard)."""
        self.in_offboard = False
        self._base_mode = AgentMode.HOLDING if in_air else self._base_mode
        self._detail = "agent stopped"


__all__ = [
    "Action",
    "AgentCore",
    "AgentCounters",
    "AssignmentRecord",
    "BringUp",
    "Control",
    "CoreSettings",
    "Counters",
    "Outbox",
    "VisitRecord",
]
