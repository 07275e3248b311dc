"""Deterministic, quiet HiGHS MILP solves from scipy CSC matrices."""

from __future__ import annotations

from dataclasses import dataclass

import highspy
import numpy as np
import scipy.sparse as sp


@dataclass(frozen=True)
class MilpOutcome:
    """What one HiGHS MILP solve returned."""

    #: "optimal", "infeasible", "time_limit", "node_limit" or HiGHS's own status name.
    status: str
    #: Column values, or None when HiGHS has no feasible solution.
    x: np.ndarray | None
    objective: float
    #: Proven lower bound on the objective (HiGHS's dual bound).
    dual_bound: float
    #: HiGHS's own reported run time [s].
    run_time_s: float
    nodes: int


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
) -> MilpOutcome:
    """Minimise `cost @ x` subject to row and column bounds, on one thread.

    `threads=1` and a fixed `random_seed` make the solve reproducible; the time
    limit is only a safety stop (a solve it cuts short is not reproducible).
    """
    h = highspy.Highs()  # type: ignore[no-untyped-call]  # highspy: untyped __init__
    h.setOptionValue("output_flag", False)
    h.setOptionValue("threads", 1)
    h.setOptionValue("random_seed", int(seed) % 2147483647)
    h.setOptionValue("time_limit", float(time_limit_s))
    h.setOptionValue("mip_rel_gap", float(mip_rel_gap))
    h.setOptionValue("mip_abs_gap", float(mip_abs_gap))
    if not presolve:
        h.setOptionValue("presolve", "off")
    if max_nodes is not None:
        h.setOptionValue("mip_max_nodes", int(max_nodes))
    lp = highspy.HighsLp()
    n_col = int(cost.size)
    lp.num_col_ = n_col
    lp.num_row_ = int(row_lower.size)
    lp.col_cost_ = np.asarray(cost, dtype=float)
    lp.col_lower_ = np.asarray(col_lower, dtype=float)
    lp.col_upper_ = np.asarray(col_upper, dtype=float)
    lp.row_lower_ = np.asarray(row_lower, dtype=float)
    lp.row_upper_ = np.asarray(row_upper, dtype=float)
    csc = sp.csc_matrix(matrix)
    csc.sort_indices()
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_ = csc.indptr.astype(np.int32)
    lp.a_matrix_.index_ = csc.indices.astype(np.int32)
    lp.a_matrix_.value_ = csc.data.astype(float)
    lp.integrality_ = [
        highspy.HighsVarType.kInteger if b else highspy.HighsVarType.kContinuous
        for b in np.asarray(integer, dtype=bool)
    ]
    h.passModel(lp)
    if start is not None:
        sol = highspy.HighsSolution()
        sol.col_value = [float(v) for v in start]
        sol.value_valid = True
        h.setSolution(sol)
    h.run()
    model_status = h.getModelStatus()
    info = h.getInfo()
    names = {
        highspy.HighsModelStatus.kOptimal: "optimal",
        highspy.HighsModelStatus.kInfeasible: "infeasible",
        highspy.HighsModelStatus.kTimeLimit: "time_limit",
        highspy.HighsModelStatus.kSolutionLimit: "node_limit",
    }
    status = names.get(model_status, h.modelStatusToString(model_status))
    has_solution = info.primal_solution_status == highspy.kSolutionStatusFeasible
    x = np.array(h.getSolution().col_value, dtype=float) if has_solution else None
    dual = float(info.mip_dual_bound)
    if status == "optimal" and x is not None:
        dual = min(dual, float(info.objective_function_value))
    return MilpOutcome(
        status=status,
        x=x,
        objective=float(info.objective_function_value) if has_solution else float("inf"),
        dual_bound=dual if np.isfinite(dual) else -float("inf"),
        run_time_s=float(h.getRunTime()),
        nodes=int(info.mip_node_count),
    )
