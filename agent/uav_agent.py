"""The onboard agent of one UAV: assignment in, plan every Δt, setpoints out (asyncio).

One process per UAV, one task group per agent (structured concurrency: every
task lives exactly as long as the agent, the first failure cancels the rest):

- control (``setpoint_rate_hz``, ≥ 10 Hz): the only task that commands the
  vehicle. Brings it up (reads its global origin and maps its local frame to the
  scenario's, :mod:`agent.frame_map`; on the ground checks it stands at its start and
  uploads its fence, :mod:`agent.geofence`, then reports READY; or refuses to, staying
  idle with why in its log and status), then at every tick does what the core decides
  from the leader's FlightOrder and the vehicle (the operator's lifecycle and hand-over
  rules are :mod:`agent.agent_core`'s): arm and take off on the operator's go, enter
  offboard, land or return to launch, or leave the vehicle to the operator; in offboard
  it watches the MAVLink link and the flight mode, detects waypoint visits and unknown
  obstacles within the sensor range, and sends the velocity setpoint: the latest
  plan's velocity at that instant (:mod:`agent.setpoint_stream`), or zero when
  holding or paused. Solves never delay it: they run in the planning worker's thread.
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

Decisions are :class:`agent.agent_core.AgentCore`'s (modes, route, visits, peers,
obstacles, counters; no I/O): this module is the asyncio runtime around it, feeding it
messages, telemetry and the time, and doing what it returns. The leader treats STALLED
and FAILSAFE that last as lost for tasking. Recording goes through one
:class:`agent.flight_recorder.AgentRecorder` (the null recorder when not recording).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from datetime import UTC, datetime
from pathlib import Path

from agent.agent_config import AgentConfig, AgentConfigError
from agent.agent_core import (
    Action,
    AgentCore,
    AgentCounters,
    AssignmentRecord,
    BringUp,
    Control,
    CoreSettings,
    Outbox,
    VisitRecord,
)
from agent.flight_recorder import AgentRecorder, NullRecorder, open_recorder
from agent.frame_map import FrameMap, scenario_origin, start_error
from agent.geofence import fence_areas
from agent.peers import PEER_STATE_PERIOD_S, PeerTable
from agent.planning_worker import PlanningWorker, PlanOutcome
from agent.route import RouteState
from agent.sdnotify import SdNotifier
from agent.trust import guarded, make_prescreen
from agent.vehicle import MavsdkVehicle, SpeedLimits, VehicleError
from agent.visit_book import VisitBook
from comms.codec import DropReason
from comms.keys import KeyKind
from comms.messages import (
    AgentMode,
    Assignment,
    FlightOrder,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    UavState,
    WaypointVisited,
)
from comms.session import CommsError, Received, SwarmSession
from planner.frames import Vector3
from planner.scenario import Scenario

_log = logging.getLogger(__name__)

STATUS_PERIOD_S = 1.0
WORKER_HANG_S = 10.0
"""A planning step running longer than this [s, wall] (and 10 Δt) stops the watchdog."""
CONTROL_HANG_S = 2.0
"""No control tick for this long [s, wall] stops the watchdog."""
RECORD_FLUSH_S = 2.0
"""At exit, how long to wait for the solves still queued for the recorder [s]."""


class _StopRequested(Exception):
    """Raised in the task group's body to end the agent cleanly."""


def recording_path(template: Path, uav_id: str, unix_s: float) -> Path:
    """The recording file: `{uav_id}` and `{start}` (UTC, e.g. 20260102T030405Z) filled in."""
    start = datetime.fromtimestamp(unix_s, tz=UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(str(template).replace("{uav_id}", uav_id).replace("{start}", start))


def _budget_s(config: AgentConfig, scenario: Scenario) -> float:
    """The planner's budget per step [s, wall clock]: the config's or the scenario's
    budget [s, scenario time] over the time scale."""
    budget_s = scenario.planning.budget_s if config.budget_s is None else config.budget_s
    if budget_s > scenario.planning.dt:
        raise AgentConfigError("budget_s", f"must be <= the scenario's dt "
                                           f"({scenario.planning.dt:g} s), got {budget_s:g}")
    return budget_s / config.time_scale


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
        self.budget_s = _budget_s(config, scenario)
        self.notifier = notifier if notifier is not None else SdNotifier(None)
        self.core = AgentCore(scenario, self.uav_id, CoreSettings(
            dt_wall_s=self.dt_wall_s, budget_s=self.budget_s,
            time_scale=config.time_scale, setpoint_rate_hz=config.setpoint_rate_hz,
            link_timeout_s=config.link_timeout_s, leader_id=config.leader_id))
        self.worker: PlanningWorker | None = None
        self.session: SwarmSession | None = None
        self.vehicle: MavsdkVehicle | None = None
        self.recorder: AgentRecorder = NullRecorder()
        self.recording_path: Path | None = None

        self._inflight: asyncio.Future[PlanOutcome] | None = None
        self._replan = asyncio.Event()
        self._last_control_tick: float | None = None
        self._bringing_up = True
        self._last_sd_status = ""
        self.control_hang_s = CONTROL_HANG_S
        self.worker_hang_s = max(WORKER_HANG_S, 10 * self.dt_wall_s)

    # ---- what others see -------------------------------------------------------------

    @property
    def limits(self) -> SpeedLimits:
        return self.core.limits

    @property
    def route(self) -> RouteState:
        return self.core.route

    @property
    def peers(self) -> PeerTable:
        return self.core.peers

    @property
    def known_visits(self) -> VisitBook:
        return self.core.known_visits

    @property
    def mode(self) -> AgentMode:
        return self.core.mode

    @property
    def detail(self) -> str:
        return self.core.detail

    def _dropped(self) -> int:
        return self.session.decoder.dropped if self.session is not None else 0

    def counters(self) -> AgentCounters:
        return self.core.snapshot(self._dropped())

    # ---- lifetime --------------------------------------------------------------------

    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Connect, fly, and on `stop` leave the vehicle holding. Raises on fatal errors
        (no autopilot, a task that failed); the caller (systemd) restarts."""
        loop = asyncio.get_running_loop()
        self.core.start(loop.time())
        self._replan = asyncio.Event()
        stop = stop if stop is not None else asyncio.Event()
        if self.config.recording is not None:
            self.recording_path = recording_path(self.config.recording, self.uav_id,
                                                 time.time())
        self.recorder = open_recorder(self.recording_path, self.scenario, self.uav_id,
                                      self.config.recording_max_file_bytes)
        if self.recorder.path is not None:  # beside an older one, never over it
            self.recording_path = self.recorder.path
            _log.info("%s: recording to %s", self.uav_id, self.recording_path)
        self.worker = PlanningWorker(self.scenario, self.uav_id, self.budget_s,
                                     on_solve=self.recorder.solve if self.recorder.enabled
                                     else None)
        try:
            # The cost maps first: the leader only counts an agent announced once it can
            # plan in time (over terrain they take seconds to build).
            t_maps = time.perf_counter()
            await self.worker.run(self.worker.world.prepare)
            _log.info("%s: cost maps ready in %.1f s", self.uav_id, time.perf_counter() - t_maps)
            with SwarmSession.open(self.config.zenoh, self.config.swarm) as session:
                self.session = session
                session.decoder.prescreen = make_prescreen(  # cheap trust rules first
                    self.core.rejections, time.time_ns, leader_id=self.config.leader_id,
                    current_epoch=self._current_epoch)
                session.announce_uav(self.uav_id)
                self._subscribe(session)
                self.core.listening(loop.time())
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
            self.recorder.close()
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
        if self.core.in_offboard and not self.core.link_lost:
            with contextlib.suppress(VehicleError, TimeoutError):
                async with asyncio.timeout(3.0):
                    await vehicle.hold(wait=False)
        self.core.stopped(vehicle.telemetry.in_air)
        self._publish_status()

    # ---- what the core asks for ------------------------------------------------------

    def _do(self, out: Outbox, rx: Received | None = None) -> None:
        """Carry out what the core returned (`rx`: the message it answers)."""
        for level, line in out.log:
            _log.log(level, "%s", line)
        if rx is not None and out.record_received:
            self.recorder.received(rx.key, rx.message, time.time_ns())
        if rx is not None and out.dropped is not None and self.session is not None:
            self.session.decoder.count_drop(rx.key, rx.message.SCHEMA_NAME,
                                            DropReason.BAD_VALUE, out.dropped)
        for record in out.records:
            if isinstance(record, VisitRecord):
                self.recorder.visit(self.uav_id, record.waypoint_id, record.mission_s,
                                    time.time_ns())
            elif isinstance(record, AssignmentRecord):
                self.recorder.assignment({self.uav_id: record.route}, time.time_ns(),
                                         record.method)
        for message in out.publish:
            self._publish(message)
        if out.status_now:
            self._publish_status()
        if out.replan:
            self._replan.set()

    # ---- zenoh -----------------------------------------------------------------------

    def _current_epoch(self) -> int | None:
        route = self.core.route
        return route.epoch if route.has_assignment else None

    def _subscribe(self, session: SwarmSession) -> None:
        keys, safe = session.keys, self.core.rejections  # no message can end the agent
        session.subscribe(keys.assignment(self.uav_id), guarded(self._on_assignment, safe))
        session.subscribe(keys.flight_order(self.uav_id), guarded(self._on_flight_order, safe))
        session.subscribe(keys.obstacle_map(), guarded(self._on_obstacle, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_OBSTACLE), guarded(self._on_obstacle, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_PLAN), guarded(self._on_plan, safe))
        session.subscribe(keys.all_uavs(KeyKind.UAV_STATE), guarded(self._on_state, safe),
                          min_interval_s=PEER_STATE_PERIOD_S)  # thinned: agent.peers
        session.subscribe(keys.all_uavs(KeyKind.UAV_VISIT), guarded(self._on_visit, safe))

    def _publish(self, message: Message) -> None:
        if self.session is None:
            return
        try:
            self.session.publish(message)
        except CommsError as exc:
            _log.warning("publish failed: %s", exc)

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def _on_assignment(self, rx: Received) -> None:
        if isinstance(rx.message, Assignment):
            self._do(self.core.on_assignment(rx.message, self._now(), time.time_ns()), rx)

    def _on_flight_order(self, rx: Received) -> None:
        if isinstance(rx.message, FlightOrder):
            self._do(self.core.on_flight_order(rx.message, self._now(), time.time_ns()), rx)

    def _on_obstacle(self, rx: Received) -> None:
        if isinstance(rx.message, ObstacleDiscovered):
            self._do(self.core.on_obstacle(rx.message, self._now()), rx)

    def _on_plan(self, rx: Received) -> None:
        if isinstance(rx.message, PlannedHorizon):
            self._do(self.core.on_plan(rx.message, self._now(), time.time_ns()), rx)

    def _on_state(self, rx: Received) -> None:
        if isinstance(rx.message, UavState):
            self._do(self.core.on_state(rx.message, self._now(), time.time_ns()), rx)

    def _on_visit(self, rx: Received) -> None:
        if isinstance(rx.message, WaypointVisited):
            self._do(self.core.on_visit(rx.message, self._now()), rx)

    # ---- the control loop (the only task that commands the vehicle) -------------------

    def _vehicle(self) -> MavsdkVehicle:
        if self.vehicle is None:
            raise VehicleError("not connected")
        return self.vehicle

    async def _control_loop(self) -> None:
        await self._bring_up()
        self._bringing_up = False
        if self.core.refused:  # never flies: keep publishing state and status till stopped
            await asyncio.Event().wait()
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
        """First telemetry, frames, and on the ground the pre-arm checks; never arms (the
        control ticks take off on the operator's go)."""
        vehicle = self._vehicle()
        core = self.core
        await vehicle.wait_for(
            lambda t: t.position_enu_m is not None and t.in_air is not None
            and t.armed is not None, self.config.connect_timeout_s, "first telemetry")
        why = await self._align_frames()
        if why is not None:
            self._do(core.refuse(why))
            return
        if core.bring_up(vehicle.telemetry, self._now()) is BringUp.ON_GROUND:
            why = await self._pre_arm_checks()
            self._do(core.refuse(why) if why is not None else core.checked(self._now()))

    async def _align_frames(self) -> str | None:
        """Read the autopilot's global origin and map its local frame to the scenario's
        (`agent.frame_map`); why not, if it cannot."""
        vehicle = self._vehicle()
        origin = await vehicle.read_global_origin(min(10.0, self.config.connect_timeout_s))
        if origin is None:
            return "vehicle has no global origin (GPS_GLOBAL_ORIGIN): refusing to fly"
        frame_map = FrameMap(origin, scenario_origin(self.scenario.origin))
        vehicle.set_frame_map(frame_map)
        e, n, u = frame_map.offset_enu_m
        _log.info("%s: vehicle origin %.7f, %.7f, %.1f m is at (%.1f, %.1f, %.1f) in the "
                  "scenario frame", self.uav_id, origin.latitude_deg, origin.longitude_deg,
                  origin.altitude_m, e, n, u)
        return None

    def _takeoff_altitude_m(self) -> float | None:
        """The configured take-off altitude; else, 2D, the scenario's cruise altitude (above
        the start); else (3D) None: the autopilot's MIS_TAKEOFF_ALT."""
        if self.config.takeoff_altitude_m is not None:
            return self.config.takeoff_altitude_m
        return self.scenario.cruise_altitude_m if self.scenario.dim == 2 else None

    async def _pre_arm_checks(self) -> str | None:
        """Before arming: the vehicle at its start, and its fence uploaded; why not."""
        vehicle = self._vehicle()
        frame_map = vehicle.frame_map
        position = vehicle.telemetry.position_enu_m
        start = self.scenario.vehicles[self.scenario.vehicle_index(self.uav_id)].start
        why = start_error(position if position is not None else (math.nan, math.nan), start,
                          self.config.start_tolerance_m)
        if why is not None or frame_map is None:
            return why
        areas = fence_areas(self.scenario)
        try:
            await vehicle.upload_fence([(a.inclusion, a.geodetic(frame_map.scenario_origin))
                                        for a in areas])
        except (VehicleError, ValueError) as exc:
            return f"{exc}: refusing to fly without the autopilot's fence"
        if areas:
            _log.info("%s: fence of %d polygons uploaded to the autopilot", self.uav_id,
                      len(areas))
        return None

    async def _take_off(self) -> None:
        """Arm and take off (the core's TAKE_OFF, on the operator's go); the control loop
        waits meanwhile (the watchdog knows)."""
        vehicle = self._vehicle()
        core = self.core
        self._bringing_up = True
        try:
            position = vehicle.telemetry.position_enu_m
            ground_up = position[2] if position is not None else 0.0
            await vehicle.arm()
            altitude = await vehicle.takeoff(altitude_m=self._takeoff_altitude_m())
        except VehicleError as exc:
            self._do(core.takeoff_failed(str(exc), vehicle.telemetry, self._now()))
            return
        finally:
            self._bringing_up = False
        self._do(core.took_off(self._now(), ground_up + altitude))

    async def _start_offboard(self) -> None:
        vehicle = self._vehicle()
        if self.core.hold_up_m is None:
            position = vehicle.telemetry.position_enu_m
            self.core.hold_up_m = position[2] if position is not None else None
        await vehicle.start_offboard(self.core.hold_setpoint(vehicle.telemetry))
        self._do(self.core.offboard_started(self._now()))

    async def _control_tick(self, now: float) -> None:
        vehicle = self._vehicle()
        control = self.core.control_tick(now, time.time_ns(), vehicle.link_age_s(now),
                                         vehicle.telemetry)
        self._do(control.out)
        await self._act(control, now)

    async def _act(self, control: Control, now: float) -> None:
        core = self.core
        if control.action is Action.SEND:
            await self._send(control.setpoint, now)
            if control.pause_gap:
                core.gap.pause()
        elif control.action is Action.RECOVER:
            try:
                await self._start_offboard()
            except VehicleError as exc:
                core.recovery_failed(str(exc))
        elif control.action is Action.TAKE_OFF:
            await self._take_off()
        elif control.action is Action.LAND:
            try:
                await self._vehicle().land(wait=False)
            except VehicleError as exc:
                self._do(core.land_refused(str(exc)))
                return
            core.landing()
        elif control.action is Action.RTL:
            try:
                await self._vehicle().return_to_launch()
            except VehicleError as exc:
                self._do(core.land_refused(str(exc)))
                return
            core.returning()

    async def _send(self, setpoint: Vector3, now: float) -> None:
        try:
            await self._vehicle().set_velocity_enu(setpoint)
        except VehicleError as exc:
            _log.warning("%s: setpoint not sent: %s", self.uav_id, exc)
            return
        self.core.setpoint_sent(now)
        self.recorder.setpoint(self.uav_id, time.time_ns(),
                               setpoint[: self.dim] if self.dim == 2 else setpoint,
                               self.core.setpoint_status)

    # ---- planning ----------------------------------------------------------------------

    async def _planning_loop(self) -> None:
        loop = asyncio.get_running_loop()
        replan = self._replan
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

    async def _plan_once(self, now: float) -> None:
        worker = self.worker
        if worker is None:
            return
        core = self.core
        busy = self._inflight is not None and not self._inflight.done()
        job, out = core.plan_job(now, time.time(), self._vehicle().telemetry, busy=busy,
                                 submitted_s=time.perf_counter())
        self._do(out)
        if job is None:
            return
        future = worker.submit(job)
        self._inflight = future
        timeout = core.step_timeout_s
        try:
            async with asyncio.timeout(timeout):
                outcome = await asyncio.shield(future)
        except TimeoutError:
            self._do(core.overrun(f"step {job.step} not back within {timeout * 1e3:.0f} ms"))
            future.add_done_callback(self._late_result)
            return
        except (ValueError, RuntimeError, ArithmeticError) as exc:
            self._inflight = None
            self._do(core.step_failed(job.step, exc))
            return
        self._inflight = None
        self._do(core.on_outcome(outcome, now))

    def _late_result(self, future: asyncio.Future[PlanOutcome]) -> None:
        if self._inflight is future:
            self._inflight = None
        if future.cancelled():
            return
        error = future.exception()
        self._do(self.core.late_result(None if error is not None else future.result(), error))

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
        if vehicle is None or vehicle.frame_map is None:
            return  # before the frames are aligned a position is the vehicle's local one
        state = self.core.state_message(vehicle.telemetry, time.time_ns())
        if state is None:
            return
        self._publish(state)
        self.recorder.state(self.uav_id, state.stamp_ns, state.position_enu_m,
                            state.velocity_enu_m_s)

    async def _status_loop(self) -> None:
        while True:
            self._publish_status()
            await asyncio.sleep(STATUS_PERIOD_S)

    def _publish_status(self) -> None:
        vehicle = self.vehicle
        foreign = sum(vehicle.telemetry.foreign_commands.values()) if vehicle else 0
        recording, write_errors = self.recorder.health()
        self._publish(self.core.status_message(
            time.time_ns(), self._dropped(), recording=recording,
            recording_write_errors=write_errors, foreign_commands=foreign))
        line = self.core.status_line()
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
