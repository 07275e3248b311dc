"""One deterministic, quiet HiGHS solve of a step MILP (threads=1, fixed seed)."""

from __future__ import annotations

from dataclasses import dataclass

import highspy
import numpy as np
from numpy.typing import NDArray

from planner.horizon.sparse import Assembled

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_FEASIBLE = 2  # HiGHS kSolutionStatusFeasible

COMPLETION_TIME = 0.01
"""Least time [s] the MIP start's completion LP may take (a few milliseconds here)."""

TUNING: dict[str, bool | int | float | str] = {
    "presolve_rule_off": 1 << 15,  # no probing: it was half the solve time on these models
    "mip_allow_restart": False,
    "mip_heuristic_run_rins": False,
    "mip_heuristic_run_rens": False,
    "mip_heuristic_run_feasibility_jump": False,
    "mip_heuristic_run_root_reduced_cost": False,
}
"""HiGHS settings measured on paper-2d steps (bench/horizon_step.py): the warm start
supplies the incumbent, so sub-MIP heuristics, restarts and probing cost more time
than they save (median step 2-3x faster, same objectives within the gap)."""


@dataclass(frozen=True)
class MilpRun:
    """What HiGHS returned."""

    status: str
    """HiGHS's model status, e.g. 'Optimal', 'Time limit reached', 'Infeasible'."""
    optimal: bool
    x: FloatArray | None
    """Column values of the best solution, None without one."""
    objective: float | None
    gap: float | None
    nodes: int
    run_time: float
    """HiGHS's own run time [s] (the start's completion LP included)."""
    start_accepted: bool = False
    """A MIP start was given and its completion LP was feasible."""
    infeasible: bool = False
    """HiGHS proved that the model has no solution."""


def run_highs(
    milp: Assembled, *, time_limit: float, mip_rel_gap: float, seed: int,
    start_idx: IntArray | None = None, start_val: FloatArray | None = None,
) -> MilpRun:
    """Solve ``milp`` within ``time_limit`` seconds (HiGHS's clock); optional MIP start.

    ``start_idx``/``start_val`` fix the integer columns of a start. It is completed
    here by one LP with those columns fixed; a feasible completion is handed to the
    MIP as a full solution (so even a solve stopped at once has it as incumbent), an
    infeasible one is dropped and the MIP starts cold. The LP's time counts against
    ``time_limit``.
    """
    run = _run_once(milp, time_limit, mip_rel_gap, seed, start_idx, start_val)
    if run.status == "Not Set" and run.nodes <= 0:
        # HiGHS fixes its thread count process-wide at the first run(); a solve asking
        # for another count silently does nothing until the scheduler is reset.
        highspy.Highs.resetGlobalScheduler(True)
        run = _run_once(milp, time_limit, mip_rel_gap, seed, start_idx, start_val)
    return run


def _new_highs(milp: Assembled, seed: int) -> highspy.Highs:
    h = highspy.Highs()  # type: ignore[no-untyped-call]  # highspy: untyped __init__
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", 1)
    h.setOptionValue("random_seed", int(seed) % 2147483647)
    lp = highspy.HighsLp()
    lp.num_col_ = milp.n_cols
    lp.num_row_ = milp.n_rows
    lp.col_cost_ = milp.cost
    lp.col_lower_ = milp.col_lo
    lp.col_upper_ = milp.col_hi
    lp.row_lower_ = milp.row_lo
    lp.row_upper_ = milp.row_hi
    lp.offset_ = milp.offset
    m = milp.matrix
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.num_col_ = milp.n_cols
    lp.a_matrix_.num_row_ = milp.n_rows
    lp.a_matrix_.start_ = m.indptr.astype(np.int32)
    lp.a_matrix_.index_ = m.indices.astype(np.int32)
    lp.a_matrix_.value_ = m.data.astype(np.float64)
    kint = highspy.HighsVarType.kInteger
    kcont = highspy.HighsVarType.kContinuous
    lp.integrality_ = [kint if b else kcont for b in milp.integer.tolist()]
    h.passModel(lp)
    return h


def _complete(h: highspy.Highs, milp: Assembled, idx: IntArray, val: FloatArray
              ) -> tuple[FloatArray | None, float]:
    """The LP with the start's integer columns fixed: its solution (or None) and run time."""
    cols = idx.astype(np.int32)
    kcont = highspy.HighsVarType.kContinuous
    kint = highspy.HighsVarType.kInteger
    h.changeColsIntegrality(int(cols.size), cols, np.array([kcont] * cols.size))
    h.changeColsBounds(int(cols.size), cols, val.astype(np.float64), val.astype(np.float64))
    h.run()
    ok = h.getModelStatus() == highspy.HighsModelStatus.kOptimal
    x = np.array(h.getSolution().col_value, dtype=np.float64) if ok else None
    lp_time = float(h.getRunTime())
    h.changeColsBounds(int(cols.size), cols, milp.col_lo[idx], milp.col_hi[idx])
    h.changeColsIntegrality(int(cols.size), cols, np.array([kint] * cols.size))
    h.clearSolver()
    if x is not None and not np.all(np.isfinite(x)):
        x = None
    return x, lp_time


def _run_once(
    milp: Assembled, time_limit: float, mip_rel_gap: float, seed: int,
    start_idx: IntArray | None, start_val: FloatArray | None,
) -> MilpRun:
    h = _new_highs(milp, seed)
    lp_time = 0.0
    start: FloatArray | None = None
    if start_idx is not None and start_val is not None and start_idx.size:
        # The completion gets at least COMPLETION_TIME: without it even a zero budget
        # has no incumbent, and the corridor fallback would cost as much.
        h.setOptionValue("time_limit", max(COMPLETION_TIME, float(time_limit)))
        start, lp_time = _complete(h, milp, start_idx, start_val)
    h.setOptionValue("time_limit", max(0.0, float(time_limit) - lp_time))
    h.setOptionValue("mip_rel_gap", float(mip_rel_gap))
    for name, value in TUNING.items():
        h.setOptionValue(name, value)
    if start is not None:
        sol = highspy.HighsSolution()
        sol.col_value = start.tolist()
        sol.value_valid = True
        h.setSolution(sol)
    h.run()
    info = h.getInfo()
    ms = h.getModelStatus()
    status = h.modelStatusToString(ms)
    has = int(info.primal_solution_status) == _FEASIBLE
    x = np.array(h.getSolution().col_value, dtype=np.float64) if has else None
    if x is not None and not np.all(np.isfinite(x)):
        x = None
    optimal = ms == highspy.HighsModelStatus.kOptimal and x is not None
    gap = float(info.mip_gap) if x is not None and np.isfinite(info.mip_gap) else None
    return MilpRun(
        status=status, optimal=optimal, x=x,
        objective=float(info.objective_function_value) if x is not None else None,
        gap=gap, nodes=int(info.mip_node_count), run_time=float(h.getRunTime()) + lp_time,
        start_accepted=start is not None,
        infeasible=ms == highspy.HighsModelStatus.kInfeasible,
    )
