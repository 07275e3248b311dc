"""The leader: splits the waypoints between the live UAVs, watches them, reassigns on loss.

Agents publish their state (with every waypoint they visited, and every visit they know
of by any UAV), visit reports and a liveliness token; the leader publishes one Assignment
per UAV under a mission epoch, with every visit it knows of, and re-sends it at 1 Hz
(zenoh keeps nothing for late joiners).

`LeaderCore` holds every decision and no I/O: events come in with `now` (seconds on a
monotonic clock), and `tick(now, stamp_ns)` returns an `Outbox` of what to publish, what
to print, and at most one `AssignRequest`. The request is solved off the event loop by
`solve_request` (the task assignment of planner.tasking, pure but up to seconds long) and
handed back with `on_routes` (agent.leader_routes). `agent.leader_runtime.run_leader` is
the asyncio runtime around the core.

Decisions:

- Fleet: a UAV is *present* while its liveliness token is alive and its latest state is
  younger than `stale_after_s` (either lapse counts only once its latest state is older
  than `link_grace_s`), it is not in a mode that takes it out at once (`OUT_MODES`:
  taken over by the operator, returning, landing, landed), it was not sent home (abort,
  battery), and it has not reported a fault mode (`FAULT_MODES`:
  failsafe, i.e. its autopilot link lost or the autopilot out of offboard, for longer
  than `failsafe_grace_s`; stalled, i.e. holding because planning misses its budget, for
  longer than `stall_grace_s`). Such
  an agent is alive but its vehicle holds: for tasking it is lost. It is *ready* to be
  given waypoints when present and in a flying-capable mode (`READY_MODES`).
- Start: the first assignment is made when every scenario UAV is ready, or after
  `fleet_timeout_s` with those ready. A leader that sees states with an epoch > 0 joined
  a mission in progress (it was restarted): it listens `rebuild_window_s`, takes the union
  of the visits (each state's own and known visits: those of UAVs gone since the
  restart included) and an epoch above every one seen, and reassigns the rest.
- Reassignment: a fleet member no longer present is dropped (and told to hold), a ready
  UAV outside the fleet that was never dropped joins; the unvisited waypoints are split
  again, from the current positions, under a new epoch. Each UAV keeps, first, the
  waypoint it is flying to, so that a reassignment never sends two UAVs to the waypoint
  one of them is about to reach.
- A dropped UAV that is ready again (its fault cleared, its agent back) is on *standby*:
  it keeps holding, and its return alone does not reassign (the waypoints it had are
  flown by others now, and a UAV that just failed may fail again). It joins at the next
  reassignment made for another reason, or at once if no fleet member is left.
- A waypoint visited by a UAV other than the one it is assigned to (a report that
  crossed a reassignment) is struck from the other's route under a new epoch.
- When every waypoint is visited, every present UAV is commanded to hold (or land) under
  a new epoch; the command is re-sent until each acknowledges it in its state (or
  `finish_timeout_s`), then the leader is done.
- Operator (agent.leader_orders): each UAV has a standing FlightOrder (wait until the
  operator's go; fly, pause, land, rtl), re-sent every `republish_period_s` and at once
  on a change; every change takes the next order_seq. `on_command` applies the trust
  rules (`CommandGate`), acks refused or accepted at once, and applied (every present
  UAV concerned reports the order_seq) or timed out later. A UAV the operator took over
  loses its waypoints at once and, released (`release`, or `resume` of that UAV),
  rejoins as soon as it is ready again, unlike the standby of a fault. An abort of the
  swarm (phase ABORTED) re-sends the abort orders until every UAV reports them or
  `abort_timeout_s`, then the leader is done; an abort of one UAV sends it home.
- Battery: each request carries each UAV's budget (its `flight_time_left_s` minus the
  scenario's `reserve_s`), which the assignment keeps to; waypoints no budget reaches
  are left unassigned (`unflyable`) and, once the rest is visited, the mission ends
  incomplete. A fleet member whose budget falls short of its remaining route causes a
  reassignment (once per epoch); one at its reserve is ordered home (RTL) and leaves.
- Journal (agent.leader_journal): every epoch, visit, obstacle, order change and
  accepted command is an event of the tick's Outbox; `restore` takes a journal back up.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from functools import partial
from typing import Any

from agent.leader_orders import (
    DEFAULT_OPERATOR_IDS,
    HOME_PHASES,
    CommandGate,
    OrderBook,
    PendingAck,
    ResumedMission,
    StandingOrder,
    action_text,
)
from agent.trust import (
    DEFAULT_LIMITS,
    ObstacleGate,
    Rejection,
    RejectionCounter,
    TrustLimits,
    check_epoch,
    check_obstacle,
    check_stamp,
    gap_reaches,
    gossip_corroborated,
    next_epoch,
    rebuild_epoch,
    visit_radius_m,
)
from comms.codec import to_json_obj
from comms.messages import (
    AckResult,
    AgentMode,
    AssignedWaypoint,
    Assignment,
    Command,
    CommandAck,
    ControlAction,
    FlightOrder,
    FlightPhase,
    ObstacleDiscovered,
    OperatorCommand,
    UavState,
    UavVisits,
    WaypointVisited,
    group_visits,
    visit_pairs,
)
from planner.scenario import OnAbort, Scenario

DEFAULT_LEADER_ID = "leader"
PENDING_VISIT_S = 2.0
"""How long [s, leader's clock] a UAV's claim of a visit (its report, or its own list in
its states) waits for its states to show the pass before it is refused (counted). States
come late, out of order or in bursts over a lossy link; a pass shown later still counts."""
MAX_PENDING = 16
"""Visit reports waiting per UAV, at most."""

#: Modes in which an agent can be given waypoints (IDLE is an agent that refused to fly).
READY_MODES = frozenset(
    {AgentMode.READY, AgentMode.TAKING_OFF, AgentMode.FLYING, AgentMode.HOLDING,
     AgentMode.PAUSED}
)
#: Modes that take a UAV out of the tasking at once (no grace): the operator took over,
#: or it is on its way down.
OUT_MODES = frozenset({AgentMode.OPERATOR, AgentMode.RETURNING, AgentMode.LANDING,
                       AgentMode.LANDED})
#: Modes in which an agent is alive but its vehicle holds for a fault (with what each
#: means): beyond its grace (`LeaderSettings.grace_s`) the UAV is lost for tasking.
FAULT_DETAIL = {AgentMode.FAILSAFE: "autopilot link lost or out of offboard",
                AgentMode.STALLED: "planning misses its budget"}
FAULT_MODES = frozenset(FAULT_DETAIL)


class LeaderSettingsError(ValueError):
    """A leader setting is out of its range."""


@dataclass(frozen=True)
class LeaderSettings:
    """How the leader waits, watches and finishes. Times are seconds of the leader's clock."""

    leader_id: str = DEFAULT_LEADER_ID
    """Id written in every Assignment."""
    fleet_timeout_s: float = 60.0
    """Longest wait for the whole fleet before flying with the UAVs that are ready (> 0)."""
    stale_after_s: float = 3.0
    """A UAV whose latest state is older than this is lost (> 0)."""
    failsafe_grace_s: float = 3.0
    """A UAV reporting a fault mode (`FAULT_MODES`) for longer than this is lost for
    tasking (>= 0): long enough for a short link drop or a few slow solves to pass
    unnoticed (the agent takes over again by itself), short against a mission."""
    stall_grace_s: float = 15.0
    """The same for a UAV whose planning stalled (>= 0). A stall is usually a spell of
    short CPU (steps late by tens of ms): the agent holds and takes over by itself within
    seconds. Reassigning the whole fleet at each of those would make every agent start
    cold at once, which makes more steps late; only a stall that lasts costs it its
    waypoints."""
    rebuild_window_s: float = 2.0
    """How long a leader joining a mission in progress listens before reassigning (>= 0)."""
    republish_period_s: float = 1.0
    """Period of re-sending the current assignments (> 0): zenoh keeps no late-joiner copy."""
    obstacle_republish_period_s: float = 5.0
    """Period of re-sending the leader's obstacle map (> 0)."""
    final_command: Command = Command.HOLD
    """What the fleet is told when the mission is complete: hold or land."""
    finish_timeout_s: float = 5.0
    """Longest re-sending of the final command before the leader is done anyway (>= 0)."""
    keep_next_waypoint: bool = True
    """On reassignment each UAV keeps the waypoint it is flying to as its first."""
    link_grace_s: float = 3.0
    """A UAV whose liveliness token went away, or whose state went stale, is lost for
    tasking only once its latest state is older than this (>= 0): a short link drop
    (a router restart, a Wi-Fi hand-over between hosts) costs it nothing; 0 makes a
    token loss immediate."""
    operator_ids: tuple[str, ...] = DEFAULT_OPERATOR_IDS
    """Ids of the operators whose commands (`skein ctl`) the leader takes (non-empty)."""
    command_max_age_s: float = 30.0
    """An operator's command stamped longer ago than this is refused (> 0)."""
    command_ack_timeout_s: float = 10.0
    """How long an accepted command waits for every UAV it concerns to report its order
    before it is acknowledged as timed out (> 0)."""
    abort_timeout_s: float = 10.0
    """Longest re-sending of the abort orders before an aborted leader ends anyway (>= 0)."""
    trust: TrustLimits = DEFAULT_LIMITS
    """Bounds of the trust rules for what the UAVs' messages say (agent.trust)."""
    time_scale: float = 1.0
    """Simulation only: the vehicles fly this many times faster than the leader's clock
    (the agents' `time_scale`); what a UAV could have flown between two of its states
    scales with it (> 0, at most agent.agent_config.MAX_TIME_SCALE)."""

    def __post_init__(self) -> None:
        positive = ("fleet_timeout_s", "stale_after_s", "republish_period_s",
                    "obstacle_republish_period_s", "command_max_age_s",
                    "command_ack_timeout_s", "time_scale")
        non_negative = ("failsafe_grace_s", "stall_grace_s", "rebuild_window_s",
                        "finish_timeout_s", "link_grace_s", "abort_timeout_s")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise LeaderSettingsError(f"{name} must be a finite number > 0, got {value!r}")
        for name in non_negative:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise LeaderSettingsError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.final_command is Command.FLY:
            raise LeaderSettingsError("final_command must be hold or land, not fly")
        if not self.operator_ids:
            raise LeaderSettingsError("operator_ids must name at least one operator")

    def grace_s(self, mode: AgentMode) -> float:
        """How long a UAV may report the fault ``mode`` before it is lost for tasking."""
        return self.stall_grace_s if mode is AgentMode.STALLED else self.failsafe_grace_s


class Phase(StrEnum):
    WAITING = "waiting"  # for the fleet (or, restarted, listening to the mission in progress)
    FLYING = "flying"  # assignments out, watching visits and the fleet
    FINISHING = "finishing"  # every waypoint visited; re-sending the final command
    ABORTED = "aborted"  # the operator aborted: re-sending the abort orders until applied
    DONE = "done"


@dataclass(frozen=True)
class AssignRequest:
    """A task assignment to solve: split `waypoint_ids` between `uav_ids` starting at
    `starts` (current positions, or the position of the waypoint a UAV keeps, `pinned`)."""

    uav_ids: tuple[str, ...]
    starts: Mapping[str, tuple[float, ...]]
    waypoint_ids: tuple[str, ...]
    pinned: Mapping[str, str]
    reason: str
    number: int
    """Sequence number of the request, to match its result."""
    budgets: Mapping[str, float] = field(default_factory=dict)
    """Flight time [s] each UAV may spend on its route, from its battery (its flight-time
    estimate minus the scenario's reserve); a UAV not listed has no battery limit (the
    scenario's `endurance` still applies)."""


@dataclass(frozen=True)
class VisitRecord:
    """The first report of a waypoint's visit."""

    waypoint_id: str
    uav_id: str
    mission_epoch: int | None
    """Epoch of the visit report; None when learned second hand (known visits)."""
    seen_at: float
    """Leader's clock when the leader first learned of it."""


@dataclass
class Outbox:
    """What one `tick` asks the runtime to do."""

    assignments: list[Assignment] = field(default_factory=list)
    obstacles: list[ObstacleDiscovered] = field(default_factory=list)
    orders: list[FlightOrder] = field(default_factory=list)
    acks: list[CommandAck] = field(default_factory=list)
    journal: list[dict[str, Any]] = field(default_factory=list)
    """Events to append to the journal (agent.leader_journal) before publishing."""
    request: AssignRequest | None = None
    log: list[str] = field(default_factory=list)
    done: bool = False


@dataclass
class UavView:
    """What the leader knows of one UAV."""

    uav_id: str
    token: bool = False
    state: UavState | None = None
    state_at: float | None = None
    fault_since: float | None = None
    """Leader's clock when the UAV began reporting a fault mode (None: not in one)."""
    last: tuple[tuple[float, ...], int, float] | None = None
    """Its newest state so far (by stamp): position, stamp_ns, the leader's clock then."""
    passed: set[str] = field(default_factory=set)
    """Waypoints it held that its states show it passed (`LeaderCore._note_passes`)."""
    nearest: dict[str, float] = field(default_factory=dict)
    """Its nearest state yet to each waypoint it held and has not passed [m] (the log)."""
    claims: dict[str, float] = field(default_factory=dict)
    """Waypoints its states list as visited, not yet shown passed: since when."""
    pending: list[tuple[WaypointVisited, float]] = field(default_factory=list)
    """Visit reports waiting for its states to show the pass (with the leader's clock)."""


@dataclass(frozen=True)
class Reassignment:
    """One published epoch, for the report."""

    epoch: int
    at: float
    reason: str
    routes: Mapping[str, tuple[str, ...]]
    command: Command


class LeaderCore:
    """The leader's decisions; see the module docstring. No sockets, no clocks."""

    def __init__(self, scenario: Scenario, settings: LeaderSettings, now: float) -> None:
        self.scenario = scenario
        self.settings = settings
        self.started_at = now
        self.phase = Phase.WAITING
        self.views: dict[str, UavView] = {v.id: UavView(v.id) for v in scenario.vehicles}
        self._positions = {w.id: tuple(float(x) for x in w.position) for w in scenario.waypoints}
        self._visit_radius = visit_radius_m(scenario.planning.step.waypoint_tolerance,
                                            scenario.dim, settings.trust)
        self._v_max = {v.id: v.v_max for v in scenario.vehicles}
        self.visits: dict[str, VisitRecord] = {}
        self.duplicate_visits: list[tuple[str, str]] = []
        """(waypoint id, UAV id) of every visit by a UAV other than the first visitor."""
        self.epoch = 0
        self._seen_epochs: dict[str, int] = {}
        self._first_epoch: int | None = None
        self._issued: dict[int, dict[str, tuple[str, ...]]] = {}
        """Routes of every epoch this leader issued."""
        self._ever_held: dict[str, set[str]] = {}
        """Waypoints each UAV held in some epoch of this leader."""
        self._refused_visits: set[tuple[str, str]] = set()
        self._gossip_reporters: dict[tuple[str, str], set[str]] = {}
        self._obstacle_gate = ObstacleGate(settings.trust)
        self.rejections = RejectionCounter(lambda line: self._log.append(line))
        """Messages refused by the trust rules, by reason (and handler errors)."""
        self.fleet: tuple[str, ...] = ()
        self.dropped: set[str] = set()
        """UAVs dropped from the fleet as lost, or seen in a fault mode beyond the grace,
        and not assigned since: on standby when ready again."""
        self.routes: dict[str, tuple[str, ...]] = {}
        self.current: dict[str, Assignment] = {}
        self.history: list[Reassignment] = []
        self.obstacles: dict[str, ObstacleDiscovered] = {}
        self.obstacle_map_version = 0
        self.first_assigned_at: float | None = None
        self.completed_at: float | None = None
        self.unknown_reports = 0
        self.joined_in_progress = False
        """Restarted: this leader did not see the mission start."""
        self._in_progress_since: float | None = None
        self._pending: AssignRequest | None = None
        self._result: tuple[AssignRequest, dict[str, list[str]], str | None] | None = None
        self._requests = 0
        self._last_publish: float | None = None
        self._last_obstacle_publish: float | None = None
        self._new_obstacles: list[ObstacleDiscovered] = []
        self._finish_at: float | None = None
        self._log: list[str] = []
        self._strip_needed = False
        self._waiting_logged = False
        self._known_cache: tuple[int, tuple[UavVisits, ...]] = (0, ())
        # the operator's lifecycle (agent.leader_orders)
        self.orders = OrderBook(self.views, settings.trust)
        self.gate = CommandGate(settings.operator_ids, self.views,
                                max_age_s=settings.command_max_age_s, limits=settings.trust)
        self.commands: list[tuple[float, str, AckResult, str]] = []
        """(leader's clock, 'go' / 'pause uav2' ..., result, detail) of every command."""
        self._pending_acks: list[PendingAck] = []
        self._acks: list[tuple[OperatorCommand, AckResult, str, tuple[str, ...]]] = []
        self._events: list[dict[str, Any]] = []
        self._released: set[str] = set()
        """UAVs the operator handed back: they rejoin as soon as they are ready."""
        self.sent_home: dict[str, str] = {}
        """UAVs ordered to land or return (by an abort, or at their battery's reserve), why."""
        self.aborted = False
        self._abort_at: float | None = None
        self._orders_changed = True
        self._last_order_publish: float | None = None
        self.unflyable: frozenset[str] = frozenset()
        """Waypoints the latest assignment could give no UAV within its battery."""
        self._short: dict[str, int] = {}
        """UAV → the epoch in which its battery was found short of its route."""
        self.resumed = False
        """Started on a journal of this mission."""
        self.go_at: float | None = None
        """Leader's clock at the operator's first go."""
        self._abort_epoch = False

    # --- events ---------------------------------------------------------------------

    def on_token(self, uav_id: str, alive: bool, now: float) -> None:
        """A UAV's liveliness token appeared or went."""
        view = self.views.get(uav_id)
        if view is None:
            self._unknown(f"token of unknown UAV {uav_id!r}")
            return
        view.token = alive

    def _screen(self, epoch: int, stamp_ns: int, now_ns: int | None, what: str) -> bool:
        """The epoch and stamp rules (agent.trust); False (counted) if refused. Before
        its first epoch the leader takes any epoch up to the limit (a mission in progress
        may be far along); `rebuild_epoch` then keeps one UAV from pushing it ahead."""
        limits = self.settings.trust
        reason = check_epoch(epoch, self.epoch if self.epoch > 0 else None, limits)
        if reason is None and now_ns is not None:
            reason = check_stamp(stamp_ns, now_ns, limits)
        if reason is not None:
            self.rejections.count(reason, what)
            return False
        return True

    def on_state(self, state: UavState, now: float, now_ns: int | None = None) -> None:
        """A UAV's state (`now_ns`: the leader's Unix clock, for the stamp rule)."""
        view = self.views.get(state.uav_id)
        if view is None:
            self._unknown(f"state of unknown UAV {state.uav_id!r}")
            return
        if not self._screen(state.mission_epoch, state.stamp_ns, now_ns,
                            f"state of {state.uav_id}, epoch {state.mission_epoch}"):
            return
        if len(state.position_enu_m) != self.scenario.dim:
            self.rejections.count(Rejection.VISIT_FAR, f"state of {state.uav_id}: "
                                  f"{len(state.position_enu_m)}D position")
            return
        self._note_passes(view, tuple(state.position_enu_m), state.stamp_ns, now)
        view.state = state
        view.state_at = now
        if state.mode in FAULT_MODES:
            if view.fault_since is None:
                view.fault_since = now
        else:
            view.fault_since = None
        self._seen_epochs[state.uav_id] = max(self._seen_epochs.get(state.uav_id, 0),
                                              state.mission_epoch)
        self.orders.note_seen(state.uav_id, state.order_seq)
        if 0 < state.order_seq <= self.orders.seen_seq and not self.resumed and \
                self.orders.orders[state.uav_id].seq == 0:
            self._adopt_order(state)
        if state.mission_epoch > 0 and self._in_progress_since is None and self.epoch == 0:
            self._in_progress_since = now
        for waypoint_id in state.visited_waypoint_ids:
            self._own_record(waypoint_id, state, now)
        self._recheck_pending(view, now)
        for uav_id, waypoint_id in visit_pairs(state.known_visits):
            if uav_id not in self.views:
                self._unknown(f"known visit by unknown UAV {uav_id!r}")
                continue
            if uav_id != state.uav_id:
                self._gossip(waypoint_id, uav_id, state.uav_id, now)

    def _adopt_order(self, state: UavState) -> None:
        """Restarted without a journal: take a UAV's order back from what it reports (the
        order_seq it applied, a phase from its mode), so that this leader never re-sends
        it an older order, and acks what it applies next. Its release count is unknown
        (0): a UAV taken over before the restart is handed back by `release` only if it
        was never released before (the journal keeps the count)."""
        mode = state.mode
        phase = {AgentMode.PAUSED: FlightPhase.PAUSE, AgentMode.RETURNING: FlightPhase.RTL,
                 AgentMode.LANDING: FlightPhase.LAND, AgentMode.LANDED: FlightPhase.LAND,
                 AgentMode.READY: FlightPhase.WAIT}.get(mode, FlightPhase.FLY)
        self.orders.restore(state.uav_id, StandingOrder(phase, state.order_seq, 0))

    def on_visit(self, visit: WaypointVisited, now: float, now_ns: int | None = None) -> None:
        view = self.views.get(visit.uav_id)
        if view is None:
            self._unknown(f"visit by unknown UAV {visit.uav_id!r}")
            return
        if not self._screen(visit.mission_epoch, visit.stamp_ns, now_ns,
                            f"visit of {visit.waypoint_id} by {visit.uav_id}"):
            return
        if visit.waypoint_id not in self._positions:
            self._unknown(f"visit of unknown waypoint {visit.waypoint_id!r}")
            return
        first = self.visits.get(visit.waypoint_id)
        if first is not None and first.uav_id == visit.uav_id:
            return  # known already
        held = self._held(visit.uav_id, visit.waypoint_id, visit.mission_epoch)
        if held is False or (held is None and not self._before_this_leader(visit.mission_epoch)):
            self._refuse_visit(Rejection.VISIT_NOT_HELD, visit.waypoint_id, visit.uav_id,
                               f"epoch {visit.mission_epoch}")
            return
        if self._near(view, visit.waypoint_id):
            self._visit(visit.waypoint_id, visit.uav_id, visit.mission_epoch, now)
        elif len(view.pending) < MAX_PENDING:
            view.pending.append((visit, now))  # its state at the waypoint may come next
        else:
            self._refuse_visit(Rejection.VISIT_FAR, visit.waypoint_id, visit.uav_id,
                               "too many visits waiting")

    def on_obstacle(self, report: ObstacleDiscovered, now: float,
                    now_ns: int | None = None) -> None:
        """A UAV discovered an obstacle: add it to the leader's map (idempotent by id),
        within the caps and plausibility rules of agent.trust."""
        if report.obstacle_id in self.obstacles:
            return
        view = self.views.get(report.reporter_id)
        if view is None:
            self._unknown(f"obstacle report by unknown UAV {report.reporter_id!r}")
            return
        limits = self.settings.trust
        reason = check_stamp(report.stamp_ns, now_ns, limits) if now_ns is not None else None
        if reason is None:
            reason = self._obstacle_gate.admit(report.reporter_id, report.obstacle_id, now)
        if reason is None:
            position = view.state.position_enu_m if view.state is not None else None
            reason = check_obstacle(report, self.scenario.dim, position,
                                    self.scenario.sensor_range, limits)
        if reason is not None:
            self.rejections.count(reason, f"obstacle {report.obstacle_id} from "
                                          f"{report.reporter_id}")
            return
        self._obstacle_gate.accept(report.reporter_id, report.obstacle_id)
        self.obstacle_map_version += 1
        entry = ObstacleDiscovered(
            reporter_id=self.settings.leader_id,
            obstacle_id=report.obstacle_id,
            obstacle_map_version=self.obstacle_map_version,
            stamp_ns=report.stamp_ns,
            geometry=report.geometry,
        )
        self.obstacles[report.obstacle_id] = entry
        self._new_obstacles.append(entry)
        self._events.append({"event": "obstacle", "message": to_json_obj(entry)})
        self._log.append(f"obstacle {report.obstacle_id} reported by {report.reporter_id}: "
                         f"obstacle map version {self.obstacle_map_version}")

    def on_routes(
        self,
        request: AssignRequest,
        routes: Mapping[str, Sequence[str]],
        now: float,
        error: str | None = None,
    ) -> None:
        """The solved request (`error` says why a fallback produced `routes`, if one did).
        Applied at the next `tick`."""
        self._result = (request, {u: list(r) for u, r in routes.items()}, error)

    def on_command(self, command: OperatorCommand, now: float,
                   now_ns: int | None = None) -> None:
        """An operator's command (`skein ctl`): refused (counted, acked with the reason)
        or accepted (acked at once; its orders published at the next tick; acked again
        once applied or timed out)."""
        text = action_text(command)
        refusal = self.gate.check(command, now_ns)
        if refusal is None:
            refusal = self._not_applicable(command)
        if refusal is not None:
            reason, detail = refusal
            self.rejections.count(reason, f"command {text} from {command.operator_id!r}: "
                                          f"{detail}")
            self._acks.append((command, AckResult.REFUSED, f"{reason}: {detail}", ()))
            if len(self.commands) < 4096:
                self.commands.append((now, text, AckResult.REFUSED, detail))
            return
        self.gate.accept(command)
        targets = self._command_targets(command)
        before = {u: self.orders.orders[u].release_seq for u in targets}
        changes = {u: self._order_after(command.action, u) for u in targets}
        seq = self.orders.change(changes)
        self._released.update(u for u in targets if changes[u][1] > before[u])
        self._log.append(f"operator {command.operator_id}: {text} (command "
                         f"{command.command_id}) accepted"
                         + (f": order {seq}" if seq is not None else ": orders unchanged"))
        self._acks.append((command, AckResult.ACCEPTED, "", ()))
        if len(self.commands) < 4096:
            self.commands.append((now, text, AckResult.ACCEPTED, ""))
        if command.action is ControlAction.GO and self.go_at is None:
            self.go_at = now
        self._events.append({"event": "command", "operator_id": command.operator_id,
                             "command_id": command.command_id,
                             "action": command.action.value, "uav_id": command.uav_id,
                             "result": AckResult.ACCEPTED.value})
        if seq is not None:
            self._orders_changed = True
            self._events.append({"event": "order", "seq": seq, "reason": text,
                                 "orders": self.orders.to_json()})
        self._pending_acks.append(PendingAck(
            command, {u: self.orders.orders[u].seq for u in targets},
            now + self.settings.command_ack_timeout_s))
        if command.action is ControlAction.ABORT:
            self._abort(command, targets, now)

    def _not_applicable(self, command: OperatorCommand) -> tuple[Rejection, str] | None:
        if self.phase is Phase.DONE:
            return Rejection.COMMAND_NOT_APPLICABLE, "the mission is over"
        if self.aborted and command.action is not ControlAction.ABORT:
            return Rejection.COMMAND_NOT_APPLICABLE, "the mission was aborted"
        u = command.uav_id
        if u is not None and u in self.sent_home and command.action is not ControlAction.ABORT:
            return Rejection.COMMAND_NOT_APPLICABLE, f"{u} was sent home ({self.sent_home[u]})"
        return None

    def _command_targets(self, command: OperatorCommand) -> tuple[str, ...]:
        if command.uav_id is not None:
            return (command.uav_id,)
        if command.action is ControlAction.ABORT:
            return tuple(self.views)
        return tuple(u for u in self.views if u not in self.sent_home)

    def _abort_phase(self) -> FlightPhase:
        return FlightPhase.LAND if self.scenario.on_abort is OnAbort.LAND else FlightPhase.RTL

    def _taken_over(self, uav_id: str) -> bool:
        state = self.views[uav_id].state
        return state is not None and state.mode is AgentMode.OPERATOR

    def _order_after(self, action: ControlAction, uav_id: str) -> tuple[FlightPhase, int]:
        """A UAV's (phase, release_seq) after `action`."""
        order = self.orders.orders[uav_id]
        release = order.release_seq
        if action is ControlAction.GO:
            return FlightPhase.FLY, release
        if action is ControlAction.PAUSE:
            return FlightPhase.PAUSE, release
        if action is ControlAction.RESUME:
            return FlightPhase.FLY, release + (1 if self._taken_over(uav_id) else 0)
        if action is ControlAction.RELEASE:
            return FlightPhase.FLY, release + 1
        if order.phase in HOME_PHASES:  # abort of a UAV already on its way down
            return order.phase, release
        return self._abort_phase(), release

    def _abort(self, command: OperatorCommand, targets: Sequence[str], now: float) -> None:
        if command.uav_id is not None:
            self.sent_home.setdefault(command.uav_id, "aborted by the operator")
            return
        for u in targets:
            self.sent_home.setdefault(u, "aborted by the operator")
        if self.aborted:
            return
        self.aborted = True
        self._abort_at = now
        self.phase = Phase.ABORTED
        self._pending = None
        self._abort_epoch = True

    def restore(self, journal: ResumedMission, now: float) -> None:
        """Take up a mission from its journal (agent.leader_journal): epochs and the routes
        issued, visits, obstacles (re-published at the first tick), standing orders and
        the operators' last command ids. The leader then listens `rebuild_window_s` to the
        UAVs (as a restarted leader does) and reassigns what is left."""
        self.resumed = True
        for epoch, routes in journal.epochs:
            self.epoch = max(self.epoch, epoch)
            self._issued[epoch] = dict(routes)
            if self._first_epoch is None or epoch < self._first_epoch:
                self._first_epoch = epoch
            for u, r in routes.items():
                if u in self.views:
                    self._ever_held.setdefault(u, set()).update(r)
        if journal.epochs:
            self.routes = {u: r for u, r in journal.epochs[-1][1].items() if u in self.views}
            self._in_progress_since = now
        for waypoint_id, uav_id, visit_epoch in journal.visits:
            if waypoint_id in self._positions and uav_id in self.views and \
                    waypoint_id not in self.visits:
                self.visits[waypoint_id] = VisitRecord(waypoint_id, uav_id, visit_epoch, now)
        for entry in journal.obstacles:
            if entry.obstacle_id not in self.obstacles:
                self.obstacles[entry.obstacle_id] = entry
                self.obstacle_map_version = max(self.obstacle_map_version,
                                                entry.obstacle_map_version)
        self._new_obstacles = list(self.obstacles.values())
        for u, order in journal.orders.items():
            self.orders.restore(u, order)
            if order.phase in HOME_PHASES:
                self.sent_home.setdefault(u, f"ordered to {order.phase.value} before the "
                                             "restart")
        self.gate.last_accepted.update(journal.last_commands)
        if all(o.phase in HOME_PHASES for o in self.orders.orders.values()):
            # restarted during an abort: finish it (re-send its orders until reported)
            self.aborted = True
            self._abort_at = now
            self.phase = Phase.ABORTED
            self._abort_epoch = True
        self._log.append(
            f"resumed from the journal: epoch {self.epoch}, {len(self.visits)} waypoints "
            f"visited, {len(self.obstacles)} obstacles, order {self.orders.seq}; listening "
            f"{self.settings.rebuild_window_s:g} s to the UAVs")

    def _unknown(self, what: str) -> None:
        self.unknown_reports += 1
        if self.unknown_reports == 1:
            self._log.append(f"ignoring {what} (not in the scenario); further ones counted")

    # --- the visit rules (agent.trust) -----------------------------------------------

    @property
    def max_seen_epoch(self) -> int:
        """The highest epoch the UAVs report, within the window of the lowest
        (agent.trust.rebuild_epoch)."""
        return rebuild_epoch(self._seen_epochs.values(), self.settings.trust)

    @property
    def _rebuilding(self) -> bool:
        """Restarted, listening to a mission in progress before its first epoch (or, resumed
        from the journal, before its first reassignment)."""
        return self._in_progress_since is not None and \
            (self.epoch == 0 or (self.resumed and self.phase is Phase.WAITING))

    def _before_this_leader(self, epoch: int) -> bool:
        """An epoch issued before this (restarted) leader started: it cannot say who
        held what then."""
        return self._in_progress_since is not None and \
            (self._first_epoch is None or epoch < self._first_epoch)

    def _held(self, uav_id: str, waypoint_id: str, epoch: int) -> bool | None:
        """Whether `uav_id` held the waypoint in `epoch`; None for an epoch this leader
        did not issue."""
        routes = self._issued.get(epoch)
        if routes is None:
            return None
        return waypoint_id in routes.get(uav_id, ())

    def _note_passes(self, view: UavView, position: tuple[float, ...], stamp_ns: int,
                     now: float) -> None:
        """Note the waypoints a UAV held that this state shows it passed: the state within
        the visit radius of one, or the leg from its newest state before (by stamp) to this
        one could have passed by it (`agent.trust.gap_reaches`: the way by the waypoint
        within v_max × the leg's time, the later of the leader's seconds between the two
        arrivals and the UAV's between the two stamps). Every leg counts, short or long (a
        lost state, a burst after a congested link, a cut, a partition), and a pass is
        kept: a claim judged before or after the states that show it is judged the same.
        A state older than the newest (by stamp) stands alone, unless it is older by more
        than the clock skew: the UAV's clock stepped back (NTP, GPS time at boot), and the
        leg is timed by the arrivals alone.
        The UAV's own states are its word of where it was; the reach only holds a claim
        to them and to what the vehicle could fly."""
        last = view.last
        leg_s = 0.0
        if last is None or stamp_ns >= last[1]:
            view.last = (position, stamp_ns, now)
            if last is not None:
                leg_s = max(now - last[2], (stamp_ns - last[1]) * 1e-9)
        elif (last[1] - stamp_ns) * 1e-9 > self.settings.trust.clock_skew_s:
            view.last = (position, stamp_ns, now)  # its clock stepped back: arrivals time it
            leg_s = now - last[2]
        else:
            last = None  # a late state, out of order: on its own, no leg
        held = self._ever_held.get(view.uav_id)
        if not held:
            return
        dt_s = leg_s * self.settings.time_scale  # at the vehicles' speed (simulation)
        for waypoint_id in held:
            if waypoint_id in view.passed:
                continue
            point = self._positions[waypoint_id]
            if len(point) != len(position):
                continue
            distance = math.dist(position, point)
            if distance <= self._visit_radius or (last is not None and gap_reaches(
                    last[0], position, dt_s, point, self._v_max[view.uav_id],
                    self._visit_radius)):
                view.passed.add(waypoint_id)
                view.nearest.pop(waypoint_id, None)
            else:
                view.nearest[waypoint_id] = min(distance,
                                                view.nearest.get(waypoint_id, math.inf))

    def _near(self, view: UavView, waypoint_id: str) -> bool:
        """The UAV's states show it passed the waypoint (`_note_passes`)."""
        return waypoint_id in view.passed

    def _far_detail(self, view: UavView, waypoint_id: str, what: str) -> str:
        """Why `_near` said no, for the log: the nearest of its states to the waypoint."""
        nearest = view.nearest.get(waypoint_id, math.inf)
        return (f"{what}: its nearest state {nearest:.1f} m, radius {self._visit_radius:.1f} m, "
                f"and no leg between two of its states could have passed by it")

    def _refuse_visit(self, reason: Rejection, waypoint_id: str, uav_id: str,
                      detail: str | Callable[[], str]) -> None:
        """Counted once per waypoint and visitor (its states keep listing it); `detail`
        (or what it returns, called only then) goes to the log."""
        if (waypoint_id, uav_id) in self._refused_visits:
            return
        if len(self._refused_visits) < 65536:
            self._refused_visits.add((waypoint_id, uav_id))
        text = detail if isinstance(detail, str) else detail()
        self.rejections.count(reason, f"visit of {waypoint_id} by {uav_id}: {text}")

    def _own_record(self, waypoint_id: str, state: UavState, now: float) -> None:
        """A waypoint in a UAV's own list of visits: counts when the UAV held it in an
        epoch of this leader and its states show it passed it (a claim waits up to
        `PENDING_VISIT_S` for them before it is refused, and counts whenever they come),
        or, restarted, when it was visited before this leader (the UAV's own record is
        all there is)."""
        uav_id = state.uav_id
        if waypoint_id not in self._positions:
            self._unknown(f"visit of unknown waypoint {waypoint_id!r}")
            return
        first = self.visits.get(waypoint_id)
        if first is not None and first.uav_id == uav_id:
            return
        view = self.views[uav_id]
        if self._rebuilding:  # the UAV's own record is all there is of the time before
            self._visit(waypoint_id, uav_id, state.mission_epoch, now)
        elif waypoint_id in self._ever_held.get(uav_id, ()):
            if self._near(view, waypoint_id):
                view.claims.pop(waypoint_id, None)
                self._visit(waypoint_id, uav_id, state.mission_epoch, now)
            elif now - view.claims.setdefault(waypoint_id, now) > PENDING_VISIT_S:
                self._refuse_visit(Rejection.VISIT_FAR, waypoint_id, uav_id,
                                   partial(self._far_detail, view, waypoint_id, "own record"))
        else:
            self._refuse_visit(Rejection.VISIT_NOT_HELD, waypoint_id, uav_id, "own record")

    def _recheck_pending(self, view: UavView, now: float) -> None:
        keep: list[tuple[WaypointVisited, float]] = []
        for visit, since in view.pending:
            if self._near(view, visit.waypoint_id):
                self._visit(visit.waypoint_id, visit.uav_id, visit.mission_epoch, now)
            elif now - since > PENDING_VISIT_S:
                self._refuse_visit(Rejection.VISIT_FAR, visit.waypoint_id, visit.uav_id,
                                   partial(self._far_detail, view, visit.waypoint_id,
                                           "its report"))
            else:
                keep.append((visit, since))
        view.pending = keep

    def _gossip(self, waypoint_id: str, uav_id: str, reporter_id: str, now: float) -> None:
        """A visit of `uav_id` known to `reporter_id`: noted while a restarted leader
        listens, weighed when it has listened (`_settle_gossip`)."""
        if not self._rebuilding or waypoint_id in self.visits \
                or waypoint_id not in self._positions:
            return
        reporters = self._gossip_reporters.setdefault((uav_id, waypoint_id), set())
        if len(reporters) < 64:
            reporters.add(reporter_id)

    def _settle_gossip(self, now: float) -> None:
        """Fill the gaps of a restarted leader from second-hand visits: only of a UAV not
        heard from itself (its own record rules otherwise), when corroborated
        (agent.trust.gossip_corroborated), and never the last unvisited waypoint."""
        claims, self._gossip_reporters = self._gossip_reporters, {}
        for (uav_id, waypoint_id), reporters in claims.items():
            if waypoint_id in self.visits or self.views[uav_id].state is not None:
                continue
            present = sum(1 for u, v in self.views.items()
                          if u != uav_id and v.token and v.state is not None)
            if not gossip_corroborated(reporters, present):
                self._refuse_visit(Rejection.GOSSIP_UNCORROBORATED, waypoint_id, uav_id,
                                   f"only {', '.join(sorted(reporters))} say so")
            elif len(self.unvisited) <= 1:
                self._refuse_visit(Rejection.GOSSIP_UNCORROBORATED, waypoint_id, uav_id,
                                   "second-hand visits never complete the mission")
            else:
                self._visit(waypoint_id, uav_id, None, now)

    def _visit(self, waypoint_id: str, uav_id: str, epoch: int | None, now: float) -> None:
        if waypoint_id not in self._positions:
            self._unknown(f"visit of unknown waypoint {waypoint_id!r}")
            return
        first = self.visits.get(waypoint_id)
        if first is None:
            self.visits[waypoint_id] = VisitRecord(waypoint_id, uav_id, epoch, now)
            self._events.append({"event": "visit", "waypoint_id": waypoint_id,
                                 "uav_id": uav_id, "epoch": epoch})
            self._log.append(f"{waypoint_id} visited by {uav_id} "
                             f"({len(self.visits)}/{len(self._positions)})")
            owner = next((u for u, r in self.routes.items() if waypoint_id in r), None)
            if owner is not None and owner != uav_id:
                self._strip_needed = True
        elif first.uav_id != uav_id and (waypoint_id, uav_id) not in self.duplicate_visits:
            self.duplicate_visits.append((waypoint_id, uav_id))
            self._log.append(f"warning: {waypoint_id} visited again, by {uav_id} "
                             f"(first by {first.uav_id})")

    # --- queries --------------------------------------------------------------------

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    @property
    def unvisited(self) -> tuple[str, ...]:
        """Waypoints not yet visited, in scenario order."""
        return tuple(w for w in self._positions if w not in self.visits)

    @property
    def complete(self) -> bool:
        return not self.unvisited

    def present(self, uav_id: str, now: float) -> bool:
        return self.loss_reason(uav_id, now) is None

    def link_loss(self, uav_id: str, now: float) -> str | None:
        """Why a UAV is not heard from (its token gone or its state stale, for longer
        than the link grace), or None."""
        view = self.views[uav_id]
        if view.state is None or view.state_at is None:
            return "no state yet" if view.token else "no liveliness token"
        age = now - view.state_at
        grace = self.settings.link_grace_s
        if not view.token and age > grace:
            return "liveliness token gone"
        if age > max(self.settings.stale_after_s, grace):
            return f"state stale for {age:.1f} s"
        return None

    def loss_reason(self, uav_id: str, now: float) -> str | None:
        """Why a UAV does not count as present for tasking, or None if it does."""
        link = self.link_loss(uav_id, now)
        if link is not None:
            return link
        view = self.views[uav_id]
        assert view.state is not None
        if uav_id in self.sent_home:
            return f"sent home: {self.sent_home[uav_id]}"
        mode = view.state.mode
        if mode is AgentMode.OPERATOR:
            return "taken over by the operator"
        if mode in OUT_MODES:
            return mode.value
        if view.fault_since is not None and \
                now - view.fault_since > self.settings.grace_s(mode):
            return f"{mode.value} for {now - view.fault_since:.1f} s: {FAULT_DETAIL[mode]}"
        return None

    def ready(self, uav_id: str, now: float) -> bool:
        view = self.views[uav_id]
        return self.present(uav_id, now) and view.state is not None \
            and view.state.mode in READY_MODES and not self._at_reserve(view.state)

    # --- battery --------------------------------------------------------------------

    def budget_s(self, uav_id: str) -> float | None:
        """Flight time [s] a UAV may spend on a route: its estimate minus the reserve
        (None: unknown, no battery limit)."""
        state = self.views[uav_id].state
        if state is None or state.flight_time_left_s is None:
            return None
        return state.flight_time_left_s - self.scenario.reserve_s

    def _at_reserve(self, state: UavState) -> bool:
        return state.flight_time_left_s is not None and \
            state.flight_time_left_s <= self.scenario.reserve_s

    def route_need_s(self, uav_id: str) -> float:
        """Flight time [s] the rest of a UAV's route needs (straight lines at v_max from
        its position through its unvisited waypoints: a lower bound of the assignment's
        visibility-graph estimate, so that a route the assignment fits in a battery never
        looks short)."""
        state = self.views[uav_id].state
        route = [w for w in self.routes.get(uav_id, ()) if w not in self.visits]
        if state is None or not route:
            return 0.0
        speed = self.scenario.vehicles[self.scenario.vehicle_index(uav_id)].v_max
        here = tuple(state.position_enu_m)
        total = 0.0
        for w in route:
            there = self._positions[w]
            total += math.dist(here, there)
            here = there
        return total / speed

    def _battery_home(self, now: float) -> None:
        """A UAV whose estimate is at its reserve is ordered home (RTL) and leaves the
        fleet (its waypoints go to the others at this tick)."""
        home = {}
        for u, view in self.views.items():
            state = view.state
            if u in self.sent_home or state is None or not self._at_reserve(state) or \
                    self.link_loss(u, now) is not None:
                continue
            if u not in self.fleet and state.mode not in (AgentMode.FLYING, AgentMode.HOLDING,
                                                          AgentMode.PAUSED,
                                                          AgentMode.STALLED):
                continue  # on the ground, or not ours: it is only never ready
            home[u] = (FlightPhase.RTL, self.orders.orders[u].release_seq)
            self.sent_home[u] = (f"battery at its reserve ({state.flight_time_left_s:.0f} s "
                                 f"left, reserve {self.scenario.reserve_s:g} s)")
            self._log.append(f"{u}: {self.sent_home[u]}: ordered to return to launch")
        seq = self.orders.change(home)
        if seq is not None:
            self._orders_changed = True
            self._events.append({"event": "order", "seq": seq, "reason": "battery reserve",
                                 "orders": self.orders.to_json()})

    def _battery_short(self) -> list[str]:
        """Fleet members whose battery no longer covers their route (once per epoch)."""
        parts = []
        for u in self.fleet:
            budget = self.budget_s(u)
            if budget is None or self._short.get(u) == self.epoch:
                continue
            need = self.route_need_s(u)
            if need > 0 and budget < need:
                self._short[u] = self.epoch
                parts.append(f"{u} battery short ({budget:.0f} s left above the reserve, "
                             f"its route needs {need:.0f} s)")
        return parts

    def ready_uavs(self, now: float) -> tuple[str, ...]:
        return tuple(u for u in self.views if self.ready(u, now))

    # --- decisions ------------------------------------------------------------------

    def tick(self, now: float, stamp_ns: int) -> Outbox:
        """Decide, and return what to publish and print now."""
        out = Outbox()
        if self.phase is not Phase.DONE:
            self._note_faults(now)
            if self.phase is Phase.FLYING:
                self._battery_home(now)
            self._apply_result(now, stamp_ns)
            if self.phase is Phase.WAITING:
                self._tick_waiting(now, stamp_ns, out)
            elif self.phase is Phase.FLYING:
                self._tick_flying(now, stamp_ns, out)
            if self.phase is Phase.FINISHING:
                self._tick_finishing(now)
            if self.phase is Phase.ABORTED:
                self._tick_aborted(now, stamp_ns)
            self._republish(now, out)
            self._publish_orders(now, stamp_ns, out)
        self._settle_acks(now)
        out.acks = [self._ack_message(*a, stamp_ns) for a in self._acks]
        self._acks = []
        out.journal, self._events = self._events, []
        out.log, self._log = self._log, []
        out.done = self.phase is Phase.DONE
        return out

    def _publish_orders(self, now: float, stamp_ns: int, out: Outbox) -> None:
        """Every UAV's standing order: at once when one changed, else every
        `republish_period_s`, to every UAV with a token."""
        if not (self._orders_changed or self._last_order_publish is None or
                now - self._last_order_publish >= self.settings.republish_period_s):
            return
        self._orders_changed = False
        self._last_order_publish = now
        out.orders.extend(self.orders.message(u, self.settings.leader_id, stamp_ns)
                          for u, v in self.views.items() if v.token)

    def _settle_acks(self, now: float) -> None:
        """APPLIED once every present UAV a command concerns reports its order (and at
        least one does), TIMED_OUT at the deadline."""
        keep: list[PendingAck] = []
        for p in self._pending_acks:
            present = [u for u in p.targets if self.link_loss(u, now) is None]
            applied = tuple(u for u, seq in p.targets.items()
                            if (s := self.views[u].state) is not None and s.order_seq >= seq)
            if present and all(u in applied for u in present):
                result, detail = AckResult.APPLIED, ""
            elif now >= p.deadline:
                missing = [u for u in p.targets if u not in applied]
                result = AckResult.TIMED_OUT
                detail = (f"not reported within {self.settings.command_ack_timeout_s:g} s "
                          f"by {', '.join(missing)}")
            else:
                keep.append(p)
                continue
            text = action_text(p.command)
            self._acks.append((p.command, result, detail, applied))
            self._log.append(f"operator {p.command.operator_id}: {text} (command "
                             f"{p.command.command_id}) {result.value}"
                             + (f": {detail}" if detail else ""))
            if len(self.commands) < 4096:
                self.commands.append((now, text, result, detail))
            self._events.append({"event": "command", "operator_id": p.command.operator_id,
                                 "command_id": p.command.command_id,
                                 "action": p.command.action.value,
                                 "uav_id": p.command.uav_id, "result": result.value,
                                 "applied_uav_ids": list(applied)})
        self._pending_acks = keep

    def _ack_message(self, command: OperatorCommand, result: AckResult, detail: str,
                     applied: tuple[str, ...], stamp_ns: int) -> CommandAck:
        return CommandAck(leader_id=self.settings.leader_id, operator_id=command.operator_id,
                          command_id=command.command_id, action=command.action,
                          uav_id=command.uav_id, result=result, detail=detail[:256],
                          applied_uav_ids=applied, stamp_ns=stamp_ns)

    def _tick_aborted(self, now: float, stamp_ns: int) -> None:
        """Re-send the abort orders until every UAV heard from reports them, or
        `abort_timeout_s`; agents that predate orders get a hold (or land) assignment."""
        if self._abort_epoch:
            self._abort_epoch = False
            command = Command.LAND if self.scenario.on_abort is OnAbort.LAND else Command.HOLD
            targets = tuple(u for u, v in self.views.items() if v.token)
            self._new_epoch({}, "aborted by the operator", command)
            self.fleet = ()
            self.routes = {}
            self.current = {u: self._assignment(u, command, (), stamp_ns) for u in targets}
            self.history.append(Reassignment(self.epoch, now, "aborted by the operator", {},
                                             command))
            self._log.append(f"epoch {self.epoch}: mission aborted by the operator, "
                             f"{len(self.visits)}/{len(self._positions)} waypoints visited; "
                             f"ordering {self._abort_phase().value} to "
                             f"{', '.join(targets) or 'nobody'}")
            self._last_publish = None
        acked = all(self.link_loss(u, now) is not None or
                    (s := self.views[u].state) is None or
                    s.order_seq >= self.orders.orders[u].seq for u in self.views)
        assert self._abort_at is not None
        if acked or now - self._abort_at >= self.settings.abort_timeout_s:
            if not acked:
                self._log.append("abort orders not reported by every UAV in time")
            self.phase = Phase.DONE

    def take_log(self) -> list[str]:
        """The lines logged since the last tick (for a runtime whose tick failed)."""
        lines, self._log = self._log, []
        return lines

    def _note_faults(self, now: float) -> None:
        """A UAV whose fault outlasted the grace stands by when it recovers, also one that
        this leader never assigned (restarted, it did not see the UAV's route)."""
        for u, view in self.views.items():
            if view.fault_since is not None and view.state is not None and \
                    now - view.fault_since > self.settings.grace_s(view.state.mode):
                self.dropped.add(u)

    def _tick_waiting(self, now: float, stamp_ns: int, out: Outbox) -> None:
        ready = self.ready_uavs(now)
        if self._in_progress_since is not None:
            if now - self._in_progress_since < self.settings.rebuild_window_s:
                return
            self._settle_gossip(now)
            if self.complete:
                self.joined_in_progress = True
                self._log.append("joined a mission in progress with every waypoint visited")
                self._finish(now, stamp_ns)
                return
            self.joined_in_progress = True
            what = "joined a mission in progress, resumed from the journal" if self.resumed \
                else "joined a mission in progress"
            reason = (f"{what} (epochs up to {max(self.epoch, self.max_seen_epoch)}, "
                      f"{len(self.visits)} waypoints visited)")
        elif len(ready) == len(self.views):
            reason = "fleet ready"
        elif now - self.started_at >= self.settings.fleet_timeout_s and ready:
            missing = [u for u in self.views if u not in ready]
            reason = f"fleet timeout, flying without {', '.join(missing)}"
        else:
            if now - self.started_at >= self.settings.fleet_timeout_s and \
                    not self._waiting_logged:
                self._waiting_logged = True
                self._log.append("fleet timeout with no UAV ready: still waiting")
            return
        if not ready:
            return
        self.phase = Phase.FLYING
        self._request(ready, now, reason, out)

    def _tick_flying(self, now: float, stamp_ns: int, out: Outbox) -> None:
        if self.complete:
            if self._pending is None:
                self._finish(now, stamp_ns)
            return
        if self._pending is not None:
            return
        lost = {u: r for u in self.fleet if (r := self.loss_reason(u, now)) is not None}
        outside = [u for u in self.ready_uavs(now) if u not in self.fleet]
        joined = [u for u in outside if u not in self.dropped or u in self._released]
        standby = [u for u in outside if u not in joined]
        left = [u for u in self.fleet if u not in lost]
        short = self._battery_short()
        if lost or joined or short or (standby and not left):
            staying = [u for u in self.views if u in left or u in outside]
            parts = [f"{u} lost ({r})" for u, r in lost.items()]
            parts += [f"{u} released by the operator" if u in self._released else
                      f"{u} joined" for u in joined]
            parts += [f"{u} back from standby" for u in standby]
            parts += short
            reason = "; ".join(parts)
            if not staying:
                self._drop_all(now, stamp_ns, reason)
                return
            self._request(tuple(staying), now, reason, out)
        elif self._strip_needed:
            self._strip_needed = False
            routes = {u: tuple(w for w in r if w not in self.visits or
                               self.visits[w].uav_id == u)
                      for u, r in self.routes.items()}
            if routes != self.routes:
                self._publish_epoch(routes, now, stamp_ns,
                                    "a waypoint was visited by another UAV than its assignee")
        elif self.unflyable and set(self.unvisited) <= self.unflyable and \
                all(w in self.visits for r in self.routes.values() for w in r):
            self._finish(now, stamp_ns, complete=False)

    def _drop_all(self, now: float, stamp_ns: int, reason: str) -> None:
        """Every fleet member is gone: tell them to hold and wait for any to come back."""
        self._publish_epoch({}, now, stamp_ns, reason)
        self._log.append("no UAV left to fly the remaining waypoints: waiting for one to join")

    def _tick_finishing(self, now: float) -> None:
        acked = all(
            not self.views[u].token or (s := self.views[u].state) is None
            or s.mission_epoch >= self.epoch
            for u in self.current
        )
        if self._finish_at is not None and (
            acked or now - self._finish_at >= self.settings.finish_timeout_s
        ):
            if not acked:
                self._log.append("final command not acknowledged by every UAV in time")
            self.phase = Phase.DONE

    def _finish(self, now: float, stamp_ns: int, complete: bool = True) -> None:
        """Every waypoint visited (or, `complete` False, every one left is beyond every
        battery): command the final hold (or land) to every UAV with a token."""
        if complete:
            self.completed_at = now
        self._finish_at = now
        self.phase = Phase.FINISHING
        command = self.settings.final_command
        targets = tuple(u for u, v in self.views.items() if v.token)
        reason = "mission complete" if complete else \
            f"mission incomplete: {', '.join(self.unvisited)} beyond every UAV's battery"
        self._new_epoch({}, reason, command)
        self.fleet = ()
        self.routes = {}
        self.current = {u: self._assignment(u, command, (), stamp_ns) for u in targets}
        self.history.append(Reassignment(self.epoch, now, reason, {}, command))
        elapsed = "" if self.first_assigned_at is None or self.joined_in_progress else \
            f" {now - self.first_assigned_at:.1f} s after the first assignment"
        self._log.append(f"epoch {self.epoch}: {reason}, {len(self.visits)} waypoints "
                         f"visited{elapsed}; commanding {command.value} to "
                         f"{', '.join(targets) or 'nobody'}")
        self._last_publish = None  # publish at once

    def _request(self, uavs: Sequence[str], now: float, reason: str, out: Outbox) -> None:
        pinned: dict[str, str] = {}
        starts: dict[str, tuple[float, ...]] = {}
        for u in uavs:
            state = self.views[u].state
            if state is None:
                continue
            starts[u] = tuple(state.position_enu_m)
            keep = self._kept_waypoint(u, state)
            if keep is not None and keep not in pinned.values():
                pinned[u] = keep
                starts[u] = self._positions[keep]
        waypoints = tuple(w for w in self.unvisited if w not in pinned.values())
        budgets: dict[str, float] = {}
        for u in starts:
            budget = self.budget_s(u)
            if budget is None:
                continue
            state = self.views[u].state
            if u in pinned and state is not None:  # the leg to the kept waypoint comes first
                speed = self.scenario.vehicles[self.scenario.vehicle_index(u)].v_max
                budget -= math.dist(tuple(state.position_enu_m), starts[u]) / speed
            budgets[u] = budget
        self._requests += 1
        request = AssignRequest(tuple(starts), starts, waypoints, pinned, reason, self._requests,
                                budgets)
        self._pending = request
        out.request = request

    def _kept_waypoint(self, uav_id: str, state: UavState) -> str | None:
        if not self.settings.keep_next_waypoint or state.mode is not AgentMode.FLYING:
            return None
        w = state.next_waypoint_id
        if w is None or w not in self._positions or w in self.visits:
            return None
        if self.routes and w not in self.routes.get(uav_id, ()):
            return None  # flying to a waypoint of an epoch it is no longer part of
        return w

    def _apply_result(self, now: float, stamp_ns: int) -> None:
        if self._result is None:
            return
        request, routes, error = self._result
        self._result = None
        if self._pending is None or request.number != self._pending.number:
            return
        self._pending = None
        if self.complete or self.phase is not Phase.FLYING:
            return  # every waypoint was visited meanwhile (the next tick finishes), or aborted
        if error is not None:
            self._log.append(f"task assignment failed ({error}): fell back to nearest-first")
        assigned = {w for r in routes.values() for w in r}
        missing = [w for w in request.waypoint_ids if w not in assigned]
        self.unflyable = frozenset(missing)
        if missing:
            self._log.append(f"waypoints {', '.join(missing)} are beyond every UAV's battery "
                             "(flight time left minus the reserve): left unassigned")
        gone = [u for u in request.uav_ids if not self.present(u, now)]
        if gone:
            self._log.append(f"discarding the assignment for {', '.join(request.uav_ids)}: "
                             f"{', '.join(gone)} lost meanwhile")
            return  # the next tick requests again
        clean = {u: tuple(w for w in routes.get(u, ()) if w not in self.visits)
                 for u in request.uav_ids}
        self._publish_epoch(clean, now, stamp_ns, request.reason)

    def _publish_epoch(
        self, routes: Mapping[str, tuple[str, ...]], now: float, stamp_ns: int, reason: str
    ) -> None:
        """Make `routes` the current assignment under a new epoch; UAVs that are not in it
        but have a token are told to hold."""
        self._new_epoch(routes, reason, Command.FLY)
        self.dropped = (self.dropped | {u for u in self.fleet if u not in routes}) - set(routes)
        self._released -= set(routes)
        self.fleet = tuple(routes)
        self.routes = dict(routes)
        current = {u: self._assignment(u, Command.FLY, r, stamp_ns) for u, r in routes.items()}
        held = [u for u, v in self.views.items() if u not in routes and v.token]
        for u in held:
            current[u] = self._assignment(u, Command.HOLD, (), stamp_ns)
        self.current = current
        if self.first_assigned_at is None and routes:
            self.first_assigned_at = now
        self.history.append(Reassignment(self.epoch, now, reason, dict(routes), Command.FLY))
        text = "; ".join(f"{u}: {' '.join(r) or '-'}" for u, r in routes.items())
        self._log.append(f"epoch {self.epoch} ({reason}): {text}"
                         + (f"; hold: {', '.join(held)}" if held else ""))
        self._last_publish = None  # publish at once

    def _new_epoch(self, routes: Mapping[str, tuple[str, ...]], reason: str,
                   command: Command) -> None:
        """The next epoch (checked arithmetic: agent.trust.next_epoch), and who holds what
        in it (journaled)."""
        self.epoch = next_epoch(self.epoch, self.max_seen_epoch)
        self._events.append({"event": "epoch", "epoch": self.epoch, "reason": reason,
                             "command": command.value,
                             "routes": {u: list(r) for u, r in routes.items()}})
        if self._first_epoch is None:
            self._first_epoch = self.epoch
        if len(self._issued) >= 4096:
            self._issued.pop(min(self._issued))
        self._issued[self.epoch] = dict(routes)
        for u, r in routes.items():
            self._ever_held.setdefault(u, set()).update(r)

    def _assignment(
        self, uav_id: str, command: Command, route: Sequence[str], stamp_ns: int
    ) -> Assignment:
        return Assignment(
            mission_epoch=self.epoch,
            leader_id=self.settings.leader_id,
            uav_id=uav_id,
            command=command,
            waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=self._positions[w])
                            for w in route),
            obstacle_map_version=self.obstacle_map_version,
            stamp_ns=stamp_ns,
            known_visits=self._known_visits(),
        )

    def _known_visits(self) -> tuple[UavVisits, ...]:
        """Every visit known, by first visitor (what the assignments carry)."""
        if self._known_cache[0] != len(self.visits):
            self._known_cache = (len(self.visits), group_visits(
                (v.uav_id, w) for w, v in self.visits.items()))
        return self._known_cache[1]

    def _republish(self, now: float, out: Outbox) -> None:
        if self.current and (self._last_publish is None or
                             now - self._last_publish >= self.settings.republish_period_s):
            self._last_publish = now
            known = self._known_visits()
            self.current = {u: a if a.known_visits is known else replace(a, known_visits=known)
                            for u, a in self.current.items()}
            out.assignments.extend(self.current.values())
        if self._new_obstacles:
            out.obstacles.extend(self._new_obstacles)
            self._new_obstacles = []
            self._last_obstacle_publish = now
        elif self.obstacles and (self._last_obstacle_publish is None or now -
                                 self._last_obstacle_publish >=
                                 self.settings.obstacle_republish_period_s):
            self._last_obstacle_publish = now
            out.obstacles.extend(self.obstacles.values())

    # --- report ---------------------------------------------------------------------

    def mission_time_s(self) -> float | None:
        """From the first assignment, or the operator's go if later (the first assignment
        is made on the ground, before it), to the last first visit (leader's clock); None
        for a leader that joined a mission in progress (it did not see the start)."""
        if self.first_assigned_at is None or not self.complete or self.joined_in_progress:
            return None
        start = max(self.first_assigned_at, self.go_at or self.first_assigned_at)
        return max(v.seen_at for v in self.visits.values()) - start

    def summary(self) -> LeaderSummary:
        return LeaderSummary(
            complete=self.complete,
            waypoints=len(self._positions),
            visited={w: v.uav_id for w, v in self.visits.items()},
            duplicate_visits=tuple(self.duplicate_visits),
            epochs=tuple(self.history),
            final_epoch=self.epoch,
            mission_time_s=self.mission_time_s(),
            obstacle_map_version=self.obstacle_map_version,
            unknown_reports=self.unknown_reports,
            started_at=self.started_at,
            rejected=self.rejections.by_reason(),
            aborted=self.aborted,
            commands=tuple((round(t - self.started_at, 3), text, result.value, detail)
                           for t, text, result, detail in self.commands),
            order_seq=self.orders.seq,
            sent_home=dict(self.sent_home),
            unflyable=tuple(sorted(self.unflyable - set(self.visits))),
        )


@dataclass(frozen=True)
class LeaderSummary:
    """The outcome of a leader run."""

    complete: bool
    waypoints: int
    visited: Mapping[str, str]
    """Waypoint id → UAV that visited it first."""
    duplicate_visits: tuple[tuple[str, str], ...]
    """(waypoint, UAV) of visits after the first by another UAV."""
    epochs: tuple[Reassignment, ...]
    final_epoch: int
    mission_time_s: float | None
    obstacle_map_version: int
    unknown_reports: int
    started_at: float
    rejected: Mapping[str, int] = field(default_factory=dict)
    """Messages refused by the trust rules (and handler errors), by reason."""
    aborted: bool = False
    """The operator aborted the mission."""
    commands: tuple[tuple[float, str, str, str], ...] = ()
    """(seconds after the start, action, result, detail) of every operator command and
    of its outcome."""
    order_seq: int = 0
    sent_home: Mapping[str, str] = field(default_factory=dict)
    """UAVs ordered to land or return, and why."""
    unflyable: tuple[str, ...] = ()
    """Unvisited waypoints beyond every UAV's battery at the latest assignment."""

    def to_json(self) -> dict[str, object]:
        return {
            "complete": self.complete,
            "waypoints": self.waypoints,
            "visited": dict(self.visited),
            "duplicate_visits": [list(d) for d in self.duplicate_visits],
            "epochs": [{"epoch": h.epoch, "t_s": round(h.at - self.started_at, 3),
                        "reason": h.reason, "command": h.command.value,
                        "routes": {u: list(r) for u, r in h.routes.items()}}
                       for h in self.epochs],
            "final_epoch": self.final_epoch,
            "mission_time_s": self.mission_time_s,
            "obstacle_map_version": self.obstacle_map_version,
            "unknown_reports": self.unknown_reports,
            "rejected": dict(self.rejected),
            "aborted": self.aborted,
            "commands": [{"t_s": t, "action": a, "result": r, "detail": d}
                         for t, a, r, d in self.commands],
            "order_seq": self.order_seq,
            "sent_home": dict(self.sent_home),
            "unflyable": list(self.unflyable),
        }


__all__ = [
    "DEFAULT_LEADER_ID",
    "FAULT_MODES",
    "OUT_MODES",
    "READY_MODES",
    "AssignRequest",
    "LeaderCore",
    "LeaderSettings",
    "LeaderSettingsError",
    "LeaderSummary",
    "Outbox",
    "Phase",
    "Reassignment",
    "UavView",
    "VisitRecord",
]
