"""Is a recorded MILP plan still a solution of the step model the current code builds?

The record holds the plan (``p_k, v_k, a_k``) and its discrete choices (the face
taken for each obstacle, line-of-sight piece and other UAV; the step at which w1
is reached; the cost point), not HiGHS's whole column vector. The vector is
rebuilt from them on the re-built model (:func:`planner.horizon.model.build_step_model`):

* the plan's columns and the recorded choices' binaries are fixed to their
  recorded values (the chosen face of a pair 1, its other faces 0, and so on);
* every row that then involves only fixed columns is checked directly;
* the remaining columns, auxiliaries that the record does not hold (``s_k >= |a_k|``,
  the terminal line length, ``x_opt``/``c_opt``, recovery slacks, the w2-arrival
  binaries ``h_k`` and the faces of a pair the recording's model did not have), are
  solved for by HiGHS at least objective with the fixed part as data;
* the whole vector is then checked against every row, column bound and
  integrality, within HiGHS's own ``mip_feasibility_tolerance`` (what HiGHS accepts
  a MIP solution with). A row that holds binaries gets that tolerance times the
  sum of their coefficients on top: HiGHS may accept a binary within the tolerance of
  0 or 1 and the record keeps only the rounded choice.

The objective of the rebuilt vector is the recorded plan's value under the current
model. A pair of the recording the rebuilt model leaves out (pruned: its reachable
box misses the obstacle) needs no check beyond the column bounds, which are checked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import cache

import highspy
import numpy as np
from numpy.typing import NDArray

from planner.highs import run_highs
from planner.horizon import StepInput, StepResult
from planner.horizon.model import KIND_LOS, KIND_TRAJ, KIND_UAV, StepModel, build_step_model
from planner.horizon.reference import shifted_plan
from planner.horizon.sparse import Assembled

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

SUBPROBLEM_TIME_LIMIT_S = 10.0
"""Time limit of HiGHS on the auxiliary columns (a few milliseconds in practice)."""


@cache
def highs_tolerance() -> float:
    """HiGHS's ``mip_feasibility_tolerance`` (rows, bounds and integrality of a MIP solution)."""
    h = highspy.Highs()  # type: ignore[no-untyped-call]  # highspy: untyped __init__
    return float(h.getOptionValue("mip_feasibility_tolerance")[1])


@dataclass(frozen=True)
class PlanCheck:
    """The recorded plan evaluated on the re-built model."""

    feasible: bool
    objective: float | None
    """The plan's objective under the re-built model (None when infeasible)."""
    violation: float = 0.0
    """Largest row, bound or integrality violation beyond what HiGHS tolerates (0: none)."""
    detail: str = ""
    """Why it is infeasible ('' when feasible)."""


def check_recorded_plan(inp: StepInput, recorded: StepResult) -> PlanCheck:
    """Evaluate a recorded MILP plan on the model the current code builds for ``inp``.

    With terrain floors, :func:`planner.horizon.plan_step` solves the exact model when
    the floors leave no plan; a recorded plan that the floored model rejects is then
    checked against the exact one too (the floors only ever remove plans).
    """
    ref = shifted_plan(inp)
    first = _check_on(build_step_model(inp, ref), recorded)
    if first.feasible or inp.options.terrain_exact_segments is None or inp.dim != 3:
        return first
    exact = replace(inp, options=replace(inp.options, terrain_exact_segments=None))
    second = _check_on(build_step_model(exact, ref), recorded)
    return second if second.feasible else first


def _infeasible(detail: str, violation: float = np.inf) -> PlanCheck:
    return PlanCheck(False, None, violation, detail)


def _check_on(model: StepModel, res: StepResult) -> PlanCheck:
    milp = model.milp
    if milp is None:
        return _infeasible(f"the re-built model has no solution: {model.infeasible}")
    n = milp.n_cols
    x = np.zeros(n)
    fixed = np.zeros(n, dtype=bool)

    def fix(cols: IntArray, vals: FloatArray | float) -> None:
        x[cols] = vals
        fixed[cols] = True

    if res.positions.shape != (model.horizon + 1, model.dim):
        return _infeasible(f"plan of shape {res.positions.shape}, the model plans "
                           f"{model.horizon + 1} x {model.dim}")
    fix(model.P[1:].ravel(), res.positions[1:].ravel())
    fix(model.V[1:].ravel(), res.velocities[1:].ravel())
    fix(model.Acc.ravel(), res.accelerations.ravel())
    why = _fix_choices(model, res, fix, x)
    if why:
        return _infeasible(why)

    A = milp.matrix.tocsc()
    free = np.flatnonzero(~fixed)
    x_fixed_act = A @ np.where(fixed, x, 0.0)
    if free.size:
        solved = _solve_free(milp, A, free, fixed, x, x_fixed_act)
        if solved is None:
            return _infeasible("no values of the unrecorded columns (|a| bounds, line "
                               "length, cost point, slacks) complete the recorded plan")
        x[free] = solved
    return _verify(model, milp, A, x)


def _fix_choices(model: StepModel, res: StepResult,
                 fix: Callable[[IntArray, FloatArray | float], None], x: FloatArray) -> str:
    """Fix the binaries of the recorded discrete choices; a reason when one is impossible."""
    b = res.binaries
    g_cols = model.g[model.g >= 0]
    if g_cols.size:
        fix(g_cols, 0.0)
        r = int(res.reach_step)
        if r >= 1:
            if r >= model.g.size or model.g[r] < 0:
                return f"w1 reached at step {r}, where the re-built model cannot reach it"
            x[model.g[r]] = 1.0
    if model.lam_col.size:
        fix(model.lam_col, 0.0)
        if b.cost_map >= 0:
            hit = np.flatnonzero((model.lam_map == b.cost_map) & (model.lam_point == b.cost_point))
            if hit.size == 0:
                return (f"cost point {b.cost_point} of map {b.cost_map} is not a candidate "
                        "of the re-built model")
            x[model.lam_col[hit[0]]] = 1.0
    sep = model.sep
    if sep.f_pair.size == 0:
        return ""
    recorded: dict[tuple[int, int, int], int] = {}
    for kind, ks, items, faces in ((KIND_TRAJ, b.traj_k, b.traj_obstacle, b.traj_face),
                                   (KIND_LOS, b.los_m, b.los_obstacle, b.los_face),
                                   (KIND_UAV, b.uav_k, b.uav_other, b.uav_face)):
        for k, i, f in zip(ks.tolist(), items.tolist(), faces.tolist(), strict=True):
            recorded[(kind, k, i)] = f
    want = np.array([recorded.get((int(kd), int(s), int(it)), -2) for kd, s, it
                     in zip(sep.kind, sep.slot, sep.item, strict=True)], dtype=np.int64)
    face_want = want[sep.f_pair]
    chosen = face_want == sep.f_local
    known = face_want != -2
    # A recorded face the re-built pair does not offer: the recorded choice is impossible.
    offered = np.zeros(sep.n_pairs, dtype=bool)
    offered[sep.f_pair[chosen]] = True
    missing = np.flatnonzero((want != -2) & ~offered)
    if missing.size:
        p = int(missing[0])
        what = {KIND_TRAJ: "segment", KIND_LOS: "line-of-sight piece", KIND_UAV: "segment"}
        item = "UAV" if sep.kind[p] == KIND_UAV else "obstacle"
        return (f"face {int(want[p])} of {item} {int(sep.item[p])} on "
                f"{what[int(sep.kind[p])]} {int(sep.slot[p])} is not a face of the re-built "
                "model")
    has_col = known & (sep.f_col >= 0)
    fix(sep.f_col[has_col], chosen[has_col].astype(float))
    return ""


def _solve_free(milp: Assembled, A: object, free: IntArray, fixed: NDArray[np.bool_],
                x: FloatArray, act_fixed: FloatArray) -> FloatArray | None:
    """The least-objective values of the free columns given the fixed ones (None: none)."""
    import scipy.sparse as sp

    assert isinstance(A, sp.csc_matrix | sp.csc_array)
    Af = A[:, free].tocsr()
    rows = np.flatnonzero(np.diff(Af.indptr) > 0)
    sub_A = Af[rows].tocsc()
    sub = Assembled(
        cost=milp.cost[free], col_lo=milp.col_lo[free], col_hi=milp.col_hi[free],
        integer=milp.integer[free],
        offset=float(milp.offset + milp.cost[fixed] @ x[fixed]),
        matrix=sp.csc_matrix(sub_A), row_lo=milp.row_lo[rows] - act_fixed[rows],
        row_hi=milp.row_hi[rows] - act_fixed[rows])
    run = run_highs(sub, time_limit_s=SUBPROBLEM_TIME_LIMIT_S, mip_rel_gap=0.0, seed=0)
    return run.x


def _verify(model: StepModel, milp: Assembled, A: object, x: FloatArray) -> PlanCheck:
    import scipy.sparse as sp

    assert isinstance(A, sp.csc_matrix | sp.csc_array)
    tol = highs_tolerance()
    worst = 0.0
    detail = ""
    col_viol = np.maximum(milp.col_lo - x, x - milp.col_hi)
    j = int(np.argmax(col_viol)) if col_viol.size else 0
    if col_viol.size and col_viol[j] > tol:
        worst, detail = float(col_viol[j]), f"{_column_name(model, j)} beyond its bounds " \
                                            f"by {col_viol[j]:.3g}"
    act = A @ x
    row_viol = np.maximum(milp.row_lo - act, act - milp.row_hi)
    allowance = tol + tol * (abs(A) @ milp.integer.astype(float))
    excess = row_viol - allowance
    i = int(np.argmax(excess)) if excess.size else 0
    if excess.size and excess[i] > 0.0 and row_viol[i] > worst:
        cols = A.tocsr()[i].indices
        names = ", ".join(_column_name(model, int(c)) for c in cols[:4])
        worst = float(row_viol[i])
        detail = f"row {i} ({names}{', ...' if cols.size > 4 else ''}) violated by " \
                 f"{row_viol[i]:.3g}"
    integral = np.abs(x - np.round(x))
    integral[~milp.integer] = 0.0
    k = int(np.argmax(integral)) if integral.size else 0
    if integral.size and integral[k] > tol and not detail:
        worst, detail = float(integral[k]), f"{_column_name(model, k)} is not integral"
    if detail:
        return _infeasible(detail, worst)
    return PlanCheck(True, float(milp.cost @ x + milp.offset))


def _column_name(model: StepModel, j: int) -> str:
    for name, cols in (("p", model.P), ("v", model.V), ("a", model.Acc)):
        hit = np.argwhere(cols == j)
        if hit.size:
            k, axis = int(hit[0][0]), int(hit[0][1])
            return f"{name}_{k}[{'xyz'[axis]}]"
    if j in set(model.g[model.g >= 0].tolist()):
        return f"g_{int(np.flatnonzero(model.g == j)[0])}"
    if j in set(model.lam_col.tolist()):
        return f"lambda_{int(np.flatnonzero(model.lam_col == j)[0])}"
    if j in set(model.sep.f_col[model.sep.f_col >= 0].tolist()):
        r = int(np.flatnonzero(model.sep.f_col == j)[0])
        p = int(model.sep.f_pair[r])
        return f"beta(kind {int(model.sep.kind[p])}, slot {int(model.sep.slot[p])}, " \
               f"item {int(model.sep.item[p])}, face {int(model.sep.f_local[r])})"
    return f"column {j}"
