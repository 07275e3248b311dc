"""The onboard agent's decisions, without I/O: `AgentCore` (the runtime is `agent.uav_agent`).

Like the leader's `LeaderCore`, the core holds every decision of one UAV's agent and
touches no socket, clock, thread or vehicle: time comes in as `now` (seconds of the
runtime's monotonic clock, the event loop's) and, where a message is stamped, `unix_ns`;
what to publish, log and record goes back as an :class:`Outbox`; what to do to the
vehicle as a :class:`Control`. The runtime does it and reports back what happened
(`offboard_started`, `setpoint_sent`, `landing`, `land_refused`, ...).

Every message received goes through one method, ``on_<message>(msg, now)``
(`on_assignment`, `on_flight_order`, `on_obstacle`, `on_plan`, `on_state`, `on_visit`):
the one place where a rule on who may send what, or on what is plausible, is applied
before the message changes anything.

**The operator's lifecycle** (the leader relays the operator's commands as one standing
:class:`comms.messages.FlightOrder` per UAV, re-sent at 1 Hz):

- Orders: taken only from the configured leader, for this UAV, stamped no later than
  the clock skew allows, their ``order_seq`` within the trust window
  (:func:`agent.trust.check_flight_order`) and above the last applied; the same
  ``order_seq`` again is a re-send (a no-op), a lower one is refused and counted
  (``order_seq_old``). The state carries the latest applied ``order_seq``.
- Bring-up: connect, align frames, then on the ground the pre-arm checks (at its start,
  fence uploaded). A refusal is IDLE with why in the detail, for the whole run. Checked,
  the agent reports READY once it has listened to orders for `ORDER_LISTEN_S` (so that a
  standing order of a live leader is heard first) and never arms by itself.
- FLY: on the ground and READY, only an order whose ``order_seq`` is above the one in
  force when the agent became READY (a go given after it was ready; never the go of a
  mission already under way) arms, takes off, enters offboard and flies the assignment
  (holding in offboard until it has one). PAUSE: zero velocity in offboard (2D: the
  hold altitude kept), mode PAUSED, route kept, no planning; FLY again resumes at once.
  LAND / RTL: the stream stops and the autopilot is commanded to land / return to
  launch (LANDING / RETURNING), then LANDED once on the ground and disarmed (final for
  this run). WAIT: on the ground the agent stays READY; in the air it leaves the vehicle
  alone. On the ground, PAUSE, LAND and RTL change nothing.
- Hand-over: when the autopilot leaves OFFBOARD (or, after a land / return to launch
  the agent commanded, LAND / RTL; after its take-off, HOLD) for a reason the agent did
  not cause and cannot put down to its own stall, the agent stops streaming and reports
  OPERATOR (the detail names the autopilot's mode); it never commands the vehicle again
  by itself, whatever the order says. A drop is the agent's own when its setpoint stream
  had a gap longer than `STREAM_STALL_S` within the last `STALL_LOOKBACK_S`, or the
  MAVLink link was lost in that time: that is FAILSAFE, recovered automatically (a
  vehicle holding, HOLD or still OFFBOARD, is taken over again, `LINK_SETTLE_S` after the
  link is back); found in any other mode, or on the ground, after a failsafe, the
  vehicle is the operator's (a hand-over; a link lost on the ground only: READY again,
  the same go rule). Anything else (RC or ground-station mode change, the autopilot's
  own geofence or battery action) is a hand-over. The agent takes control
  back only on an order whose ``release_seq`` is above the one in force at the hand-over:
  in the air it enters offboard again (from whatever mode) and flies its assignment, or
  follows the order (PAUSE, LAND, RTL); on the ground it becomes READY and needs a new go
  (a FLY ``order_seq`` above the release's).
- A restarted agent whose vehicle is in the air: in HOLD (PX4's offboard-loss failsafe
  after the agent died) or still OFFBOARD, it takes over on a FLY or PAUSE order (LAND,
  RTL: commands them); in any other mode (Position, RTL, Land, ...) it is a hand-over,
  kept until a release.
- A vehicle seen in the air while the agent is READY was taken off by someone else: a
  hand-over too.

Battery: each state carries the autopilot's ``battery_remaining`` and
``flight_time_left_s``: the autopilot's own estimate when it gives one, else the charge
left × the scenario vehicle's ``endurance`` when that is finite, else unknown (scenario
seconds; clamped to the schema's range, never NaN).

Modes (:class:`comms.AgentMode`): STARTING → READY (or IDLE: refused) → TAKING_OFF →
FLYING / HOLDING / PAUSED in offboard (STALLED: holding with waypoints left because
planning missed its budget `STALL_STEPS` times in a row) → LANDING / RETURNING → LANDED;
FAILSAFE (link lost, or the agent's own stall) and OPERATOR (a hand-over) as above.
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
    Rejection,
    RejectionCounter,
    check_assignment,
    check_flight_order,
    check_obstacle,
    check_stamp,
)
from agent.vehicle import SpeedLimits, VehicleTelemetry
from agent.visit_book import VisitBook
from comms.messages import (
    MAX_FLIGHT_TIME_S,
    AgentMode,
    AgentStatus,
    Assignment,
    Command,
    FlightOrder,
    FlightPhase,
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
"""Between two attempts to enter offboard (again) [s, wall]."""
STREAM_STALL_S = 0.5
"""A gap between two setpoints longer than this [s, wall] is the agent's own stall: PX4
leaves offboard after ``COM_OF_LOSS_T`` (1 s by default) without a setpoint, so a drop
out of offboard that follows such a gap may be the agent's doing, while a healthy stream
(>= 10 Hz) never gaps by more than a fifth of it. Half the default COM_OF_LOSS_T."""
STALL_LOOKBACK_S = 3.0
"""A drop out of offboard is put down to the agent's own stall (or link loss) when one
happened within this long before it is seen [s, wall]: PX4's failsafe fires
``COM_OF_LOSS_T`` after the gap began and its mode reaches the agent a heartbeat later."""
LINK_SETTLE_S = 1.5
"""After the MAVLink link comes back, how long [s, wall] the agent waits before it goes by
the autopilot's mode (a heartbeat, 1 Hz, has brought it by then): a mode read before may
be the one from before the loss."""
ORDER_LISTEN_S = 1.5
"""How long [s, wall] the agent listens to orders before it reports READY: a live
leader re-sends its standing order every second, so the go of a mission already under
way is heard first and never taken for a new one."""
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
    RECOVER = "recover"  # start offboard (then `offboard_started` or `recovery_failed`)
    TAKE_OFF = "take_off"  # arm and take off (then `took_off` or `takeoff_failed`)
    LAND = "land"  # command landing (then `landing` or `land_refused`)
    RTL = "rtl"  # command return to launch (then `returning` or `land_refused`)


@dataclass
class Control:
    """One control tick's decision."""

    action: Action = Action.NOTHING
    setpoint: Vector3 = (0.0, 0.0, 0.0)
    pause_gap: bool = False
    """After sending, do not count the time to the next setpoint as a gap (link lost)."""
    out: Outbox = field(default_factory=Outbox)


class BringUp(Enum):
    """Where the agent finds its vehicle at bring-up (`AgentCore.bring_up`)."""

    IN_AIR = "in_air"  # a restarted agent: the control ticks decide (take over, hand-over)
    ON_GROUND = "on_ground"  # run the pre-arm checks, then `checked` (or `refuse`)


class Ctl(Enum):
    """Who commands the vehicle and how (the core's own state; `AgentCore.mode` shows it)."""

    STARTING = "starting"  # bringing up, or checked and listening for orders
    REFUSED = "refused"  # may not fly in this run (IDLE)
    GROUND = "ground"  # READY on the ground
    TAKING_OFF = "taking_off"  # the runtime arms and takes off
    AIRBORNE = "airborne"  # in the air, the agent in command, not (yet) in offboard
    # (mode TAKING_OFF after its take-off, STARTING when found in the air, else HOLDING)
    OFFBOARD = "offboard"  # streaming setpoints in offboard
    LANDING = "landing"  # land commanded by the agent
    RETURNING = "returning"  # return to launch commanded by the agent
    LANDED = "landed"
    FAILSAFE = "failsafe"  # link lost, or the agent's own stall dropped offboard
    OPERATOR = "operator"  # handed over: the operator commands the vehicle


_MODE_OF = {
    Ctl.STARTING: AgentMode.STARTING, Ctl.REFUSED: AgentMode.IDLE, Ctl.GROUND: AgentMode.READY,
    Ctl.TAKING_OFF: AgentMode.TAKING_OFF, Ctl.AIRBORNE: AgentMode.HOLDING,
    Ctl.LANDING: AgentMode.LANDING, Ctl.RETURNING: AgentMode.RETURNING,
    Ctl.LANDED: AgentMode.LANDED, Ctl.FAILSAFE: AgentMode.FAILSAFE,
    Ctl.OPERATOR: AgentMode.OPERATOR,
}
HOLDING_MODES = frozenset({"HOLD", "OFFBOARD"})
"""Autopilot modes (MAVSDK's names) in which a vehicle the agent flew is taken over again."""
_AUTO_MODES = {Ctl.LANDING: frozenset({"LAND"}),
               Ctl.RETURNING: frozenset({"RETURN_TO_LAUNCH", "LAND"})}
"""The autopilot modes that a land / return to launch the agent commanded shows."""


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

def battery_fraction(value: float | None) -> float | None:
    """The autopilot's charge left as a fraction 0..1 (clamped), None if unknown or NaN."""
    if value is None or not math.isfinite(value):
        return None
    return min(max(float(value), 0.0), 1.0)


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
        self._leader_visits: set[str] = set()
        """Waypoints the leader's assignments list as visited (by anyone)."""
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

        self.endurance_s = vehicle.endurance
        """The scenario's endurance of this vehicle [s] (inf: unknown)."""
        self._ctl = Ctl.STARTING
        self._detail = ""
        self.stalled = False
        self.link_lost = False
        self.in_offboard = False
        self._offboard_since = -math.inf
        self._next_recovery = -math.inf
        self._assignment_land = False
        """The assignment said land (Command.LAND): as a LAND order."""
        self._order: FlightOrder | None = None
        self._ready_seq = 0
        """order_seq in force when the agent became READY: a go must be above it."""
        self._checked = False
        self._listen_until = ORDER_LISTEN_S
        self._handover_release: int | None = None
        """release_seq in force at the hand-over (None: no order heard yet)."""
        self._airborne_mode = AgentMode.HOLDING
        self._any_mode = False
        """AIRBORNE after a release: enter offboard from whatever mode the autopilot is in."""
        self._airborne_since = -math.inf
        self._commanded_at = -math.inf
        self._commanded_seq = 0
        self._failsafe_from = Ctl.OFFBOARD
        self._ready_before_failsafe = 0
        self._last_sent: float | None = None
        self._last_gap_at = -math.inf
        self._last_link_loss_at = -math.inf
        self._link_back_at = -math.inf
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
    def ctl(self) -> Ctl:
        return self._ctl

    @property
    def refused(self) -> bool:
        """Refused to fly at bring-up (`refuse`): it never will in this run."""
        return self._ctl is Ctl.REFUSED

    @property
    def order(self) -> FlightOrder | None:
        """The latest flight order applied."""
        return self._order

    @property
    def order_seq(self) -> int:
        """order_seq of the latest flight order applied (0 before any)."""
        return self._order.order_seq if self._order is not None else 0

    @property
    def phase(self) -> FlightPhase | None:
        """What the agent is ordered to do: the order's phase (LAND after an assignment that
        says land); None before any order."""
        if self._assignment_land:
            return FlightPhase.LAND
        return self._order.phase if self._order is not None else None

    @property
    def paused(self) -> bool:
        return self.phase is FlightPhase.PAUSE

    @property
    def mode(self) -> AgentMode:
        if self._ctl is Ctl.OFFBOARD:
            if self.paused:
                return AgentMode.PAUSED
            if self.stalled:
                return AgentMode.STALLED
            return AgentMode.FLYING if self.route.flying else AgentMode.HOLDING
        if self._ctl is Ctl.AIRBORNE:
            return self._airborne_mode
        return _MODE_OF[self._ctl]

    @property
    def detail(self) -> str:
        if self._ctl is Ctl.OFFBOARD:
            if self.paused:
                return "paused by the operator"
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
        self._listen_until = now + ORDER_LISTEN_S

    def listening(self, now: float) -> None:
        """The runtime subscribed to the flight orders now: READY not before
        `ORDER_LISTEN_S` from now."""
        self._listen_until = now + ORDER_LISTEN_S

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
            # The leader's word (it checks each visit against the visitor's track): the
            # only visits by others that take a waypoint off this UAV's route.
            self._leader_visits.update(w for g in msg.known_visits for w in g.waypoint_ids)
        decision = self.route.apply(msg, self._leader_visits)
        if decision.outcome is not AssignmentOutcome.ACCEPTED:
            self._drop_known(out)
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
            self._assignment_land = True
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
            # first hand only: a peer's known visits are not relayed (agent.trust); a
            # peer's word alone never changes this UAV's route (a liar could empty it):
            # the leader weighs it and strikes the waypoint under a new epoch
            self.known_visits.note_all((msg.uav_id, w) for w in msg.visited_waypoint_ids)
        return Outbox()

    def on_visit(self, msg: WaypointVisited, now: float) -> Outbox:
        # Not recorded either: a visit report changes no solve, only what this agent's
        # state tells a restarted leader.
        if msg.uav_id != self.uav_id:
            self.known_visits.note_report(msg)
        return Outbox()

    def _drop_known(self, out: Outbox) -> Outbox:
        """Take the waypoints the leader says are visited (its assignments' known visits,
        re-sent at 1 Hz) off the route."""
        head = self.route.next_id
        dropped = self.route.drop_visited(self._leader_visits)
        if dropped:
            out.say(logging.INFO, f"{self.uav_id}: {' '.join(dropped)} visited by others: "
                                  "not flown")
            if self.route.next_id != head:
                self.track = None
                out.replan = True
        return out

    def on_flight_order(self, msg: FlightOrder, now: float, unix_ns: int | None = None
                        ) -> Outbox:
        """The leader's standing order (re-sent at 1 Hz): applied when its order_seq is
        above the last applied; `unix_ns` as for `on_assignment`."""
        out = Outbox()
        current = self._order
        refused = check_flight_order(
            msg, leader_id=self.settings.leader_id, uav_id=self.uav_id,
            current_seq=current.order_seq if current is not None else None,
            now_ns=msg.stamp_ns if unix_ns is None else unix_ns)
        if refused is not None:
            self.rejections.count(refused, f"flight order {msg.order_seq} from {msg.leader_id}"
                                           f" for {msg.uav_id}")
            return out
        if current is not None and msg.order_seq <= current.order_seq:
            if msg.order_seq < current.order_seq:
                self.rejections.count(Rejection.ORDER_SEQ_OLD,
                                      f"flight order {msg.order_seq} < {current.order_seq}")
            return out
        before = self.phase
        self._order = msg
        out.record_received = True
        out.status_now = True
        out.say(logging.INFO, f"{self.uav_id}: order {msg.order_seq}: {msg.phase.value}"
                              f" (releases {msg.release_seq})")
        if self.phase is FlightPhase.PAUSE and before is not FlightPhase.PAUSE:
            self.track = None  # zero velocity from the next tick, the route kept
            self.stalled = False
            self.counters.consecutive_overruns = 0
        elif self.phase is FlightPhase.FLY and before is not FlightPhase.FLY:
            self._reset_warm = True
            out.replan = True
        return out

    def _learn(self, obstacle: Polytope, out: Outbox) -> None:
        self._known_ids.add(obstacle.id)
        self.world.add_obstacles([obstacle])
        self._pending_obstacles.append(obstacle)
        out.replan = True

    # ---- bringing the vehicle up -----------------------------------------------------

    def bring_up(self, tel: VehicleTelemetry, now: float) -> BringUp:
        """Where the vehicle is at the first telemetry (frames aligned): in the air, the
        control ticks decide whether to take over; on the ground, the pre-arm checks."""
        if tel.in_air:
            self._enter_airborne(now, any_mode=False, why="in the air at start: waiting "
                                                          "for the leader's order",
                                 mode=AgentMode.STARTING)
            return BringUp.IN_AIR
        self._detail = "pre-arm checks"
        return BringUp.ON_GROUND

    def checked(self, now: float) -> Outbox:
        """The pre-arm checks passed: READY once the agent has listened to orders long
        enough (`ORDER_LISTEN_S`)."""
        self._checked = True
        out = Outbox()
        self._maybe_ready(now, out)
        if self._ctl is Ctl.STARTING:
            self._detail = "checked: listening for the leader's orders"
        return out

    def _maybe_ready(self, now: float, out: Outbox) -> None:
        if self._ctl is Ctl.STARTING and self._checked and now >= self._listen_until:
            self._become_ready("", out)

    def _become_ready(self, detail: str, out: Outbox) -> None:
        self._ctl = Ctl.GROUND
        self._ready_seq = self.order_seq
        self._detail = detail or "on the ground, checked: waiting for the operator's go"
        out.status_now = True
        out.say(logging.INFO, f"{self.uav_id}: ready (order {self._ready_seq} in force)")

    def refuse(self, why: str) -> Outbox:
        """The vehicle may not fly (no global origin, away from its start, no fence): the
        agent stays idle on the ground, `why` in its log and its status."""
        self._ctl = Ctl.REFUSED
        self._detail = why
        out = Outbox(status_now=True)
        out.say(logging.ERROR, f"{self.uav_id}: {why}")
        return out

    def took_off(self, now: float, hold_up_m: float | None) -> Outbox:
        """The take-off ended at its altitude (`hold_up_m`: the 2D hold altitude)."""
        if hold_up_m is not None:
            self.hold_up_m = hold_up_m
        self._enter_airborne(now, any_mode=False, why="took off: entering offboard",
                             mode=AgentMode.TAKING_OFF)
        return Outbox(status_now=True)

    def takeoff_failed(self, why: str, tel: VehicleTelemetry, now: float) -> Outbox:
        """Arming or taking off failed: on the ground READY again (a new go needed); in the
        air (the climb was interfered with) the vehicle is the operator's."""
        out = Outbox()
        if tel.in_air:
            self._hand_over(f"take-off failed in the air ({why}): autopilot in "
                            f"{tel.flight_mode}", out)
        else:
            self._become_ready(f"take-off failed: {why}; waiting for a new go", out)
            out.say(logging.ERROR, f"{self.uav_id}: take-off failed: {why}")
        return out

    def _enter_airborne(self, now: float, *, any_mode: bool, why: str,
                        mode: AgentMode = AgentMode.HOLDING) -> None:
        self._ctl = Ctl.AIRBORNE
        self._airborne_mode = mode
        self._any_mode = any_mode
        self._airborne_since = now
        self._next_recovery = -math.inf
        self._detail = why

    def hold_setpoint(self, tel: VehicleTelemetry) -> Vector3:
        """Zero velocity (in 2D: the vertical speed that keeps the hold altitude)."""
        up = tel.position_enu_m[2] if tel.position_enu_m is not None else None
        return sanitise_velocity(compose_setpoint(None, self.dim, up, self.hold_up_m),
                                 self.limits)[0]

    def offboard_started(self, now: float) -> Outbox:
        """The vehicle is in offboard now (after take-off, a take-over, a release or a
        failsafe)."""
        recovered = self._ctl is Ctl.FAILSAFE
        self._ctl = Ctl.OFFBOARD
        self.in_offboard = True
        self._offboard_since = now
        self._last_sent = now
        self.gap.pause()
        self._detail = ""
        self._reset_warm = True
        self.stalled = False
        self.counters.consecutive_overruns = 0
        out = Outbox(replan=True, status_now=True)
        if recovered:
            self.counters.recoveries += 1
            out.say(logging.WARNING, f"{self.uav_id}: back in offboard after a failsafe")
        return out

    def recovery_failed(self, why: str) -> None:
        """Entering offboard failed: tried again after `RECOVERY_RETRY_S`."""
        self._detail = f"entering offboard failed: {why}"

    # ---- the control tick ------------------------------------------------------------

    def control_tick(self, now: float, unix_ns: int, link_age_s: float,
                     tel: VehicleTelemetry) -> Control:
        """One setpoint tick: link and flight-mode watch, the orders, visits, obstacles,
        the setpoint."""
        s = self.settings
        # After a tick that came late (this process starved), the telemetry queued meanwhile
        # has not been read yet: look at the link again on the next tick, not now.
        late = self._prev_tick is not None and \
            now - self._prev_tick > s.link_timeout_s / 2 and not self._skipped_check
        self._prev_tick = now
        self._skipped_check = late
        if not late and link_age_s > s.link_timeout_s:
            return self._link_down(link_age_s, now)
        control = Control()
        out = control.out
        if self.link_lost:
            self.link_lost = False
            self._link_back_at = now
            out.say(logging.WARNING, f"{self.uav_id}: MAVLink link back")
        ctl = self._ctl
        if ctl is Ctl.STARTING:
            self._maybe_ready(now, out)
        elif ctl is Ctl.GROUND:
            self._tick_ground(tel, control)
        elif ctl is Ctl.AIRBORNE:
            self._tick_airborne(now, tel, control)
        elif ctl is Ctl.OFFBOARD:
            self._tick_offboard(now, unix_ns, tel, control)
        elif ctl in (Ctl.LANDING, Ctl.RETURNING):
            self._tick_auto(now, tel, control)
        elif ctl is Ctl.FAILSAFE:
            self._tick_failsafe(now, tel, control)
        elif ctl is Ctl.OPERATOR:
            self._tick_operator(now, tel, out)
        return control

    def _tick_ground(self, tel: VehicleTelemetry, control: Control) -> None:
        if tel.in_air:
            self._hand_over(f"the vehicle took off without the agent: autopilot in "
                            f"{tel.flight_mode}", control.out)
        elif self.phase is FlightPhase.FLY and self.order_seq > self._ready_seq:
            self._ctl = Ctl.TAKING_OFF
            self._detail = f"taking off on order {self.order_seq}"
            control.action = Action.TAKE_OFF
            control.out.status_now = True

    def _tick_airborne(self, now: float, tel: VehicleTelemetry, control: Control) -> None:
        mode = tel.flight_mode
        if mode == "UNKNOWN":
            return
        if not (self._any_mode or mode in HOLDING_MODES):
            # not holding as the agent left it (or as its take-off ends): the operator's,
            # once the take-off's own mode has had time to end
            if mode != "TAKEOFF" and now - self._airborne_since > OFFBOARD_GRACE_S:
                self._hand_over(f"operator took over: autopilot in {mode}", control.out)
            return
        phase = self.phase
        if phase in (FlightPhase.LAND, FlightPhase.RTL):
            self._command_auto(phase, now, control)
        elif phase in (FlightPhase.FLY, FlightPhase.PAUSE) and now >= self._next_recovery:
            self._next_recovery = now + RECOVERY_RETRY_S
            control.action = Action.RECOVER
        elif phase in (None, FlightPhase.WAIT):
            self._detail = "in the air: leaving the vehicle alone until an order"

    def _tick_offboard(self, now: float, unix_ns: int, tel: VehicleTelemetry,
                       control: Control) -> None:
        out = control.out
        phase = self.phase
        if phase in (FlightPhase.LAND, FlightPhase.RTL):
            self._stop_streaming()
            self._command_auto(phase, now, control)
            return
        if tel.flight_mode != "OFFBOARD" and now - self._offboard_since > OFFBOARD_GRACE_S:
            self._stop_streaming()
            if self._own_drop(now):
                self._failsafe(f"autopilot left offboard (mode {tel.flight_mode}) after a "
                               "gap in the setpoint stream", out, now)
            else:
                self._hand_over(f"operator took over: autopilot in {tel.flight_mode}", out)
            return
        position = tel.position_enu_m
        if position is None:
            return
        here = np.asarray(position[: self.dim], dtype=np.float64)
        self._check_visits(here, now, unix_ns, out)
        self._detect_obstacles(here, unix_ns, out)
        planned = None
        if self.mode is AgentMode.FLYING and self.track is not None:
            planned = self.track.velocity_at(now + 1.0 / self.settings.setpoint_rate_hz)
        setpoint, what = sanitise_velocity(
            compose_setpoint(planned, self.dim, position[2], self.hold_up_m), self.limits)
        self.counters.setpoints_zeroed += what == "zeroed"
        self.counters.setpoints_clipped += what == "clipped"
        control.action = Action.SEND
        control.setpoint = setpoint

    def _tick_auto(self, now: float, tel: VehicleTelemetry, control: Control) -> None:
        out = control.out
        if tel.landed_state == "ON_GROUND" and tel.armed is False:
            self._ctl = Ctl.LANDED
            self._detail = "landed"
            out.status_now = True
            out.say(logging.INFO, f"{self.uav_id}: landed")
            return
        phase = self.phase
        newer = self.order_seq > self._commanded_seq
        if newer and tel.in_air and phase in (FlightPhase.FLY, FlightPhase.PAUSE):
            # the operator's go after an abort, before the ground: fly on from here
            self._enter_airborne(now, any_mode=True, why=f"order {self.order_seq}: "
                                                         f"{phase.value} again")
            return
        wanted = Ctl.LANDING if phase is FlightPhase.LAND else \
            Ctl.RETURNING if phase is FlightPhase.RTL else self._ctl
        if newer and wanted is not self._ctl and phase is not None:
            self._command_auto(phase, now, control)
            return
        if tel.in_air and tel.flight_mode not in _AUTO_MODES[self._ctl] and \
                now - self._commanded_at > OFFBOARD_GRACE_S:
            self._hand_over(f"operator took over: autopilot in {tel.flight_mode}", out)

    def _tick_failsafe(self, now: float, tel: VehicleTelemetry, control: Control) -> None:
        if now < self._next_recovery or now - self._link_back_at < LINK_SETTLE_S:
            return
        self._next_recovery = now + RECOVERY_RETRY_S
        if self._failsafe_from is Ctl.GROUND:
            if tel.in_air:  # taken off by someone else while the link was down
                self._hand_over(f"the vehicle took off without the agent: autopilot in "
                                f"{tel.flight_mode}", control.out)
            else:
                self._become_ready("", control.out)
                self._ready_seq = self._ready_before_failsafe
            return
        if not tel.in_air:
            self._hand_over("vehicle on the ground after a failsafe: not taking over",
                            control.out)
            return
        if tel.flight_mode not in HOLDING_MODES:
            self._hand_over(f"autopilot in {tel.flight_mode} after a failsafe: not taking "
                            "over", control.out)
            return
        phase = self.phase
        if phase in (FlightPhase.LAND, FlightPhase.RTL):
            self._command_auto(phase, now, control)
        elif phase is not FlightPhase.WAIT:
            control.action = Action.RECOVER

    def _tick_operator(self, now: float, tel: VehicleTelemetry, out: Outbox) -> None:
        order = self._order
        if order is None:
            return
        if self._handover_release is None:
            self._handover_release = order.release_seq
            return
        if order.release_seq <= self._handover_release:
            return
        self._handover_release = None
        out.say(logging.WARNING, f"{self.uav_id}: released by the operator "
                                 f"(release {order.release_seq})")
        out.status_now = True
        if tel.in_air:
            self._enter_airborne(now, any_mode=True, why="released by the operator")
        else:
            self._become_ready("released on the ground: waiting for a new go", out)

    def _own_drop(self, now: float) -> bool:
        """Whether a drop out of offboard seen now can be the agent's own doing: a gap in
        its setpoint stream, or a link loss, within `STALL_LOOKBACK_S`."""
        age = math.inf if self._last_sent is None else now - self._last_sent
        return age > STREAM_STALL_S or now - self._last_gap_at < STALL_LOOKBACK_S \
            or now - self._last_link_loss_at < STALL_LOOKBACK_S

    def _stop_streaming(self) -> None:
        self.track = None
        self.in_offboard = False
        self.gap.pause()

    def _command_auto(self, phase: FlightPhase, now: float, control: Control) -> None:
        control.action = Action.LAND if phase is FlightPhase.LAND else Action.RTL
        self._commanded_at = now
        self._commanded_seq = self.order_seq

    def _hand_over(self, why: str, out: Outbox) -> None:
        self._ctl = Ctl.OPERATOR
        self._handover_release = self._order.release_seq if self._order is not None else None
        self._stop_streaming()
        self.stalled = False
        self._detail = why
        out.status_now = True
        out.say(logging.WARNING, f"{self.uav_id}: hand-over: {why}")

    def setpoint_sent(self, now: float) -> None:
        self.counters.setpoints_sent += 1
        self.gap.mark(now)
        if self._last_sent is not None and now - self._last_sent > STREAM_STALL_S:
            self._last_gap_at = now
        self._last_sent = now

    def _link_down(self, link_age_s: float, now: float) -> Control:
        control = Control()
        self._last_link_loss_at = now
        if not self.link_lost:
            self.link_lost = True
            self.counters.link_losses += 1
            self._failsafe(f"MAVLink link lost (no telemetry for {link_age_s:.1f} s)",
                           control.out, now)
            control.out.say(logging.WARNING, f"{self.uav_id}: MAVLink link lost")
        if self.in_offboard:
            # Whatever MAVSDK keeps re-sending must be zero, not the last planned velocity.
            control.action = Action.SEND
            control.pause_gap = True
        return control

    def _failsafe(self, why: str, out: Outbox, now: float) -> None:
        if self._ctl not in (Ctl.OFFBOARD, Ctl.AIRBORNE, Ctl.GROUND, Ctl.FAILSAFE):
            return
        if self._ctl is not Ctl.FAILSAFE:
            self._failsafe_from = self._ctl
            self._ready_before_failsafe = self._ready_seq
        self._ctl = Ctl.FAILSAFE
        self._detail = why
        self._next_recovery = -math.inf
        self.track = None
        out.status_now = True

    def failsafe(self, why: str, now: float = 0.0) -> Outbox:
        """Something the runtime saw puts the agent in failsafe."""
        out = Outbox()
        self._failsafe(why, out, now)
        return out

    def landing(self) -> None:
        """The autopilot took the land command."""
        self._ctl = Ctl.LANDING
        self._detail = "landing"

    def returning(self) -> None:
        """The autopilot took the return-to-launch command."""
        self._ctl = Ctl.RETURNING
        self._detail = "returning to launch"

    def land_refused(self, why: str) -> Outbox:
        """A land or return-to-launch command was refused: failsafe, tried again."""
        out = Outbox()
        self._ctl = Ctl.FAILSAFE
        self._failsafe_from = Ctl.OFFBOARD
        self._detail = f"land refused: {why}"
        self._next_recovery = -math.inf
        out.status_now = True
        return out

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
        return self._ctl is Ctl.OFFBOARD and not self.paused and self.route.flying \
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
                known_visits=self.known_visits.groups(), order_seq=self.order_seq,
                battery_remaining=battery_fraction(tel.battery_remaining),
                flight_time_left_s=self.flight_time_left_s(tel))
        except ValueError:  # e.g. NaN telemetry before the estimator converged
            return None
        self.counters.states_published += 1
        return state

    def flight_time_left_s(self, tel: VehicleTelemetry) -> float | None:
        """The flight time the battery has left [s, scenario time]: the autopilot's estimate
        when it gives one, else the charge left × the scenario's endurance when finite,
        else None; within the schema's range."""
        left = tel.battery_time_left_s
        if left is not None and math.isfinite(left):
            return min(max(float(left), 0.0), MAX_FLIGHT_TIME_S)
        charge = battery_fraction(tel.battery_remaining)
        if charge is None or not math.isfinite(self.endurance_s):
            return None
        return min(max(charge * self.endurance_s, 0.0), MAX_FLIGHT_TIME_S)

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
        if self.in_offboard and in_air:
            self._ctl = Ctl.AIRBORNE
            self._airborne_mode = AgentMode.HOLDING
        self.in_offboard = False
        self._detail = "agent stopped"


__all__ = [
    "HOLDING_MODES",
    "LINK_SETTLE_S",
    "ORDER_LISTEN_S",
    "STALL_LOOKBACK_S",
    "STREAM_STALL_S",
    "Action",
    "AgentCore",
    "AgentCounters",
    "AssignmentRecord",
    "BringUp",
    "Control",
    "CoreSettings",
    "Counters",
    "Ctl",
    "Outbox",
    "VisitRecord",
    "battery_fraction",
]
