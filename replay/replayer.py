"""Re-solve every recorded solve from its recorded inputs and judge it (``skein replay``).

Each step gets an :class:`Outcome` (the README's "Replay verdicts" says what each
promises):

* ``identical``: the re-solve reproduces every recorded output bit for bit
  (everything but the wall-clock timings);
* ``equivalent``: same resort; for a MILP plan, the recorded plan and its discrete
  choices are a solution of the re-built model within HiGHS's feasibility tolerance
  (:mod:`replay.equivalence`), and its objective there, the recorded objective and
  the re-solved one agree within the larger proven gap plus a relative
  :data:`OBJECTIVE_REL_TOL`; the flown command agrees within :data:`COMMAND_TOL`,
  or the step is reported as an alternative optimum. A fallback plan must pass
  :func:`plan_problems` and fly the same command within its tolerance;
* ``diverged``: anything else.

A solve stopped by its budget (``incumbent``, or a fallback after the clock ran
out) is not reproducible by nature: its recorded plan is checked (and an incumbent
checked on the re-built model), and the re-solve without the wall-clock limit must
be at least as good within its gap; then it is ``equivalent``.

Works on recordings whose writer was killed (the reader skips the open chunk).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from enum import StrEnum
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from planner.geometry import segment_is_free
from planner.horizon import PlanStatus, StepInput, StepResult, plan_step
from replay.equivalence import check_recorded_plan
from replay.highs_banner import quiet_highs_banner
from replay.reader import Recording
from replay.solve_log import TOPIC_COSTMAP, TOPIC_OBSTACLES, TOPIC_SOLVE, expand_input

UNLIMITED_BUDGET_S = 60.0
"""Budget of a re-solve that must not be cut short by the clock [s]."""

OBJECTIVE_REL_TOL = 1e-9
"""Relative slack on top of the proven gaps when comparing objectives."""

COMMAND_TOL = 1e-6
"""Largest difference, ∞-norm, between a recorded and a re-solved MILP or brake setpoint
(velocity [m/s] and feed-forward acceleration [m/s²]) counted as the same command."""

CORRIDOR_COMMAND_TOL = 1e-3
"""The same for a corridor plan: OSQP stops at eps_abs = eps_rel = 1e-5
(planner.horizon.corridor), so its iterates may differ at that scale between machines."""

Alter = Callable[[StepInput], StepInput]
"""A change to every recorded input before it is re-solved (what-if replays, tests)."""


@dataclass(frozen=True)
class RecordedSolve:
    uav_id: str
    step: int
    t_s: float
    log_time_ns: int
    inp: StepInput
    result: dict[str, Any]
    """The recorded StepResult.to_dict()."""

    @property
    def name(self) -> str:
        return f"{self.uav_id} step {self.step} (t = {self.t_s:g} s)"


class Outcome(StrEnum):
    """What a re-solved step is, against its recording (README: "Replay verdicts")."""

    IDENTICAL = "identical"
    """Every recorded output reproduced bit for bit (timings aside)."""
    EQUIVALENT = "equivalent"
    """Same resort; the recorded plan is a solution of the re-built model, as good as the
    re-solve within the proven gaps (see :func:`check_solve`)."""
    DIVERGED = "diverged"
    """Anything else: the current code would not have flown the recorded plan."""


@dataclass
class Verdict:
    solve: RecordedSolve
    outcome: Outcome
    detail: str = ""
    """Why it diverged, or how an equivalent step differs from the recording."""
    wall_s: float = 0.0
    alternative_optimum: bool = False
    """Equivalent, but the re-solve flies another command (as good within the gaps)."""

    @property
    def ok(self) -> bool:
        return self.outcome is not Outcome.DIVERGED

    @property
    def kind(self) -> str:
        return self.outcome.value


@dataclass
class ReplaySummary:
    path: Path
    complete_file: bool
    verdicts: list[Verdict] = field(default_factory=list)
    exact: bool = False
    """Every step must be identical (replaying on the machine that recorded)."""

    @property
    def ok(self) -> bool:
        if self.exact:
            return all(v.outcome is Outcome.IDENTICAL for v in self.verdicts)
        return all(v.ok for v in self.verdicts)

    @property
    def divergences(self) -> list[Verdict]:
        """The steps that fail the replay (with ``exact``: every step not identical)."""
        if self.exact:
            return [v for v in self.verdicts if v.outcome is not Outcome.IDENTICAL]
        return [v for v in self.verdicts if not v.ok]

    @property
    def alternative_optima(self) -> list[Verdict]:
        return [v for v in self.verdicts if v.alternative_optimum]

    def counts(self) -> dict[str, int]:
        """Steps per verdict (every verdict named, zero counts included)."""
        out = {o.value: 0 for o in Outcome}
        for v in self.verdicts:
            out[v.outcome.value] += 1
        return out


def recorded_solves(path: str | Path) -> Iterator[RecordedSolve]:
    """Every solve in a recording, with its input rebuilt exactly."""
    obstacles: dict[str, dict[str, Any]] = {}
    cost_maps: dict[str, dict[str, Any]] = {}
    rec = Recording(path)
    for m in rec.messages([TOPIC_SOLVE, TOPIC_OBSTACLES, TOPIC_COSTMAP]):
        p = m.payload
        if m.topic == TOPIC_OBSTACLES:
            obstacles[p["digest"]] = p
        elif m.topic == TOPIC_COSTMAP:
            cost_maps[p.get("key", p["digest"])] = p
        else:
            inp = expand_input(p["input"], obstacles[p["obstacles_digest"]], cost_maps)
            yield RecordedSolve(p["uav_id"], int(p["step"]), float(p["t_s"]), m.log_time_ns,
                                inp, p["result"])


def _pure(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if k != "timings"}


def _same(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return json.dumps(_pure(a), sort_keys=True) == json.dumps(_pure(b), sort_keys=True)


def first_difference(a: Any, b: Any, path: str = "") -> str:
    """Where two JSON-like values first differ (for the divergence message)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k == "timings":
                continue
            if k not in a or k not in b:
                return f"{path}.{k} present on one side only"
            diff = first_difference(a[k], b[k], f"{path}.{k}")
            if diff:
                return diff
        return ""
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{path}: length {len(a)} != {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            diff = first_difference(x, y, f"{path}[{i}]")
            if diff:
                return diff
        return ""
    return "" if a == b else f"{path}: recorded {a!r}, re-solved {b!r}"


def plan_problems(inp: StepInput, res: StepResult, *, tol: float = 1e-5) -> list[str]:
    """Why a recorded plan would be infeasible for its recorded problem (empty: feasible).

    Checks the dynamics (eq. 9), speed and acceleration limits, the floor and
    every planned segment against the obstacles the solve saw.
    """
    out: list[str] = []
    P, V, A, dt = res.positions, res.velocities, res.accelerations, res.dt
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(V)) and np.all(np.isfinite(A))):
        return ["non-finite plan"]
    if np.max(np.abs(P[0] - inp.position)) > tol or np.max(np.abs(V[0] - inp.velocity)) > tol:
        out.append("plan does not start at the recorded state")
    p_next = P[:-1] + dt * V[:-1] + 0.5 * dt * dt * A
    if np.max(np.abs(p_next - P[1:]), initial=0.0) > tol * max(1.0, float(np.max(np.abs(P)))):
        out.append("positions do not follow the dynamics")
    if np.max(np.abs(V[:-1] + dt * A - V[1:]), initial=0.0) > tol * 10:
        out.append("velocities do not follow the dynamics")
    lim = inp.limits
    if np.max(np.linalg.norm(V, axis=1)) > lim.v_max * (1 + tol):
        out.append("speed above v_max")
    if A.size and np.max(np.linalg.norm(A, axis=1)) > lim.a_max * (1 + tol):
        out.append("acceleration above a_max")
    if inp.floor_z is not None and np.min(P[:, 2]) < inp.floor_z - tol:
        out.append("below the floor")
    if res.recovery <= 0.0:
        polys = inp.obstacles.polytopes
        for k in range(len(P) - 1):
            if not segment_is_free(polys, P[k], P[k + 1], tol=1e-4):
                out.append(f"planned segment {k} enters an obstacle")
                break
    return out


def objective_tolerance(a: float, gap_a: float | None, b: float,
                        gap_b: float | None) -> float:
    """How far two objectives may differ: the larger proven gap plus OBJECTIVE_REL_TOL,
    relative to the larger objective (at least 1)."""
    gap = max(gap_a or 0.0, gap_b or 0.0)
    return (gap + OBJECTIVE_REL_TOL) * max(1.0, abs(a), abs(b))


def command_difference(a: StepResult, b: StepResult) -> float:
    """∞-norm difference of two setpoints (velocity and feed-forward acceleration)."""
    dv = np.max(np.abs(a.setpoint.velocity - b.setpoint.velocity))
    da = np.max(np.abs(a.setpoint.acceleration - b.setpoint.acceleration))
    return float(max(dv, da))


def check_solve(solve: RecordedSolve, clock: Callable[[], float] | None = None,
                alter: Alter | None = None) -> Verdict:
    """Re-solve one recorded solve and judge it (README: "Replay verdicts").

    ``alter`` changes the recorded input first (the re-built model for the
    feasibility check is built from the changed input too).
    """
    t0 = clock() if clock else 0.0
    inp = solve.inp if alter is None else alter(solve.inp)
    recorded = solve.result
    status = PlanStatus(recorded["status"])
    mip_status = str(recorded.get("mip_status", ""))
    stopped_by_clock = "time limit" in mip_status.lower() or status is PlanStatus.INCUMBENT
    # The time limit does not change a solve that finishes before it.
    again = plan_step(_with_budget(inp, UNLIMITED_BUDGET_S))
    again_d = again.to_dict()

    def verdict(outcome: Outcome, detail: str = "", alternative: bool = False) -> Verdict:
        wall = (clock() - t0) if clock else 0.0
        return Verdict(solve, outcome, detail, wall, alternative)

    if not stopped_by_clock and _same(recorded, again_d):
        return verdict(Outcome.IDENTICAL)
    rec = StepResult.from_dict(recorded)
    if stopped_by_clock:
        outcome, detail = _judge_clock_bound(inp, rec, again)
        return verdict(outcome, detail)
    if again.status is not status:
        return verdict(Outcome.DIVERGED, f"resort: recorded {status.value}, re-solved "
                       f"{again.status.value}{' (' + again.note + ')' if again.note else ''}")
    first = first_difference(_pure(recorded), _pure(again_d))
    if status is not PlanStatus.OPTIMAL:
        problems = plan_problems(inp, rec)
        if problems:
            return verdict(Outcome.DIVERGED, "recorded plan: " + "; ".join(problems))
        tol = CORRIDOR_COMMAND_TOL if status is PlanStatus.CORRIDOR else COMMAND_TOL
        diff = command_difference(rec, again)
        if diff > tol:
            return verdict(Outcome.DIVERGED, f"{status.value} command differs by {diff:.3g} "
                           f"(tolerance {tol:g}); {first}")
        return verdict(Outcome.EQUIVALENT, f"command within {diff:.2g}; {first}")
    check = check_recorded_plan(inp, rec)
    if not check.feasible or check.objective is None:
        return verdict(Outcome.DIVERGED, "the recorded plan is not a solution of the re-built "
                       f"model: {check.detail}")
    rec_obj, new_obj = rec.objective, again.objective
    if rec_obj is None or new_obj is None:
        return verdict(Outcome.DIVERGED, "no objective recorded or re-solved")
    tol = objective_tolerance(rec_obj, rec.mip_gap, new_obj, again.mip_gap)
    if abs(check.objective - rec_obj) > tol:
        return verdict(Outcome.DIVERGED, f"the recorded plan is worth {check.objective!r} under "
                       f"the re-built model, {rec_obj!r} recorded (tolerance {tol:.3g})")
    if abs(new_obj - rec_obj) > tol:
        return verdict(Outcome.DIVERGED, f"objective: recorded {rec_obj!r}, re-solved "
                       f"{new_obj!r} (tolerance {tol:.3g} from the gaps)")
    diff = command_difference(rec, again)
    if diff > COMMAND_TOL:
        choices = "" if _same_choices(rec, again) else ", other discrete choices"
        return verdict(Outcome.EQUIVALENT,
                       f"alternative optimum: command differs by {diff:.3g}{choices} "
                       f"(objective {rec_obj:.12g} recorded, {new_obj:.12g} re-solved)",
                       alternative=True)
    return verdict(Outcome.EQUIVALENT, f"command within {diff:.2g}; {first}")


def _judge_clock_bound(inp: StepInput, rec: StepResult, again: StepResult
                       ) -> tuple[Outcome, str]:
    """A solve the wall clock cut short: not reproducible, so checked for what it promises."""
    problems = plan_problems(inp, rec)
    if problems:
        return Outcome.DIVERGED, "recorded plan: " + "; ".join(problems)
    if rec.status is not PlanStatus.INCUMBENT:
        return Outcome.EQUIVALENT, (f"{rec.status.value} after the clock: plan checked; "
                                    f"unlimited re-solve {again.status.value}")
    check = check_recorded_plan(inp, rec)
    if not check.feasible or check.objective is None:
        return Outcome.DIVERGED, ("the recorded incumbent is not a solution of the re-built "
                                  f"model: {check.detail}")
    rec_obj, new_obj = rec.objective, again.objective
    if rec_obj is None or new_obj is None or again.status is not PlanStatus.OPTIMAL:
        return Outcome.DIVERGED, f"unlimited re-solve ended {again.status.value}"
    tol = objective_tolerance(rec_obj, rec.mip_gap, check.objective, None)
    if abs(check.objective - rec_obj) > tol:
        return Outcome.DIVERGED, (f"the recorded incumbent is worth {check.objective!r} under "
                                  f"the re-built model, {rec_obj!r} recorded")
    # The unlimited re-solve proves a bound within its gap: the incumbent cannot beat it.
    tol_new = objective_tolerance(rec_obj, None, new_obj, again.mip_gap)
    if new_obj > rec_obj + tol_new:
        return Outcome.DIVERGED, (f"unlimited re-solve objective {new_obj:.6g} > recorded "
                                  f"incumbent {rec_obj:.6g}")
    return Outcome.EQUIVALENT, f"incumbent {rec_obj:.6g}, unlimited re-solve {new_obj:.6g}"


def _same_choices(a: StepResult, b: StepResult) -> bool:
    return json.dumps(a.binaries.to_dict(), sort_keys=True) == json.dumps(
        b.binaries.to_dict(), sort_keys=True)


def _with_budget(inp: StepInput, budget_s: float) -> StepInput:
    return replace(inp, options=replace(inp.options, budget_s=budget_s))


def _check_timed(solve: RecordedSolve, alter: Alter | None = None) -> Verdict:
    return check_solve(solve, time.perf_counter, alter)


def replay_file(path: str | Path, *, jobs: int = 1,
                progress: Callable[[int, Verdict], None] | None = None,
                exact: bool = False, alter: Alter | None = None) -> ReplaySummary:
    """Check every solve of a recording, on ``jobs`` processes (solves are independent).

    ``exact``: the summary passes only if every step is identical. ``alter``: a change
    applied to every recorded input before it is re-solved (a module-level function
    when ``jobs > 1``).
    """
    summary = ReplaySummary(Path(path), Recording(path).complete, exact=exact)
    solves = recorded_solves(path)
    check = partial(_check_timed, alter=alter)
    if jobs <= 1:
        verdicts: Iterator[Verdict] = (check(s) for s in solves)
        pool = None
    else:
        pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork"),
                                   initializer=quiet_highs_banner)
        verdicts = pool.map(check, solves, chunksize=4)
    try:
        for i, v in enumerate(verdicts):
            summary.verdicts.append(v)
            if progress is not None:
                progress(i, v)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    return summary


def recorded_duration_s(summary: ReplaySummary) -> float:
    """Simulated or flown time the recording covers [s]."""
    ts = [v.solve.t_s for v in summary.verdicts]
    if not ts:
        return 0.0
    return max(ts) - min(ts) + (summary.verdicts[0].solve.inp.options.dt)


def speed_up(summary: ReplaySummary, wall_s: float) -> float:
    """Flight time covered per second of replay."""
    return recorded_duration_s(summary) / wall_s if wall_s > 0 else math.inf
