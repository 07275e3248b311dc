"""The onboard agent of one UAV: assignment in, plan every Δt, setpoints out (asyncio).

One process per UAV, one task group per agent (structured concurrency: every
task lives exactly as long as the agent, the first failure cancels the rest):

- control (``setpoint_rate_hz``, ≥ 10 Hz): the only task that commands the
  vehicle. Brings it up (arm, take off, offboard), then at every tick: watches
  the MAVLink link and the flight mode, detects waypoint visits and unknown
  obstacles within the sensor range, and sends the velocity setpoint: the latest
  plan's velocity at that instant (:mod:`agent.setpoint_stream`), or zero when
  holding. Solves never delay it: they run in the planning worker's thread.
- planning (every Δt, or at once after a new assignment or obstacle): one step
  of the receding-horizon MILP (:class:`agent.planning_worker.PlanningWorker`)
  under the step's budget, deconflicted against the other UAVs' latest plans;
  publishes the plan. A step not back by its deadline is an overrun; two in a
  row command hold (zero velocity) until planning keeps time again, so the
  autopilot never keeps flying a stale velocity (MAVSDK re-sends the last one).
- state (``state_rate_hz``, ≥ 5 Hz) and status (1 Hz) publications. The state carries,
  besides this UAV's own visits, every visit the agent knows of
  (:class:`agent.visit_book.VisitBook`: the others' visit reports and states, the
  known visits of its assignments), so that a restarted leader learns from any live
  agent the visits of UAVs gone since.
- watchdog: ``WATCHDOG=1`` to systemd while the control loop and the planner
  are healthy.

Time: the agent reads the wall clock (`loop.time()` to schedule, Unix time for
message stamps) and passes `now` to everything else. With ``time_scale`` s ≠ 1
(a simulated vehicle running s times faster) a step is Δt / s wall seconds, its
budget budget / s, and plans go out with ``dt_s`` = Δt / s so that every time in
the messages is wall time.

Modes (:class:`comms.AgentMode`): STARTING → TAKING_OFF (or IDLE while waiting for
someone else to take off) → FLYING / HOLDING in offboard (STALLED: holding with
waypoints left because planning missed its budget twice in a row); LANDING → LANDED
on a land command; FAILSAFE when the link is lost or the autopilot leaves offboard.
The leader treats STALLED and FAILSAFE that last as lost for tasking.
From FAILSAFE the agent takes over again when the link is back and the vehicle
is in the air holding (PX4's own failsafe); any other mode (a pilot's) it leaves
alone.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from agent.agent_config import AgentConfig, AgentConfigError
from agent.peers import PeerTable
from agent.planning_worker import PlanJob, PlanningWorker, PlanOutcome
from agent.route import AssignmentOutcome, RouteState
from agent.sdnotify import SdNotifier
from agent.setpoint_stream import GapMeter, PlanTrack, compose_setpoint, sanitise_velocity
from agent.trust import (
    ObstacleGate,
    RejectionCounter,
    check_assignment,
    check_obstacle,
    guarded,
    make_prescreen,
)
from agent.vehicle import MavsdkVehicle, SpeedLimits, VehicleError, VehicleTelemetry
from agent.visit_book import VisitBook
from comms.codec import DropReason
from comms.keys import KeyKind
from comms.messages import (
    AgentMode,
    AgentStatus,
    Assignment,
    Command,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    RejectionCount,
    UavState,
    WaypointVisited,
)
from comms.obstacles import ObstacleMessageError, geometry_of, polytope_of
from comms.session import CommsError, Received, SwarmSession
from planner.frames import Vector3
from planner.geometry import Polytope
from planner.horizon import PlanStatus as StepStatus
from planner.mission import SolveEvent
from planner.navigator import newly_seen
from planner.scenario import Scenario

_log = logging.getLogger(__name__)

STALL_GRACE = 1.25
"""A step is an overrun when it is not back within this × its wall budget (capped at Δt):
HiGHS stops at the budget, the fallbacks and the decoding need a little more."""
STALL_STEPS = 2
"""Overruns in a row that command hold."""
OFFBOARD_GRACE_S = 2.0
"""After entering offboard, how long [s, wall] the flight mode may still read otherwise."""
RECOVERY_RETRY_S = 1.0
"""Between two attempts to take over again after a failsafe [s, wall]."""
STATUS_PERIOD_S = 1.0
WORKER_HANG_S = 10.0
"""A planning step running longer than this [s, wall] (and 10 Δt) stops the watchdog."""
CONTROL_HANG_S = 2.0
"""No control tick for this long [s, wall] stops the watchdog."""
SOLVE_TIMES_KEPT = 100_000
RECORD_FLUSH_S = 2.0
"""At exit, how long to wait for the solves still queued for the recorder [s]."""


class _StopRequested(Exception):
    """Raised in the task group's body to end the agent cleanly."""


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


def recording_path(template: Path, uav_id: str, unix_s: float) -> Path:
    """The recording file: `{uav_id}` and `{start}` (UTC, e.g. 20260102T030405Z) filled in."""
    start = datetime.fromtimestamp(unix_s, tz=UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(str(template).replace("{uav_id}", uav_id).replace("{start}", start))


def _budget_wall_s(config: AgentConfig, scenario: Scenario) -> float:
    budget = scenario.planning.budget if config.budget_s is None else config.budget_s
    if budget > scenario.planning.dt:
        raise AgentConfigError("budget_s", f"must be <= the scenario's dt "
                                           f"({scenario.planning.dt:g} s), got {budget:g}")
    return budget / config.time_scale


class UavAgent:
    """One UAV's agent. `await agent.run(stop)` flies until `stop` is set."""

    def __init__(self, config: AgentConfig, scenario: Scenario, *,
                 notifier: SdNotifier | None = None) -> None:
        try:
            self.vehicle_spec = scenario.vehicles[scenario.vehicle_index(config.uav_id)]
        except KeyError:
            raise AgentConfigError("uav_id", f"{config.uav_id!r} is not a vehicle of the "
                                             f"scenario {scenario.name!r}") from None
        self.config = config
        self.scenario = scenario
        self.uav_id = config.uav_id
        self.dim = scenario.dim
        self.dt_wall_s = scenario.planning.dt / config.time_scale
        self.budget_wall_s = _budget_wall_s(config, scenario)
        self.horizon = scenario.planning.horizon
        self.notifier = notifier if notifier is not None else SdNotifier(None)
        v = self.vehicle_spec
        self.limits = SpeedLimits(v.v_max, v.climb_max if self.dim == 3 else None,
                                  v.descent_max if self.dim == 3 else None)
        self.route = RouteState(self.uav_id, {w.id: w.position for w in scenario.waypoints},
                                scenario.planning.waypoint_tolerance)
        self.rejections = RejectionCounter()  # trust rules (agent.trust), by reason
        self.peers = PeerTable(self.uav_id, self.dim, stale_s=max(3.0, 3 * self.dt_wall_s),
                               rejections=self.rejections)
        self.known_visits = VisitBook((v.id for v in scenario.vehicles),
                                      (w.id for w in scenario.waypoints))
        enlarged = scenario.enlarged_obstacles()
        self._scenario_obstacles = {o.id: o for o in enlarged if o.id}
        self._unknown = [o for o in enlarged if not o.known]
        self._known_ids = {o.id for o in enlarged if o.known}
        self._pending_obstacles: list[Polytope] = []
        self._obstacle_gate = ObstacleGate()
        self._reported: list[str] = []
        self.worker: PlanningWorker | None = None
        self.session: SwarmSession | None = None
        self.vehicle: MavsdkVehicle | None = None
        self._recorder: Any = None
        self.recording_path: Path | None = None

        self._base_mode = AgentMode.STARTING
        self._detail = ""
        self._stalled = False
        self._link_lost = False
        self._in_offboard = False
        self._offboard_since = -math.inf
        self._next_recovery = -math.inf
        self._pending_land = False
        self._reset_warm = False
        self._hold_up_m: float | None = None
        self._track: PlanTrack | None = None
        self._inflight: asyncio.Future[PlanOutcome] | None = None
        self._replan: asyncio.Event | None = None
        self._t_start = 0.0
        self._last_control_tick: float | None = None
        self._prev_tick: float | None = None
        self._skipped_check = False
        self._bringing_up = True
        self._step = 0

        self._gap = GapMeter()
        self._plan_steps = 0
        self._fallbacks = 0
        self._overruns = 0
        self._consecutive_overruns = 0
        self._late = 0
        self._failed = 0
        self._solve_times: deque[float] = deque(maxlen=SOLVE_TIMES_KEPT)
        self._max_solve: float | None = None
        self._last_status: PlanStatus | None = None
        self._sent = 0
        self._zeroed = 0
        self._clipped = 0
        self._states = 0
        self._accepted = 0
        self._link_losses = 0
        self._recoveries = 0
        self._last_sd_status = ""
        self.control_hang_s = CONTROL_HANG_S
        self.worker_hang_s = max(WORKER_HANG_S, 10 * self.dt_wall_s)

    # ---- what others see -------------------------------------------------------------

    @property
    def mode(self) -> AgentMode:
        if self._base_mode is AgentMode.FLYING:
            if self._stalled:
                return AgentMode.STALLED
            return AgentMode.FLYING if self.route.flying else AgentMode.HOLDING
        return self._base_mode

    @property
    def detail(self) -> str:
        if self._base_mode is AgentMode.FLYING:
            if self._stalled:
                return "planning stalled: holding"
            if self.route.command is Command.HOLD:
                return "commanded to hold"
            if not self.route.has_assignment:
                return "no assignment: holding"
            if not self.route.remaining:
                return "route done: holding"
        return self._detail

    def counters(self) -> AgentCounters:
        dropped = self.session.decoder.dropped if self.session is not None else 0
        return AgentCounters(
            plan_steps=self._plan_steps, fallbacks=self._fallbacks, overruns=self._overruns,
            late_results=self._late, failed_steps=self._failed,
            solve_times_s=tuple(self._solve_times), setpoints_sent=self._sent,
            setpoints_zeroed=self._zeroed, setpoints_clipped=self._clipped,
            max_setpoint_gap_s=self._gap.max_gap_s, states_published=self._states,
            visits=self.route.visited, obstacles_reported=tuple(self._reported),
            assignments_accepted=self._accepted, assignments_ignored=self.route.ignored_older,
            dropped_messages=dropped, link_losses=self._link_losses,
            recoveries=self._recoveries,
        )

    # ---- lifetime --------------------------------------------------------------------

    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Connect, fly, and on `stop` leave the vehicle holding. Raises on fatal errors
        (no autopilot, a task that failed); the caller (systemd) restarts."""
        loop = asyncio.get_running_loop()
        self._t_start = loop.time()
        self._replan = asyncio.Event()
        stop = stop if stop is not None else asyncio.Event()
        self._open_recorder()
        self.worker = PlanningWorker(self.scenario, self.uav_id, self.budget_wall_s,
                                     on_solve=self._record_solve if self._recorder else None)
        try:
            # The cost maps first: the leader only counts an agent announced once it can
            # plan in time (over terrain they take seconds to build).
            t_maps = time.perf_counter()
            await self.worker.run(self.worker.world.prepare)
            _log.info("%s: cost maps ready in %.1f s", self.uav_id, time.perf_counter() - t_maps)
            with SwarmSession.open(self.config.zenoh, self.config.swarm) as session:
                self.session = session
                session.decoder.prescreen = make_prescreen(  # cheap trust rules first
                    self.rejections, time.time_ns, leader_id=self.config.leader_id,
                    current_epoch=lambda: self.route.epoch if self.route.has_assignment else None)
                session.announce_uav(self.uav_id)
                self._subscribe(session)
                vehicle = MavsdkVehicle(self.config.mavlink_url, self.limits,
                                        connect_timeout_s=self.config.connect_timeout_s)
                async with vehicle:
                    self.vehicle = vehicle
                    self.notifier.ready(f"{self.uav_id}: connected to {self.config.mavlink_url}")
                    try:
                        await self._run_tasks(stop)
                    finally:
                        await self._shut_down()
        finally:
            self.worker.close()
            if not self.worker.flush_records(RECORD_FLUSH_S):
                _log.warning("%s: solves still being recorded at exit", self.uav_id)
            if self._recorder is not None:
                self._record(self._recorder.close)
            self.notifier.close()

    async def _run_tasks(self, stop: asyncio.Event) -> None:
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._control_loop(), name=f"{self.uav_id}-control")
                tg.create_task(self._planning_loop(), name=f"{self.uav_id}-planning")
                tg.create_task(self._state_loop(), name=f"{self.uav_id}-state")
                tg.create_task(self._status_loop(), name=f"{self.uav_id}-status")
                if self.notifier.enabled and self.notifier.watchdog_s:
                    tg.create_task(self._watchdog_loop(self.notifier.watchdog_s),
                                   name=f"{self.uav_id}-watchdog")
                await stop.wait()
                raise _StopRequested
        except* _StopRequested:
            pass

    async def _shut_down(self) -> None:
        self.notifier.stopping(f"{self.uav_id}: stopping")
        vehicle = self.vehicle
        if vehicle is None:
            return
        if self._in_offboard and not self._link_lost:
            with contextlib.suppress(VehicleError, TimeoutError):
                async with asyncio.timeout(3.0):
                    await vehicle.hold(wait=False)
        self._in_offboard = False
        self._base_mode = AgentMode.HOLDING if vehicle.telemetry.in_air else self._base_mode
        self._detail = "agent stopped"
        self._publish_status()

    # ---- recording -------------------------------------------------------------------

    def _open_recorder(self) -> None:
        if self.config.recording is None:
            return
        from replay.solve_log import SolveRecorder

        path = recording_path(self.config.recording, self.uav_id, time.time())
        path.parent.mkdir(parents=True, exist_ok=True)
        self.recording_path = path
        self._recorder = SolveRecorder.open(path, self.scenario, source="skein agent",
                                            uav_id=self.uav_id)

    def _record_solve(self, event: SolveEvent, stamp_ns: int) -> None:
        """In the worker thread: the solve's record, logged at the step's Unix time."""
        recorder = self._recorder
        if recorder is not None:
            recorder.solve(event, t_ns=stamp_ns)

    def _record(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        try:
            fn(*args, **kwargs)
        except (OSError, RuntimeError, ValueError, TypeError) as exc:
            _log.error("recording failed (flight goes on): %r", exc)
            self._recorder = None

    # ---- zenoh -----------------------------------------------------------------------

    def _subscribe(self, session: SwarmSession) -> None:
        keys, safe = session.keys, self.rejections  # no message can end the agent
        session.subscribe(keys.assignment(self.uav_id), guarded(self._on_assignment, safe))
        session.subscribe(keys.obstacle_map(), guarded(self._on_obstacle, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_OBSTACLE), guarded(self._on_obstacle, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_PLAN), guarded(self._on_plan, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_STATE), guarded(self._on_state, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_VISIT), guarded(self._on_visit, safe))

    def _publish(self, message: Any) -> None:
        if self.session is None:
            return
        try:
            self.session.publish(message)
        except CommsError as exc:
            _log.warning("publish failed: %s", exc)

    def _received(self, rx: Received) -> None:
        if self._recorder is not None:
            self._record(self._recorder.received, rx.key, rx.message, time.time_ns())

    def _on_assignment(self, rx: Received) -> None:
        self._received(rx)
        msg = rx.message
        if not isinstance(msg, Assignment):
            return
        if (refused := check_assignment(msg, leader_id=self.config.leader_id, current_epoch=(
                self.route.epoch if self.route.has_assignment else None),
                now_ns=time.time_ns())) is not None:
            self.rejections.count(refused, f"assignment epoch {msg.mission_epoch} "
                                           f"from {msg.leader_id}")
            return
        if msg.uav_id == self.uav_id:
            self.known_visits.note_assignment(msg)  # whatever its epoch: visits are facts
        decision = self.route.apply(msg)
        if decision.outcome is not AssignmentOutcome.ACCEPTED:
            if decision.outcome is not AssignmentOutcome.SAME_EPOCH:
                _log.info("%s: assignment %s (%s)", self.uav_id, decision.outcome.value,
                          decision.detail)
            return
        self._accepted += 1
        if self._recorder is not None:
            self._record(self._recorder.assignment, {self.uav_id: self.route.remaining},
                         t_ns=time.time_ns(), method=f"epoch {msg.mission_epoch} "
                                                     f"{msg.command.value}")
        _log.info("%s: epoch %d, %s %s", self.uav_id, msg.mission_epoch, msg.command.value,
                  " ".join(self.route.remaining) or "-")
        if msg.command is Command.LAND:
            self._pending_land = True
        if not self.route.flying:
            self._track = None
        if self._replan is not None:
            self._replan.set()

    def _on_obstacle(self, rx: Received) -> None:
        msg = rx.message
        if not isinstance(msg, ObstacleDiscovered) or msg.reporter_id == self.uav_id:
            return
        self._received(rx)
        if msg.obstacle_id in self._known_ids:
            return
        if msg.reporter_id != self.config.leader_id and (refused := (
                self._obstacle_gate.admit(msg.reporter_id, msg.obstacle_id, time.monotonic())
                or check_obstacle(msg, self.dim, self.peers.position_of(msg.reporter_id),
                                  self.scenario.sensor_range))) is not None:
            self.rejections.count(refused, f"obstacle {msg.obstacle_id} from {msg.reporter_id}")
            return
        self._obstacle_gate.accept(msg.reporter_id, msg.obstacle_id)
        try:
            obstacle = polytope_of(msg, self.dim, self.scenario.safety_margin,
                                   self._scenario_obstacles)
        except ObstacleMessageError as exc:
            if self.session is not None:
                self.session.decoder.count_drop(rx.key, msg.SCHEMA_NAME, DropReason.BAD_VALUE,
                                                str(exc))
            return
        self._learn(obstacle)

    def _on_plan(self, rx: Received) -> None:
        if isinstance(rx.message, PlannedHorizon) and rx.message.uav_id != self.uav_id:
            self._received(rx)
            self.peers.add_plan(rx.message, time.time())

    def _on_state(self, rx: Received) -> None:
        # Not recorded: the peers' states are in their own recordings, and what a solve
        # used of them is in its record (the others' positions).
        if isinstance(rx.message, UavState) and rx.message.uav_id != self.uav_id:
            self.peers.add_state(rx.message, time.time())
            # first hand only: a peer's known visits are not relayed (agent.trust)
            self.known_visits.note_all((rx.message.uav_id, w)
                                       for w in rx.message.visited_waypoint_ids)

    def _on_visit(self, rx: Received) -> None:
        # Not recorded either: a visit report changes no solve, only what this agent's
        # state tells a restarted leader.
        if isinstance(rx.message, WaypointVisited) and rx.message.uav_id != self.uav_id:
            self.known_visits.note_report(rx.message)

    def _learn(self, obstacle: Polytope) -> None:
        self._known_ids.add(obstacle.id)
        self._pending_obstacles.append(obstacle)
        if self._replan is not None:
            self._replan.set()

    # ---- the control loop (the only task that commands the vehicle) -------------------

    def _mission_s(self, now: float | None = None) -> float:
        """Scenario seconds since the agent started (wall time × time scale)."""
        t = asyncio.get_running_loop().time() if now is None else now
        return (t - self._t_start) * self.config.time_scale

    def _vehicle(self) -> MavsdkVehicle:
        if self.vehicle is None:
            raise VehicleError("not connected")
        return self.vehicle

    async def _control_loop(self) -> None:
        await self._bring_up()
        self._bringing_up = False
        loop = asyncio.get_running_loop()
        period = 1.0 / self.config.setpoint_rate_hz
        next_t = loop.time()
        while True:
            self._last_control_tick = loop.time()
            await self._control_tick(self._last_control_tick)
            next_t += period
            delay = next_t - loop.time()
            if delay < -period:  # fell behind: start the cadence again from now
                next_t = loop.time()
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))

    async def _bring_up(self) -> None:
        vehicle = self._vehicle()
        tel = await vehicle.wait_for(
            lambda t: t.position_enu_m is not None and t.in_air is not None
            and t.armed is not None, self.config.connect_timeout_s, "first telemetry")
        if tel.in_air:
            self._detail = "took over a vehicle in the air"
        elif self.config.takeoff:
            self._base_mode = AgentMode.TAKING_OFF
            ground_up = tel.position_enu_m[2] if tel.position_enu_m is not None else 0.0
            await vehicle.arm()
            altitude = await vehicle.takeoff(altitude_m=self.config.takeoff_altitude_m)
            self._hold_up_m = ground_up + altitude
        else:
            self._base_mode = AgentMode.IDLE
            self._detail = "on the ground: waiting for take-off"
            while not vehicle.telemetry.in_air:
                await asyncio.sleep(0.1)
        if self._hold_up_m is None:
            position = vehicle.telemetry.position_enu_m
            self._hold_up_m = position[2] if position is not None else None
        await self._start_offboard()

    async def _start_offboard(self) -> None:
        vehicle = self._vehicle()
        loop = asyncio.get_running_loop()
        await vehicle.start_offboard(self._hold_setpoint(vehicle.telemetry))
        self._in_offboard = True
        self._offboard_since = loop.time()
        self._gap.pause()
        self._base_mode = AgentMode.FLYING
        self._detail = ""
        self._reset_warm = True
        self._stalled = False
        self._consecutive_overruns = 0
        if self._replan is not None:
            self._replan.set()

    def _hold_setpoint(self, tel: VehicleTelemetry) -> Vector3:
        up = tel.position_enu_m[2] if tel.position_enu_m is not None else None
        return sanitise_velocity(compose_setpoint(None, self.dim, up, self._hold_up_m),
                                 self.limits)[0]

    async def _control_tick(self, now: float) -> None:
        vehicle = self._vehicle()
        # After a tick that came late (this process starved), the telemetry queued meanwhile
        # has not been read yet: look at the link again on the next tick, not now.
        late = self._prev_tick is not None and \
            now - self._prev_tick > self.config.link_timeout_s / 2 and not self._skipped_check
        self._prev_tick = now
        self._skipped_check = late
        if not late and vehicle.link_age_s(now) > self.config.link_timeout_s:
            await self._link_down(now)
            return
        tel = vehicle.telemetry
        if self._link_lost:
            self._link_lost = False
            _log.warning("%s: MAVLink link back", self.uav_id)
        if self._base_mode is AgentMode.FAILSAFE:
            await self._try_recover(tel, now)
            if self._base_mode is AgentMode.FAILSAFE:
                return
        if self._pending_land:
            await self._land()
            return
        if self._base_mode is AgentMode.LANDING:
            if tel.landed_state == "ON_GROUND":
                self._base_mode = AgentMode.LANDED
                self._detail = "landed"
            return
        if not self._in_offboard:
            return
        if tel.flight_mode != "OFFBOARD" and now - self._offboard_since > OFFBOARD_GRACE_S:
            self._failsafe(f"autopilot left offboard (mode {tel.flight_mode})")
            self._in_offboard = False
            return
        position = tel.position_enu_m
        if position is None:
            return
        here = np.asarray(position[: self.dim], dtype=np.float64)
        self._check_visits(here)
        self._detect_obstacles(here)
        planned = None
        if self.mode is AgentMode.FLYING and self._track is not None:
            planned = self._track.velocity_at(now + 1.0 / self.config.setpoint_rate_hz)
        setpoint, what = sanitise_velocity(
            compose_setpoint(planned, self.dim, position[2], self._hold_up_m), self.limits)
        self._zeroed += what == "zeroed"
        self._clipped += what == "clipped"
        await self._send(setpoint, now)

    async def _send(self, setpoint: Vector3, now: float) -> None:
        try:
            await self._vehicle().set_velocity_enu(setpoint)
        except VehicleError as exc:
            _log.warning("%s: setpoint not sent: %s", self.uav_id, exc)
            return
        self._sent += 1
        self._gap.mark(now)
        if self._recorder is not None:
            status = self._last_status.value if self.mode is AgentMode.FLYING and \
                self._last_status is not None else "hold"
            self._record(self._recorder.setpoint, self.uav_id, time.time_ns(),
                         setpoint[: self.dim] if self.dim == 2 else setpoint, status)

    async def _link_down(self, now: float) -> None:
        if not self._link_lost:
            self._link_lost = True
            self._link_losses += 1
            self._failsafe(f"MAVLink link lost (no telemetry for "
                           f"{self._vehicle().link_age_s(now):.1f} s)")
            _log.warning("%s: %s", self.uav_id, self._detail)
        if self._in_offboard:
            # Whatever MAVSDK keeps re-sending must be zero, not the last planned velocity.
            await self._send((0.0, 0.0, 0.0), now)
            self._gap.pause()

    def _failsafe(self, why: str) -> None:
        if self._base_mode in (AgentMode.LANDING, AgentMode.LANDED):
            return
        self._base_mode = AgentMode.FAILSAFE
        self._detail = why
        self._track = None
        self._publish_status()

    async def _try_recover(self, tel: VehicleTelemetry, now: float) -> None:
        if now < self._next_recovery:
            return
        self._next_recovery = now + RECOVERY_RETRY_S
        if not (tel.in_air and tel.armed):
            self._detail = "vehicle not in the air: not taking over"
            return
        if tel.flight_mode not in ("HOLD", "OFFBOARD"):
            self._detail = f"autopilot in {tel.flight_mode}: not taking over"
            return
        try:
            await self._start_offboard()
        except VehicleError as exc:
            self._base_mode = AgentMode.FAILSAFE
            self._detail = f"taking over again failed: {exc}"
            return
        self._recoveries += 1
        _log.warning("%s: back in offboard after a failsafe", self.uav_id)

    async def _land(self) -> None:
        self._pending_land = False
        self._track = None
        self._in_offboard = False
        self._gap.pause()
        try:
            await self._vehicle().land(wait=False)
        except VehicleError as exc:
            self._failsafe(f"land refused: {exc}")
            return
        self._base_mode = AgentMode.LANDING
        self._detail = "landing"

    def _check_visits(self, here: np.ndarray) -> None:
        for waypoint in self.route.check_visits(here):
            _log.info("%s: visited %s", self.uav_id, waypoint)
            self.known_visits.note(self.uav_id, waypoint)
            if self._recorder is not None:
                now_ns = time.time_ns()
                self._record(self._recorder.visit, self.uav_id, waypoint,
                             self._mission_s(), t_ns=now_ns)
            self._publish(WaypointVisited(
                uav_id=self.uav_id, waypoint_id=waypoint, mission_epoch=self.route.epoch,
                stamp_ns=time.time_ns(), position_enu_m=tuple(here)))
        if not self.route.flying:
            self._track = None

    def _detect_obstacles(self, here: np.ndarray) -> None:
        if self.worker is None or not self._unknown:
            return
        candidates = [o for o in self._unknown if o.id not in self._known_ids]
        if not candidates:
            return
        for obstacle in newly_seen(candidates, here, self.scenario.sensor_range,
                                   self.worker.world):
            _log.info("%s: discovered %s", self.uav_id, obstacle.id)
            self._reported.append(obstacle.id)
            self._learn(obstacle)
            self._publish(ObstacleDiscovered(
                reporter_id=self.uav_id, obstacle_id=obstacle.id,
                obstacle_map_version=self.worker.world.version, stamp_ns=time.time_ns(),
                geometry=geometry_of(obstacle)))

    # ---- planning ----------------------------------------------------------------------

    async def _planning_loop(self) -> None:
        loop = asyncio.get_running_loop()
        replan = self._replan if self._replan is not None else asyncio.Event()
        period = self.dt_wall_s
        next_t = loop.time()
        while True:
            wait = next_t - loop.time()
            if wait > 0:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(wait):
                        await replan.wait()
            replan.clear()
            now = loop.time()
            base = next_t if abs(now - next_t) < period / 2 else now
            next_t = base + period
            await self._plan_once(now)

    def _can_plan(self) -> bool:
        return (self._base_mode is AgentMode.FLYING and self.route.flying
                and not self._link_lost and self.worker is not None)

    async def _plan_once(self, now: float) -> None:
        worker = self.worker
        if not self._can_plan() or worker is None:
            self._consecutive_overruns = 0
            self._stalled = False
            return
        if self._inflight is not None and not self._inflight.done():
            self._overrun("the previous step is still running")
            return
        tel = self._vehicle().telemetry
        if tel.position_enu_m is None or tel.velocity_enu_m_s is None:
            return
        unix_now = time.time()
        job = PlanJob(
            step=self._step,
            t_s=self._mission_s(now),
            position=np.asarray(tel.position_enu_m[: self.dim], dtype=np.float64),
            velocity=np.asarray(tel.velocity_enu_m_s[: self.dim], dtype=np.float64),
            route=self.route.remaining,
            others=tuple(self.peers.other_plans(unix_now, self.dt_wall_s, self.horizon,
                                                unix_now)),
            new_obstacles=tuple(self._pending_obstacles),
            reset_warm=self._reset_warm,
            deadline=time.perf_counter() + self.budget_wall_s,
            stamp_ns=round(unix_now * 1e9),
        )
        self._pending_obstacles = []
        self._reset_warm = False
        self._step += 1
        stamp_ns = job.stamp_ns
        future = worker.submit(job)
        self._inflight = future
        deadline = min(self.dt_wall_s, self.budget_wall_s * STALL_GRACE)
        try:
            async with asyncio.timeout(deadline):
                outcome = await asyncio.shield(future)
        except TimeoutError:
            self._overrun(f"step {job.step} not back within {deadline * 1e3:.0f} ms")
            future.add_done_callback(self._late_result)
            return
        except (ValueError, RuntimeError, ArithmeticError) as exc:
            self._inflight = None
            self._failed += 1
            _log.error("%s: planning step %d failed: %r", self.uav_id, job.step, exc)
            self._overrun(f"step {job.step} failed: {type(exc).__name__}")
            return
        self._inflight = None
        self._apply(outcome, now, stamp_ns)

    def _note_solve(self, solve_s: float) -> None:
        self._solve_times.append(solve_s)
        self._max_solve = solve_s if self._max_solve is None else max(self._max_solve, solve_s)

    def _overrun(self, why: str) -> None:
        self._overruns += 1
        self._consecutive_overruns += 1
        if self._consecutive_overruns >= STALL_STEPS and not self._stalled:
            self._stalled = True
            self._track = None
            _log.warning("%s: planning stalled (%s): holding", self.uav_id, why)

    def _late_result(self, future: asyncio.Future[PlanOutcome]) -> None:
        if self._inflight is future:
            self._inflight = None
        if future.cancelled():
            return
        exc = future.exception()
        if exc is not None:
            self._failed += 1
            _log.error("%s: a late planning step failed: %r", self.uav_id, exc)
            return
        self._late += 1
        self._note_solve(future.result().solve_s)

    def _apply(self, outcome: PlanOutcome, t0: float, stamp_ns: int) -> None:
        result = outcome.result
        self._consecutive_overruns = 0
        if self._stalled:
            self._stalled = False
            _log.warning("%s: planning keeps time again", self.uav_id)
        self._plan_steps += 1
        self._note_solve(outcome.solve_s)
        status = PlanStatus(result.status.value)
        self._last_status = status
        self._fallbacks += result.status is not StepStatus.OPTIMAL
        if self.mode is not AgentMode.FLYING:
            return
        if outcome.job.route[:1] != self.route.remaining[:1]:
            # A waypoint was reached during the solve: plan again for the new one now.
            if self._replan is not None:
                self._replan.set()
        else:
            self._track = PlanTrack(t0, self.dt_wall_s, result.velocities)
        try:
            plan = PlannedHorizon.from_arrays(
                positions_enu_m=result.positions, velocities_enu_m_s=result.velocities,
                uav_id=self.uav_id, stamp_ns=stamp_ns, mission_epoch=self.route.epoch,
                plan_step=outcome.job.step, dt_s=self.dt_wall_s, status=status)
        except ValueError as exc:
            _log.error("%s: plan not published: %s", self.uav_id, exc)
            return
        self._publish(plan)

    # ---- publications ------------------------------------------------------------------

    async def _state_loop(self) -> None:
        period = 1.0 / self.config.state_rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while True:
            self._publish_state()
            next_t += period
            await asyncio.sleep(max(0.0, next_t - loop.time()))

    def _publish_state(self) -> None:
        vehicle = self.vehicle
        if vehicle is None:
            return
        tel = vehicle.telemetry
        if tel.position_enu_m is None or tel.velocity_enu_m_s is None:
            return
        position = tuple(tel.position_enu_m[: self.dim])
        velocity = tuple(tel.velocity_enu_m_s[: self.dim])
        stamp = time.time_ns()
        try:
            state = UavState(
                uav_id=self.uav_id, stamp_ns=stamp, mission_epoch=self.route.epoch,
                mode=self.mode, position_enu_m=position, velocity_enu_m_s=velocity,
                next_waypoint_index=self.route.next_index, next_waypoint_id=self.route.next_id,
                visited_waypoint_ids=self.route.visited,
                known_visits=self.known_visits.groups())
        except ValueError as exc:  # e.g. NaN telemetry before the estimator converged
            _log.debug("state not published: %s", exc)
            return
        self._publish(state)
        self._states += 1
        if self._recorder is not None:
            self._record(self._recorder.state, self.uav_id, stamp, position, velocity)

    async def _status_loop(self) -> None:
        while True:
            self._publish_status()
            await asyncio.sleep(STATUS_PERIOD_S)

    def _publish_status(self) -> None:
        def capped(x: float | None) -> float | None:
            return None if x is None else min(x, 3600.0)

        detail = self.detail[:256]
        status = AgentStatus(
            uav_id=self.uav_id, stamp_ns=time.time_ns(), mode=self.mode,
            mission_epoch=self.route.epoch, plan_step=self._plan_steps,
            last_plan_status=self._last_status,
            last_solve_s=capped(self._solve_times[-1] if self._solve_times else None),
            max_solve_s=capped(self._max_solve), max_setpoint_gap_s=capped(self._gap.max_gap_s),
            fallback_count=self._fallbacks, consecutive_overruns=self._consecutive_overruns,
            dropped_message_count=self.session.decoder.dropped if self.session else 0,
            detail=detail, rejected_by_reason=tuple(
                RejectionCount(reason=r, count=n)
                for r, n in self.rejections.by_reason().items()))
        self._publish(status)
        line = f"{self.mode.value}, epoch {self.route.epoch}, " \
               f"{len(self.route.remaining)} waypoints left" + (f": {detail}" if detail else "")
        if line != self._last_sd_status:
            self._last_sd_status = line
            self.notifier.status(line)

    # ---- systemd watchdog --------------------------------------------------------------

    def healthy(self, now: float) -> bool:
        """The control loop ticks and the planner is not hung (for the watchdog)."""
        if not self._bringing_up and (self._last_control_tick is None
                                      or now - self._last_control_tick > self.control_hang_s):
            return False
        worker = self.worker
        return worker is None or worker.busy_for_s() < self.worker_hang_s

    async def _watchdog_loop(self, interval_s: float) -> None:
        loop = asyncio.get_running_loop()
        while True:
            if self.healthy(loop.time()):
                self.notifier.watchdog()
            await asyncio.sleep(interval_s / 3.0)


__all__ = ["AgentCounters", "UavAgent", "recording_path"]
