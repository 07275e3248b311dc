"""The planner off the event loop: one worker thread per agent.

Every planning step runs in a single-thread executor (`loop.run_in_executor`),
so the asyncio loop keeps streaming setpoints while HiGHS works (it releases the
GIL; the model building in Python shares it in 5 ms slices). The navigator and
the world map (cost maps, known obstacles) are touched only in that thread; a job
carries everything the step needs from the loop (state, route, the other UAVs'
plans, newly known obstacles), so nothing is shared while a solve runs.

Each step has its wall budget (``budget_s``), counted from the moment it is submitted.
What the worker spends before the solve (cost maps rebuilt after a new obstacle)
comes off HiGHS's time limit, so the step as a whole keeps to its budget where it
can; the fallback chain (incumbent → corridor → brake) does the rest. A thread
cannot be cancelled: a step that overruns is left to finish and its result is
dropped by the caller.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from planner.geometry import Polytope
from planner.horizon import OtherPlan, StepInput, StepResult, plan_step
from planner.mission import SolveEvent
from planner.navigator import Navigator, NavigatorSettings, WorldMap
from planner.scenario import Scenario

_log = logging.getLogger(__name__)

T = TypeVar("T")
FloatArray = NDArray[np.float64]


PLANNER_NICENESS = 10
"""Niceness added to the planning thread. The setpoint loop must run on time whatever
the solves do; when the CPU is short (several agents on one computer, or the recorder
writing) the kernel now runs the loop's thread first and the solve a little later,
which the step's budget and fallback chain are there to absorb."""


def lower_thread_priority() -> None:
    """Raise the calling thread's niceness by :data:`PLANNER_NICENESS` (Linux sets
    niceness per thread; elsewhere, or if refused, the thread keeps its priority)."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid)
                       + PLANNER_NICENESS)
    except (AttributeError, OSError) as exc:
        _log.debug("planning thread keeps its priority: %s", exc)


@dataclass(frozen=True, eq=False)
class PlanJob:
    """One step's inputs, taken on the event loop."""

    step: int
    t_s: float
    """Scenario time of the step [s] since the agent started (for the record)."""
    position: FloatArray
    velocity: FloatArray
    route: tuple[str, ...]
    others: tuple[OtherPlan, ...] = ()
    new_obstacles: tuple[Polytope, ...] = ()
    reset_warm: bool = False
    submitted_s: float | None = None
    """`time.perf_counter()` when the step was submitted: its budget counts from here
    (None: from when the worker starts it)."""
    stamp_ns: int = 0
    """Unix time of the step [ns] (the plan's point 0, the record's log time)."""


@dataclass(frozen=True, eq=False)
class PlanOutcome:
    job: PlanJob
    inp: StepInput
    result: StepResult
    solve_s: float
    """Wall time of the whole step in the worker (input, cost maps, solve) [s]."""
    map_version: int


class PlanningWorker:
    """The navigator of one UAV, driven in one worker thread."""

    def __init__(self, scenario: Scenario, uav_id: str, budget_s: float, *,
                 on_solve: Callable[[SolveEvent, int], None] | None = None) -> None:
        """`on_solve(event, stamp_ns)` is called in the worker thread after every solve
        (a recorder), queued behind the step so that the step's result does not wait
        for it; its errors are logged and counted, never raised."""
        self.uav_id = uav_id
        self.budget_s = budget_s
        """The planner's budget per step [s, wall clock]."""
        self._executor = ThreadPoolExecutor(max_workers=1,
                                            thread_name_prefix=f"skein-plan-{uav_id}",
                                            initializer=lower_thread_priority)
        self.world = WorldMap.of_scenario(scenario)
        settings = NavigatorSettings.of_scenario(scenario, uav_id, budget_s=budget_s)
        self.navigator = Navigator(settings, self.world)
        self._on_solve = on_solve
        self._records: set[Future[None]] = set()
        self.record_errors = 0
        self._busy_since: float | None = None
        self._closed = False

    # ---- running things in the thread ------------------------------------------------

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run `fn(*args)` in the worker thread (after whatever is queued there)."""
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, self._timed, fn, args)

    def submit(self, job: PlanJob) -> asyncio.Future[PlanOutcome]:
        """Start one planning step; the future resolves on the event loop."""
        loop = asyncio.get_running_loop()
        return loop.run_in_executor(self._executor, self._timed, self._plan, (job,))

    def busy_for_s(self, now: float | None = None) -> float:
        """How long the current job has been running (0 when idle), perf-counter seconds."""
        since = self._busy_since
        if since is None:
            return 0.0
        return max(0.0, (time.perf_counter() if now is None else now) - since)

    def _timed(self, fn: Callable[..., T], args: tuple[Any, ...]) -> T:
        self._busy_since = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self._busy_since = None

    def close(self) -> None:
        """Stop taking steps: a queued step fails at once, a running one finishes on its
        own (threads cannot be stopped); recordings already queued are still written."""
        if not self._closed:
            self._closed = True
            self._executor.shutdown(wait=False, cancel_futures=False)

    def flush_records(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the queued recordings; True when all are written."""
        _, pending = futures_wait(list(self._records), timeout=timeout_s)
        return not pending

    # ---- in the thread -----------------------------------------------------------------

    def _sync_route(self, route: tuple[str, ...]) -> None:
        nav = self.navigator
        current = nav.route
        if current == route:
            return
        popped = len(current) - len(route)
        if popped > 0 and current[popped:] == route:
            # Waypoints reached (seen on the loop): pop them as the offline mission's
            # check_visit does, which keeps the warm start.
            for w in current[:popped]:
                nav.check_visit(self.world.position(w))
            return
        nav.set_route(route)

    def _plan(self, job: PlanJob) -> PlanOutcome:
        if self._closed:
            raise RuntimeError("the planning worker is closed")
        t_start = time.perf_counter()
        if job.new_obstacles:
            self.world.add_obstacles(list(job.new_obstacles))
        if job.reset_warm:
            self.navigator.warm = None
        self._sync_route(job.route)
        inp = self.navigator.step_input(job.position, job.velocity, job.others)
        if job.submitted_s is not None:
            left = self.budget_s - (time.perf_counter() - job.submitted_s)
            if left < inp.options.budget_s:
                inp = replace(inp, options=replace(inp.options, budget_s=max(0.0, left)))
        result = plan_step(inp, time.perf_counter)
        self.navigator.accept(inp, result)
        solve_s = time.perf_counter() - t_start
        if self._on_solve is not None and not self._closed:
            # Queued behind this step in the same thread, so the step's result reaches
            # the loop without waiting for the recorder (tens of ms over terrain).
            event = SolveEvent(self.uav_id, job.step, job.t_s, inp, result, self.world.version)
            try:
                pending = self._executor.submit(self._record, event, job.stamp_ns)
            except RuntimeError:  # shut down meanwhile: record it here
                self._record(event, job.stamp_ns)
            else:
                self._records.add(pending)
                pending.add_done_callback(self._records.discard)
        return PlanOutcome(job, inp, result, solve_s, self.world.version)

    def _record(self, event: SolveEvent, stamp_ns: int) -> None:
        if self._on_solve is None:
            return
        try:
            self._on_solve(event, stamp_ns)
        except (OSError, RuntimeError, ValueError, TypeError) as exc:
            self.record_errors += 1
            if self.record_errors == 1:
                _log.error("recording a solve failed (flight goes on): %r", exc)


__all__ = ["PlanJob", "PlanOutcome", "PlanningWorker"]
