"""Re-solve every recorded solve from its recorded inputs and compare (``skein replay``).

* A solve that ended ``optimal`` must reproduce the same result bit for bit
  (everything but the wall-clock timings).
* A solve stopped by its budget (``incumbent``) is not reproducible by nature:
  its recorded plan is checked feasible for the recorded problem, and the
  re-solve without the wall-clock limit must be at least as good.
* A fallback (``corridor``, ``brake``) is reproduced exactly when the MILP had
  no solution for a reason other than the clock; otherwise its recorded plan
  is checked finite, within limits and collision-free.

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
from pathlib import Path
from typing import Any

import numpy as np

from planner.geometry import segment_is_free
from planner.horizon import PlanStatus, StepInput, StepResult, plan_step
from replay.highs_banner import quiet_highs_banner
from replay.reader import Recording
from replay.solve_log import TOPIC_COSTMAP, TOPIC_OBSTACLES, TOPIC_SOLVE, expand_input

UNLIMITED_BUDGET_S = 60.0
"""Budget of a re-solve that must not be cut short by the clock [s]."""

OBJECTIVE_TOL = 1e-6
"""Relative slack when comparing an incumbent with its unlimited re-solve."""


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


@dataclass
class Verdict:
    solve: RecordedSolve
    ok: bool
    kind: str
    """'identical', 'feasible-and-improved', 'fallback-checked', or the failure kind."""
    detail: str = ""
    wall_s: float = 0.0


@dataclass
class ReplaySummary:
    path: Path
    complete_file: bool
    verdicts: list[Verdict] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(v.ok for v in self.verdicts)

    @property
    def divergences(self) -> list[Verdict]:
        return [v for v in self.verdicts if not v.ok]

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for v in self.verdicts:
            out[v.kind] = out.get(v.kind, 0) + 1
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


def check_solve(solve: RecordedSolve, clock: Callable[[], float] | None = None) -> Verdict:
    """Re-solve one recorded solve and judge it (see the module docstring)."""
    t0 = clock() if clock else 0.0
    recorded = solve.result
    status = PlanStatus(recorded["status"])
    mip_status = str(recorded.get("mip_status", ""))
    stopped_by_clock = "time limit" in mip_status.lower() or status is PlanStatus.INCUMBENT
    unlimited = _with_budget(solve.inp, UNLIMITED_BUDGET_S)
    if status is PlanStatus.OPTIMAL or (status in (PlanStatus.CORRIDOR, PlanStatus.BRAKE)
                                        and not stopped_by_clock):
        # The time limit does not change a solve that finishes before it.
        again = plan_step(unlimited).to_dict()
        wall = (clock() - t0) if clock else 0.0
        if _same(recorded, again):
            return Verdict(solve, True, "identical", wall_s=wall)
        return Verdict(solve, False, "diverged", first_difference(_pure(recorded), _pure(again)),
                       wall)
    rec_result = StepResult.from_dict(recorded)
    problems = plan_problems(solve.inp, rec_result)
    again_res = plan_step(unlimited)
    wall = (clock() - t0) if clock else 0.0
    if problems:
        return Verdict(solve, False, "infeasible-record", "; ".join(problems), wall)
    if status is PlanStatus.INCUMBENT:
        rec_obj = rec_result.objective
        new_obj = again_res.objective
        if rec_obj is None or new_obj is None or again_res.status is not PlanStatus.OPTIMAL:
            return Verdict(solve, False, "re-solve-failed",
                           f"unlimited re-solve ended {again_res.status.value}", wall)
        if new_obj > rec_obj + OBJECTIVE_TOL * max(1.0, abs(rec_obj)):
            return Verdict(solve, False, "worse-re-solve",
                           f"re-solve objective {new_obj:.6g} > recorded {rec_obj:.6g}", wall)
        return Verdict(solve, True, "feasible-and-improved",
                       f"{rec_obj:.6g} -> {new_obj:.6g}", wall)
    return Verdict(solve, True, "fallback-checked", f"re-solve {again_res.status.value}", wall)


def _with_budget(inp: StepInput, budget_s: float) -> StepInput:
    return replace(inp, options=replace(inp.options, budget_s=budget_s))


def _check_timed(solve: RecordedSolve) -> Verdict:
    return check_solve(solve, time.perf_counter)


def replay_file(path: str | Path, *, jobs: int = 1,
                progress: Callable[[int, Verdict], None] | None = None) -> ReplaySummary:
    """Check every solve of a recording, on ``jobs`` processes (solves are independent)."""
    summary = ReplaySummary(Path(path), Recording(path).complete)
    solves = recorded_solves(path)
    if jobs <= 1:
        verdicts: Iterator[Verdict] = (_check_timed(s) for s in solves)
        pool = None
    else:
        pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("fork"),
                                   initializer=quiet_highs_banner)
        verdicts = pool.map(_check_timed, solves, chunksize=4)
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
