"""The set-partitioning MILP of formulation.md §2 (eqs. 6-8) on HiGHS.

    min   t_max + (α / N_V) Σ_j c_j b_j
    s.t.  Σ_j V_ij b_j = 1             every waypoint exactly once   (eq. 6)
          Σ_{j ∈ P_p} b_j = 1          every UAV exactly one column  (eq. 7)
          Σ_{j ∈ P_p} c_j b_j <= t_max  for every UAV p              (eq. 8)

Its LP relaxation is weak (the fractional makespan averages long and short
columns), so the model HiGHS sees is made tight without changing the optimum:

- Columns that cannot be part of an assignment better than a known one (from
  `mask_search`) are left out.
- With shortest-path distances (the triangle inequality holds), dropping a
  waypoint from a column never lengthens it, so "exactly once" can be relaxed
  to "at least once" (eq. 6 as >=): any cover shortcuts to a partition that is
  no worse.
- With α = 0 the objective is the makespan alone, and eq. 8 moves into the
  column set: "is there an assignment with makespan < T?" is the MILP of eqs.
  6-7 over the columns shorter than T, and only the maximal ones are needed
  (every subset of a short column is short). Each feasible answer lowers T;
  an infeasible one proves the incumbent optimal. A last MILP then picks,
  among the makespan-optimal assignments, one of least total flight time.
- With α > 0, eqs. 6-8 go to HiGHS as written, with t_max bounded below by the
  least makespan (found as above), and columns pruned by what the other UAVs
  must at least fly (`_rest_bound`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from planner.assignment.columns import Columns
from planner.assignment.mask_search import least_total_search
from planner.assignment.problem import AssignmentInputError, AssignmentStatus, InfeasibleError
from planner.highs import MilpRun, MilpStatus, solve_milp

#: Relative tolerance on times when comparing columns with a threshold.
_RTOL = 1e-9
#: Safety cap on the rounds of the makespan threshold loop.
_MAX_ROUNDS = 200
#: Above this many columns the α = 0 tie-break uses local search instead of a MILP
#: (HiGHS's root cuts on very many near-identical columns take seconds).
TIE_BREAK_MAX_COLUMNS = 2000


@dataclass(frozen=True)
class PartitionSolution:
    """Chosen subset mask per UAV, with HiGHS's proof."""

    masks: tuple[int, ...]
    #: FEASIBLE: stopped by the safety time limit with an incumbent.
    status: AssignmentStatus
    #: Proven lower bound on the objective of formulation.md §2.
    lower_bound: float
    #: Columns in the largest MILP given to HiGHS.
    n_columns: int
    #: HiGHS's own run time [s], summed over its solves.
    run_time_s: float
    #: "milp" when HiGHS proved the bound, else "waypoint".
    bound_source: str


def solve_set_partition(
    columns: Columns,
    start_masks: tuple[int, ...],
    *,
    seed: int = 0,
    time_limit_s: float = 10.0,
    tie_break: bool = True,
) -> PartitionSolution:
    """Optimal choice of one column per UAV covering every waypoint once (eqs. 6-8).

    `start_masks` is a feasible assignment (one subset per UAV, e.g. from
    `search_masks`); it is the incumbent the MILP must beat.
    """
    pr = columns.problem
    if pr.n_wp == 0:
        return PartitionSolution((0,) * pr.n_uav, AssignmentStatus.OPTIMAL, 0.0, 0, 0.0, "milp")
    _check_start(columns, start_masks)
    if pr.alpha == 0.0 and columns.metric:
        return _solve_makespan(columns, start_masks, seed, time_limit_s, tie_break)
    return _solve_weighted(columns, start_masks, seed, time_limit_s)


def _check_start(columns: Columns, masks: tuple[int, ...]) -> None:
    pr = columns.problem
    if len(masks) != pr.n_uav:
        raise AssignmentInputError(f"start_masks: need {pr.n_uav} masks, got {len(masks)}")
    union = 0
    for s in masks:
        if union & s:
            raise AssignmentInputError("start_masks: subsets overlap")
        union |= s
    if union != (1 << pr.n_wp) - 1:
        raise AssignmentInputError("start_masks: subsets do not cover every waypoint")


def waypoint_bound(columns: Columns) -> float:
    """max over waypoints of the best single-waypoint column: a lower bound on t_max.

    (Only with the triangle inequality: otherwise a detour can be shorter; 0 then.)
    """
    n = columns.problem.n_wp
    if not columns.metric:
        return 0.0
    singles = columns.time[:, 1 << np.arange(n)]
    return float(np.max(np.min(singles, axis=0))) if n else 0.0


def _objective(columns: Columns, masks: tuple[int, ...] | list[int]) -> float:
    pr = columns.problem
    t = columns.time[np.arange(pr.n_uav), np.asarray(masks)]
    return float(np.max(t) + pr.alpha / pr.n_uav * np.sum(t))


def _makespan(columns: Columns, masks: tuple[int, ...] | list[int]) -> float:
    return float(np.max(columns.time[np.arange(columns.problem.n_uav), np.asarray(masks)]))


def _min_makespan(
    columns: Columns, start: tuple[int, ...] | list[int], seed: int, time_limit_s: float
) -> tuple[list[int], float, bool, float, int]:
    """Least makespan: lower the threshold until the covering MILP is infeasible.

    Needs the triangle inequality. Returns (masks, makespan, proven, HiGHS time,
    largest column count).
    """
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    time = columns.time
    best = list(start)
    t_best = _makespan(columns, best)
    run_time = 0.0
    largest = 0
    for _ in range(_MAX_ROUNDS):
        short = time < t_best * (1 - _RTOL)
        keep = np.zeros_like(short)
        for p in range(m):
            keep[p] = maximal_columns(short[p], n)
        keep[:, 0] = False  # a UAV with no short column simply takes none (eq. 7 as <=)
        uav, mask = np.nonzero(keep)
        largest = max(largest, int(uav.size))
        if uav.size == 0 or np.bitwise_or.reduce(mask) != (1 << n) - 1:
            return best, t_best, True, run_time, largest
        out = _cover_milp(uav, mask, n, m, np.zeros(uav.size), seed, time_limit_s)
        run_time += out.run_time_s
        if out.status is MilpStatus.INFEASIBLE:
            return best, t_best, True, run_time, largest
        if out.x is None:
            break
        best = _shortcut(_picked(out, uav, mask), m)
        t_best = _makespan(columns, best)
    return best, t_best, False, run_time, largest


def _solve_makespan(
    columns: Columns,
    start: tuple[int, ...],
    seed: int,
    time_limit_s: float,
    tie_break: bool,
) -> PartitionSolution:
    """α = 0: least makespan, then (tie-break) least total time at that makespan."""
    m = columns.problem.n_uav
    best, t_best, proven, run_time, largest = _min_makespan(columns, start, seed, time_limit_s)
    if tie_break and m > 1:
        best, extra, size = _least_total(columns, best, t_best, seed, time_limit_s)
        run_time += extra
        largest = max(largest, size)
    return PartitionSolution(
        masks=tuple(best),
        status=AssignmentStatus.OPTIMAL if proven else AssignmentStatus.FEASIBLE,
        lower_bound=t_best if proven else waypoint_bound(columns),
        n_columns=largest,
        run_time_s=run_time,
        bound_source="milp" if proven else "waypoint",
    )


def _least_total(
    columns: Columns, best: list[int], t_best: float, seed: int, time_limit_s: float
) -> tuple[list[int], float, int]:
    """Among assignments of makespan <= t_best, one of least total flight time.

    Exact (a min-sum partitioning MILP) up to TIE_BREAK_MAX_COLUMNS columns, else
    the best found by local search in the column table.
    """
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    time = columns.time
    cap = t_best * (1 + _RTOL)
    keep = time <= cap
    uav, mask = np.nonzero(keep)
    if uav.size > TIE_BREAK_MAX_COLUMNS:
        return least_total_search(columns, best, cap), 0.0, 0
    cost = time[uav, mask]
    start = np.zeros(uav.size)
    for p, s in enumerate(best):
        start[np.nonzero((uav == p) & (mask == s))[0][0]] = 1.0
    bits = ((mask[:, None] >> np.arange(n)) & 1).astype(bool)
    k = int(uav.size)
    out = solve_milp(
        cost, _matrix(bits, uav, n, m, cost_rows=None), np.ones(n + m), np.ones(n + m),
        np.zeros(k), np.ones(k), np.ones(k, dtype=bool),
        seed=seed, time_limit_s=time_limit_s, start=start, presolve=False,
    )
    if out.x is None:
        return best, out.run_time_s, k
    chosen = _shortcut(_picked(out, uav, mask), m)
    if _objective(columns, chosen) > cap or (
        np.sum(time[np.arange(m), chosen]) > np.sum(time[np.arange(m), best])
    ):
        return best, out.run_time_s, k
    return chosen, out.run_time_s, k


def feasible_partition(
    columns: Columns, *, seed: int = 0, time_limit_s: float = 10.0
) -> tuple[int, ...]:
    """Some assignment within every UAV's endurance (eqs. 6-7 alone), or InfeasibleError."""
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    keep = np.isfinite(columns.time)
    keep[:, 0] = False
    uav, mask = np.nonzero(keep)
    covered = int(np.bitwise_or.reduce(mask)) if mask.size else 0
    if covered != (1 << n) - 1:
        missing = ", ".join(pr.waypoint_ids[i] for i in range(n) if not covered >> i & 1)
        raise InfeasibleError(f"assignment: waypoint(s) {missing} out of every UAV's reach")
    if columns.metric:
        out = _cover_milp(uav, mask, n, m, columns.time[uav, mask], seed, time_limit_s)
    else:
        bits = ((mask[:, None] >> np.arange(n)) & 1).astype(bool)
        a = _matrix(bits, uav, n, m, cost_rows=None)
        k = int(uav.size)
        out = solve_milp(
            columns.time[uav, mask], a,
            np.concatenate([np.ones(n), np.full(m, -np.inf)]), np.ones(n + m),
            np.zeros(k), np.ones(k), np.ones(k, dtype=bool),
            seed=seed, time_limit_s=time_limit_s,
        )
    if out.x is None:
        if out.status is MilpStatus.INFEASIBLE:
            raise InfeasibleError(
                "assignment: no split of the waypoints between the UAVs keeps every "
                "UAV's flight time within its endurance"
            )
        raise InfeasibleError(f"assignment: HiGHS found no feasible split ({out.highs_status})")
    return tuple(_shortcut(_picked(out, uav, mask), m))


def _solve_weighted(
    columns: Columns, start: tuple[int, ...], seed: int, time_limit_s: float
) -> PartitionSolution:
    """α > 0 (or distances without the triangle inequality): eqs. 6-8 as written."""
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    weight = pr.alpha / m
    time = columns.time
    # The least makespan bounds t_max from below, which closes most of the weak
    # LP relaxation's gap; its assignment may also be a better start.
    t_floor, run_time = 0.0, 0.0
    if columns.metric:
        fast, t_fast, proven, run_time, _ = _min_makespan(columns, start, seed, time_limit_s)
        if proven:
            t_floor = t_fast
        if _objective(columns, fast) < _objective(columns, start):
            start = tuple(fast)
    upper = _objective(columns, start)
    # With column j = (p, S) chosen, some other UAV flies to each waypoint outside
    # S: the objective is at least max(t_floor, c_j, r_j) + w (c_j + r_j), where
    # r_j is the longest of those single flights.
    rest = _rest_bound(columns)
    with np.errstate(invalid="ignore"):  # 0 * inf: such a column is out anyway
        least = np.maximum(np.maximum(time, t_floor), rest) + weight * (time + rest)
    keep = np.isfinite(time) & (least <= upper * (1 + _RTOL))
    keep[np.arange(m), np.asarray(start)] = True
    keep[:, 0] = True
    uav, mask = np.nonzero(keep)
    cost = time[uav, mask]
    k = int(uav.size)
    bits = ((mask[:, None] >> np.arange(n)) & 1).astype(bool)
    a = _matrix(bits, uav, n, m, cost_rows=cost)
    tmax_col = sp.csc_matrix(
        (-np.ones(m), (n + m + np.arange(m), np.zeros(m, dtype=int))), shape=(n + 2 * m, 1)
    )
    matrix = sp.hstack([a, tmax_col], format="csc")
    obj = np.concatenate([weight * cost, [1.0]])
    cover_lo = np.ones(n)
    cover_hi = np.full(n, np.inf) if columns.metric else np.ones(n)
    row_lo = np.concatenate([cover_lo, np.ones(m), np.full(m, -np.inf)])
    row_hi = np.concatenate([cover_hi, np.ones(m), np.zeros(m)])
    x0 = np.zeros(k + 1)
    for p, s in enumerate(start):
        x0[np.nonzero((uav == p) & (mask == s))[0][0]] = 1.0
    x0[-1] = float(np.max(time[np.arange(m), np.asarray(start)]))
    out = solve_milp(
        obj,
        matrix,
        row_lo,
        row_hi,
        np.concatenate([np.zeros(k), [t_floor]]),
        np.concatenate([np.ones(k), [np.inf]]),
        np.concatenate([np.ones(k, dtype=bool), [False]]),
        seed=seed,
        time_limit_s=time_limit_s,
        start=x0,
        presolve=False,
    )
    if out.x is None:
        if out.status is MilpStatus.INFEASIBLE:
            raise InfeasibleError("assignment: no feasible split of the waypoints")
        return PartitionSolution(
            tuple(start), AssignmentStatus.FEASIBLE, max(t_floor, waypoint_bound(columns)), k,
            run_time + out.run_time_s, "milp" if t_floor > 0 else "waypoint",
        )
    chosen = _shortcut(_picked(out, uav, mask), m)
    if _objective(columns, chosen) > upper:
        chosen = list(start)
    proven = out.status is MilpStatus.OPTIMAL
    return PartitionSolution(
        masks=tuple(chosen),
        status=AssignmentStatus.OPTIMAL if proven else AssignmentStatus.FEASIBLE,
        lower_bound=min(max(out.dual_bound, t_floor), _objective(columns, chosen)),
        n_columns=k,
        run_time_s=run_time + out.run_time_s,
        bound_source="milp",
    )


def _rest_bound(columns: Columns) -> np.ndarray:
    """(n_uav, 2^n): for UAV p taking S, the longest best single flight by another UAV
    to a waypoint outside S (0 if S is everything or there is no other UAV)."""
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    size = 1 << n
    singles = columns.time[:, 1 << np.arange(n)]  # (m, n)
    masks = np.arange(size)
    out = np.zeros((m, size))
    if m == 1 or not columns.metric:  # a detour may beat the direct flight otherwise
        return out
    full = size - 1
    for p in range(m):
        others = np.min(np.delete(singles, p, axis=0), axis=0)  # (n,)
        worst = np.zeros(size)  # max of `others` over the members of a mask
        for i in range(n):
            has = (masks >> i) & 1 == 1
            worst[has] = np.maximum(worst[has], others[i])
        out[p] = worst[full ^ masks]
    return out


def _cover_milp(
    uav: np.ndarray,
    mask: np.ndarray,
    n: int,
    m: int,
    cost: np.ndarray,
    seed: int,
    time_limit_s: float,
    start: np.ndarray | None = None,
) -> MilpRun:
    """Eq. 6 as >= 1 and eq. 7 as <= 1 (a UAV may take no column: it stays home)."""
    bits = ((mask[:, None] >> np.arange(n)) & 1).astype(bool)
    a = _matrix(bits, uav, n, m, cost_rows=None)
    k = int(uav.size)
    return solve_milp(
        cost,
        a,
        np.concatenate([np.ones(n), np.full(m, -np.inf)]),
        np.concatenate([np.full(n, np.inf), np.ones(m)]),
        np.zeros(k),
        np.ones(k),
        np.ones(k, dtype=bool),
        seed=seed,
        time_limit_s=time_limit_s,
        start=start,
    )


def _matrix(
    bits: np.ndarray, uav: np.ndarray, n: int, m: int, *, cost_rows: np.ndarray | None
) -> sp.csc_matrix:
    """Rows: waypoints (eq. 6), UAVs (eq. 7) and, with costs, the makespan rows (eq. 8)."""
    k = uav.size
    col_w, row_w = np.nonzero(bits)
    cols = [col_w, np.arange(k)]
    rows = [row_w, n + uav]
    vals = [np.ones(col_w.size), np.ones(k)]
    n_rows = n + m
    if cost_rows is not None:
        nz = cost_rows > 0
        cols.append(np.arange(k)[nz])
        rows.append(n + m + uav[nz])
        vals.append(cost_rows[nz])
        n_rows += m
    return sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, k)
    )


def _picked(out: MilpRun, uav: np.ndarray, mask: np.ndarray) -> list[tuple[int, int]]:
    assert out.x is not None
    picked = np.nonzero(out.x[: uav.size] > 0.5)[0]
    return [(int(uav[j]), int(mask[j])) for j in picked]


def _shortcut(picked: list[tuple[int, int]], m: int) -> list[int]:
    """Masks per UAV with every waypoint kept only in the first column covering it."""
    out: dict[int, int] = {}
    taken = 0
    for p, s in sorted(picked):
        own = s & ~taken
        out[p] = out.get(p, 0) | own
        taken |= own
    return [out.get(p, 0) for p in range(m)]


def maximal_columns(feasible: np.ndarray, n: int) -> np.ndarray:
    """Members of a downward-closed family of subsets that no member extends by one waypoint."""
    masks = np.arange(feasible.size)
    extendable = np.zeros(feasible.size, dtype=bool)
    for i in range(n):
        bit = 1 << i
        without = (masks & bit) == 0
        extendable[without] |= feasible[masks[without] | bit]
    return feasible & ~extendable
