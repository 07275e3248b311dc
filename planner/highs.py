"""The one HiGHS wrapper: deterministic, quiet MILP solves (threads=1, fixed seed).

Two entry points share the instance, the model transfer and the reading of the
result (:class:`MilpRun`):

* :func:`solve_milp` (task assignment): a MILP given as arrays and a CSC matrix,
  optionally with a complete MIP start;
* :func:`run_highs` (the receding-horizon step and the fixed-horizon reference): an
  :class:`Assembled` MILP, optionally with a MIP start on its integer columns only,
  completed here by one LP, and HiGHS settings tuned for those models.

``threads=1`` and a fixed ``random_seed`` make every solve reproducible; only a
solve cut short by its time limit depends on the machine.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import highspy
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["COMPLETION_TIME", "TUNING", "Assembled", "MilpRun", "MilpStatus", "run_highs",
           "solve_milp"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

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
"""HiGHS settings of :func:`run_highs`, measured on paper-2d steps (bench/horizon_step.py):
the warm start supplies the incumbent, so sub-MIP heuristics, restarts and probing cost
more time than they save (median step 2-3x faster, same objectives within the gap)."""


class MilpStatus(StrEnum):
    """How a solve ended (HiGHS's own text is :attr:`MilpRun.highs_status`)."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    TIME_LIMIT = "time_limit"
    NODE_LIMIT = "node_limit"
    OTHER = "other"
    """Anything else HiGHS reports (unbounded, interrupted, not run, ...)."""


_STATUS = {
    highspy.HighsModelStatus.kOptimal: MilpStatus.OPTIMAL,
    highspy.HighsModelStatus.kInfeasible: MilpStatus.INFEASIBLE,
    highspy.HighsModelStatus.kTimeLimit: MilpStatus.TIME_LIMIT,
    highspy.HighsModelStatus.kSolutionLimit: MilpStatus.NODE_LIMIT,
}


@dataclass
class Assembled:
    """A MILP in the form HiGHS takes: min ``cost x + offset``, rows and bounds."""

    cost: FloatArray
    col_lo: FloatArray
    col_hi: FloatArray
    integer: NDArray[np.bool_]
    offset: float
    matrix: sp.csc_matrix
    row_lo: FloatArray
    row_hi: FloatArray

    @property
    def n_cols(self) -> int:
        return int(self.cost.shape[0])

    @property
    def n_rows(self) -> int:
        return int(self.row_lo.shape[0])


@dataclass(frozen=True)
class MilpRun:
    """What one HiGHS solve returned."""

    status: MilpStatus
    highs_status: str
    """HiGHS's model status text, e.g. 'Optimal', 'Time limit reached', 'Infeasible'
    (what a step records as its ``mip_status``)."""
    x: FloatArray | None
    """Column values of the best solution; None without a (finite) one."""
    objective: float | None
    """Objective of ``x`` (None without one)."""
    gap: float | None
    """HiGHS's relative MIP gap of ``x`` (None without a solution or a finite gap)."""
    dual_bound: float
    """Proven lower bound on the objective (-inf when HiGHS has none)."""
    nodes: int
    run_time_s: float
    """HiGHS's own run time [s] (a MIP start's completion LP included)."""
    start_accepted: bool = False
    """A MIP start was given and its completion LP was feasible (:func:`run_highs`)."""

    @property
    def optimal(self) -> bool:
        """Solved to its gap, with a solution."""
        return self.status is MilpStatus.OPTIMAL and self.x is not None

    @property
    def infeasible(self) -> bool:
        """HiGHS proved that the model has no solution."""
        return self.status is MilpStatus.INFEASIBLE


# ----------------------------------------------------------------------------- shared


def _quiet_highs(seed: int) -> highspy.Highs:
    h = highspy.Highs()  # type: ignore[no-untyped-call]  # highspy: untyped __init__
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", 1)
    h.setOptionValue("random_seed", int(seed) % 2147483647)
    return h


def _pass_model(h: highspy.Highs, milp: Assembled) -> None:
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


def _set_start(h: highspy.Highs, x: FloatArray) -> None:
    sol = highspy.HighsSolution()
    sol.col_value = x.tolist()
    sol.value_valid = True
    h.setSolution(sol)


def _result(h: highspy.Highs, extra_time_s: float = 0.0, start_accepted: bool = False
            ) -> MilpRun:
    """Read a finished run."""
    info = h.getInfo()
    ms = h.getModelStatus()
    status = _STATUS.get(ms, MilpStatus.OTHER)
    has = info.primal_solution_status == highspy.kSolutionStatusFeasible
    x = np.array(h.getSolution().col_value, dtype=np.float64) if has else None
    if x is not None and not np.all(np.isfinite(x)):
        x = None
    objective = float(info.objective_function_value) if x is not None else None
    dual = float(info.mip_dual_bound)
    if status is MilpStatus.OPTIMAL and objective is not None:
        dual = min(dual, objective)
    return MilpRun(
        status=status, highs_status=h.modelStatusToString(ms), x=x, objective=objective,
        gap=float(info.mip_gap) if x is not None and np.isfinite(info.mip_gap) else None,
        dual_bound=dual if np.isfinite(dual) else -float("inf"),
        nodes=int(info.mip_node_count), run_time_s=float(h.getRunTime()) + extra_time_s,
        start_accepted=start_accepted,
    )


def _not_run(run: MilpRun) -> bool:
    """HiGHS fixes its thread count process-wide at the first run(); a solve asking for
    another count silently does nothing until the scheduler is reset."""
    return run.highs_status == "Not Set" and run.nodes <= 0


# ----------------------------------------------------------------------------- assignment


def solve_milp(
    cost: np.ndarray,
    matrix: sp.csc_matrix,
    row_lower: np.ndarray,
    row_upper: np.ndarray,
    col_lower: np.ndarray,
    col_upper: np.ndarray,
    integer: np.ndarray,
    *,
    seed: int,
    time_limit_s: float,
    mip_rel_gap: float = 0.0,
    mip_abs_gap: float = 1e-9,
    max_nodes: int | None = None,
    start: np.ndarray | None = None,
    presolve: bool = True,
) -> MilpRun:
    """Minimise ``cost @ x`` subject to row and column bounds; ``start``: a full MIP start.

    The time limit is only a safety stop (a solve it cuts short is not reproducible).
    """
    csc = sp.csc_matrix(matrix)
    csc.sort_indices()
    milp = Assembled(
        cost=np.asarray(cost, dtype=float), col_lo=np.asarray(col_lower, dtype=float),
        col_hi=np.asarray(col_upper, dtype=float), integer=np.asarray(integer, dtype=bool),
        offset=0.0, matrix=csc, row_lo=np.asarray(row_lower, dtype=float),
        row_hi=np.asarray(row_upper, dtype=float),
    )

    def once() -> MilpRun:
        h = _quiet_highs(seed)
        h.setOptionValue("time_limit", float(time_limit_s))
        h.setOptionValue("mip_rel_gap", float(mip_rel_gap))
        h.setOptionValue("mip_abs_gap", float(mip_abs_gap))
        if not presolve:
            h.setOptionValue("presolve", "off")
        if max_nodes is not None:
            h.setOptionValue("mip_max_nodes", int(max_nodes))
        _pass_model(h, milp)
        if start is not None:
            _set_start(h, np.asarray(start, dtype=np.float64))
        h.run()
        return _result(h)

    run = once()
    if _not_run(run):
        highspy.Highs.resetGlobalScheduler(True)
        run = once()
    return run


# ----------------------------------------------------------------------------- horizon


def run_highs(
    milp: Assembled, *, time_limit_s: float, mip_rel_gap: float, seed: int,
    start_idx: IntArray | None = None, start_val: FloatArray | None = None,
) -> MilpRun:
    """Solve ``milp`` within ``time_limit_s`` seconds (HiGHS's clock), with :data:`TUNING`.

    ``start_idx``/``start_val`` fix the integer columns of a start. It is completed
    here by one LP with those columns fixed; a feasible completion is handed to the
    MIP as a full solution (so even a solve stopped at once has it as incumbent), an
    infeasible one is dropped and the MIP starts cold. The LP's time counts against
    ``time_limit_s``.
    """
    run = _run_once(milp, time_limit_s, mip_rel_gap, seed, start_idx, start_val)
    if _not_run(run):
        highspy.Highs.resetGlobalScheduler(True)
        run = _run_once(milp, time_limit_s, mip_rel_gap, seed, start_idx, start_val)
    return run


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
    milp: Assembled, time_limit_s: float, mip_rel_gap: float, seed: int,
    start_idx: IntArray | None, start_val: FloatArray | None,
) -> MilpRun:
    h = _quiet_highs(seed)
    _pass_model(h, milp)
    lp_time = 0.0
    start: FloatArray | None = None
    if start_idx is not None and start_val is not None and start_idx.size:
        # The completion gets at least COMPLETION_TIME: without it even a zero budget
        # has no incumbent, and the corridor fallback would cost as much.
        h.setOptionValue("time_limit", max(COMPLETION_TIME, float(time_limit_s)))
        start, lp_time = _complete(h, milp, start_idx, start_val)
    h.setOptionValue("time_limit", max(0.0, float(time_limit_s) - lp_time))
    h.setOptionValue("mip_rel_gap", float(mip_rel_gap))
    for name, value in TUNING.items():
        h.setOptionValue(name, value)
    if start is not None:
        _set_start(h, start)
    h.run()
    return _result(h, lp_time, start_accepted=start is not None)
